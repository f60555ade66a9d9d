"""rosbag2 bags in MCAP storage, written and read without ROS.

The node records what it receives and publishes as a *real* rosbag2 bag, the
same bytes ``ros2 bag record -s mcap`` (rosbag2 Jazzy, metadata version 9)
produces, so ``ros2 bag play``/``info``, Foxglove and the ``rosbags`` and
``mcap`` libraries can read it::

    <bag>/metadata.yaml          rosbag2_bagfile_information, version 9
    <bag>/<bag>_0.mcap           MCAP, profile "ros2", chunked + indexed
    <bag>/<bag>_1.mcap           ... (one file per ``max_file_bytes``)

Each MCAP file is laid out like ``rosbag2_storage_mcap`` writes it:

* header profile ``ros2``;
* one schema per message type: encoding ``ros2msg``, data = the full message
  definition text, i.e. the type's ``.msg`` file followed, for every
  dependency (depth first, each once, in sorted order per level), by
  ``"\\n" + "=" * 80 + "\\nMSG: pkg/Type\\n"`` and that type's ``.msg`` text
  (``LocalMessageDefinitionSource::get_full_text``);
* one channel per topic: message encoding ``cdr``, metadata
  ``offered_qos_profiles`` (a YAML *string* holding the list of QoS maps, v9
  spelling: ``keep_last``, ``reliable``, ``transient_local``...) and
  ``topic_type_hash`` (``RIHS01_...``);
* a ``rosbag2`` metadata record whose ``serialized_metadata`` is the YAML of
  the bag metadata, written right after opening and again before closing the
  file (the reader takes the last one);
* chunks of at most ``chunk_bytes`` with message indexes, then the summary
  (schemas, channels, statistics, chunk/metadata indexes, summary offsets).

Two deliberate differences to ``rosbag2_storage_mcap``'s defaults, neither
visible to readers: chunks are never compressed (rosbag2's default too) but
*do* carry CRC-32s (rosbag2 sets ``noChunkCRC``), which lets the reader detect
damaged chunks after a crash; and ``metadata.yaml`` is also rewritten
(atomically) at every file rollover, so a crash leaves it listing every
closed file.

In ``metadata.yaml`` (v9), ``offered_qos_profiles`` is a YAML *list* of maps
(before v9 it was a YAML string with integer enums), as encoded by rosbag2
Jazzy's ``convert<TopicMetadata>::encode``.

Crash behaviour
---------------
Closed files are complete.  The open file consists of whole chunks (each
finished by :meth:`BagWriter.flush` or when it reaches ``chunk_bytes``) and
possibly a partial one.  :class:`BagReader` reads such a file with a
non-seeking record scan up to the first incomplete or damaged record, warns,
and never raises; :func:`reindex` rewrites ``metadata.yaml`` (and, by
default, re-finishes the damaged file so every tool can read it).

This module does not import rclpy.  CDR helpers for ``std_msgs/msg/String``
and ``std_msgs/msg/Float64MultiArray`` are provided; other types may be
passed as CDR bytes serialized by the caller.
"""

from __future__ import annotations

import heapq
import io
import math
import os
import re
import struct
import tempfile
import threading
import time
import warnings
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np
import yaml
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.reader import SeekingReader
from mcap.records import Channel, Chunk, Footer, Header, Message, Metadata, Schema
from mcap.stream_reader import breakup_chunk
from mcap.writer import LIBRARY_IDENTIFIER, CompressionType, IndexType, Writer

__all__ = [
    "MESSAGE_DEFINITIONS",
    "METADATA_VERSION",
    "QOS_PRESETS",
    "TYPE_DESCRIPTION_HASHES",
    "BagError",
    "BagReader",
    "BagWarning",
    "BagWriter",
    "TopicInfo",
    "deserialize_float64_multiarray",
    "deserialize_string",
    "reindex",
    "serialize_float64_multiarray",
    "serialize_string",
]

#: rosbag2 metadata version written (rosbag2 Jazzy).
METADATA_VERSION = 9
ROS_DISTRO = "jazzy"
STORAGE_ID = "mcap"
METADATA_FILE = "metadata.yaml"
_MCAP_MAGIC = b"\x89MCAP0\r\n"
_CDR_LE = b"\x00\x01\x00\x00"
_CDR_BE = b"\x00\x00\x00\x00"
_INT64_MAX = 2**63 - 1
#: rmw's RMW_DURATION_INFINITE as rosbag2 writes it.
_INFINITE = {"sec": 9223372036, "nsec": 854775807}
_MSG_OVERHEAD = 1 + 8 + 2 + 4 + 8 + 8  # opcode, length, channel id, sequence, log/publish time


class BagError(RuntimeError):
    """A bag cannot be written or read; the message names the path."""


class BagWarning(UserWarning):
    """A recoverable bag problem (truncated file, missing metadata.yaml ...)."""


