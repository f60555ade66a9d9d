"""rosbag2's ``metadata.yaml`` (version 9, rosbag2 Jazzy): building, writing and loading it.

The same map, as YAML, is also the ``serialized_metadata`` of the
``rosbag2`` metadata record inside each MCAP file.  In ``metadata.yaml``
``offered_qos_profiles`` is a YAML *list* of maps (before v9 it was a YAML
string with integer enums), as encoded by rosbag2 Jazzy's
``convert<TopicMetadata>::encode``.
"""

from __future__ import annotations

import os
import re
import tempfile
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from .topics import RecordedTopic

__all__ = [
    "METADATA_FILE",
    "METADATA_VERSION",
    "ROS_DISTRO",
    "STORAGE_ID",
    "FileStats",
    "bag_metadata",
    "dump_yaml",
    "file_index",
    "fsync_dir",
    "load_metadata_yaml",
    "write_metadata_yaml",
]

#: rosbag2 metadata version written (rosbag2 Jazzy).
METADATA_VERSION = 9
ROS_DISTRO = "jazzy"
STORAGE_ID = "mcap"
METADATA_FILE = "metadata.yaml"
INT64_MAX = 2**63 - 1


def dump_yaml(data: Any) -> str:
    """YAML as rosbag2 writes it: block style, keys in the given order, no line wrapping."""
    return yaml.safe_dump(
        data, sort_keys=False, default_flow_style=False, allow_unicode=True, width=1 << 16
    )


@dataclass
class FileStats:
    """Message count and time range of one ``.mcap`` file (written, or found by a scan)."""

    path: Path
    count: int = 0
    start: int | None = None
    end: int | None = None

    def add(self, ts: int) -> None:
        """Count one message logged at ``ts`` (ns)."""
        self.count += 1
        self.start = ts if self.start is None or ts < self.start else self.start
        self.end = ts if self.end is None or ts > self.end else self.end


def _time_block(start: int | None, end: int | None) -> tuple[dict[str, int], dict[str, int]]:
    """``starting_time`` and ``duration``; rosbag2 writes INT64_MAX and 0 for no messages."""
    if start is None or end is None:
        return {"nanoseconds_since_epoch": INT64_MAX}, {"nanoseconds": 0}
    return {"nanoseconds_since_epoch": int(start)}, {"nanoseconds": int(end - start)}


def bag_metadata(
    topics: Sequence[RecordedTopic],
    files: Sequence[FileStats],
    custom_data: Mapping[str, str] | None,
    ros_distro: str = ROS_DISTRO,
) -> dict[str, Any]:
    """The ``rosbag2_bagfile_information`` map, keys in rosbag2's order."""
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
                    "name": t.info.name,
                    "type": t.info.msgtype,
                    "serialization_format": "cdr",
                    "offered_qos_profiles": t.qos_profiles,
                    "type_description_hash": t.type_hash,
                },
                "message_count": int(t.message_count),
            }
            for t in topics
        ],
        "compression_format": "",
        "compression_mode": "",
        "relative_file_paths": [f.path.name for f in files],
        "files": file_entries,
        "custom_data": dict(custom_data) if custom_data else None,
        "ros_distro": ros_distro,
    }


def fsync_dir(directory: Path) -> None:
    """Make a directory's entries (new or renamed files) durable; best effort."""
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


def write_metadata_yaml(directory: Path, info: Mapping[str, Any]) -> None:
    """Atomically (temp file + fsync + rename) write ``metadata.yaml``."""
    text = dump_yaml({"rosbag2_bagfile_information": dict(info)})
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
    fsync_dir(directory)


def load_metadata_yaml(path: Path) -> tuple[dict[str, Any] | None, str | None]:
    """``(rosbag2_bagfile_information, None)``, or ``(None, what is wrong)``."""
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as exc:
        return None, f"cannot parse {path}: {exc}"
    info = data.get("rosbag2_bagfile_information") if isinstance(data, dict) else None
    if not isinstance(info, dict):
        return None, f"{path} has no rosbag2_bagfile_information"
    return info, None


def file_index(path: Path) -> tuple[int, str]:
    """Sort key of a bag's files: the ``_<n>`` suffix rosbag2 appends, then the name."""
    m = re.search(r"_(\d+)$", path.stem)
    return (int(m.group(1)) if m else -1, path.name)
