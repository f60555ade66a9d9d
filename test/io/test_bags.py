"""Tests of the rosbag2/MCAP bag writer and reader, checked against independent readers.

Independent readers: ``rosbags`` (``rosbags.rosbag2.Reader`` + ``rosbags.typesys``) and ``mcap_ros2``
(decodes from the schema text stored in the file); the check against ``rclpy``'s own serialization is
``test/ros/test_bag_cdr_rclpy.py``.
"""

from __future__ import annotations

import json
import os
import selectors
import shutil
import signal
import subprocess
import sys
import textwrap
import threading
import time
import warnings
from pathlib import Path

import numpy as np
import pytest
import yaml

from feedback_irl_ros.io.bag import (
    MESSAGE_DEFINITIONS,
    TYPE_DESCRIPTION_HASHES,
    BagError,
    BagReader,
    BagWarning,
    BagWriter,
    TopicInfo,
    deserialize_float64_multiarray,
    deserialize_string,
    reindex,
    serialize_float64_multiarray,
    serialize_string,
)

REPO = Path(__file__).resolve().parents[2]

rosbags_typesys = pytest.importorskip("rosbags.typesys")
from bag_samples import DIAG, PREF, TS, WEIGHTS, preference_json, write_sample_bag  # noqa: E402
from rosbags.rosbag2 import Reader as RosbagsReader  # noqa: E402
from rosbags.typesys import Stores, get_types_from_msg, get_typestore  # noqa: E402
from testkit import reap, run_benchmark_quick, run_python  # noqa: E402


# --------------------------------------------------------------------------- definitions
def test_message_definitions_follow_rosbag2_layout() -> None:
    sep = "\n" + "=" * 80 + "\n"
    s = MESSAGE_DEFINITIONS["std_msgs/msg/String"]
    assert "string data" in s and "MSG:" not in s
    f = MESSAGE_DEFINITIONS["std_msgs/msg/Float64MultiArray"]
    parts = f.split(sep)
    assert [p.split("\n", 1)[0] for p in parts[1:]] == [
        "MSG: std_msgs/MultiArrayLayout",
        "MSG: std_msgs/MultiArrayDimension",
    ]
    assert "float64[] data" in parts[0]
    d = MESSAGE_DEFINITIONS["diagnostic_msgs/msg/DiagnosticArray"]
    # rosbags' order: nested types depth first, in field order (rosbag2 sorts each level by name)
    assert [p.split("\n", 1)[0] for p in d.split(sep)[1:]] == [
        "MSG: std_msgs/Header",
        "MSG: builtin_interfaces/Time",
        "MSG: diagnostic_msgs/DiagnosticStatus",
        "MSG: diagnostic_msgs/KeyValue",
    ]


def test_message_definitions_match_the_installed_interface_files() -> None:
    shares = {}
    for pkg in ("std_msgs", "diagnostic_msgs", "builtin_interfaces"):
        try:
            from ament_index_python.packages import get_package_share_directory

            shares[pkg] = Path(get_package_share_directory(pkg))
        except (
            Exception
        ):  # no sourced workspace: pip-installed ROS wheels put share/ under the prefix
            candidate = Path(sys.prefix) / "share" / pkg
            if not (candidate / "msg").is_dir():
                pytest.skip(f"ROS interface package {pkg} not installed")
            shares[pkg] = candidate
    # the schema text is rosbags' (no comments), so compare types: every type in each definition
    # has exactly the fields and constants of the installed .msg file
    for msgtype, text in MESSAGE_DEFINITIONS.items():
        for key, fields in get_types_from_msg(text, msgtype).items():
            pkg, _, name = key.split("/")
            installed = (shares[pkg] / "msg" / f"{name}.msg").read_text()
            assert get_types_from_msg(installed, key)[key] == fields, key
    for msgtype, digest in TYPE_DESCRIPTION_HASHES.items():
        pkg, _, name = msgtype.split("/")
        desc = json.loads((shares[pkg] / "msg" / f"{name}.json").read_text())
        assert desc["type_hashes"][0]["hash_string"] == digest