# ---------------------------------------------------------------------------- message definitions
# The interface files exactly as installed by ROS 2 Jazzy (std_msgs 5.3, diagnostic_msgs 5.3,
# builtin_interfaces 2.0): rosbag2 stores the raw text, comments included.
_MSG_FILES: dict[str, str] = {
    "std_msgs/msg/String": """\
# This was originally provided as an example message.
# It is deprecated as of Foxy
# It is recommended to create your own semantically meaningful message.
# However if you would like to continue using this please use the equivalent in example_msgs.

string data
""",
    "std_msgs/msg/Float64MultiArray": """\
# This was originally provided as an example message.
# It is deprecated as of Foxy
# It is recommended to create your own semantically meaningful message.
# However if you would like to continue using this please use the equivalent in example_msgs.

# Please look at the MultiArrayLayout message definition for
# documentation on all multiarrays.

MultiArrayLayout  layout        # specification of data layout
float64[]         data          # array of data
""",
    "std_msgs/msg/MultiArrayLayout": """\
# This was originally provided as an example message.
# It is deprecated as of Foxy
# It is recommended to create your own semantically meaningful message.
# However if you would like to continue using this please use the equivalent in example_msgs.

# The multiarray declares a generic multi-dimensional array of a
# particular data type.  Dimensions are ordered from outer most
# to inner most.
#
# Accessors should ALWAYS be written in terms of dimension stride
# and specified outer-most dimension first.
#
# multiarray(i,j,k) = data[data_offset + dim_stride[1]*i + dim_stride[2]*j + k]
#
# A standard, 3-channel 640x480 image with interleaved color channels
# would be specified as:
#
# dim[0].label  = "height"
# dim[0].size   = 480
# dim[0].stride = 3*640*480 = 921600  (note dim[0] stride is just size of image)
# dim[1].label  = "width"
# dim[1].size   = 640
# dim[1].stride = 3*640 = 1920
# dim[2].label  = "channel"
# dim[2].size   = 3
# dim[2].stride = 3
#
# multiarray(i,j,k) refers to the ith row, jth column, and kth channel.

MultiArrayDimension[] dim # Array of dimension properties
uint32 data_offset        # padding bytes at front of data
""",
    "std_msgs/msg/MultiArrayDimension": """\
# This was originally provided as an example message.
# It is deprecated as of Foxy
# It is recommended to create your own semantically meaningful message.
# However if you would like to continue using this please use the equivalent in example_msgs.

string label   # label of given dimension
uint32 size    # size of given dimension (in type units)
uint32 stride  # stride of given dimension
""",
    "diagnostic_msgs/msg/DiagnosticArray": """\
# This message is used to send diagnostic information about the state of the robot.
std_msgs/Header header # for timestamp
DiagnosticStatus[] status # an array of components being reported on
""",
    "diagnostic_msgs/msg/DiagnosticStatus": """\
# This message holds the status of an individual component of the robot.

# Possible levels of operations.
byte OK=0
byte WARN=1
byte ERROR=2
byte STALE=3

# Level of operation enumerated above.
byte level
# A description of the test/component reporting.
string name
# A description of the status.
string message
# A hardware unique string.
string hardware_id
# An array of values associated with the status.
KeyValue[] values

""",
    "diagnostic_msgs/msg/KeyValue": """\
# What to label this value when viewing.
string key
# A value to track over time.
string value
""",
    "std_msgs/msg/Header": """\
# Standard metadata for higher-level stamped data types.
# This is generally used to communicate timestamped data
# in a particular coordinate frame.

# Two-integer timestamp that is expressed as seconds and nanoseconds.
builtin_interfaces/Time stamp

# Transform frame with which this data is associated.
string frame_id
""",
    "builtin_interfaces/msg/Time": """\
# This message communicates ROS Time defined here:
# https://design.ros2.org/articles/clock_and_time.html

# The seconds component, valid over all int32 values.
int32 sec

# The nanoseconds component, valid in the range [0, 1e9), to be added to the seconds component.\x20
# e.g.
# The time -1.7 seconds is represented as {sec: -2, nanosec: 3e8}
# The time 1.7 seconds is represented as {sec: 1, nanosec: 7e8}
uint32 nanosec
""",
}

#: RIHS01 type description hashes (``type_description_hash`` / ``topic_type_hash``), ROS 2 Jazzy.
TYPE_DESCRIPTION_HASHES: dict[str, str] = {
    "std_msgs/msg/String": "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18",
    "std_msgs/msg/Float64MultiArray": "RIHS01_1025ddc6b9552d191f89ef1a8d2f60f3d373e28b283d8891ddcc974e8c55397f",
    "diagnostic_msgs/msg/DiagnosticArray": "RIHS01_5a8a36efb05fb25070fa0fb3810290c0e6cd4862b54a8fb975a1ee8dc55a333e",
}

# rosbag2_cpp's MSG_FIELD_TYPE_REGEX: the type at the start of each field line.
_FIELD_TYPE_RE = re.compile(r"(?:^|\n)\s*([a-zA-Z0-9_/]+)(?:\[[^\]]*\])?\s+")
_PRIMITIVES = frozenset(
    {
        "bool",
        "byte",
        "char",
        "float32",
        "float64",
        "int8",
        "uint8",
        "int16",
        "uint16",
        "int32",
        "uint32",
        "int64",
        "uint64",
        "string",
    }
)


def _msg_dependencies(text: str, package: str) -> list[str]:
    """Dependencies of a ``.msg`` text as ``pkg/Type``, sorted (a ``std::set`` in rosbag2)."""
    deps = set()
    for match in _FIELD_TYPE_RE.finditer(text):
        name = match.group(1)
        if name in _PRIMITIVES:
            continue
        deps.add(name if "/" in name else f"{package}/{name}")
    return sorted(deps)


def _full_definition(root: str) -> str:
    """Concatenate a type's definition with its dependencies the way rosbag2 Jazzy does."""
    seen: set[str] = set()

    def text_of(type_name: str) -> str:
        pkg, _, name = type_name.partition("/")
        name = name.split("/")[-1]
        return _MSG_FILES[f"{pkg}/msg/{name}"]

    def append(type_name: str, depth: int) -> str:
        if depth <= 0:
            raise RecursionError(f"message definition of {root} nests too deeply")
        text = text_of(type_name)
        out = text
        for dep in _msg_dependencies(text, type_name.partition("/")[0]):
            if dep not in seen:
                seen.add(dep)
                out += "\n" + "=" * 80 + "\nMSG: " + dep + "\n" + append(dep, depth - 1)
        return out

    return append(root, 50)


#: Full ``ros2msg`` schema text per supported message type, dependencies included.
MESSAGE_DEFINITIONS: dict[str, str] = {t: _full_definition(t) for t in TYPE_DESCRIPTION_HASHES}

# ---------------------------------------------------------------------------- QoS
#: QoS presets of :class:`TopicInfo` -> (reliability, durability, default depth).
QOS_PRESETS: dict[str, tuple[str, str, int]] = {
    "latched": ("reliable", "transient_local", 1),
    "reliable_volatile": ("reliable", "volatile", 10),
    "best_effort": ("best_effort", "volatile", 10),
}


@dataclass(frozen=True)
class TopicInfo:
    """A recorded topic.

    Attributes
    ----------
    name : str
        Fully qualified topic name (``/ns/feedback/preference``).
    msgtype : str
        ROS 2 type, e.g. ``"std_msgs/msg/String"``.
    qos : {"latched", "reliable_volatile", "best_effort"}
        The publisher's offered QoS; ``ros2 bag play`` re-offers it, so a
        latched topic is replayed transient-local.
    depth : int, optional
        History depth (default 1 for latched, else 10).
    """

    name: str
    msgtype: str
    qos: str = "reliable_volatile"
    depth: int | None = None

    def __post_init__(self) -> None:
        if (
            not isinstance(self.name, str)
            or not self.name.startswith("/")
            or self.name.endswith("/")
            or "//" in self.name
            or any(c.isspace() for c in self.name)
        ):
            raise ValueError(
                f"topic name must be fully qualified like '/ns/topic', got {self.name!r} "
                "(resolve relative names with node.resolve_topic_name first)"
            )
        if not isinstance(self.msgtype, str) or self.msgtype.count("/") != 2:
            raise ValueError(f"msgtype must look like 'pkg/msg/Type', got {self.msgtype!r}")
        if self.qos not in QOS_PRESETS:
            raise ValueError(f"qos must be one of {sorted(QOS_PRESETS)}, got {self.qos!r}")
        if self.depth is not None and (not isinstance(self.depth, int) or self.depth < 1):
            raise ValueError(f"depth must be a positive int, got {self.depth!r}")

    @property
    def history_depth(self) -> int:
        """The effective history depth."""
        return self.depth if self.depth is not None else QOS_PRESETS[self.qos][2]

    def offered_qos_profiles(self) -> list[dict[str, Any]]:
        """The ``offered_qos_profiles`` list as rosbag2 Jazzy writes it (v9 spelling)."""
        reliability, durability, _ = QOS_PRESETS[self.qos]
        return [
            {
                "history": "keep_last",
                "depth": self.history_depth,
                "reliability": reliability,
                "durability": durability,
                "deadline": dict(_INFINITE),
                "lifespan": dict(_INFINITE),
                "liveliness": "automatic",
                "liveliness_lease_duration": dict(_INFINITE),
                "avoid_ros_namespace_conventions": False,
            }
        ]


