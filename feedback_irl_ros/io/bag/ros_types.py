"""The ROS 2 message types a bag records, taken from the ``rosbags`` type store.

``rosbags`` (pure Python, no ROS installation needed) ships the ROS 2 Jazzy
message types.  From its type store come

* the schema text of each recorded type (:data:`MESSAGE_DEFINITIONS`): the
  ``ros2msg`` definition ``rosbags`` itself writes into rosbag2 MCAP files,
  the type followed, for each nested type, by ``"=" * 80``, ``MSG: pkg/Type``
  and that type's fields;
* the RIHS01 type description hashes (:data:`TYPE_DESCRIPTION_HASHES`), the
  ``topic_type_hash`` / ``type_description_hash`` of ROS 2 Jazzy;
* the CDR (de)serialization of the messages.

The functions here are what the node and the offline tools need on top of
that: ``std_msgs/msg/String`` to and from ``str``, and
``std_msgs/msg/Float64MultiArray`` to and from an N-d array following the
``MultiArrayLayout`` convention.  Errors are :class:`ValueError` (malformed
CDR names the type) or :class:`UnicodeDecodeError` (text that is not UTF-8).
"""

from __future__ import annotations

import math
import struct
from collections.abc import Sequence
from typing import Any

import numpy as np
from rosbags.serde import SerdeError
from rosbags.typesys import Stores, get_typestore

__all__ = [
    "MESSAGE_DEFINITIONS",
    "RECORDED_TYPES",
    "TYPESTORE",
    "TYPE_DESCRIPTION_HASHES",
    "deserialize_float64_multiarray",
    "deserialize_string",
    "serialize_float64_multiarray",
    "serialize_string",
]

#: The ROS 2 Jazzy type store of ``rosbags``.
TYPESTORE = get_typestore(Stores.ROS2_JAZZY)

#: The message types a :class:`~feedback_irl_ros.io.bag.BagWriter` records: the feedback topics
#: and the learner's status (String), its reward weights (Float64MultiArray) and diagnostics.
RECORDED_TYPES: tuple[str, ...] = (
    "std_msgs/msg/String",
    "std_msgs/msg/Float64MultiArray",
    "diagnostic_msgs/msg/DiagnosticArray",
)

#: Full ``ros2msg`` schema text per recorded type, nested types included.
MESSAGE_DEFINITIONS: dict[str, str] = {
    msgtype: TYPESTORE.generate_msgdef(msgtype, ros_version=2)[0] for msgtype in RECORDED_TYPES
}

#: RIHS01 type description hashes (``type_description_hash`` / ``topic_type_hash``), ROS 2 Jazzy.
TYPE_DESCRIPTION_HASHES: dict[str, str] = {
    msgtype: TYPESTORE.hash_rihs01(msgtype) for msgtype in RECORDED_TYPES
}

_STRING = "std_msgs/msg/String"
_FLOAT64_MULTIARRAY = "std_msgs/msg/Float64MultiArray"
_ENCAPSULATIONS = {b"\x00\x00": False, b"\x00\x01": True}  # plain CDR: big, little endian
#: What the generated deserializers raise on data that ends early or does not fit the type.
_MALFORMED = (SerdeError, struct.error, IndexError)


def _check_text(text: str, what: str) -> None:
    if not isinstance(text, str):
        raise TypeError(f"{what} must be a string, got {text!r}")
    if "\x00" in text:
        raise ValueError(f"ROS strings cannot contain NUL characters ({what})")


# Library CDR instead of a hand-written codec: within 10% of its speed (docs/decisions/004-library-cdr.md).
def _serialize(message: object, msgtype: str) -> bytes:
    """Little-endian CDR of ``message`` with the type store's generated serializer.

    What ``TYPESTORE.serialize_cdr`` runs, without its read-only view (which costs a copy).
    """
    msgdef = TYPESTORE.get_msgdef(msgtype)
    raw = bytearray(4 + msgdef.getsize_cdr(0, message, TYPESTORE))
    raw[1] = 1  # encapsulation CDR_LE: 00 01 00 00
    msgdef.serialize_cdr_le(memoryview(raw)[4:], 0, message, TYPESTORE)
    return bytes(raw)


def _deserialize(data: bytes | bytearray | memoryview, msgtype: str) -> Any:
    """Decode plain CDR of ``msgtype``, either byte order.

    Like ``TYPESTORE.deserialize_cdr`` but trailing bytes are accepted: Fast
    CDR (rclpy) pads after an empty trailing sequence, which ``rosbags``
    rejects as a size mismatch.
    """
    view = memoryview(data).cast("B")
    if len(view) < 4:
        raise ValueError(f"{msgtype}: CDR data too short ({len(view)} bytes)")
    little_endian = _ENCAPSULATIONS.get(bytes(view[:2]))
    if little_endian is None:
        raise ValueError(
            f"{msgtype}: unsupported CDR encapsulation {bytes(view[:4]).hex()} (want plain CDR)"
        )
    msgdef = TYPESTORE.get_msgdef(msgtype)
    decode = msgdef.deserialize_cdr_le if little_endian else msgdef.deserialize_cdr_be
    try:
        message, _ = decode(view[4:], 0, msgdef.cls, TYPESTORE)
    except UnicodeDecodeError:
        raise
    except (*_MALFORMED, ValueError) as exc:
        raise ValueError(f"{msgtype}: CDR data truncated or malformed ({exc})") from None
    return message