def test_type_hashes_match_rosbags() -> None:
    for msgtype, digest in TYPE_DESCRIPTION_HASHES.items():
        assert TS.hash_rihs01(msgtype) == digest


def test_schema_text_parses_with_an_independent_parser() -> None:
    for msgtype, text in MESSAGE_DEFINITIONS.items():
        types = get_types_from_msg(text, msgtype)
        assert msgtype in types
        store = get_typestore(Stores.EMPTY)
        store.register(types)
        assert store.hash_rihs01(msgtype) == TYPE_DESCRIPTION_HASHES[msgtype]


# --------------------------------------------------------------------------- CDR
@pytest.mark.parametrize(
    "text", ["", "hello", "hell", "ünïcødé ✓", preference_json(3), "x" * 1001]
)
def test_string_round_trip_and_rosbags(text: str) -> None:
    cdr = serialize_string(text)
    assert deserialize_string(cdr) == text
    assert TS.deserialize_cdr(cdr, "std_msgs/msg/String").data == text
    be = bytes(
        TS.serialize_cdr(
            TS.types["std_msgs/msg/String"](data=text), "std_msgs/msg/String", little_endian=False
        )
    )
    assert deserialize_string(be) == text


SHAPES = [(0,), (1,), (7,), (2, 3), (3, 1, 4), (2, 0, 3)]


@pytest.mark.parametrize("shape", SHAPES)
def test_float64_multiarray_round_trip_and_rosbags(shape: tuple[int, ...]) -> None:
    arr = np.random.default_rng(0).normal(size=shape)
    labels = [f"d{i}" for i in range(len(shape))]
    cdr = serialize_float64_multiarray(arr, labels)
    back, back_labels = deserialize_float64_multiarray(cdr)
    assert back_labels == labels and back.shape == arr.shape
    np.testing.assert_array_equal(back, arr)
    msg = TS.deserialize_cdr(cdr, "std_msgs/msg/Float64MultiArray")
    assert [d.label for d in msg.layout.dim] == labels
    assert [d.size for d in msg.layout.dim] == list(shape)
    assert [d.stride for d in msg.layout.dim] == [
        int(np.prod(shape[i:])) for i in range(len(shape))
    ]
    assert msg.layout.data_offset == 0
    np.testing.assert_array_equal(msg.data, arr.ravel())
    be = bytes(TS.serialize_cdr(msg, "std_msgs/msg/Float64MultiArray", little_endian=False))
    np.testing.assert_array_equal(deserialize_float64_multiarray(be)[0], arr)


def test_float64_multiarray_offset_and_strides() -> None:
    # A 2x2 view into a 2x3 buffer after one padding value, built by hand (ROS stride convention).
    t = TS.types
    dim = t["std_msgs/msg/MultiArrayDimension"]
    msg = t["std_msgs/msg/Float64MultiArray"](
        layout=t["std_msgs/msg/MultiArrayLayout"](
            dim=[dim(label="r", size=2, stride=6), dim(label="c", size=2, stride=3)], data_offset=1
        ),
        data=np.array([-1, 0, 1, 2, 10, 11, 12], dtype=np.float64),
    )
    arr, labels = deserialize_float64_multiarray(
        bytes(TS.serialize_cdr(msg, "std_msgs/msg/Float64MultiArray"))
    )
    assert labels == ["r", "c"]
    np.testing.assert_array_equal(arr, [[0, 1], [10, 11]])
    assert arr.flags.writeable


def test_cdr_errors() -> None:
    with pytest.raises(ValueError, match="labels"):
        serialize_float64_multiarray(np.zeros((2, 2)), ["only-one"])
    with pytest.raises(ValueError, match="NUL"):
        serialize_string("a\x00b")
    with pytest.raises(ValueError, match="truncated"):
        deserialize_string(serialize_string("hello")[:-3])
    with pytest.raises(ValueError, match="truncated"):
        deserialize_float64_multiarray(serialize_float64_multiarray(np.ones(4), ["x"])[:-8])
    with pytest.raises(ValueError, match="encapsulation"):
        deserialize_string(b"\x00\x07\x00\x00\x01\x00\x00\x00\x00")
    with pytest.raises(ValueError):
        deserialize_string(b"\x00")