def _dump_yaml(data: Any) -> str:
    return yaml.safe_dump(
        data, sort_keys=False, default_flow_style=False, allow_unicode=True, width=1 << 16
    )


def _qos_from_profiles(profiles: Any) -> tuple[str, int | None]:
    """Map recorded QoS profiles (v9 strings or v8 integers) back to a preset and depth."""
    if isinstance(profiles, str):
        try:
            profiles = yaml.safe_load(profiles) if profiles.strip() else []
        except yaml.YAMLError:
            profiles = []
    if not isinstance(profiles, list) or not profiles or not isinstance(profiles[0], dict):
        return "reliable_volatile", None
    p = profiles[0]
    durability, reliability, history = p.get("durability"), p.get("reliability"), p.get("history")
    if durability in ("transient_local", 1):
        qos = "latched"
    elif reliability in ("best_effort", 2):
        qos = "best_effort"
    else:
        qos = "reliable_volatile"
    depth = p.get("depth")
    keep_last = history in ("keep_last", 1)
    if not (keep_last and isinstance(depth, int) and depth > 0) or depth == QOS_PRESETS[qos][2]:
        depth = None  # the preset's default: TopicInfo round-trips unchanged
    return qos, depth


# ---------------------------------------------------------------------------- CDR
class _CdrReader:
    """Minimal XCDR1 reader: alignment is relative to the end of the 4-byte encapsulation header."""

    def __init__(self, data: bytes | bytearray | memoryview, what: str) -> None:
        buf = bytes(data)
        if len(buf) < 4:
            raise ValueError(f"{what}: CDR data too short ({len(buf)} bytes)")
        if buf[:2] == _CDR_LE[:2]:
            self.endian = "<"
        elif buf[:2] == _CDR_BE[:2]:
            self.endian = ">"
        else:
            raise ValueError(
                f"{what}: unsupported CDR encapsulation {buf[:4].hex()} (want plain CDR)"
            )
        self.buf = buf
        self.pos = 4
        self.what = what

    def align(self, n: int) -> None:
        self.pos += (-(self.pos - 4)) % n

    def take(self, n: int) -> bytes:
        if self.pos + n > len(self.buf):
            raise ValueError(f"{self.what}: CDR data truncated at byte {self.pos} (need {n} more)")
        out = self.buf[self.pos : self.pos + n]
        self.pos += n
        return out

    def uint32(self) -> int:
        self.align(4)
        return struct.unpack(self.endian + "I", self.take(4))[0]

    def string(self) -> str:
        n = self.uint32()
        raw = self.take(n)
        if n == 0:
            return ""  # tolerated (some writers omit the terminator of empty strings)
        if raw[-1:] != b"\x00":
            raise ValueError(f"{self.what}: CDR string is not NUL-terminated")
        return raw[:-1].decode("utf-8")


def _put_uint32(buf: bytearray, value: int) -> None:
    buf += b"\x00" * ((-(len(buf) - 4)) % 4)
    buf += struct.pack("<I", value)


def _put_string(buf: bytearray, text: str) -> None:
    raw = text.encode("utf-8")
    if b"\x00" in raw:
        raise ValueError("ROS strings cannot contain NUL characters")
    _put_uint32(buf, len(raw) + 1)
    buf += raw
    buf += b"\x00"


def serialize_string(text: str) -> bytes:
    """CDR (little-endian, with encapsulation header) of ``std_msgs/msg/String``.

    Byte-identical to ``rclpy.serialization.serialize_message(String(data=text))``.
    """
    buf = bytearray(_CDR_LE)
    _put_string(buf, text)
    return bytes(buf)


