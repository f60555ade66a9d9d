"""The bag writer: rosbag2 MCAP files written with the ``mcap`` library, split by size.

Each MCAP file is laid out like ``rosbag2_storage_mcap`` writes it:

* header profile ``ros2``;
* one schema per message type: encoding ``ros2msg``, data = the full message
  definition text (:data:`~feedback_irl_ros.io.bag.ros_types.MESSAGE_DEFINITIONS`);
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
"""

from __future__ import annotations

import os
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np
from mcap.writer import LIBRARY_IDENTIFIER, CompressionType, IndexType, Writer

from .errors import BagError
from .metadata import (
    INT64_MAX,
    FileStats,
    bag_metadata,
    dump_yaml,
    fsync_dir,
    write_metadata_yaml,
)
from .ros_types import MESSAGE_DEFINITIONS, TYPE_DESCRIPTION_HASHES
from .topics import RecordedTopic, TopicInfo

__all__ = ["BagWriter"]

_MSG_OVERHEAD = 1 + 8 + 2 + 4 + 8 + 8  # opcode, length, channel id, sequence, log/publish time


@dataclass
class _OpenFile:
    """The ``.mcap`` file being written and what is registered in it."""

    stats: FileStats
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
    :class:`~feedback_irl_ros.io.bag.BagReader` / :func:`~feedback_irl_ros.io.bag.reindex`.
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
        self._closed_files: list[FileStats] = []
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
    def _all_files(self) -> list[FileStats]:
        return self._closed_files + ([self._file.stats] if self._file is not None else [])

    def _metadata(self) -> dict[str, Any]:
        topics = [
            RecordedTopic(
                info,
                TYPE_DESCRIPTION_HASHES[info.msgtype],
                info.offered_qos_profiles(),
                self._counts[name],
            )
            for name, info in self._topics.items()
        ]
        return bag_metadata(topics, self._all_files(), self.custom_data)

    def _open(self) -> _OpenFile:
        if self._file is None:
            raise BagError(
                f"{self.directory}: bag writer failed earlier (could not start a new file)"
            )
        return self._file

    def _write_rosbag2_record(self) -> None:
        self._open().writer.add_metadata(
            "rosbag2", {"serialized_metadata": dump_yaml(self._metadata())}
        )

    def _register(self, info: TopicInfo) -> None:
        f = self._open()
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
                "offered_qos_profiles": dump_yaml(info.offered_qos_profiles()),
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
        self._file = _OpenFile(FileStats(path), fh, writer)
        for info in self._topics.values():
            self._register(info)
        self._write_rosbag2_record()
        fh.flush()
        fsync_dir(self.directory)

    def _close_file(self) -> None:
        f = self._open()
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

    def _check_open(self) -> _OpenFile:
        if self._closed:
            raise BagError(f"{self.directory}: bag writer is closed")
        return self._open()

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
            or not 0 <= int(timestamp_ns) <= INT64_MAX
        ):
            raise ValueError(f"timestamp_ns must be an int in [0, 2**63), got {timestamp_ns!r}")
        if not isinstance(cdr, (bytes, bytearray, memoryview)):
            raise TypeError(f"cdr must be bytes, got {type(cdr).__name__}")
        data = bytes(cdr)
        ts = int(timestamp_ns)
        with self._lock:
            f = self._check_open()
            if topic not in self._topics:
                raise KeyError(
                    f"{self.directory}: topic {topic!r} was not added (call add_topic first)"
                )
            pos = f.fh.tell()
            if pos != f.last_pos:  # a chunk went out: the pending estimate restarts
                f.last_pos, f.pending = pos, 0
            if f.stats.count and pos + f.pending + len(data) + _MSG_OVERHEAD > self.max_file_bytes:
                self._close_file()
                write_metadata_yaml(self.directory, self._metadata())
                self._open_file()
                f = self._open()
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
            write_metadata_yaml(self.directory, self._metadata())

    def __enter__(self) -> BagWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"BagWriter({str(self.directory)!r}, {self.message_count} messages)"
