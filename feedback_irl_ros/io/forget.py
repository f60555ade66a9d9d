"""Forget requests: the JSON of ``feedback/forget``, parsed and checked, and its outcome as JSON.

A request names stored feedback items by any combination of ``ids``, ``source``
and a received-time range (``since <= received < until``, seconds since the
epoch); an item is forgotten when it meets every criterion given.  The request
may carry its own ``id`` (applied once however often it is received: a re-sent
request, or one replayed from a bag), ``requested_by`` and ``reason`` (kept in
the store's ``forgets`` table) and ``purge`` (also erase what the items said).
The schema is ``msg_schemas/forget.schema.json``; the learner's outcome is
:func:`outcome_json` (published on ``feedback/forget/result``).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Any

from jsonschema.exceptions import best_match

from .message_errors import ROOT, MessageError, format_path
from .messages import DEFAULT_LIMITS, decode_json
from .schemas import get_forget_validator
from .store import Selection

__all__ = ["FORGET_RESULT_TOPIC", "FORGET_TOPIC", "ForgetRequest", "encode_forget", "parse_forget"]

#: The topic that carries forget requests, and the one that carries their outcomes.
FORGET_TOPIC = "feedback/forget"
FORGET_RESULT_TOPIC = "feedback/forget/result"


@dataclass(frozen=True)
class ForgetRequest:
    """A checked forget request.

    Attributes
    ----------
    selection : Selection
    reason, requested_by, request_id : str or None
    purge : bool
    """

    selection: Selection
    reason: str | None = None
    requested_by: str | None = None
    request_id: str | None = None
    purge: bool = False

    def as_json(self) -> dict[str, Any]:
        """The request as the JSON object :func:`parse_forget` reads."""
        out = self.selection.as_json()
        for key, value in (
            ("reason", self.reason),
            ("requested_by", self.requested_by),
            ("id", self.request_id),
        ):
            if value is not None:
                out[key] = value
        if self.purge:
            out["purge"] = True
        return out


def parse_forget(text: str | bytes) -> ForgetRequest:
    """Parse and check one forget request (strict JSON, then its schema).

    Raises
    ------
    MessageError
        Naming the field and the reason (``"(root)"`` for the message as a whole).
    """
    obj = decode_json(text, DEFAULT_LIMITS)
    if not isinstance(obj, dict):
        raise MessageError(ROOT, "must be a JSON object")
    error = best_match(get_forget_validator().iter_errors(obj))
    if error is not None:
        path = format_path(list(error.absolute_path)) or ROOT
        if error.validator == "anyOf" and not error.absolute_path:
            raise MessageError(ROOT, "give at least one of ids, source, since, until")
        if error.validator == "additionalProperties":
            extra = sorted(set(obj) - set(error.schema.get("properties", {})))
            raise MessageError(str(extra[0]) if extra else ROOT, "unexpected property")
        raise MessageError(path, error.message)
    try:
        selection = Selection(
            ids=tuple(obj["ids"]) if "ids" in obj else None,
            source=obj.get("source"),
            since=obj.get("since"),
            until=obj.get("until"),
        )
    except ValueError as exc:
        name, _, reason = str(exc).partition(": ")
        raise MessageError(name, reason) from None
    return ForgetRequest(
        selection,
        obj.get("reason"),
        obj.get("requested_by"),
        obj.get("id"),
        bool(obj.get("purge")),
    )


def encode_forget(request: ForgetRequest) -> str:
    """Compact JSON text of a request."""
    return json.dumps(request.as_json(), separators=(",", ":"), allow_nan=False)