def deserialize_string(data: bytes | bytearray | memoryview) -> str:
    """Inverse of :func:`serialize_string` (little- or big-endian CDR)."""
    return _CdrReader(data, "std_msgs/msg/String").string()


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
    Padding bytes are zero (rclpy leaves them uninitialised); for an empty
    array the trailing alignment padding is omitted (see the code comment).
    """
    arr = np.ascontiguousarray(array, dtype=np.float64)
    labels = list(labels)
    if len(labels) != arr.ndim:
        raise ValueError(f"{arr.ndim}-d array needs {arr.ndim} labels, got {len(labels)}")
    buf = bytearray(_CDR_LE)
    _put_uint32(buf, arr.ndim)
    shape = arr.shape
    for i, label in enumerate(labels):
        if not isinstance(label, str):
            raise TypeError(f"labels must be strings, got {label!r}")
        _put_string(buf, label)
        _put_uint32(buf, shape[i])
        _put_uint32(buf, int(math.prod(shape[i:])))
    _put_uint32(buf, 0)  # data_offset
    _put_uint32(buf, arr.size)
    if arr.size:
        # float64 alignment.  Fast CDR also pads after an *empty* sequence; rosbags rejects that
        # trailing padding while rclpy accepts either form, so an empty array is left unpadded.
        buf += b"\x00" * ((-(len(buf) - 4)) % 8)
        buf += arr.astype("<f8", copy=False).tobytes()
    return bytes(buf)


def deserialize_float64_multiarray(
    data: bytes | bytearray | memoryview,
) -> tuple[np.ndarray, list[str]]:
    """Decode ``std_msgs/msg/Float64MultiArray`` CDR into ``(array, labels)``.

    The array gets the shape of ``layout.dim`` (1-d when there are no dims),
    honouring ``data_offset`` and the dimension strides; it is a fresh,
    writable copy.
    """
    what = "std_msgs/msg/Float64MultiArray"
    r = _CdrReader(data, what)
    n_dims = r.uint32()
    if n_dims > 64:
        raise ValueError(f"{what}: implausible number of dimensions {n_dims}")
    labels, sizes, strides = [], [], []
    for _ in range(n_dims):
        labels.append(r.string())
        sizes.append(r.uint32())
        strides.append(r.uint32())
    offset = r.uint32()
    n = r.uint32()
    if n:
        r.align(8)
    flat = np.frombuffer(r.take(8 * n), dtype=r.endian + "f8").astype(np.float64)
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


# ---------------------------------------------------------------------------- metadata helpers
def _time_block(start: int | None, end: int | None) -> tuple[dict, dict]:
    if start is None:
        return {"nanoseconds_since_epoch": _INT64_MAX}, {"nanoseconds": 0}
    return {"nanoseconds_since_epoch": int(start)}, {"nanoseconds": int(end - start)}


@dataclass
class _FileStats:
    """Per-file bookkeeping (also what a scan of an existing file yields)."""

    path: Path
    count: int = 0
    start: int | None = None
    end: int | None = None

    def add(self, ts: int) -> None:
        self.count += 1
        self.start = ts if self.start is None or ts < self.start else self.start
        self.end = ts if self.end is None or ts > self.end else self.end


def _bag_metadata(
    topics: Sequence[tuple[TopicInfo, str, Any, int]],
    files: Sequence[_FileStats],
    custom_data: Mapping[str, str] | None,
    ros_distro: str = ROS_DISTRO,
) -> dict[str, Any]:
    """The ``rosbag2_bagfile_information`` map, keys in rosbag2's order.

    ``topics`` holds ``(info, type_hash, offered_qos_profiles, message_count)``.
    """
    starts = [f.start for f in files if f.start is not None]
    ends = [f.end for f in files if f.end is not None]
    start, duration = _time_block(min(starts) if starts else None, max(ends) if ends else None)
    file_entries = []
    for f in files:
        fs, fd = _time_block(f.start, f.end)
        file_entries.append(
            {"path": f.path.name, "starting_time": fs, "duration": fd, "message_count": f.count}
        )
    return {
        "version": METADATA_VERSION,
        "storage_identifier": STORAGE_ID,
        "duration": duration,
        "starting_time": start,
        "message_count": sum(f.count for f in files),
        "topics_with_message_count": [
            {
                "topic_metadata": {
                    "name": info.name,
                    "type": info.msgtype,
                    "serialization_format": "cdr",
                    "offered_qos_profiles": qos,
                    "type_description_hash": type_hash,
                },
                "message_count": int(count),
            }
            for info, type_hash, qos, count in topics
        ],
        "compression_format": "",
        "compression_mode": "",
        "relative_file_paths": [f.path.name for f in files],
        "files": file_entries,
        "custom_data": dict(custom_data) if custom_data else None,
        "ros_distro": ros_distro,
    }


def _fsync_dir(directory: Path) -> None:
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _write_metadata_yaml(directory: Path, info: Mapping[str, Any]) -> None:
    """Atomically (temp file + fsync + rename) write ``metadata.yaml``."""
    text = _dump_yaml({"rosbag2_bagfile_information": dict(info)})
    fd, tmp = tempfile.mkstemp(prefix=".metadata.", suffix=".yaml.tmp", dir=directory)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            fh.write(text)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, directory / METADATA_FILE)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise
    _fsync_dir(directory)


def _file_index(path: Path) -> tuple[int, str]:
    """Sort key: the ``_<n>`` suffix rosbag2 appends, then the name."""
    m = re.search(r"_(\d+)$", path.stem)
    return (int(m.group(1)) if m else -1, path.name)


# ---------------------------------------------------------------------------- writer
@dataclass
class _OpenFile:
    stats: _FileStats
    fh: BinaryIO
    writer: Writer
    channels: dict[str, int] = field(default_factory=dict)
    schemas: dict[str, int] = field(default_factory=dict)
    last_pos: int = 0
    pending: int = 0


class BagWriter:
    """Write a rosbag2 bag (MCAP storage) like ``ros2 bag record -s mcap``.

    Parameters
    ----------
    directory : str or Path
        The bag directory; must not exist yet (like ``ros2 bag record -o``).
        Files are named ``<dirname>_<n>.mcap``.
    max_file_bytes : int
        Split size: a new file is started before a message would take the
        current one past this size (summary and indexes come on top).
    chunk_bytes : int
        Chunk size; a chunk is written as soon as it exceeds this, so a crash
        loses at most the last partial chunk (plus what :meth:`flush` has not
        yet written).
    flush_interval_s : float or None
        If set, :meth:`write` also calls :meth:`flush` when the last flush is
        older than this (default 1 s), bounding the loss in time as well.
        Set ``None`` and call :meth:`flush` from a timer to keep the fsync off
        the thread that writes.
    fsync_on_flush : bool
        Whether those automatic flushes also ``fsync`` (default True: durable
        against power loss; a process crash loses nothing flushed either way).
    custom_data : mapping of str to str, optional
        Stored in ``custom_data`` of the metadata.

    Notes
    -----
    Thread-safe: all methods take one lock.  Use as a context manager or call
    :meth:`close`; without it the bag is still readable with
    :class:`BagReader` / :func:`reindex`.
    """

    def __init__(
        self,
        directory: str | Path,
        *,
        max_file_bytes: int = 64 * 2**20,
        chunk_bytes: int = 1 * 2**20,
        flush_interval_s: float | None = 1.0,
        fsync_on_flush: bool = True,
        custom_data: Mapping[str, str] | None = None,
    ) -> None:
        self.directory = Path(directory).expanduser()
        if max_file_bytes < 4096:
            raise ValueError(f"max_file_bytes must be >= 4096, got {max_file_bytes}")
        if chunk_bytes < 1:
            raise ValueError(f"chunk_bytes must be >= 1, got {chunk_bytes}")
        if custom_data and not all(
            isinstance(k, str) and isinstance(v, str) for k, v in custom_data.items()
        ):
            raise TypeError("custom_data must map str to str")
        self.max_file_bytes = int(max_file_bytes)
        self.chunk_bytes = int(chunk_bytes)
        self.flush_interval_s = flush_interval_s
        self.fsync_on_flush = bool(fsync_on_flush)
        self.custom_data = dict(custom_data or {})
        self._lock = threading.Lock()
        self._topics: dict[str, TopicInfo] = {}
        self._counts: dict[str, int] = {}
        self._closed_files: list[_FileStats] = []
        self._file: _OpenFile | None = None
        self._closed = False
        self._last_flush = time.monotonic()
        if self.directory.exists():
            raise FileExistsError(
                f"{self.directory}: bag directory already exists (refusing to overwrite)"
            )
        try:
            self.directory.mkdir(parents=True)
        except OSError as exc:
            raise BagError(f"{self.directory}: cannot create the bag directory: {exc}") from exc
        self._open_file()

    # -- properties
    @property
    def files(self) -> list[Path]:
        """Paths of all files written so far (the last one may be open)."""
        with self._lock:
            out = [f.path for f in self._closed_files]
            if self._file is not None:
                out.append(self._file.stats.path)
            return out

    @property
    def message_counts(self) -> dict[str, int]:
        """Messages written per topic."""
        with self._lock:
            return dict(self._counts)

    @property
    def message_count(self) -> int:
        """Messages written in total."""
        with self._lock:
            return sum(self._counts.values())

    @property
    def closed(self) -> bool:
        """Whether :meth:`close` was called."""
        return self._closed

    # -- internals
    def _all_files(self) -> list[_FileStats]:
        return self._closed_files + ([self._file.stats] if self._file is not None else [])

    def _metadata(self) -> dict[str, Any]:
        topics = [
            (
                info,
                TYPE_DESCRIPTION_HASHES[info.msgtype],
                info.offered_qos_profiles(),
                self._counts[name],
            )
            for name, info in self._topics.items()
        ]
        return _bag_metadata(topics, self._all_files(), self.custom_data)

    def _write_rosbag2_record(self) -> None:
        assert self._file is not None
        self._file.writer.add_metadata(
            "rosbag2", {"serialized_metadata": _dump_yaml(self._metadata())}
        )

    def _register(self, info: TopicInfo) -> None:
        f = self._file
        assert f is not None
        schema_id = f.schemas.get(info.msgtype)
        if schema_id is None:
            schema_id = f.writer.register_schema(
                info.msgtype, "ros2msg", MESSAGE_DEFINITIONS[info.msgtype].encode("utf-8")
            )
            f.schemas[info.msgtype] = schema_id
        f.channels[info.name] = f.writer.register_channel(
            info.name,
            "cdr",
            schema_id,
            {
                "offered_qos_profiles": _dump_yaml(info.offered_qos_profiles()),
                "topic_type_hash": TYPE_DESCRIPTION_HASHES[info.msgtype],
            },
        )

    def _open_file(self) -> None:
        index = len(self._closed_files)
        path = self.directory / f"{self.directory.name}_{index}.mcap"
        try:
            fh = open(path, "xb")  # noqa: SIM115 (the writer owns it)
        except OSError as exc:
            raise BagError(f"{path}: cannot create bag file: {exc}") from exc
        writer = Writer(
            fh,
            chunk_size=self.chunk_bytes,
            compression=CompressionType.NONE,
            index_types=IndexType.ALL,
            repeat_channels=True,
            repeat_schemas=True,
            use_chunking=True,
            use_statistics=True,
            use_summary_offsets=True,
            enable_crcs=True,
        )
        writer.start(profile="ros2", library=f"feedback_irl_ros ({LIBRARY_IDENTIFIER})")
        self._file = _OpenFile(_FileStats(path), fh, writer)
        for info in self._topics.values():
            self._register(info)
        self._write_rosbag2_record()
        fh.flush()
        _fsync_dir(self.directory)

    def _close_file(self) -> None:
        f = self._file
        assert f is not None
        try:
            self._write_rosbag2_record()
            f.writer.finish()
            f.fh.flush()
            os.fsync(f.fh.fileno())
        except OSError as exc:
            raise BagError(f"{f.stats.path}: cannot finish bag file: {exc}") from exc
        finally:
            f.fh.close()
            self._closed_files.append(f.stats)
            self._file = None

    def _check_open(self) -> None:
        if self._closed:
            raise BagError(f"{self.directory}: bag writer is closed")
        if self._file is None:
            raise BagError(
                f"{self.directory}: bag writer failed earlier (could not start a new file)"
            )

    # -- public API
    def add_topic(self, info: TopicInfo) -> None:
        """Declare a topic before writing to it (re-adding the same info is a no-op)."""
        if info.msgtype not in MESSAGE_DEFINITIONS:
            raise ValueError(
                f"{info.name}: no message definition for {info.msgtype!r}; "
                f"supported: {', '.join(sorted(MESSAGE_DEFINITIONS))}"
            )
        with self._lock:
            self._check_open()
            old = self._topics.get(info.name)
            if old is not None:
                if old != info:
                    raise ValueError(f"{info.name}: already added as {old}, not {info}")
                return
            self._topics[info.name] = info
            self._counts[info.name] = 0
            self._register(info)

    def write(self, topic: str, timestamp_ns: int, cdr: bytes | bytearray | memoryview) -> None:
        """Append one serialized message (``log_time = publish_time = timestamp_ns``).

        Starts a new file first if this message would take the current one
        past ``max_file_bytes``.
        """
        if (
            isinstance(timestamp_ns, bool)
            or not isinstance(timestamp_ns, (int, np.integer))
            or not 0 <= int(timestamp_ns) <= _INT64_MAX
        ):
            raise ValueError(f"timestamp_ns must be an int in [0, 2**63), got {timestamp_ns!r}")
        if not isinstance(cdr, (bytes, bytearray, memoryview)):
            raise TypeError(f"cdr must be bytes, got {type(cdr).__name__}")
        data = bytes(cdr)
        ts = int(timestamp_ns)
        with self._lock:
            self._check_open()
            if topic not in self._topics:
                raise KeyError(
                    f"{self.directory}: topic {topic!r} was not added (call add_topic first)"
                )
            f = self._file
            assert f is not None
            pos = f.fh.tell()
            if pos != f.last_pos:  # a chunk went out: the pending estimate restarts
                f.last_pos, f.pending = pos, 0
            if f.stats.count and pos + f.pending + len(data) + _MSG_OVERHEAD > self.max_file_bytes:
                self._close_file()
                _write_metadata_yaml(self.directory, self._metadata())
                self._open_file()
                f = self._file
                assert f is not None
                f.last_pos = f.fh.tell()
            f.writer.add_message(
                f.channels[topic],
                log_time=ts,
                data=data,
                publish_time=ts,
                sequence=self._counts[topic] & 0xFFFFFFFF,
            )
            f.pending += len(data) + _MSG_OVERHEAD
            f.stats.add(ts)
            self._counts[topic] += 1
            if (
                self.flush_interval_s is not None
                and time.monotonic() - self._last_flush >= self.flush_interval_s
            ):
                self._flush_locked(fsync=self.fsync_on_flush)

    def _flush_locked(self, fsync: bool) -> None:
        f = self._file
        if f is None:
            return
        try:
            f.writer.flush()
            if fsync:
                os.fsync(f.fh.fileno())
        except OSError as exc:
            raise BagError(f"{f.stats.path}: flush failed: {exc}") from exc
        f.last_pos, f.pending = f.fh.tell(), 0
        self._last_flush = time.monotonic()

    def flush(self, *, fsync: bool = True) -> None:
        """Finish the current chunk and hand it to the OS (and, by default, the disk).

        After this returns a crash loses only messages written later.
        """
        with self._lock:
            self._check_open()
            self._flush_locked(fsync)

    def close(self) -> None:
        """Finish the open file and write ``metadata.yaml`` (idempotent)."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            if self._file is not None:
                self._close_file()
            _write_metadata_yaml(self.directory, self._metadata())

    def __enter__(self) -> BagWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"BagWriter({str(self.directory)!r}, {self.message_count} messages)"