# ---------------------------------------------------------------------------- std_msgs/msg/String
def serialize_string(text: str) -> bytes:
    """CDR (little-endian, with encapsulation header) of ``std_msgs/msg/String``.

    Byte-identical to ``rclpy.serialization.serialize_message(String(data=text))``.
    """
    _check_text(text, "String.data")
    return _serialize(TYPESTORE.types[_STRING](data=text), _STRING)


def deserialize_string(data: bytes | bytearray | memoryview) -> str:
    """Inverse of :func:`serialize_string` (little- or big-endian CDR).

    An empty string without its NUL terminator (length 0) is accepted too.
    """
    if len(data) == 8 and bytes(data[4:]) == bytes(4) and bytes(data[:2]) in _ENCAPSULATIONS:
        return ""
    text: str = _deserialize(data, _STRING).data
    return text


# ---------------------------------------------------------------------------- Float64MultiArray
def serialize_float64_multiarray(
    array: np.ndarray | Sequence[float], labels: Sequence[str]
) -> bytes:
    """CDR of ``std_msgs/msg/Float64MultiArray`` for an N-d array.

    Parameters
    ----------
    array : array_like of float
        Any shape; written in C order.
    labels : sequence of str
        One label per dimension, outermost first (``len(labels) == array.ndim``).

    Notes
    -----
    Follows the ``MultiArrayLayout`` convention: ``dim[i].size`` is the shape,
    ``dim[i].stride`` the product of the sizes from dimension ``i`` inward
    (so ``dim[0].stride`` is the element count), ``data_offset`` is 0.
    Padding bytes are zero (rclpy leaves them uninitialised); after an empty
    array there is no trailing alignment padding (Fast CDR adds some; both
    forms decode everywhere but in ``rosbags``, which rejects the padded one).
    """
    arr = np.ascontiguousarray(array, dtype=np.float64)
    labels = list(labels)
    if len(labels) != arr.ndim:
        raise ValueError(f"{arr.ndim}-d array needs {arr.ndim} labels, got {len(labels)}")
    types = TYPESTORE.types
    dims = []
    for i, label in enumerate(labels):
        if not isinstance(label, str):
            raise TypeError(f"labels must be strings, got {label!r}")
        _check_text(label, "MultiArrayDimension.label")
        dims.append(
            types["std_msgs/msg/MultiArrayDimension"](
                label=label, size=arr.shape[i], stride=int(math.prod(arr.shape[i:]))
            )
        )
    message = types[_FLOAT64_MULTIARRAY](
        layout=types["std_msgs/msg/MultiArrayLayout"](dim=dims, data_offset=0),
        data=arr.reshape(-1),
    )
    return _serialize(message, _FLOAT64_MULTIARRAY)


def deserialize_float64_multiarray(
    data: bytes | bytearray | memoryview,
) -> tuple[np.ndarray, list[str]]:
    """Decode ``std_msgs/msg/Float64MultiArray`` CDR into ``(array, labels)``.

    The array gets the shape of ``layout.dim`` (1-d when there are no dims),
    honouring ``data_offset`` and the dimension strides; it is a fresh,
    writable copy.
    """
    what = _FLOAT64_MULTIARRAY
    message = _deserialize(data, what)
    dims = message.layout.dim
    labels = [str(d.label) for d in dims]
    sizes = [int(d.size) for d in dims]
    strides = [int(d.stride) for d in dims]
    offset = int(message.layout.data_offset)
    flat = np.asarray(message.data, dtype=np.float64)
    n_dims = len(sizes)
    if not sizes:
        return flat[offset:].copy(), labels
    shape = tuple(sizes)
    count = math.prod(shape)
    dense = [math.prod(sizes[i:]) for i in range(n_dims)]
    if strides == dense or count == 0:
        if offset + count > flat.size:
            raise ValueError(f"{what}: layout needs {offset + count} values, data has {flat.size}")
        return flat[offset : offset + count].reshape(shape).copy(), labels
    # General strides: element (i, j, k) is at offset + stride[1]*i + stride[2]*j + k.
    mult = [strides[i + 1] for i in range(n_dims - 1)] + [1]
    last = offset + sum(m * (s - 1) for m, s in zip(mult, sizes))
    if last >= flat.size:
        raise ValueError(f"{what}: strides {strides} reach element {last}, data has {flat.size}")
    view = np.lib.stride_tricks.as_strided(
        flat[offset:], shape=shape, strides=[8 * m for m in mult]
    )
    return np.array(view), labels
