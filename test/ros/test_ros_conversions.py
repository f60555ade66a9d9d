"""numpy <-> ``std_msgs/Float64MultiArray`` and diagnostics helpers (ROS message types, rclpy serialization)."""

from __future__ import annotations

import numpy as np
import pytest

pytestmark = pytest.mark.timeout(60)


def test_multiarray_layout_round_trip():
    from feedback_irl_ros.nodes.ros_conversions import array_to_multiarray, multiarray_to_array

    policy = np.random.default_rng(0).random((3, 4, 5))
    msg = array_to_multiarray(policy, ("t", "s", "a"))
    assert [(d.label, d.size, d.stride) for d in msg.layout.dim] == [
        ("t", 3, 60),
        ("s", 4, 20),
        ("a", 5, 5),
    ]
    assert msg.layout.data_offset == 0 and len(msg.data) == 60
    back, labels = multiarray_to_array(msg)
    assert labels == ["t", "s", "a"]
    np.testing.assert_array_equal(back, policy)
    from rclpy.serialization import serialize_message

    from feedback_irl_ros.io.bag import deserialize_float64_multiarray

    wire, wire_labels = deserialize_float64_multiarray(serialize_message(msg))
    assert wire_labels == ["t", "s", "a"]
    np.testing.assert_array_equal(wire, policy)
    with pytest.raises(ValueError, match="labels"):
        array_to_multiarray(policy, ("t",))


def test_multiarray_with_padding_strides_and_offset():
    from std_msgs.msg import Float64MultiArray, MultiArrayDimension

    from feedback_irl_ros.nodes.ros_conversions import MultiArrayLayoutError, multiarray_to_array

    msg = Float64MultiArray()
    # 2 x 3 matrix stored row-padded to 4 columns after 1 value of offset
    msg.layout.dim = [
        MultiArrayDimension(label="r", size=2, stride=8),
        MultiArrayDimension(label="c", size=3, stride=4),
    ]
    msg.layout.data_offset = 1
    msg.data = [float(x) for x in range(9)]
    arr, _ = multiarray_to_array(msg)
    np.testing.assert_array_equal(arr, [[1, 2, 3], [5, 6, 7]])
    msg.data = [0.0, 1.0]
    with pytest.raises(MultiArrayLayoutError):
        multiarray_to_array(msg)


def test_diagnostic_status_levels():
    from diagnostic_msgs.msg import DiagnosticStatus

    from feedback_irl_ros.nodes.ros_conversions import (
        diagnostic_array,
        diagnostic_status,
        level_name,
    )

    st = diagnostic_status("WARN", "n", "m", "hw", {"a": 1, "b": 0.5, "c": True, "d": None})
    assert st.level == DiagnosticStatus.WARN == b"\x01" and level_name(st.level) == "WARN"
    assert [(kv.key, kv.value) for kv in st.values] == [
        ("a", "1"),
        ("b", "0.5"),
        ("c", "true"),
        ("d", "None"),
    ]
    arr = diagnostic_array([st], 1_500_000_000_123)
    assert (arr.header.stamp.sec, arr.header.stamp.nanosec) == (1500, 123)
    with pytest.raises(ValueError):
        diagnostic_status("LOUD", "n", "m")