# ---------------------------------------------------------------------------- reading
@dataclass
class _Scan:
    """What one ``.mcap`` file contains, from its summary or a linear scan."""

    path: Path
    complete: bool = False
    problem: str | None = None
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    counts: dict[int, int] = field(default_factory=dict)
    start: int | None = None
    end: int | None = None
    rosbag2: dict | None = None
    header: Header | None = None
    indexed: bool = False  # scanned via a valid summary: messages can be read with the index

    @property
    def message_count(self) -> int:
        return sum(self.counts.values())

    def topic_infos(self) -> dict[str, tuple[TopicInfo, str, Any]]:
        """``topic -> (TopicInfo, type_hash, offered_qos_profiles)`` for channels with a ros2msg schema."""
        out: dict[str, tuple[TopicInfo, str, Any]] = {}
        for ch in self.channels.values():
            schema = self.schemas.get(ch.schema_id)
            if schema is None or ch.topic in out:
                continue
            raw_qos = ch.metadata.get("offered_qos_profiles", "")
            qos, depth = _qos_from_profiles(raw_qos)
            try:
                info = TopicInfo(ch.topic, schema.name, qos, depth)
            except ValueError:
                continue
            try:
                profiles = yaml.safe_load(raw_qos) if raw_qos.strip() else []
            except yaml.YAMLError:
                profiles = []
            if not isinstance(profiles, list):
                profiles = []
            type_hash = ch.metadata.get("topic_type_hash") or TYPE_DESCRIPTION_HASHES.get(
                schema.name, ""
            )
            out[ch.topic] = (info, type_hash, profiles)
        return out

    def stats(self) -> _FileStats:
        return _FileStats(self.path, self.message_count, self.start, self.end)