# --------------------------------------------------------------------------- full bag, three readers
@pytest.mark.filterwarnings("ignore:.*mcap_ros1.reader.*:DeprecationWarning")
def test_bag_round_trip_with_three_readers(tmp_path: Path) -> None:
    bag = tmp_path / "session"
    written = write_sample_bag(bag, n=40)
    assert sorted(p.name for p in bag.iterdir()) == ["metadata.yaml", "session_0.mcap"]

    # 1. our reader
    with warnings.catch_warnings():
        warnings.simplefilter("error", BagWarning)
        r = BagReader(bag)
    assert r.complete and r.problems == []
    assert r.topics == {PREF.name: PREF, WEIGHTS.name: WEIGHTS, DIAG.name: DIAG}
    got = list(r.messages())
    assert got == written
    assert [m for m in r.messages([WEIGHTS.name])] == [m for m in written if m[0] == WEIGHTS.name]
    assert list(r.messages(topics=[])) == []

    # 2. rosbags: its own rosbag2 Reader (metadata.yaml + MCAP storage plugin) and typesys CDR decoding
    with RosbagsReader(bag) as rb:
        assert rb.message_count == len(written)
        conns = {c.topic: c for c in rb.connections}
        assert conns[PREF.name].msgcount == 40 and conns[DIAG.name].msgcount == 8
        assert conns[WEIGHTS.name].ext.offered_qos_profiles[0].durability.name == "TRANSIENT_LOCAL"
        assert conns[DIAG.name].ext.offered_qos_profiles[0].reliability.name == "BEST_EFFORT"
        assert conns[DIAG.name].ext.offered_qos_profiles[0].depth == 5
        assert conns[PREF.name].digest == TYPE_DESCRIPTION_HASHES[PREF.msgtype]
        rows = [(c.topic, t, raw) for c, t, raw in rb.messages()]
    assert [(tp, t) for tp, t, _ in rows] == [(tp, t) for tp, t, _ in written]
    for (topic, _, raw), (_, _, cdr) in zip(rows, written):
        assert bytes(raw) == cdr
        msg = TS.deserialize_cdr(
            raw,
            {PREF.name: PREF.msgtype, WEIGHTS.name: WEIGHTS.msgtype, DIAG.name: DIAG.msgtype}[
                topic
            ],
        )
        if topic == PREF.name:
            assert msg.data == deserialize_string(cdr)
        elif topic == WEIGHTS.name:
            np.testing.assert_array_equal(msg.data, deserialize_float64_multiarray(cdr)[0].ravel())
        else:
            assert msg.status[0].name == "learner" and msg.header.frame_id == "base"

    # 3. mcap_ros2 decodes with the schema text stored in the file
    from mcap_ros2.reader import read_ros2_messages

    decoded = list(read_ros2_messages(str(bag / "session_0.mcap")))
    assert [(m.channel.topic, m.log_time_ns) for m in decoded] == [(tp, t) for tp, t, _ in written]
    for m, (topic, _, cdr) in zip(decoded, written):
        if topic == PREF.name:
            assert m.ros_msg.data == deserialize_string(cdr)
        elif topic == WEIGHTS.name:
            arr, labels = deserialize_float64_multiarray(cdr)
            assert [d.label for d in m.ros_msg.layout.dim] == labels
            np.testing.assert_array_equal(np.asarray(m.ros_msg.data), arr.ravel())
        else:
            assert m.ros_msg.status[0].values[0].key == "items"
            assert m.ros_msg.header.stamp.nanosec == 7


