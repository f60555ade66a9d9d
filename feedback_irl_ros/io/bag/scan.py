"""What one ``.mcap`` file holds, found from its summary or, for a damaged file, a linear scan.

A finished file is read through its summary (schemas, channels, statistics,
the ``rosbag2`` metadata record).  A file without a usable summary (the
recording crashed, or the file was cut or damaged) is read front to back,
record by record, up to the first incomplete or damaged record; chunk CRCs
are verified.  Such a scan never raises for damaged content: the problem is
kept in :attr:`FileScan.problem`.
"""

from __future__ import annotations

import io
import struct
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO

import yaml
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.reader import SeekingReader
from mcap.records import Channel, Chunk, Footer, Header, McapRecord, Message, Metadata, Schema
from mcap.stream_reader import breakup_chunk

from .metadata import ROS_DISTRO, FileStats, bag_metadata
from .ros_types import TYPE_DESCRIPTION_HASHES
from .topics import RecordedTopic, TopicInfo, qos_from_profiles

__all__ = [
    "MCAP_MAGIC",
    "FileScan",
    "ScannedMessage",
    "linear_scan",
    "metadata_from_scans",
    "scan_file",
    "summary_scan",
    "topics_of",
]

MCAP_MAGIC = b"\x89MCAP0\r\n"

#: ``(log_time_ns, position in the file, channel id, CDR)`` of one message found by a scan.
ScannedMessage = tuple[int, int, int, bytes]


@dataclass
class FileScan:
    """What one ``.mcap`` file contains, from its summary or a linear scan."""

    path: Path
    complete: bool = False
    problem: str | None = None
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    counts: dict[int, int] = field(default_factory=dict)
    start: int | None = None
    end: int | None = None
    rosbag2: dict[str, Any] | None = None
    header: Header | None = None
    indexed: bool = False  # scanned via a valid summary: messages can be read with the index

    @property
    def message_count(self) -> int:
        """Messages found in the file."""
        return sum(self.counts.values())

    def topics(self) -> dict[str, RecordedTopic]:
        """The topics of channels with a schema (``message_count`` left 0)."""
        out: dict[str, RecordedTopic] = {}
        for ch in self.channels.values():
            schema = self.schemas.get(ch.schema_id)
            if schema is None or ch.topic in out:
                continue
            raw_qos = ch.metadata.get("offered_qos_profiles", "")
            qos, depth = qos_from_profiles(raw_qos)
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
            out[ch.topic] = RecordedTopic(info, type_hash, profiles)
        return out

    def topic_counts(self) -> dict[str, int]:
        """Messages found per topic."""
        out: dict[str, int] = {}
        for cid, n in self.counts.items():
            ch = self.channels.get(cid)
            if ch is not None:
                out[ch.topic] = out.get(ch.topic, 0) + n
        return out

    def stats(self) -> FileStats:
        """The file's entry of ``metadata.yaml``."""
        return FileStats(self.path, self.message_count, self.start, self.end)


def topics_of(scans: Sequence[FileScan]) -> dict[str, RecordedTopic]:
    """Every topic of the files, as the first file declaring it describes it."""
    out: dict[str, RecordedTopic] = {}
    for scan in scans:
        for name, topic in scan.topics().items():
            out.setdefault(name, topic)
    return out


def metadata_from_scans(
    scans: Sequence[FileScan], topics: Mapping[str, RecordedTopic]
) -> dict[str, Any]:
    """The ``rosbag2_bagfile_information`` of what the files hold.

    Message counts are those found in the files; ``custom_data`` and
    ``ros_distro`` come from the last file's ``rosbag2`` metadata record.
    """
    counts: dict[str, int] = {}
    for scan in scans:
        for name, n in scan.topic_counts().items():
            counts[name] = counts.get(name, 0) + n
    listed = [
        RecordedTopic(t.info, t.type_hash, t.qos_profiles, counts.get(name, 0))
        for name, t in topics.items()
    ]
    last = next((s.rosbag2 for s in reversed(scans) if s.rosbag2), None) or {}
    custom = last.get("custom_data") if isinstance(last.get("custom_data"), dict) else None
    distro = str(last.get("ros_distro") or ROS_DISTRO)
    return bag_metadata(listed, [s.stats() for s in scans], custom, distro)


def _parse_rosbag2_record(record: Metadata) -> dict[str, Any] | None:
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


def summary_scan(path: Path) -> FileScan | None:
    """Scan a finished file via its summary, or ``None`` if it has no usable one."""
    try:
        with open(path, "rb") as fh:
            fh.seek(0, io.SEEK_END)
            if fh.tell() < 2 * len(MCAP_MAGIC):
                return None
            fh.seek(-len(MCAP_MAGIC), io.SEEK_END)
            if fh.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
                return None
            fh.seek(0)
            reader = SeekingReader(fh, validate_crcs=True)
            summary = reader.get_summary()
            if summary is None or summary.statistics is None:
                return None
            header = reader.get_header()
            scan = FileScan(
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


def _stream_records(fh: BinaryIO, size: int, scan: FileScan) -> Iterator[McapRecord]:
    """Yield top-level records (and the contents of chunks) until the end or the first damage.

    The framing (opcode + length) is checked against the file size before a
    record is read, so a file cut anywhere ends cleanly at the last whole
    record; chunk CRCs are verified.  Problems are noted in ``scan.problem``.
    """
    if fh.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
        scan.problem = "not an MCAP file (bad magic)"
        return
    pos = len(MCAP_MAGIC)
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
                if fh.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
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


def linear_scan(path: Path, want_messages: bool) -> tuple[FileScan, list[ScannedMessage]]:
    """Read a file front to back, tolerating damage; optionally collect its messages.

    The messages come sorted by log time (ties in file order).
    """
    scan = FileScan(path)
    messages: list[ScannedMessage] = []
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


def scan_file(path: Path) -> FileScan:
    """Scan a file via its summary, else linearly (without collecting messages)."""
    scan = summary_scan(path)
    if scan is not None:
        return scan
    scan, _ = linear_scan(path, want_messages=False)
    return scan
