"""Conversions between NumPy / plain Python values and ROS 2 messages, and the QoS profiles.

This is the only place that knows how the learner's arrays and reports look
on the wire:

* :func:`array_to_multiarray` / :func:`multiarray_to_array`:
  ``std_msgs/msg/Float64MultiArray`` with one ``MultiArrayDimension`` per
  array axis, outermost first, ``stride`` = product of the sizes from that
  axis inward (so ``dim[0].stride`` is the element count), ``data_offset = 0``
  and the data in C order as an ``array.array('d')``;
* :func:`diagnostic_status` / :func:`diagnostic_array`: ``diagnostic_msgs``
  messages (``DiagnosticStatus.level`` is a one-byte ``bytes`` value such as
  ``b'\\x00'``);
* :func:`string_message` / :func:`string_from_cdr`: ``std_msgs/msg/String``
  built from text and decoded from raw CDR (subscriptions created with
  ``raw=True`` receive the serialized bytes, which the node also records);
* the QoS profiles of the interface (:data:`FEEDBACK_QOS`, :data:`LATCHED_QOS`,
  :data:`EVENT_QOS`, :data:`DIAGNOSTICS_QOS`);
* :func:`take_pending`: drain the messages already queued on a subscription
  from inside its callback, so that a burst becomes one batch (one store
  transaction) instead of one executor round trip per message.
"""

from __future__ import annotations

import array
import math
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import numpy as np
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from std_msgs.msg import Float64MultiArray, MultiArrayDimension, String

from ..io.bag import deserialize_string
from .rclpy_private import take_queued

__all__ = [
    "DIAGNOSTICS_QOS",
    "EVENT_QOS",
    "FEEDBACK_QOS",
    "FEEDBACK_QUEUE_DEPTH",
    "LATCHED_QOS",
    "LEVELS",
    "MultiArrayLayoutError",
    "array_to_multiarray",
    "diagnostic_array",
    "diagnostic_status",
    "level_name",
    "multiarray_to_array",
    "reliable_qos",
    "string_from_cdr",
    "string_message",
    "take_pending",
    "time_from_ns",
]

#: History depth of the feedback subscriptions: deep enough for bursts from several stations.
FEEDBACK_QUEUE_DEPTH = 10_000


def reliable_qos(depth: int, durability: DurabilityPolicy) -> QoSProfile:
    """A reliable QoS profile keeping the last ``depth`` messages (as every topic of the package has)."""
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=depth,
        reliability=ReliabilityPolicy.RELIABLE,
        durability=durability,
    )


#: Feedback inputs: reliable + volatile (what ``ros2 topic pub`` offers) with a deep queue.
FEEDBACK_QOS = reliable_qos(FEEDBACK_QUEUE_DEPTH, DurabilityPolicy.VOLATILE)

#: Latched outputs (``reward_weights``, ``policy``, ``learner_status``): a late subscriber
#: that asks for transient-local durability gets the latest message at once.
LATCHED_QOS = reliable_qos(1, DurabilityPolicy.TRANSIENT_LOCAL)

#: Event streams (``feedback/rejected``, ``operator_sim/evaluation``): reliable, volatile.
EVENT_QOS = reliable_qos(1000, DurabilityPolicy.VOLATILE)

#: ``/diagnostics``, as ``diagnostic_updater`` publishes it (reliable, volatile, depth 10).
DIAGNOSTICS_QOS = reliable_qos(10, DurabilityPolicy.VOLATILE)


# ----------------------------------------------------------------------------- multi-arrays
class MultiArrayLayoutError(ValueError):
    """A ``Float64MultiArray`` whose layout does not describe its data."""


def array_to_multiarray(
    values: np.ndarray | Sequence[float], labels: Sequence[str]
) -> Float64MultiArray:
    """An N-d float array as ``std_msgs/msg/Float64MultiArray``.

    Parameters
    ----------
    values : array_like of float
        Any shape; copied in C order.
    labels : sequence of str
        One label per axis, outermost first (``len(labels) == values.ndim``),
        e.g. ``("t", "s", "a")`` for a ``(T, S, A)`` policy.

    Returns
    -------
    Float64MultiArray
        ``layout.dim[i] = (labels[i], shape[i], prod(shape[i:]))``, ``data_offset = 0``.

    Raises
    ------
    ValueError
        Wrong number of labels, or a dimension too large for ``uint32``.
    """
    arr = np.ascontiguousarray(values, dtype=np.float64)
    labels = list(labels)
    if len(labels) != arr.ndim:
        raise ValueError(f"a {arr.ndim}-d array needs {arr.ndim} labels, got {len(labels)}")
    msg = Float64MultiArray()
    dims = []
    for i, label in enumerate(labels):
        stride = int(math.prod(arr.shape[i:]))
        if stride >= 2**32:
            raise ValueError(
                f"array of shape {arr.shape} is too large for a MultiArrayLayout (uint32 strides)"
            )
        dims.append(MultiArrayDimension(label=str(label), size=int(arr.shape[i]), stride=stride))
    msg.layout.dim = dims
    msg.layout.data_offset = 0
    data = array.array("d")
    data.frombytes(arr.tobytes())
    msg.data = data
    return msg


