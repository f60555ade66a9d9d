"""Feedback files: JSON Lines of ``{"kind": ..., "message": {...}}``, as ``learn`` reads them.

Each line goes through the same parser and validation as a message on a topic
(:func:`~.messages.parse_message`); an invalid line is reported with its path, line
number, field and reason (:class:`FeedbackFileError`), or skipped and counted.
"""

from __future__ import annotations

import json
import os
from collections.abc import Generator, Iterator, Mapping
from typing import Any

from ..core.feedback import KINDS
from ..core.mdp import MDP
from .message_errors import ROOT, MessageError, describe_value, short_json
from .messages import (
    DEFAULT_LIMITS,
    TOPIC_FOR_KIND,
    MessageLimits,
    ParsedMessage,
    check_max_stars,
    decode_json,
    json_default,
    kind_validator,
    parse_decoded,
)

__all__ = [
    "FeedbackFileError",
    "FeedbackFileReader",
    "encode_feedback_line",
    "parse_feedback_line",
    "read_feedback_jsonl",
]


def encode_feedback_line(kind: str, body: Mapping[str, Any]) -> str:
    """One JSON Lines record ``{"kind": ..., "message": ...}`` (no trailing newline); see :func:`encode_message`."""
    kind_validator(kind)
    return json.dumps(
        {"kind": kind, "message": body},
        separators=(",", ":"),
        allow_nan=False,
        default=json_default,
    )


_LINE_KEYS = ("kind", "message")
#: Optional keys of a line: ``received``, the receive time (seconds since the epoch, or null) that
#: ``export`` writes beside each message.
_OPTIONAL_LINE_KEYS = ("received",)


def parse_feedback_line(
    line: str | bytes, mdp: MDP, *, max_stars: int = 10, limits: MessageLimits = DEFAULT_LIMITS
) -> ParsedMessage:
    """Parse one JSON Lines record ``{"kind": "<kind>", "message": {...}}`` (and an optional ``received``).

    Parameters
    ----------
    line : str or bytes
        One line (surrounding whitespace is ignored).  ``limits.max_message_bytes``
        applies to the whole line.
    mdp, max_stars, limits
        As for :func:`parse_message`.

    Raises
    ------
    MessageError
        ``field`` is ``"(root)"`` (JSON, size, not an object), ``"kind"``,
        ``"message"`` or a path inside it, such as ``"message.preferred.states[3]"``.
    """
    check_max_stars(max_stars)
    record = decode_json(line, limits)
    if not isinstance(record, dict):
        raise MessageError(
            ROOT, f"must be an object {{kind, message}}, got {describe_value(record)}"
        )
    for key in record:
        if key not in _LINE_KEYS and key not in _OPTIONAL_LINE_KEYS:
            raise MessageError(str(key), "unexpected property (allowed: kind, message, received)")
    received = record.get("received")
    if received is not None and (
        isinstance(received, bool) or not isinstance(received, (int, float)) or received < 0
    ):
        raise MessageError(
            "received", f"must be null or a number >= 0, got {describe_value(received)}"
        )
    for key in _LINE_KEYS:
        if key not in record:
            raise MessageError(key, "required property is missing")
    kind, message = record["kind"], record["message"]
    if not isinstance(kind, str) or kind not in TOPIC_FOR_KIND:
        raise MessageError(
            "kind", f"unknown feedback kind {short_json(kind)}; expected one of {', '.join(KINDS)}"
        )
    if not isinstance(message, dict):
        raise MessageError("message", f"must be an object, got {describe_value(message)}")
    try:
        return parse_decoded(kind, message, mdp, max_stars, limits)
    except MessageError as exc:
        raise exc.prefixed("message") from None


