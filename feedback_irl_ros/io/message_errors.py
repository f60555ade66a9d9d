"""Why a feedback message was rejected: :class:`MessageError`, and the most useful schema error.

A rejection names a *field*, a path into the message (``"preferred.states[3]"``,
``"stars"``, or ``"(root)"`` for the message as a whole), and a *reason* meant for
the operator.  jsonschema reports every violation it finds; :func:`best_schema_error`
picks the one an operator should fix first (the deepest in the ``oneOf`` branch the
message meant, a missing or unexpected property by name) and words it.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from typing import Any

from jsonschema.exceptions import ValidationError, best_match

__all__ = [
    "ARTICLE",
    "ROOT",
    "MessageError",
    "best_schema_error",
    "describe_value",
    "format_path",
    "join_field",
    "json_type",
    "short_json",
]

#: The field of an error about the message as a whole.
ROOT = "(root)"


class MessageError(ValueError):
    """A feedback message was rejected.

    Parameters
    ----------
    field : str
        Where the problem is: a dotted/indexed path such as
        ``"preferred.states[3]"``, a top-level name such as ``"stars"``, or
        ``"(root)"`` for the message as a whole (size, JSON syntax).
    reason : str
        Human-readable explanation.

    Notes
    -----
    ``str(exc) == f"{field}: {reason}"``.
    """

    def __init__(self, field: str, reason: str) -> None:
        super().__init__(f"{field}: {reason}")
        self.field = field
        self.reason = reason

    def __reduce__(self) -> tuple:  # keep picklable despite the two-argument constructor
        return (type(self), (self.field, self.reason))

    def prefixed(self, prefix: str) -> MessageError:
        """The same error with its ``field`` nested under ``prefix`` (e.g. ``"message"``)."""
        return MessageError(join_field(prefix, self.field), self.reason)


def join_field(prefix: str, name: str) -> str:
    """``join_field("preferred", "states[3]") == "preferred.states[3]"``; ``(root)`` is the identity."""
    if not prefix or prefix == ROOT:
        return name or ROOT
    if not name or name == ROOT:
        return prefix
    return prefix + name if name.startswith("[") else f"{prefix}.{name}"


def format_path(parts: Sequence[Any]) -> str:
    """jsonschema path parts ``["preferred", "states", 3]`` -> ``"preferred.states[3]"``."""
    out = ""
    for part in parts:
        if isinstance(part, int):
            out += f"[{part}]"
        else:
            out = f"{out}.{part}" if out else str(part)
    return out or ROOT


def short_json(value: Any, limit: int = 40) -> str:
    """A compact JSON-ish rendering of ``value`` for error messages, truncated."""
    try:
        text = json.dumps(value, separators=(",", ":"), allow_nan=True, default=repr)
    except (TypeError, ValueError, RecursionError):
        text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def json_type(value: Any) -> str:
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "boolean"
    if isinstance(value, int):
        return "integer"
    if isinstance(value, float):
        return "number"
    if isinstance(value, str):
        return "string"
    if isinstance(value, (list, tuple)):
        return "array"
    if isinstance(value, Mapping):
        return "object"
    return type(value).__name__


def describe_value(value: Any) -> str:
    """``'number 2.5'``, ``'string "abc"'``, ``'an empty object'`` ..."""
    kind = json_type(value)
    if kind == "object" and not value:
        return "an empty object"
    if kind == "array" and not value:
        return "an empty array"
    return f"{kind} {short_json(value)}"


ARTICLE = {
    "integer": "an integer",
    "number": "a number",
    "string": "a string",
    "array": "an array",
    "object": "an object",
    "boolean": "a boolean",
    "null": "null",
}


# ----------------------------------------------------------------------------- schema errors
def _matches_type(instance: Any, schema_type: Any) -> bool:
    types = schema_type if isinstance(schema_type, list) else [schema_type]
    return any(
        json_type(instance) == t or (t == "number" and json_type(instance) == "integer")
        for t in types
    )


def _pick_branch(error: ValidationError) -> int | None:
    """The ``oneOf`` alternative the sender evidently meant, or None when ambiguous.

    An alternative is a candidate when the instance has its JSON type and, for
    objects, at least one of its required properties.  ``{"states": ...}``
    therefore selects ``{states, actions}`` and its precise errors are reported,
    while ``{}`` or a mix of both forms gets the generic "must be A or B".
    """
    instance = error.instance
    candidates = []
    for index, branch in enumerate(error.validator_value):
        if not isinstance(branch, dict):
            continue
        if "type" in branch and not _matches_type(instance, branch["type"]):
            continue
        required = branch.get("required", [])
        if (
            isinstance(instance, dict)
            and required
            and not any(name in instance for name in required)
        ):
            continue
        candidates.append(index)
    return candidates[0] if len(candidates) == 1 else None


def _one_of_reason(error: ValidationError) -> str:
    titles = [b.get("title", "?") for b in error.validator_value if isinstance(b, dict)]
    instance = error.instance
    if isinstance(instance, dict) and instance:
        got = "got keys " + ", ".join(sorted(map(str, instance)))
    else:
        got = "got " + describe_value(instance)
    return f"must be {' or '.join(titles)} ({got})"


def _select_error(
    errors: list[ValidationError], parent: ValidationError | None = None
) -> tuple[ValidationError, bool]:
    """Most relevant error; ``(error, True)`` when it is an ambiguous ``oneOf`` to report as a whole.

    :func:`jsonschema.exceptions.best_match` ranks the errors; when its pick lies
    inside a ``oneOf``, we instead descend into the alternative chosen by
    :func:`_pick_branch` (best_match's depth heuristic can otherwise blame the
    wrong form of a segment).
    """
    best = best_match(errors)
    chain = []
    node: ValidationError | None = best
    while node is not None and node is not parent:
        chain.append(node)
        node = node.parent
    for ancestor in reversed(chain):  # outermost first
        if ancestor.validator != "oneOf":
            continue
        branch = _pick_branch(ancestor)
        sub = [
            e
            for e in ancestor.context
            if e.relative_schema_path and e.relative_schema_path[0] == branch
        ]
        if branch is None or not sub:
            return ancestor, True
        return _select_error(sub, ancestor)
    return best, False


def _schema_error(error: ValidationError, ambiguous_one_of: bool) -> MessageError:
    path = format_path(error.absolute_path)
    keyword, value, instance = error.validator, error.validator_value, error.instance
    if ambiguous_one_of or keyword == "oneOf":
        return MessageError(path, _one_of_reason(error))
    if keyword == "required" and isinstance(instance, dict):
        missing = [name for name in value if name not in instance]
        if missing:
            return MessageError(join_field(path, missing[0]), "required property is missing")
    if keyword == "additionalProperties" and isinstance(instance, dict):
        allowed = list(error.schema.get("properties", {}))
        extra = [str(k) for k in instance if k not in allowed]
        if extra:
            also = f"; also unexpected: {', '.join(extra[1:])}" if len(extra) > 1 else ""
            return MessageError(
                join_field(path, extra[0]),
                f"unexpected property (allowed: {', '.join(allowed)}){also}",
            )
    if keyword == "type":
        types = value if isinstance(value, list) else [value]
        want = " or ".join(ARTICLE.get(str(t), str(t)) for t in types)
        return MessageError(path, f"must be {want}, got {describe_value(instance)}")
    if keyword == "minimum":
        return MessageError(path, f"must be >= {value}, got {short_json(instance)}")
    if keyword == "maximum":
        return MessageError(path, f"must be <= {value}, got {short_json(instance)}")
    if keyword == "minItems":
        return MessageError(
            path, "must not be empty" if value == 1 else f"must have at least {value} items"
        )
    if keyword == "maxItems":
        return MessageError(path, f"must have at most {value} items, got {len(instance)}")
    if keyword == "minLength":
        return MessageError(
            path, "must not be empty" if value == 1 else f"must have at least {value} characters"
        )
    if keyword == "maxLength":
        return MessageError(path, f"must have at most {value} characters, got {len(instance)}")
    message = error.message
    return MessageError(path, message if len(message) <= 200 else message[:197] + "...")


def best_schema_error(errors: Sequence[ValidationError]) -> MessageError:
    """The violation among ``errors`` (of one validation) that the operator should fix first."""
    return _schema_error(*_select_error(list(errors)))
