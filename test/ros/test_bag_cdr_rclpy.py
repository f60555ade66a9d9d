"""The bag writer's CDR against ``rclpy``'s own serialization (the real ROS 2 type support).

The other independent readers (``rosbags``, ``mcap_ros2``) are checked in
``test/io/test_bags.py``; these tests need rclpy and the ROS message packages.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from feedback_irl_ros.io.bag import (
    BagReader,
    deserialize_float64_multiarray,
    deserialize_string,
    serialize_float64_multiarray,
    serialize_string,
)

rosbags_typesys = pytest.importorskip("rosbags.typesys")
from bag_samples import PREF, WEIGHTS, preference_json, write_sample_bag  # noqa: E402

try:  # rclpy is optional: it proves CDR compatibility with the real ROS 2 type support
    from rclpy.serialization import deserialize_message, serialize_message
    from std_msgs.msg import Float64MultiArray as RclFloat64MultiArray
    from std_msgs.msg import String as RclString

    HAVE_RCLPY = True
except Exception:  # pragma: no cover - depends on the machine
    HAVE_RCLPY = False
needs_rclpy = pytest.mark.skipif(not HAVE_RCLPY, reason="rclpy / std_msgs not importable")

SHAPES = [(0,), (1,), (7,), (2, 3), (3, 1, 4), (2, 0, 3)]


@needs_rclpy
@pytest.mark.parametrize("text", ["", "hello", "hell", "ünïcødé ✓", preference_json(3)])
def test_string_is_byte_identical_to_rclpy(text: str) -> None:
    assert serialize_string(text) == serialize_message(RclString(data=text))
    assert deserialize_message(serialize_string(text), RclString).data == text
    assert deserialize_string(serialize_message(RclString(data=text))) == text


@needs_rclpy
@pytest.mark.parametrize("shape", SHAPES)
def test_float64_multiarray_matches_rclpy(shape: tuple[int, ...]) -> None:
    arr = np.random.default_rng(1).normal(size=shape)
    labels = [f"dim{i}" for i in range(len(shape))]
    ours = serialize_float64_multiarray(arr, labels)
    msg = deserialize_message(ours, RclFloat64MultiArray)
    assert [d.label for d in msg.layout.dim] == labels
    assert [d.size for d in msg.layout.dim] == list(shape)
    np.testing.assert_array_equal(np.asarray(msg.data), arr.ravel())
    theirs = serialize_message(msg)
    # same layout (rclpy's padding bytes are uninitialised, and it pads after an empty sequence)
    assert len(theirs) == len(ours) + (4 if arr.size == 0 and len(ours) % 8 == 0 else 0)
    back, back_labels = deserialize_float64_multiarray(theirs)
    np.testing.assert_array_equal(back, arr)
    assert back_labels == labels


@needs_rclpy
def test_recorded_cdr_deserializes_with_rclpy(tmp_path: Path) -> None:
    bag = tmp_path / "rcl"
    write_sample_bag(bag, n=5)
    for topic, _, cdr in BagReader(bag).messages([PREF.name, WEIGHTS.name]):
        if topic == PREF.name:
            assert json.loads(deserialize_message(cdr, RclString).data)["id"].startswith("pref-")
        else:
            msg = deserialize_message(cdr, RclFloat64MultiArray)
            assert [d.size for d in msg.layout.dim] == [2, 3] and len(msg.data) == 6