def _parse_rosbag2_record(record: Metadata) -> dict | None:
    if record.name != "rosbag2":
        return None
    text = record.metadata.get("serialized_metadata")
    if not text:
        return None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError:
        return None
    return data if isinstance(data, dict) else None


def _summary_scan(path: Path) -> _Scan | None:
    """Scan a finished file via its summary, or ``None`` if it has no usable one."""
    try:
        with open(path, "rb") as fh:
            fh.seek(0, io.SEEK_END)
            if fh.tell() < 2 * len(_MCAP_MAGIC):
                return None
            fh.seek(-len(_MCAP_MAGIC), io.SEEK_END)
            if fh.read(len(_MCAP_MAGIC)) != _MCAP_MAGIC:
                return None
            fh.seek(0)
            reader = SeekingReader(fh, validate_crcs=True)
            summary = reader.get_summary()
            if summary is None or summary.statistics is None:
                return None
            header = reader.get_header()
            scan = _Scan(
                path,
                complete=True,
                header=header,
                schemas=dict(summary.schemas),
                channels=dict(summary.channels),
                indexed=True,
            )
            stats = summary.statistics
            scan.counts = {cid: int(n) for cid, n in stats.channel_message_counts.items()}
            if stats.message_count:
                scan.start, scan.end = int(stats.message_start_time), int(stats.message_end_time)
            for record in reader.iter_metadata():
                parsed = _parse_rosbag2_record(record)
                if parsed is not None:
                    scan.rosbag2 = parsed
            return scan
    except (McapError, OSError, ValueError, struct.error, KeyError, EOFError, StopIteration):
        return None


def _stream_records(fh: BinaryIO, size: int, scan: _Scan) -> Iterator[Any]:
    """Yield top-level records (and the contents of chunks) until the end or the first damage.

    The framing (opcode + length) is checked against the file size before a
    record is read, so a file cut anywhere ends cleanly at the last whole
    record; chunk CRCs are verified.  Problems are noted in ``scan.problem``.
    """
    if fh.read(len(_MCAP_MAGIC)) != _MCAP_MAGIC:
        scan.problem = "not an MCAP file (bad magic)"
        return
    pos = len(_MCAP_MAGIC)
    while True:
        head = fh.read(9)
        if not head:
            scan.problem = "file ends without an MCAP footer (unfinished recording)"
            return
        if len(head) < 9:
            scan.problem = f"truncated record header at byte {pos}"
            return
        opcode, length = struct.unpack("<BQ", head)
        if opcode == 0 or pos + 9 + length > size:
            scan.problem = (
                f"invalid record (opcode {opcode}) at byte {pos}"
                if opcode == 0
                else f"record at byte {pos} is cut off ({length} bytes declared, "
                f"{size - pos - 9} available)"
            )
            return
        body = fh.read(length)
        if len(body) != length:
            scan.problem = f"short read at byte {pos}"
            return
        stream = ReadDataStream(io.BytesIO(body))
        try:
            if opcode == 0x05:
                yield Message.read(stream, length)
            elif opcode == 0x06:
                chunk = Chunk.read(stream)
                yield from breakup_chunk(chunk, validate_crc=True)
            elif opcode == 0x01:
                yield Header.read(stream)
            elif opcode == 0x02:
                footer = Footer.read(stream)
                if fh.read(len(_MCAP_MAGIC)) != _MCAP_MAGIC:
                    scan.problem = "file ends inside the closing MCAP magic"
                yield footer
                return
            elif opcode == 0x03:
                yield Schema.read(stream)
            elif opcode == 0x04:
                yield Channel.read(stream)
            elif opcode == 0x0C:
                yield Metadata.read(stream)
            # other records (indexes, statistics, data end, attachments ...) carry nothing we need
        except (McapError, ValueError, struct.error, UnicodeDecodeError, EOFError) as exc:
            scan.problem = f"damaged record (opcode {opcode:#04x}) at byte {pos}: {exc}"
            return
        pos += 9 + length