def test_metadata_yaml_is_rosbag2_v9(tmp_path: Path) -> None:
    bag = tmp_path / "meta"
    written = write_sample_bag(bag, n=20, custom_data={"learner": "feedback_irl_ros"})
    info = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert list(info) == [
        "version",
        "storage_identifier",
        "duration",
        "starting_time",
        "message_count",
        "topics_with_message_count",
        "compression_format",
        "compression_mode",
        "relative_file_paths",
        "files",
        "custom_data",
        "ros_distro",
    ]
    assert (
        info["version"] == 9
        and info["storage_identifier"] == "mcap"
        and info["ros_distro"] == "jazzy"
    )
    assert info["compression_format"] == "" and info["compression_mode"] == ""
    assert info["custom_data"] == {"learner": "feedback_irl_ros"}
    t_first, t_last = written[0][1], max(t for _, t, _ in written)
    assert info["starting_time"] == {"nanoseconds_since_epoch": t_first}
    assert info["duration"] == {"nanoseconds": t_last - t_first}
    assert info["message_count"] == len(written)
    assert info["relative_file_paths"] == ["meta_0.mcap"]
    assert info["files"] == [
        {
            "path": "meta_0.mcap",
            "starting_time": {"nanoseconds_since_epoch": t_first},
            "duration": {"nanoseconds": t_last - t_first},
            "message_count": len(written),
        }
    ]
    topics = {t["topic_metadata"]["name"]: t for t in info["topics_with_message_count"]}
    assert {n: t["message_count"] for n, t in topics.items()} == {
        PREF.name: 20,
        WEIGHTS.name: 20,
        DIAG.name: 4,
    }
    inf = {"sec": 9223372036, "nsec": 854775807}
    for name, expected in [
        (PREF.name, ("reliable", "volatile", 10)),
        (WEIGHTS.name, ("reliable", "transient_local", 1)),
        (DIAG.name, ("best_effort", "volatile", 5)),
    ]:
        tm = topics[name]["topic_metadata"]
        assert tm["serialization_format"] == "cdr"
        assert tm["type_description_hash"] == TYPE_DESCRIPTION_HASHES[tm["type"]]
        qos = tm["offered_qos_profiles"]
        assert isinstance(qos, list) and len(qos) == 1  # v9: a YAML list, not a string
        assert qos[0] == {
            "history": "keep_last",
            "depth": expected[2],
            "reliability": expected[0],
            "durability": expected[1],
            "deadline": inf,
            "lifespan": inf,
            "liveliness": "automatic",
            "liveliness_lease_duration": inf,
            "avoid_ros_namespace_conventions": False,
        }


def test_mcap_file_layout_matches_rosbag2_storage_mcap(tmp_path: Path) -> None:
    from mcap.reader import make_reader

    bag = tmp_path / "layout"
    write_sample_bag(bag, n=300, chunk_bytes=8 * 1024)
    with open(bag / "layout_0.mcap", "rb") as fh:
        reader = make_reader(fh)
        assert reader.get_header().profile == "ros2"
        summary = reader.get_summary()
        assert len(summary.chunk_indexes) > 3  # chunked ...
        assert all(ci.message_index_offsets for ci in summary.chunk_indexes)  # ... and indexed
        assert all(ci.compression == "" for ci in summary.chunk_indexes)
        assert all(ci.uncompressed_size <= 8 * 1024 + 1024 for ci in summary.chunk_indexes)
        schemas = {s.name: s for s in summary.schemas.values()}
        assert set(schemas) == set(MESSAGE_DEFINITIONS)
        for name, schema in schemas.items():
            assert (
                schema.encoding == "ros2msg" and schema.data.decode() == MESSAGE_DEFINITIONS[name]
            )
        for ch in summary.channels.values():
            assert ch.message_encoding == "cdr"
            assert ch.metadata["topic_type_hash"].startswith("RIHS01_")
            qos = yaml.safe_load(
                ch.metadata["offered_qos_profiles"]
            )  # a YAML *string* in the channel
            assert (
                isinstance(ch.metadata["offered_qos_profiles"], str)
                and qos[0]["history"] == "keep_last"
            )
        assert summary.statistics.message_count == 300 * 2 + 60
        records = [m for m in reader.iter_metadata() if m.name == "rosbag2"]
    assert len(records) == 2  # written after opening and before closing, like rosbag2
    final = yaml.safe_load(records[-1].metadata["serialized_metadata"])
    assert (
        final["version"] == 9 and final["message_count"] == 660 and final["ros_distro"] == "jazzy"
    )
    assert isinstance(
        final["topics_with_message_count"][0]["topic_metadata"]["offered_qos_profiles"], list
    )


