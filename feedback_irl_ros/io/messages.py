"""Parse and validate operator-feedback messages (JSON in ``std_msgs/String``).

Each feedback kind has its own topic (:data:`TOPIC_FOR_KIND`) and JSON Schema
(``msg_schemas/<kind>.schema.json``).  A message is one JSON object:

=================  ==========================================  =====================
kind               body                                        extra checks
=================  ==========================================  =====================
``demonstration``  ``{"trajectory": SEG}``                     ``T`` states if given
                                                               as states/actions
``preference``     ``{"preferred": SEG, "rejected": SEG}``
``star_rating``    ``{"segment": SEG, "stars": k}``            JSON integer,
                                                               ``1 <= k <= max_stars``
``oracle``         ``{"segment": SEG, "reward": r}``           ``r`` finite
=================  ==========================================  =====================

plus the optional metadata ``"id"`` (1..128 characters), ``"source"`` (up to
128 characters) and ``"stamp"`` (seconds since the Unix epoch, a number
``>= 0``).  No other property is allowed, so typos are reported instead of
ignored.  ``SEG`` is ``{"states": [...], "actions": [...]}`` or
``{"feature_counts": [K numbers]}`` or
``{"feature_counts": {"indices": [...], "values": [...]}}``.

:func:`parse_message` runs, in order, and stops at the first failure:

1. the byte-size limit (:class:`MessageLimits`);
2. strict JSON decoding (``NaN``/``Infinity`` tokens and duplicate keys refused);
3. the per-list size limits (cheap ``len`` checks, before schema validation so
   that an oversized list never costs a full validation pass);
4. JSON Schema validation with a compiled, cached validator
   (:mod:`feedback_irl_ros.io.schemas`);
5. semantic validation against the MDP (index ranges, lengths, finiteness,
   star range, full-horizon demonstrations);
6. reduction to a :class:`~feedback_irl_ros.core.feedback.FeedbackItem`.

Every rejection is a :class:`MessageError` whose ``field`` is a path into the
message (``"preferred.states[3]"``, ``"segment.feature_counts.indices[2]"``,
``"stars"``, or ``"(root)"`` for the message as a whole) and whose ``reason``
is meant for the operator.

Offline, the ``learn`` command reads JSON Lines files with one
``{"kind": ..., "message": {...}}`` object per line (:mod:`.feedback_files`); the
errors and their wording are :mod:`.message_errors`.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from dataclasses import field as dc_field
from typing import Any

import numpy as np

from ..core.feedback import (
    KINDS,
    FeedbackError,
    FeedbackItem,
    SparseCounts,
    segment_feature_counts,
)
from ..core.mdp import MDP
from .message_errors import (
    ROOT,
    MessageError,
    best_schema_error,
    join_field,
    short_json,
)
from .schemas import get_validator

__all__ = [
    "DEFAULT_LIMITS",
    "KIND_FOR_TOPIC",
    "TOPIC_FOR_KIND",
    "MessageError",
    "MessageLimits",
    "ParsedMessage",
    "check_max_stars",
    "decode_json",
    "encode_message",
    "json_default",
    "kind_validator",
    "parse_decoded",
    "parse_message",
    "segment_counts",
    "validate_against_schema",
]

#: Topic (relative name) each feedback kind is published on.
TOPIC_FOR_KIND: dict[str, str] = {
    "demonstration": "feedback/demonstration",
    "preference": "feedback/preference",
    "star_rating": "feedback/star_rating",
    "oracle": "feedback/oracle",
}
#: Inverse of :data:`TOPIC_FOR_KIND`.
KIND_FOR_TOPIC: dict[str, str] = {topic: kind for kind, topic in TOPIC_FOR_KIND.items()}

#: The segment-valued properties of each kind, in FeedbackItem.counts order.
_SEGMENT_FIELDS: dict[str, tuple[str, ...]] = {
    "demonstration": ("trajectory",),
    "preference": ("preferred", "rejected"),
    "star_rating": ("segment",),
    "oracle": ("segment",),
}
assert tuple(TOPIC_FOR_KIND) == KINDS


# ----------------------------------------------------------------------------- limits / result
@dataclass(frozen=True)
class MessageLimits:
    """Size limits that bound the work one message can cause (node parameters).

    Attributes
    ----------
    max_message_bytes : int
        Largest accepted encoded message (UTF-8 bytes); for JSONL input, the
        whole line.  Checked before decoding.
    max_segment_length : int
        Most states (and actions) in one ``{states, actions}`` segment.
    max_sparse_entries : int
        Most ``indices``/``values`` entries of one sparse ``feature_counts``
        (duplicates count, they are summed later).
    """

    max_message_bytes: int = 1_000_000
    max_segment_length: int = 10_000
    max_sparse_entries: int = 100_000

    def __post_init__(self) -> None:
        for name in ("max_message_bytes", "max_segment_length", "max_sparse_entries"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f"MessageLimits.{name} must be an integer >= 1, got {value!r}")


#: The default limits.
DEFAULT_LIMITS = MessageLimits()


@dataclass(frozen=True)
class ParsedMessage:
    """A validated feedback message.

    Attributes
    ----------
    kind : str
        One of :data:`~feedback_irl_ros.core.feedback.KINDS`.
    item : FeedbackItem
        The feedback reduced to feature counts, ``item.item_id == item_id``.
    item_id : str or None
        The message's ``"id"``.
    source : str or None
        The message's ``"source"``.
    stamp : float or None
        The message's ``"stamp"`` (seconds since the Unix epoch).
    message : dict
        The decoded JSON object as received (not copied; do not mutate).
    """

    kind: str
    item: FeedbackItem
    item_id: str | None
    source: str | None
    stamp: float | None
    message: dict = dc_field(repr=False, compare=False)

    @property
    def query_id(self) -> str | None:
        """The suggested query this message answers (``"query_id"``), if any."""
        value = self.message.get("query_id") if isinstance(self.message, dict) else None
        return value if isinstance(value, str) else None


# ----------------------------------------------------------------------------- decoding
def _reject_constant(token: str) -> Any:
    raise MessageError(ROOT, f"non-finite number {token} is not allowed")


def _object_without_duplicates(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    obj = dict(pairs)
    if len(obj) != len(pairs):
        seen: set[str] = set()
        for key, _ in pairs:
            if key in seen:
                raise MessageError(ROOT, f"duplicate key {key!r} in a JSON object")
            seen.add(key)
    return obj


_DECODER = json.JSONDecoder(
    parse_constant=_reject_constant, object_pairs_hook=_object_without_duplicates
)

Payload = str | bytes | bytearray | Mapping[str, Any]


def _check_size(payload: str | bytes | bytearray, limit: int) -> None:
    n = len(payload)
    if isinstance(payload, str) and limit < 4 * n <= 4 * limit:
        n = len(
            payload.encode("utf-8", "surrogatepass")
        )  # only when the char count is not conclusive
    if n > limit:
        raise MessageError(ROOT, f"message of {n} bytes exceeds max_message_bytes = {limit}")


def _decode(payload: str | bytes | bytearray, limits: MessageLimits) -> Any:
    """Size check then strict JSON decoding; every failure is a ``(root)`` :class:`MessageError`."""
    _check_size(payload, limits.max_message_bytes)
    if isinstance(payload, (bytes, bytearray)):
        try:
            payload = bytes(payload).decode("utf-8")
        except UnicodeDecodeError as exc:
            raise MessageError(ROOT, f"not valid UTF-8 (byte {exc.start})") from None
    try:
        return _DECODER.decode(payload)
    except json.JSONDecodeError as exc:
        raise MessageError(
            ROOT, f"invalid JSON: {exc.msg} (line {exc.lineno}, column {exc.colno})"
        ) from None
    except RecursionError:
        raise MessageError(ROOT, "invalid JSON: nested too deeply") from None


def decode_json(payload: str | bytes | bytearray, limits: MessageLimits = DEFAULT_LIMITS) -> Any:
    """Decode JSON text as the learner does: size limit, then strict decoding.

    ``NaN``/``Infinity`` tokens and duplicate keys are refused, so that a station's tools
    (``python -m feedback_irl_ros sign``) see exactly the object the learner will see.

    Raises
    ------
    MessageError
        Field ``"(root)"``.
    """
    return _decode(payload, limits)


# ----------------------------------------------------------------------------- schema stage
def _check_list_limits(kind: str, obj: Any, mdp: MDP, limits: MessageLimits) -> None:
    """O(1)-per-list size checks, run before schema validation (which is O(length))."""
    if not isinstance(obj, dict):
        return
    for key in _SEGMENT_FIELDS[kind]:
        seg = obj.get(key)
        if not isinstance(seg, dict):
            continue
        _check_list_lengths(
            seg, ("states", "actions"), key, "max_segment_length", limits.max_segment_length
        )
        counts = seg.get("feature_counts")
        if isinstance(counts, list) and len(counts) > mdp.n_features:
            raise MessageError(
                f"{key}.feature_counts",
                f"expected {mdp.n_features} values (one per feature), got {len(counts)}",
            )
        if isinstance(counts, dict):
            _check_list_lengths(
                counts,
                ("indices", "values"),
                f"{key}.feature_counts",
                "max_sparse_entries",
                limits.max_sparse_entries,
            )


def _check_list_lengths(
    obj: dict, names: Sequence[str], path: str, limit_name: str, limit: int
) -> None:
    """Reject a list field of ``obj`` longer than ``limit`` (the :class:`MessageLimits` ``limit_name``).

    Parameters
    ----------
    obj : dict
        A decoded JSON object (a segment or its sparse feature counts).
    names : sequence of str
        The fields to check; a missing or non-list field is left to the schema.
    path : str
        Where ``obj`` is in the message (the error's field is ``path.name``).
    limit_name, limit : str, int
        The limit, by name (for the message) and value.

    Raises
    ------
    MessageError
        The first field that is too long.
    """
    for name in names:
        values = obj.get(name)
        if isinstance(values, list) and len(values) > limit:
            raise MessageError(
                f"{path}.{name}", f"{len(values)} entries exceed {limit_name} = {limit}"
            )


def validate_against_schema(kind: str, obj: Any) -> None:
    """Validate a decoded message against its kind's JSON Schema.

    Parameters
    ----------
    kind : str
        Feedback kind (a key of :data:`TOPIC_FOR_KIND`).
    obj : object
        The decoded JSON value.

    Raises
    ------
    MessageError
        The most relevant violation, with ``field`` built from the error's path
        (``"preferred.states[3]"``); a missing or unexpected property is named
        in ``field`` itself (``"rejected"``, ``"trajectory.foo"``).
    """
    validator = kind_validator(kind)
    try:
        errors = list(validator.iter_errors(obj))
    except RecursionError:
        raise MessageError(ROOT, "nested too deeply") from None
    if errors:
        raise best_schema_error(errors)


def kind_validator(kind: str) -> Any:
    """The compiled schema validator of ``kind``; an unknown kind is a :class:`MessageError` on ``kind``."""
    if kind not in TOPIC_FOR_KIND:
        raise MessageError(
            "kind", f"unknown feedback kind {short_json(kind)}; expected one of {', '.join(KINDS)}"
        )
    return get_validator(kind)


# ----------------------------------------------------------------------------- semantic stage
def _check_index_range(values: list, upper: int, field: str, what: str) -> None:
    """Values are schema-checked non-negative ints; name the first one ``>= upper``."""
    if values and max(values) >= upper:
        i = next(i for i, v in enumerate(values) if v >= upper)
        raise MessageError(f"{field}[{i}]", f"{what} index {values[i]} out of range [0, {upper})")


def _finite_array(values: list, field: str) -> np.ndarray:
    """``values`` as float64, naming the first non-finite entry (``1e400`` decodes to inf)."""
    try:
        arr = np.asarray(values, dtype=np.float64)
    except OverflowError:  # an integer too large for a float
        arr = None
    if arr is not None and np.isfinite(arr).all():
        return arr
    for i, v in enumerate(values):
        try:
            finite = math.isfinite(float(v))
        except OverflowError:
            finite = False
        if not finite:
            raise MessageError(f"{field}[{i}]", f"must be a finite number, got {short_json(v)}")
    raise MessageError(field, "must hold finite numbers")  # not reached: some entry is not finite


def _check_finite(value: Any, field: str) -> float:
    try:
        number = float(value)
    except OverflowError:
        number = math.inf
    if not math.isfinite(number):
        raise MessageError(field, f"must be a finite number, got {short_json(value)}")
    return number


def segment_counts(seg: dict, path: str, mdp: MDP, full_horizon: bool) -> SparseCounts:
    """Validate one schema-valid SEG against the MDP and reduce it to its feature count."""
    n_features = mdp.n_features
    if "feature_counts" in seg:
        counts = seg["feature_counts"]
        where = f"{path}.feature_counts"
        if isinstance(counts, list):
            if len(counts) != n_features:
                raise MessageError(
                    where, f"expected {n_features} values (one per feature), got {len(counts)}"
                )
            return SparseCounts.from_dense(_finite_array(counts, where))
        indices, values = counts["indices"], counts["values"]
        if len(indices) != len(values):
            raise MessageError(where, f"{len(indices)} indices but {len(values)} values")
        _check_index_range(indices, n_features, f"{where}.indices", "feature")
        _finite_array(values, f"{where}.values")
        return SparseCounts.from_pairs(indices, values)

    states, actions = seg["states"], seg["actions"]
    n = len(states)
    if full_horizon and n != mdp.horizon:
        raise MessageError(
            f"{path}.states",
            f"a demonstration must cover the full horizon: expected {mdp.horizon} states, got {n}",
        )
    _check_index_range(states, mdp.n_states, f"{path}.states", "state")
    if mdp.state_only_features:
        if len(actions) not in (n, n - 1):
            raise MessageError(
                f"{path}.actions",
                f"expected {n} or {n - 1} actions for {n} states "
                f"(state-only features), got {len(actions)}",
            )
    elif len(actions) != n:
        raise MessageError(
            f"{path}.actions",
            f"expected {n} actions for {n} states (state-action features), got {len(actions)}",
        )
    _check_index_range(actions, mdp.n_actions, f"{path}.actions", "action")
    return segment_feature_counts(mdp, states, actions)


def _build(kind: str, obj: dict, mdp: MDP, max_stars: int) -> ParsedMessage:
    """Semantic validation of a schema-valid message and conversion to a FeedbackItem."""
    counts = []
    for key in _SEGMENT_FIELDS[kind]:
        try:
            counts.append(
                segment_counts(obj[key], key, mdp, full_horizon=(kind == "demonstration"))
            )
        except FeedbackError as exc:
            raise MessageError(join_field(key, exc.field), exc.reason) from None
    value: float | None = None
    if kind == "star_rating":
        stars = obj["stars"]
        if stars > max_stars:
            raise MessageError("stars", f"must be <= max_stars = {max_stars}, got {stars}")
        value = stars
    elif kind == "oracle":
        value = _check_finite(obj["reward"], "reward")
    stamp = obj.get("stamp")
    if stamp is not None:
        stamp = _check_finite(stamp, "stamp")
    item_id = obj.get("id")
    source = obj.get("source")
    try:
        item = FeedbackItem(
            kind, tuple(counts), value, item_id, source, _demonstration_steps(kind, obj)
        )
    except FeedbackError as exc:
        raise MessageError(exc.field, exc.reason) from None
    return ParsedMessage(
        kind=kind, item=item, item_id=item_id, source=source, stamp=stamp, message=obj
    )


def _demonstration_steps(kind: str, obj: dict) -> np.ndarray | None:
    """``(t, s_t, a_t)`` of a demonstration given as states and actions (validated already), else None.

    A state-only trajectory may omit its last action: that step gets ``a = -1`` (no
    action to explain).
    """
    if kind != "demonstration" or "states" not in obj["trajectory"]:
        return None
    states, actions = obj["trajectory"]["states"], obj["trajectory"]["actions"]
    padded = list(actions[: len(states)]) + [-1] * max(len(states) - len(actions), 0)
    return np.column_stack([np.arange(len(states)), states, padded]).astype(np.int32)


def check_max_stars(max_stars: int) -> None:
    """Refuse a ``max_stars`` that is not an integer >= 1 (a caller's error, not the message's)."""
    if (
        not isinstance(max_stars, (int, np.integer))
        or isinstance(max_stars, bool)
        or max_stars < 1
    ):
        raise ValueError(f"max_stars must be an integer >= 1, got {max_stars!r}")


def parse_decoded(
    kind: str, obj: Any, mdp: MDP, max_stars: int, limits: MessageLimits
) -> ParsedMessage:
    """Stages 3-6 of :func:`parse_message` on an already decoded message (a JSON Lines record's)."""
    kind_validator(kind)
    _check_list_limits(kind, obj, mdp, limits)
    validate_against_schema(kind, obj)
    return _build(kind, obj, mdp, max_stars)


# ----------------------------------------------------------------------------- public API
def parse_message(
    kind: str,
    payload: Payload,
    mdp: MDP,
    *,
    max_stars: int = 10,
    limits: MessageLimits = DEFAULT_LIMITS,
) -> ParsedMessage:
    """Parse, validate and reduce one feedback message.

    Parameters
    ----------
    kind : str
        ``"demonstration"``, ``"preference"``, ``"star_rating"`` or ``"oracle"``
        (known from the topic the message arrived on).
    payload : str, bytes or dict
        The JSON text (``std_msgs/String.data``) or an already decoded object.
        A dict skips the byte-size limit and JSON decoding (it must hold plain
        JSON types: lists, not tuples or arrays); everything else still applies.
    mdp : MDP
        The world model indices and lengths are checked against.
    max_stars : int
        Highest allowed star rating (lowest is 1).
    limits : MessageLimits
        Size limits.

    Returns
    -------
    ParsedMessage

    Raises
    ------
    MessageError
        Naming the offending field; see the module docstring for the order of checks.
    ValueError
        ``max_stars`` is not an integer >= 1 (a configuration error, not a bad message).
    """
    check_max_stars(max_stars)
    kind_validator(kind)
    if isinstance(payload, (str, bytes, bytearray)):
        obj = _decode(payload, limits)
    else:
        obj = payload
    return parse_decoded(kind, obj, mdp, max_stars, limits)


def parse_stored_message(
    kind: str, payload: str | bytes, mdp: MDP, *, max_stars: int = 1_000_000
) -> ParsedMessage:
    """Rebuild a message that was validated when it was accepted (a durable store's payload).

    Skips the JSON Schema check, which is about two thirds of :func:`parse_message`'s
    cost, so reloading a store of a million items takes tens of seconds instead of
    minutes.  The semantic checks against the MDP still run, and a payload that is
    not a well-formed message (a tampered or foreign store) raises
    :class:`MessageError` instead of anything else.
    """
    if kind not in _SEGMENT_FIELDS:
        raise MessageError("kind", f"unknown feedback kind {kind!r}")
    try:
        obj = json.loads(payload)
        if not isinstance(obj, dict):
            raise TypeError("not a JSON object")
        return _build(kind, obj, mdp, max_stars)
    except MessageError:
        raise
    except (ValueError, TypeError, KeyError, AttributeError) as exc:
        raise MessageError(
            "(root)", f"stored payload is not a valid {kind} message: {exc}"
        ) from None


def json_default(value: Any) -> Any:
    """``json.dumps`` ``default``: NumPy arrays and scalars as JSON lists and numbers."""
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"{type(value).__name__} is not JSON serialisable")


def encode_message(kind: str, body: Mapping[str, Any]) -> str:
    """Compact JSON text of a message body, for publishers and tests.

    The body is not validated (tests encode malformed messages on purpose);
    NumPy scalars and arrays are converted to JSON numbers and lists.

    Raises
    ------
    MessageError
        Unknown ``kind`` (field ``"kind"``).
    ValueError
        ``body`` contains NaN or an infinity, which JSON cannot carry.
    """
    kind_validator(kind)
    return json.dumps(body, separators=(",", ":"), allow_nan=False, default=json_default)