def _linear_scan(
    path: Path, want_messages: bool
) -> tuple[_Scan, list[tuple[int, int, int, bytes]]]:
    """Read a file front to back, tolerating damage; optionally collect its messages."""
    scan = _Scan(path)
    messages: list[tuple[int, int, int, bytes]] = []
    try:
        size = path.stat().st_size
        with open(path, "rb") as fh:
            for record in _stream_records(fh, size, scan):
                if isinstance(record, Message):
                    if record.channel_id not in scan.channels:
                        continue  # a message before its channel: not decodable
                    scan.counts[record.channel_id] = scan.counts.get(record.channel_id, 0) + 1
                    t = int(record.log_time)
                    scan.start = t if scan.start is None or t < scan.start else scan.start
                    scan.end = t if scan.end is None or t > scan.end else scan.end
                    if want_messages:
                        messages.append((t, len(messages), record.channel_id, bytes(record.data)))
                elif isinstance(record, Channel):
                    scan.channels.setdefault(record.id, record)
                elif isinstance(record, Schema):
                    scan.schemas.setdefault(record.id, record)
                elif isinstance(record, Metadata):
                    parsed = _parse_rosbag2_record(record)
                    if parsed is not None:
                        scan.rosbag2 = parsed
                elif isinstance(record, Header):
                    scan.header = record
                elif isinstance(record, Footer):
                    scan.complete = scan.problem is None
    except OSError as exc:
        scan.problem = f"cannot read: {exc}"
    if scan.problem is None and not scan.complete:
        scan.problem = "file ends without an MCAP footer (unfinished recording)"
    if scan.problem is not None:
        scan.complete = False
    messages.sort(key=lambda m: (m[0], m[1]))
    return scan, messages


def _scan_file(path: Path) -> _Scan:
    scan = _summary_scan(path)
    if scan is not None:
        return scan
    scan, _ = _linear_scan(path, want_messages=False)
    return scan


def _load_metadata_yaml(path: Path) -> tuple[dict | None, str | None]:
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as exc:
        return None, f"cannot parse {path}: {exc}"
    info = data.get("rosbag2_bagfile_information") if isinstance(data, dict) else None
    if not isinstance(info, dict):
        return None, f"{path} has no rosbag2_bagfile_information"
    return info, None


