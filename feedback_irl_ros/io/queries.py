"""The wire forms of active queries: a station's ``query_candidates`` in, ``query_suggestions`` out.

Both are JSON (``msg_schemas/query_candidates.schema.json`` and ``query_suggestions.schema.json``).
Candidates go through the same decoding, schema and MDP checks as feedback messages, so a bad one
is refused with the field and the reason; suggestions are validated before they leave, so that a
station can trust the form it receives.
"""

from __future__ import annotations

import json
from typing import Any

from ..core.feedback import FeedbackError
from ..core.mdp import MDP
from ..core.queries import QuerySegment, Suggestions
from .message_errors import MessageError, best_schema_error, join_field
from .messages import MessageLimits, decode_json, segment_counts
from .schemas import get_validator

__all__ = ["encode_suggestions", "parse_query_candidates", "validate_suggestions"]


def _validate(name: str, obj: Any) -> None:
    try:
        errors = list(get_validator(name).iter_errors(obj))
    except RecursionError:
        raise MessageError("(root)", "nested too deeply") from None
    if errors:
        raise best_schema_error(errors)


def parse_query_candidates(
    payload: str | bytes,
    mdp: MDP,
    *,
    limits: MessageLimits = MessageLimits(),  # noqa: B008
) -> list[QuerySegment]:
    """The segments of a ``query_candidates`` message, reduced to feature counts.

    Raises
    ------
    MessageError
        Not JSON, not of the schema, or a segment that does not fit the MDP (``field`` names it:
        ``segments[2].segment.states``).
    """
    obj = decode_json(payload, limits)
    _validate("query_candidates", obj)
    source = obj.get("source")
    out = []
    seen: set[str] = set()
    for i, entry in enumerate(obj["segments"]):
        where = f"segments[{i}]"
        if entry["id"] in seen:
            raise MessageError(join_field(where, "id"), f"repeated segment id {entry['id']!r}")
        seen.add(entry["id"])
        try:
            counts = segment_counts(entry["segment"], f"{where}.segment", mdp, False)
        except FeedbackError as exc:
            raise MessageError(join_field(f"{where}.segment", exc.field), exc.reason) from None
        out.append(QuerySegment(entry["id"], counts, entry["segment"], "station", source))
    return out


def validate_suggestions(obj: Any) -> None:
    """Check a ``query_suggestions`` object against its schema.

    Raises
    ------
    MessageError
        The most relevant violation.
    """
    _validate("query_suggestions", obj)


def encode_suggestions(suggestions: Suggestions) -> str:
    """The ``query_suggestions`` JSON text of a batch (validated)."""
    obj = suggestions.as_dict()
    validate_suggestions(obj)
    return json.dumps(obj, separators=(",", ":"))
