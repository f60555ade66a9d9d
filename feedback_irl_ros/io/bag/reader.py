"""The tolerant bag reader: a rosbag2 MCAP bag directory or one ``.mcap`` file, damaged or not.

Closed files of a recording are complete.  The file that was open when a
recording crashed consists of whole chunks and possibly a partial one;
:class:`BagReader` reads it up to the first incomplete or damaged record,
warns (:class:`~feedback_irl_ros.io.bag.BagWarning`) and never raises for
it.  :func:`~feedback_irl_ros.io.bag.reindex` repairs such a bag for other
tools.
"""

from __future__ import annotations

import heapq
import struct
import warnings
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

from mcap.exceptions import McapError
from mcap.reader import SeekingReader

from .errors import BagError, BagWarning
from .metadata import METADATA_FILE, file_index, load_metadata_yaml
from .scan import FileScan, linear_scan, metadata_from_scans, scan_file, topics_of
from .topics import RecordedTopic, TopicInfo, qos_from_profiles

__all__ = ["BagReader"]

#: ``(log_time_ns, position in its file, topic, CDR)`` of one message read from one file.
_FileMessage = tuple[int, int, str, bytes]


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
        meta: dict[str, Any] | None = None
        if self.path.is_dir():
            self.directory = self.path
            listed: list[Path] = []
            meta_path = self.path / METADATA_FILE
            if meta_path.exists():
                meta, err = load_metadata_yaml(meta_path)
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
            on_disk = sorted(self.path.glob("*.mcap"), key=file_index)
            extra = [p for p in on_disk if p not in listed]
            if meta is not None and extra:
                self._problem(
                    f"{self.path}: {', '.join(p.name for p in extra)} not listed in {METADATA_FILE} "
                    "(unfinished recording?); reading them too — run reindex() to update it"
                )
            files = [p for p in listed if p.exists()] + extra
            self.files = sorted(dict.fromkeys(files), key=file_index)
            if not self.files:
                raise BagError(f"{self.path}: no .mcap files in the bag directory")
        elif self.path.is_file():
            self.directory = self.path.parent
            self.files = [self.path]
        else:
            raise BagError(f"{self.path}: no such bag directory or file")

        self._scans = [scan_file(p) for p in self.files]
        for scan in self._scans:
            if scan.problem:
                self._problem(
                    f"{scan.path}: {scan.problem}; read {scan.message_count} messages up to there"
                )

        recorded = topics_of(self._scans)
        if meta is not None:
            for entry in meta.get("topics_with_message_count") or []:
                tm = entry.get("topic_metadata", {}) if isinstance(entry, dict) else {}
                name, msgtype = tm.get("name"), tm.get("type")
                if name in recorded or not isinstance(name, str) or not isinstance(msgtype, str):
                    continue
                qos, depth = qos_from_profiles(tm.get("offered_qos_profiles"))
                try:
                    recorded[name] = RecordedTopic(
                        TopicInfo(name, msgtype, qos, depth),
                        str(tm.get("type_description_hash", "")),
                        tm.get("offered_qos_profiles") or [],
                    )
                except ValueError:
                    continue
        self._recorded = recorded
        self.topics: dict[str, TopicInfo] = {name: t.info for name, t in recorded.items()}
        self.metadata: dict[str, Any] = (
            meta if meta is not None else metadata_from_scans(self._scans, recorded)
        )

    def _problem(self, text: str) -> None:
        self.problems.append(text)
        warnings.warn(text, BagWarning, stacklevel=3)

    @property
    def message_count(self) -> int:
        """Messages readable in the files."""
        return sum(s.message_count for s in self._scans)

    @property
    def message_counts(self) -> dict[str, int]:
        """Readable messages per topic."""
        counts = {name: 0 for name in self._recorded}
        for scan in self._scans:
            for name, n in scan.topic_counts().items():
                if name in counts:
                    counts[name] += n
        return counts

    @property
    def complete(self) -> bool:
        """Whether every file is finished and undamaged."""
        return all(s.complete for s in self._scans) and not any(s.problem for s in self._scans)

    def _file_messages(self, scan: FileScan, wanted: set[str] | None) -> Iterator[_FileMessage]:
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
        lin, messages = linear_scan(scan.path, want_messages=True)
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
        stream: Iterator[_FileMessage], index: int
    ) -> Iterator[tuple[tuple[int, int, int], str, bytes]]:
        """Key each message by (time, file, position) so that the merge never compares data."""
        for t, n, topic, data in stream:
            yield (t, index, n), topic, data

    def __repr__(self) -> str:
        return f"BagReader({str(self.path)!r}, {len(self.files)} files, {self.message_count} messages)"