def multiarray_to_array(msg: Float64MultiArray) -> tuple[np.ndarray, list[str]]:
    """Decode a ``Float64MultiArray`` into ``(array, labels)``.

    Honours ``data_offset`` and general strides (element ``(i, j, k)`` is at
    ``offset + dim[1].stride * i + dim[2].stride * j + k``); a message without
    dims decodes to a 1-d array.  The result is a fresh, writable copy.

    Raises
    ------
    MultiArrayLayoutError
        The layout needs more data than the message has.
    """
    flat = np.frombuffer(msg.data, dtype=np.float64) if len(msg.data) else np.zeros(0)
    offset = int(msg.layout.data_offset)
    dims = list(msg.layout.dim)
    labels = [d.label for d in dims]
    if not dims:
        return flat[offset:].copy(), labels
    sizes = [int(d.size) for d in dims]
    strides = [int(d.stride) for d in dims]
    count = math.prod(sizes)
    dense = [math.prod(sizes[i:]) for i in range(len(sizes))]
    if strides == dense or count == 0:
        if offset + count > flat.size:
            raise MultiArrayLayoutError(
                f"layout {sizes} needs {offset + count} values, data has {flat.size}"
            )
        return flat[offset : offset + count].reshape(sizes).copy(), labels
    mult = [strides[i + 1] for i in range(len(sizes) - 1)] + [1]
    last = offset + sum(m * (s - 1) for m, s in zip(mult, sizes))
    if last >= flat.size:
        raise MultiArrayLayoutError(
            f"strides {strides} reach element {last}, data has {flat.size}"
        )
    view = np.lib.stride_tricks.as_strided(
        flat[offset:], shape=sizes, strides=[8 * m for m in mult]
    )
    return np.array(view), labels


# ----------------------------------------------------------------------------- diagnostics
#: Diagnostic level names and their ``DiagnosticStatus.level`` bytes.
LEVELS: dict[str, bytes] = {
    "OK": DiagnosticStatus.OK,
    "WARN": DiagnosticStatus.WARN,
    "ERROR": DiagnosticStatus.ERROR,
    "STALE": DiagnosticStatus.STALE,
}


def level_name(level: bytes | int) -> str:
    """``b'\\x01'`` (or ``1``) -> ``"WARN"``."""
    value = level[0] if isinstance(level, (bytes, bytearray)) else int(level)
    for name, raw in LEVELS.items():
        if raw[0] == value:
            return name
    return f"LEVEL_{value}"


def _level_bytes(level: str | bytes | int) -> bytes:
    if isinstance(level, str):
        try:
            return LEVELS[level.upper()]
        except KeyError:
            raise ValueError(
                f"unknown diagnostic level {level!r}; expected one of {sorted(LEVELS)}"
            ) from None
    if isinstance(level, (bytes, bytearray)):
        if len(level) != 1:
            raise ValueError(f"a diagnostic level is one byte, got {bytes(level)!r}")
        return bytes(level)
    return bytes([int(level)])


def _text(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return f"{value:.6g}"
    return str(value)


def diagnostic_status(
    level: str | bytes | int,
    name: str,
    message: str,
    hardware_id: str = "",
    values: Mapping[str, Any] | None = None,
) -> DiagnosticStatus:
    """Build a ``DiagnosticStatus``.

    Parameters
    ----------
    level : {"OK", "WARN", "ERROR", "STALE"} or bytes or int
    name, message, hardware_id : str
    values : mapping, optional
        Key values; values are rendered as text (floats with 6 significant
        digits, booleans as ``true``/``false``).
    """
    status = DiagnosticStatus()
    status.level = _level_bytes(level)
    status.name = name
    status.message = message
    status.hardware_id = hardware_id
    status.values = [KeyValue(key=str(k), value=_text(v)) for k, v in (values or {}).items()]
    return status


def time_from_ns(ns: int) -> Time:
    """``builtin_interfaces/Time`` from nanoseconds."""
    return Time(sec=int(ns // 1_000_000_000), nanosec=int(ns % 1_000_000_000))


def diagnostic_array(statuses: Iterable[DiagnosticStatus], stamp_ns: int) -> DiagnosticArray:
    """A ``DiagnosticArray`` with ``header.stamp`` at ``stamp_ns``."""
    msg = DiagnosticArray()
    msg.header.stamp = time_from_ns(stamp_ns)
    msg.status = list(statuses)
    return msg


# ----------------------------------------------------------------------------- strings
def string_message(text: str) -> String:
    """``std_msgs/msg/String`` holding ``text``."""
    return String(data=text)


def string_from_cdr(raw: bytes | bytearray | memoryview) -> str:
    """Decode the serialized ``std_msgs/msg/String`` a raw subscription receives.

    Raises
    ------
    ValueError
        Not a CDR-encoded ``String`` (wrong encapsulation, truncated, bad UTF-8).
    """
    try:
        return deserialize_string(raw)
    except UnicodeDecodeError as exc:
        raise ValueError(
            f"std_msgs/msg/String: data is not valid UTF-8 ({exc.reason} at byte {exc.start})"
        ) from None


# ----------------------------------------------------------------------------- subscriptions
def take_pending(subscription: Any, limit: int) -> list[tuple[Any, dict]]:
    """Take up to ``limit`` messages already queued on ``subscription``.

    Meant to be called from the subscription's own callback in a
    mutually-exclusive callback group: the executor only takes a message after
    the group admitted the callback, so nothing else takes from this
    subscription meanwhile, and a later wake-up that finds the queue empty is
    harmless (rclpy skips the callback when the take returns nothing).  rclpy has
    no public call for it: :func:`.rclpy_private.take_queued`.

    Returns
    -------
    list of (message, info)
        ``message`` as the subscription delivers it (bytes for ``raw=True``),
        ``info`` the rmw message info dict (``received_timestamp`` ...).  Empty
        when nothing is queued, or when this rclpy lacks the take API.
    """
    return take_queued(subscription, limit)