def test_single_mcap_file_and_time_order(tmp_path: Path) -> None:
    bag = tmp_path / "order"
    with BagWriter(bag) as w:
        w.add_topic(PREF)
        for t in [50, 10, 30, 20, 40]:
            w.write(PREF.name, t, serialize_string(str(t)))
    msgs = list(BagReader(bag / "order_0.mcap").messages())
    assert [t for _, t, _ in msgs] == [10, 20, 30, 40, 50]
    assert [deserialize_string(d) for _, _, d in msgs] == ["10", "20", "30", "40", "50"]


def test_empty_bag(tmp_path: Path) -> None:
    bag = tmp_path / "empty"
    with BagWriter(bag) as w:
        w.add_topic(PREF)
    info = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert info["message_count"] == 0 and info["duration"] == {"nanoseconds": 0}
    r = BagReader(bag)
    assert r.topics == {PREF.name: PREF} and list(r.messages()) == []
    with RosbagsReader(bag) as rb:
        assert rb.message_count == 0 and [c.topic for c in rb.connections] == [PREF.name]


def test_writer_errors(tmp_path: Path) -> None:
    bag = tmp_path / "err"
    w = BagWriter(bag)
    with pytest.raises(FileExistsError):
        BagWriter(bag)
    with pytest.raises(KeyError, match="add_topic"):
        w.write(PREF.name, 1, serialize_string("x"))
    with pytest.raises(ValueError, match="no message definition"):
        w.add_topic(TopicInfo("/img", "sensor_msgs/msg/Image"))
    w.add_topic(PREF)
    w.add_topic(PREF)  # same info again: no-op
    with pytest.raises(ValueError, match="already added"):
        w.add_topic(TopicInfo(PREF.name, PREF.msgtype, "latched"))
    with pytest.raises(ValueError, match="timestamp"):
        w.write(PREF.name, -1, serialize_string("x"))
    with pytest.raises(TypeError):
        w.write(PREF.name, 1, "not bytes")  # type: ignore[arg-type]
    w.close()
    w.close()
    with pytest.raises(BagError, match="closed"):
        w.write(PREF.name, 1, serialize_string("x"))
    for bad in ["relative/name", "/trailing/", "/a//b", "/sp ace"]:
        with pytest.raises(ValueError, match="fully qualified"):
            TopicInfo(bad, "std_msgs/msg/String")
    with pytest.raises(ValueError, match="qos"):
        TopicInfo("/x", "std_msgs/msg/String", "sometimes")
    with pytest.raises(BagError):
        BagReader(tmp_path / "does-not-exist")


def test_concurrent_writers(tmp_path: Path) -> None:
    bag = tmp_path / "threads"
    with BagWriter(bag, chunk_bytes=4096, max_file_bytes=64 * 1024) as w:
        w.add_topic(PREF)
        w.add_topic(WEIGHTS)

        def worker(k: int) -> None:
            for i in range(300):
                if k % 2:
                    w.write(PREF.name, k * 10_000 + i, serialize_string(preference_json(i)))
                else:
                    w.write(
                        WEIGHTS.name,
                        k * 10_000 + i,
                        serialize_float64_multiarray(np.full(3, i), ["x"]),
                    )

        threads = [threading.Thread(target=worker, args=(k,)) for k in range(6)]
        for th in threads:
            th.start()
        for th in threads:
            th.join(timeout=60)
            assert not th.is_alive()
    r = BagReader(bag)
    assert r.message_count == 1800 and r.message_counts == {PREF.name: 900, WEIGHTS.name: 900}
    ts = [t for _, t, _ in r.messages()]
    assert ts == sorted(ts) and len(set(ts)) == 1800