class BagReader:
    """Read a rosbag2 MCAP bag directory, or a single ``.mcap`` file, tolerantly.

    Parameters
    ----------
    path : str or Path
        Bag directory or ``.mcap`` file.

    Attributes
    ----------
    topics : dict of str to TopicInfo
        Every topic found (channels in the files, else ``metadata.yaml``).
    files : list of Path
        The ``.mcap`` files read, in order.
    metadata : dict
        ``rosbag2_bagfile_information`` from ``metadata.yaml`` or, when that
        is missing/unreadable, reconstructed from the files.
    problems : list of str
        What was wrong (each also issued as a :class:`BagWarning`).

    Notes
    -----
    Never raises for damaged content: a missing ``metadata.yaml`` is rebuilt
    from the ``.mcap`` files, an unfinished or truncated file is read up to
    the last complete record (chunk CRCs are checked).  Only a path that does
    not exist, or a directory without bag files, raises :class:`BagError`.
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path).expanduser()
        self.problems: list[str] = []
        meta: dict | None = None
        if self.path.is_dir():
            self.directory = self.path
            listed: list[Path] = []
            meta_path = self.path / METADATA_FILE
            if meta_path.exists():
                meta, err = _load_metadata_yaml(meta_path)
                if err:
                    self._problem(err + "; reconstructing from the .mcap files")
                elif meta is not None:
                    listed = [
                        self.path / Path(str(p)).name
                        for p in meta.get("relative_file_paths") or []
                    ]
                    for p in listed:
                        if not p.exists():
                            self._problem(f"{p}: listed in {METADATA_FILE} but missing")
            else:
                self._problem(
                    f"{meta_path}: missing (crashed recording?); reconstructing from the .mcap files"
                )
            on_disk = sorted(self.path.glob("*.mcap"), key=_file_index)
            extra = [p for p in on_disk if p not in listed]
            if meta is not None and extra:
                self._problem(
                    f"{self.path}: {', '.join(p.name for p in extra)} not listed in {METADATA_FILE} "
                    "(unfinished recording?); reading them too — run reindex() to update it"
                )
            files = [p for p in listed if p.exists()] + extra
            self.files = sorted(dict.fromkeys(files), key=_file_index)
            if not self.files:
                raise BagError(f"{self.path}: no .mcap files in the bag directory")
        elif self.path.is_file():
            self.directory = self.path.parent
            self.files = [self.path]
        else:
            raise BagError(f"{self.path}: no such bag directory or file")

        self._scans = [_scan_file(p) for p in self.files]
        for scan in self._scans:
            if scan.problem:
                self._problem(
                    f"{scan.path}: {scan.problem}; read {scan.message_count} messages up to there"
                )

        infos: dict[str, tuple[TopicInfo, str, Any]] = {}
        for scan in self._scans:
            for name, entry in scan.topic_infos().items():
                infos.setdefault(name, entry)
        if meta is not None:
            for entry in meta.get("topics_with_message_count") or []:
                tm = entry.get("topic_metadata", {}) if isinstance(entry, dict) else {}
                name, msgtype = tm.get("name"), tm.get("type")
                if name in infos or not isinstance(name, str) or not isinstance(msgtype, str):
                    continue
                qos, depth = _qos_from_profiles(tm.get("offered_qos_profiles"))
                try:
                    infos[name] = (
                        TopicInfo(name, msgtype, qos, depth),
                        str(tm.get("type_description_hash", "")),
                        tm.get("offered_qos_profiles") or [],
                    )
                except ValueError:
                    continue
        self._infos = infos
        self.topics: dict[str, TopicInfo] = {name: entry[0] for name, entry in infos.items()}
        self.metadata: dict[str, Any] = meta if meta is not None else self._reconstruct()

    def _problem(self, text: str) -> None:
        self.problems.append(text)
        warnings.warn(text, BagWarning, stacklevel=3)

    def _topic_counts(self) -> dict[str, int]:
        counts = {name: 0 for name in self._infos}
        for scan in self._scans:
            for cid, n in scan.counts.items():
                ch = scan.channels.get(cid)
                if ch is not None and ch.topic in counts:
                    counts[ch.topic] += n
        return counts

    def _reconstruct(self) -> dict[str, Any]:
        counts = self._topic_counts()
        topics = [
            (info, type_hash, qos, counts[name])
            for name, (info, type_hash, qos) in self._infos.items()
        ]
        last_meta = next((s.rosbag2 for s in reversed(self._scans) if s.rosbag2), None) or {}
        custom = (
            last_meta.get("custom_data")
            if isinstance(last_meta.get("custom_data"), dict)
            else None
        )
        distro = str(last_meta.get("ros_distro") or ROS_DISTRO)
        return _bag_metadata(topics, [s.stats() for s in self._scans], custom, distro)

    @property
    def message_count(self) -> int:
        """Messages readable in the files."""
        return sum(s.message_count for s in self._scans)

    @property
    def message_counts(self) -> dict[str, int]:
        """Readable messages per topic."""
        return self._topic_counts()

    @property
    def complete(self) -> bool:
        """Whether every file is finished and undamaged."""
        return all(s.complete for s in self._scans) and not any(s.problem for s in self._scans)

    def _file_messages(
        self, scan: _Scan, wanted: set[str] | None
    ) -> Iterator[tuple[int, int, str, bytes]]:
        if scan.indexed:
            n = 0
            try:
                with open(scan.path, "rb") as fh:
                    reader = SeekingReader(fh, validate_crcs=True)
                    for _, channel, message in reader.iter_messages(
                        topics=None if wanted is None else sorted(wanted), log_time_order=True
                    ):
                        yield int(message.log_time), n, channel.topic, bytes(message.data)
                        n += 1
                return
            except (McapError, OSError, ValueError, struct.error, KeyError, EOFError) as exc:
                if n:
                    self._problem(
                        f"{scan.path}: damaged despite a valid summary ({exc}); "
                        f"stopped after {n} messages"
                    )
                    return
                self._problem(
                    f"{scan.path}: indexed read failed ({exc}); falling back to a linear scan"
                )
        lin, messages = _linear_scan(scan.path, want_messages=True)
        for t, n, cid, data in messages:
            ch = lin.channels.get(cid)
            if ch is not None and (wanted is None or ch.topic in wanted):
                yield t, n, ch.topic, data

    def messages(self, topics: Iterable[str] | None = None) -> Iterator[tuple[str, int, bytes]]:
        """Yield ``(topic, log_time_ns, cdr)`` of all (or the given) topics in time order."""
        wanted = None if topics is None else ({topics} if isinstance(topics, str) else set(topics))
        streams = [
            self._tagged(self._file_messages(scan, wanted), i)
            for i, scan in enumerate(self._scans)
        ]
        for (t, _, _), topic, data in heapq.merge(*streams):
            yield topic, t, data

    @staticmethod
    def _tagged(
        stream: Iterator[tuple[int, int, str, bytes]], index: int
    ) -> Iterator[tuple[tuple, str, bytes]]:
        for t, n, topic, data in stream:
            yield (t, index, n), topic, data

    def __repr__(self) -> str:
        return f"BagReader({str(self.path)!r}, {len(self.files)} files, {self.message_count} messages)"


# ---------------------------------------------------------------------------- reindex
def _rewrite_finished(scan: _Scan, messages: list[tuple[int, int, int, bytes]]) -> None:
    """Rewrite a damaged/unfinished file as a finished MCAP holding everything readable.

    Its ``rosbag2`` metadata record is regenerated for the recovered content
    (keeping ``custom_data`` and ``ros_distro`` of the original record).
    """
    tmp = scan.path.with_name(scan.path.name + ".reindex.tmp")
    with open(tmp, "wb") as fh:
        writer = Writer(
            fh,
            chunk_size=1 * 2**20,
            compression=CompressionType.NONE,
            index_types=IndexType.ALL,
            enable_crcs=True,
        )
        writer.start(
            profile=scan.header.profile if scan.header else "ros2",
            library=f"feedback_irl_ros reindex ({LIBRARY_IDENTIFIER})",
        )
        schema_ids = {
            sid: writer.register_schema(s.name, s.encoding, s.data)
            for sid, s in scan.schemas.items()
        }
        channel_ids = {}
        for cid, ch in scan.channels.items():
            channel_ids[cid] = writer.register_channel(
                ch.topic, ch.message_encoding, schema_ids.get(ch.schema_id, 0), dict(ch.metadata)
            )
        old = scan.rosbag2 or {}
        counts: dict[str, int] = {}
        for cid, n in scan.counts.items():
            if cid in scan.channels:
                counts[scan.channels[cid].topic] = counts.get(scan.channels[cid].topic, 0) + n
        topics = [
            (info, type_hash, qos, counts.get(name, 0))
            for name, (info, type_hash, qos) in scan.topic_infos().items()
        ]
        custom = old.get("custom_data") if isinstance(old.get("custom_data"), dict) else None
        record = _bag_metadata(
            topics, [scan.stats()], custom, str(old.get("ros_distro") or ROS_DISTRO)
        )
        writer.add_metadata("rosbag2", {"serialized_metadata": _dump_yaml(record)})
        for t, _, cid, data in messages:
            writer.add_message(channel_ids[cid], log_time=t, data=data, publish_time=t)
        writer.finish()
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, scan.path)


def reindex(directory: str | Path, *, repair: bool = True) -> None:
    """Rebuild ``metadata.yaml`` of a bag directory from its ``.mcap`` files (``ros2 bag reindex``).

    Parameters
    ----------
    directory : str or Path
        The bag directory.
    repair : bool
        Also rewrite every unfinished or damaged ``.mcap`` file as a finished
        one containing all its readable messages (default), so that readers
        that require an MCAP footer (``rosbags``, some ``ros2 bag`` code
        paths) accept the bag.  The unreadable tail is dropped.  Do not run
        this on a bag that is still being recorded.
    """
    directory = Path(directory).expanduser()
    if not directory.is_dir():
        raise BagError(f"{directory}: not a bag directory")
    files = sorted(directory.glob("*.mcap"), key=_file_index)
    if not files:
        raise BagError(f"{directory}: no .mcap files to reindex")
    scans: list[_Scan] = []
    for path in files:
        scan = _summary_scan(path)
        if scan is None:
            scan, messages = _linear_scan(path, want_messages=repair)
            if scan.problem:
                warnings.warn(
                    f"{path}: {scan.problem}; keeping {scan.message_count} readable messages",
                    BagWarning,
                    stacklevel=2,
                )
            if repair:
                _rewrite_finished(scan, messages)
                _fsync_dir(directory)
        scans.append(scan)
    infos: dict[str, tuple[TopicInfo, str, Any]] = {}
    counts: dict[str, int] = {}
    for scan in scans:
        for name, entry in scan.topic_infos().items():
            infos.setdefault(name, entry)
        for cid, n in scan.counts.items():
            ch = scan.channels.get(cid)
            if ch is not None:
                counts[ch.topic] = counts.get(ch.topic, 0) + n
    topics = [
        (info, type_hash, qos, counts.get(name, 0))
        for name, (info, type_hash, qos) in infos.items()
    ]
    last_meta = next((s.rosbag2 for s in reversed(scans) if s.rosbag2), None) or {}
    custom = (
        last_meta.get("custom_data") if isinstance(last_meta.get("custom_data"), dict) else None
    )
    distro = str(last_meta.get("ros_distro") or ROS_DISTRO)
    _write_metadata_yaml(
        directory, _bag_metadata(topics, [s.stats() for s in scans], custom, distro)
    )
