"""``ros2 bag reindex`` for a crashed recording: rebuild ``metadata.yaml``, re-finish damaged files."""

from __future__ import annotations

import os
import warnings
from pathlib import Path

from mcap.writer import LIBRARY_IDENTIFIER, CompressionType, IndexType, Writer

from .errors import BagError, BagWarning
from .metadata import dump_yaml, file_index, fsync_dir, write_metadata_yaml
from .scan import (
    FileScan,
    ScannedMessage,
    linear_scan,
    metadata_from_scans,
    summary_scan,
    topics_of,
)

__all__ = ["reindex"]


def _rewrite_finished(scan: FileScan, messages: list[ScannedMessage]) -> None:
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
        record = metadata_from_scans([scan], scan.topics())
        writer.add_metadata("rosbag2", {"serialized_metadata": dump_yaml(record)})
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
    files = sorted(directory.glob("*.mcap"), key=file_index)
    if not files:
        raise BagError(f"{directory}: no .mcap files to reindex")
    scans: list[FileScan] = []
    for path in files:
        scan = summary_scan(path)
        if scan is None:
            scan, messages = linear_scan(path, want_messages=repair)
            if scan.problem:
                warnings.warn(
                    f"{path}: {scan.problem}; keeping {scan.message_count} readable messages",
                    BagWarning,
                    stacklevel=2,
                )
            if repair:
                _rewrite_finished(scan, messages)
                fsync_dir(directory)
        scans.append(scan)
    write_metadata_yaml(directory, metadata_from_scans(scans, topics_of(scans)))