# --------------------------------------------------------------------------- rollover and volume
def test_rollover_produces_several_listed_files(tmp_path: Path) -> None:
    bag = tmp_path / "split"
    max_bytes = 64 * 1024
    w = BagWriter(bag, max_file_bytes=max_bytes, chunk_bytes=8 * 1024)
    w.add_topic(PREF)
    w.add_topic(WEIGHTS)
    written = []
    for i in range(1500):
        cdr = serialize_string(preference_json(i))
        w.write(PREF.name, 1_000 + 10 * i, cdr)
        written.append((PREF.name, 1_000 + 10 * i, cdr))
        if i % 100 == 0:
            cdr = serialize_float64_multiarray(np.full((2, 2), float(i)), ["a", "b"])
            w.write(WEIGHTS.name, 1_000 + 10 * i + 1, cdr)
            written.append((WEIGHTS.name, 1_000 + 10 * i + 1, cdr))
        if i == 1000:  # metadata.yaml already lists the closed files while recording
            mid = yaml.safe_load((bag / "metadata.yaml").read_text())[
                "rosbag2_bagfile_information"
            ]
            assert len(mid["relative_file_paths"]) >= 2
    w.close()
    files = sorted(bag.glob("*.mcap"), key=lambda p: int(p.stem.rsplit("_", 1)[1]))
    assert len(files) >= 5
    assert [p.name for p in files] == [f"split_{k}.mcap" for k in range(len(files))]
    for p in files[:-1]:
        assert p.stat().st_size <= max_bytes + 16 * 1024  # + summary and message indexes
    info = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert info["relative_file_paths"] == [p.name for p in files]
    assert [f["path"] for f in info["files"]] == [p.name for p in files]
    assert sum(f["message_count"] for f in info["files"]) == info["message_count"] == len(written)
    assert all(f["message_count"] > 0 for f in info["files"])
    for f_prev, f_next in zip(info["files"], info["files"][1:]):
        assert (
            f_prev["starting_time"]["nanoseconds_since_epoch"] + f_prev["duration"]["nanoseconds"]
            < f_next["starting_time"]["nanoseconds_since_epoch"]
        )
    assert list(BagReader(bag).messages()) == written
    with RosbagsReader(bag) as rb:
        assert rb.message_count == len(written)
        assert [(c.topic, t) for c, t, _ in rb.messages()] == [(tp, t) for tp, t, _ in written]
    for p in files:  # every file is a self-contained MCAP with all topics declared
        with open(p, "rb") as fh:
            from mcap.reader import make_reader

            assert {c.topic for c in make_reader(fh).get_summary().channels.values()} == {
                PREF.name,
                WEIGHTS.name,
            }


@pytest.mark.filterwarnings("ignore:.*mcap_ros1.reader.*:DeprecationWarning")
def test_5000_messages_all_readable(tmp_path: Path) -> None:
    bag = tmp_path / "five"
    payloads = [serialize_string(preference_json(i)) for i in range(5000)]
    with BagWriter(bag, chunk_bytes=64 * 1024) as w:
        w.add_topic(PREF)
        for i, cdr in enumerate(payloads):
            w.write(PREF.name, 10**18 + i, cdr)
    assert [d for _, _, d in BagReader(bag).messages()] == payloads
    with RosbagsReader(bag) as rb:
        assert [bytes(raw) for _, _, raw in rb.messages()] == payloads
    from mcap_ros2.reader import read_ros2_messages

    assert sum(1 for _ in read_ros2_messages(str(bag / "five_0.mcap"))) == 5000