class FeedbackFileError(ValueError):
    """An invalid line in a feedback JSON Lines file.

    Attributes
    ----------
    path : str
    line : int
        1-based physical line number.
    field, reason : str
        As in :class:`MessageError` (``field`` relative to the line's record,
        e.g. ``"message.stars"``).

    Notes
    -----
    ``str(exc) == f"{path}:{line}: {field}: {reason}"``.
    """

    def __init__(self, path: str | os.PathLike, line: int, field: str, reason: str) -> None:
        self.path = os.fspath(path)
        self.line = line
        self.field = field
        self.reason = reason
        super().__init__(f"{self.path}:{line}: {field}: {reason}")

    def __reduce__(self) -> tuple:
        return (type(self), (self.path, self.line, self.field, self.reason))


class FeedbackFileReader(Iterator[ParsedMessage]):
    """Iterate over the valid feedback of a JSON Lines file, one :class:`ParsedMessage` per record.

    Blank lines and lines whose first non-blank character is ``#`` are skipped.
    The file is read lazily (opened on the first ``next``) as UTF-8 (a BOM on
    the first line is tolerated), one line at a time.

    Parameters
    ----------
    path : str or os.PathLike
    mdp : MDP
    max_stars : int
    limits : MessageLimits
        ``max_message_bytes`` applies to each line.
    skip_invalid : bool
        False (default): the first invalid line raises :class:`FeedbackFileError`.
        True: invalid lines are skipped and recorded in :attr:`errors`.

    Attributes
    ----------
    errors : list of FeedbackFileError
        The skipped lines so far (only with ``skip_invalid``).
    n_records : int
        Non-blank, non-comment lines seen so far (valid or not).

    Raises
    ------
    OSError
        The file cannot be opened or read (from the first ``next``).
    """

    def __init__(
        self,
        path: str | os.PathLike,
        mdp: MDP,
        *,
        max_stars: int = 10,
        limits: MessageLimits = DEFAULT_LIMITS,
        skip_invalid: bool = False,
    ) -> None:
        check_max_stars(max_stars)
        self.path = os.fspath(path)
        self.mdp = mdp
        self.max_stars = max_stars
        self.limits = limits
        self.skip_invalid = skip_invalid
        self.errors: list[FeedbackFileError] = []
        self.n_records = 0
        self._lines = self._generate()

    def __iter__(self) -> FeedbackFileReader:
        return self

    def __next__(self) -> ParsedMessage:
        return next(self._lines)

    def close(self) -> None:
        """Close the file early (it closes by itself when exhausted)."""
        self._lines.close()

    def _generate(self) -> Generator[ParsedMessage, None, None]:
        with open(self.path, "rb") as fh:
            for lineno, raw in enumerate(fh, start=1):
                if lineno == 1 and raw.startswith(b"\xef\xbb\xbf"):
                    raw = raw[3:]
                text = raw.strip()
                if not text or text.startswith(b"#"):
                    continue
                self.n_records += 1
                try:
                    parsed = parse_feedback_line(
                        text, self.mdp, max_stars=self.max_stars, limits=self.limits
                    )
                except MessageError as exc:
                    err = FeedbackFileError(self.path, lineno, exc.field, exc.reason)
                    if not self.skip_invalid:
                        raise err from None
                    self.errors.append(err)
                    continue
                yield parsed


def read_feedback_jsonl(
    path: str | os.PathLike,
    mdp: MDP,
    *,
    max_stars: int = 10,
    limits: MessageLimits = DEFAULT_LIMITS,
    skip_invalid: bool = False,
) -> FeedbackFileReader:
    """Read a feedback JSON Lines file (the offline ``learn`` command's input).

    Returns a :class:`FeedbackFileReader`: iterate it for the
    :class:`ParsedMessage` of every valid record; with ``skip_invalid=True``
    inspect its ``errors`` afterwards.

    Examples
    --------
    >>> reader = read_feedback_jsonl("feedback.jsonl", mdp, skip_invalid=True)  # doctest: +SKIP
    >>> items = [m.item for m in reader]                                         # doctest: +SKIP
    >>> for err in reader.errors: print(err)                                     # doctest: +SKIP
    """
    return FeedbackFileReader(
        path, mdp, max_stars=max_stars, limits=limits, skip_invalid=skip_invalid
    )