# --------------------------------------------------------------------------- crashes
def _chunk_ends(path: Path) -> list[tuple[int, int, int]]:
    """(start, end) offsets of each chunk record and the messages in it and all earlier chunks."""
    from mcap.data_stream import ReadDataStream
    from mcap.reader import make_reader
    from mcap.records import Chunk, Message
    from mcap.stream_reader import breakup_chunk

    out, total = [], 0
    with open(path, "rb") as fh:
        summary = make_reader(fh).get_summary()
        for ci in sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset):
            fh.seek(ci.chunk_start_offset + 9)
            total += sum(
                isinstance(r, Message) for r in breakup_chunk(Chunk.read(ReadDataStream(fh)))
            )
            out.append((ci.chunk_start_offset, ci.chunk_start_offset + ci.chunk_length, total))
    return out


def test_bag_cut_in_the_middle_is_read_up_to_the_cut_and_reindexed(tmp_path: Path) -> None:
    src = tmp_path / "orig"
    written = write_sample_bag(src, n=400, chunk_bytes=6 * 1024, max_file_bytes=96 * 1024)
    files = sorted(src.glob("*.mcap"), key=lambda p: int(p.stem.rsplit("_", 1)[1]))
    assert len(files) >= 2
    last = files[-1]
    in_earlier = sum(BagReader(p).message_count for p in files[:-1])
    ends = _chunk_ends(last)
    size = last.stat().st_size
    first_chunk_end = ends[0][1]
    cuts = sorted(
        {
            0,
            5,
            8,
            30,
            first_chunk_end - 1,
            first_chunk_end,
            first_chunk_end + 3,
            ends[len(ends) // 2][1] + 100,
            ends[-1][1],
            ends[-1][1] + 50,
            size - 40,
            size - 8,
            size - 1,
        }
    )
    prev = -1
    for cut in cuts:
        bag = tmp_path / f"cut_{cut}"
        shutil.copytree(src, bag)
        (bag / "metadata.yaml").unlink()
        with open(bag / last.name, "r+b") as fh:
            fh.truncate(cut)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            r = BagReader(bag)
            got = list(r.messages())
        assert any(issubclass(w.category, BagWarning) for w in caught)
        expected_last = max([n for _, end, n in ends if end <= cut], default=0)
        assert len(got) == in_earlier + expected_last, cut
        assert got == written[: len(got)]  # a prefix, in order, byte-exact
        assert len(got) >= prev
        prev = len(got)
        assert set(r.topics) == {PREF.name, WEIGHTS.name, DIAG.name}

        with warnings.catch_warnings():
            warnings.simplefilter("ignore", BagWarning)
            reindex(bag)
        info = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
        assert info["version"] == 9 and info["message_count"] == len(got)
        assert info["relative_file_paths"] == [p.name for p in files]
        with warnings.catch_warnings():
            warnings.simplefilter("error", BagWarning)
            assert list(BagReader(bag).messages()) == got  # repaired: complete, no warnings
        with RosbagsReader(bag) as rb:
            assert rb.message_count == len(got)
            assert [bytes(raw) for _, _, raw in rb.messages()] == [d for _, _, d in got]


def test_reindex_without_repair_and_garbage_tail(tmp_path: Path) -> None:
    bag = tmp_path / "garbage"
    written = write_sample_bag(bag, n=100, chunk_bytes=4096)
    (bag / "metadata.yaml").unlink()
    path = bag / "garbage_0.mcap"
    data = path.read_bytes()
    ends = _chunk_ends(path)
    cut = ends[2][1]
    path.write_bytes(
        data[:cut] + b"\x00" * 5000
    )  # e.g. a file system that zero-filled after power loss
    with pytest.warns(BagWarning):
        r = BagReader(bag)
    assert list(r.messages()) == written[: ends[2][2]]
    with pytest.warns(BagWarning):
        reindex(bag, repair=False)
    assert path.read_bytes() == data[:cut] + b"\x00" * 5000  # untouched
    info = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert info["message_count"] == ends[2][2]


def test_corrupted_chunk_is_detected_by_crc(tmp_path: Path) -> None:
    bag = tmp_path / "crc"
    written = write_sample_bag(bag, n=100, chunk_bytes=4096)
    path = bag / "crc_0.mcap"
    ends = _chunk_ends(path)
    data = bytearray(path.read_bytes())
    data = data[: ends[-1][1]]  # unfinished file ...
    data[ends[2][0] + 200] ^= 0xFF  # ... with a flipped byte inside the third chunk's records
    path.write_bytes(bytes(data))
    with pytest.warns(BagWarning, match="damaged"):
        got = list(BagReader(bag).messages())
    assert got == written[: ends[1][2]]


CHILD = textwrap.dedent("""
    import sys
    from feedback_irl_ros.io.bag import BagWriter, TopicInfo, serialize_string
    w = BagWriter(sys.argv[1], chunk_bytes=2048, max_file_bytes=40000, flush_interval_s=None)
    w.add_topic(TopicInfo("/feedback/preference", "std_msgs/msg/String"))
    i = 0
    while True:
        w.write("/feedback/preference", 1000 + i, serialize_string('{"i": %d, "pad": "%s"}' % (i, "x" * 200)))
        i += 1
        if i % 25 == 0:
            w.flush(fsync=False)
            print(i, flush=True)
""")


def test_kill_9_during_recording_keeps_flushed_messages(tmp_path: Path) -> None:
    bag = tmp_path / "killed"
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]),
    }
    proc = subprocess.Popen(
        [sys.executable, "-c", CHILD, str(bag)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        env=env,
    )
    flushed = 0
    try:
        sel = selectors.DefaultSelector()
        sel.register(proc.stdout, selectors.EVENT_READ)
        deadline = time.monotonic() + 45
        buf = b""
        while flushed < 2000:
            if time.monotonic() > deadline:
                raise AssertionError(
                    f"child too slow ({flushed} flushed); stderr {proc.stderr.read1(2000)!r}"
                )
            if not sel.select(timeout=1.0):
                continue
            chunk = os.read(proc.stdout.fileno(), 4096)
            if not chunk:
                raise AssertionError(f"child died: {proc.stderr.read()!r}")
            buf += chunk
            *lines, buf = buf.split(b"\n")
            if lines:
                flushed = int(lines[-1])
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
        sel.close()
    finally:
        reap(proc)
    assert len(list(bag.glob("*.mcap"))) >= 2  # it rolled over at least once
    with pytest.warns(BagWarning):
        r = BagReader(bag)
    got = list(r.messages())
    assert len(got) >= flushed
    assert [json.loads(deserialize_string(d))["i"] for _, _, d in got] == list(range(len(got)))
    with pytest.warns(BagWarning):
        reindex(bag)
    with RosbagsReader(bag) as rb:
        assert rb.message_count == len(got)


# --------------------------------------------------------------------------- no ROS needed
def test_works_without_ros(tmp_path: Path) -> None:
    script = """
        import sys
        for name in ("rclpy", "std_msgs", "diagnostic_msgs", "rosidl_runtime_py"):
            sys.modules[name] = None  # any import of ROS now fails
        from feedback_irl_ros.io.bag import BagReader, BagWriter, TopicInfo, serialize_string, deserialize_string
        with BagWriter(sys.argv[1]) as w:
            w.add_topic(TopicInfo("/feedback/oracle", "std_msgs/msg/String"))
            w.write("/feedback/oracle", 5, serialize_string("ok"))
        assert [deserialize_string(d) for _, _, d in BagReader(sys.argv[1]).messages()] == ["ok"]
        assert not any(m.startswith("rclpy") and sys.modules[m] is not None for m in sys.modules)
    """
    res = run_python(script, str(tmp_path / "noros"))
    assert res.returncode == 0, res.stderr


# --------------------------------------------------------------------------- benchmark smoke test
@pytest.mark.slow
def test_benchmark_quick_runs() -> None:
    res = run_benchmark_quick("bench_bags.py")
    assert "msgs/s" in res.stdout and "overhead" in res.stdout
