"""A sample bag with all three topic kinds, shared by ``test/io/test_bags.py`` and
``test/ros/test_bag_cdr_rclpy.py``.

Not a test module: importable as ``bag_samples`` from any test because loading
``test/conftest.py`` puts ``test/`` on ``sys.path`` (pytest's default ``prepend``
import mode).  It needs ``rosbags``: import it after ``pytest.importorskip("rosbags.typesys")``.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from rosbags.typesys import Stores, get_typestore

from feedback_irl_ros.io.bag import (
    BagWriter,
    TopicInfo,
    serialize_float64_multiarray,
    serialize_string,
)

TS = get_typestore(Stores.ROS2_JAZZY)

PREF = TopicInfo("/feedback/preference", "std_msgs/msg/String", "reliable_volatile")
WEIGHTS = TopicInfo("/reward_weights", "std_msgs/msg/Float64MultiArray", "latched")
DIAG = TopicInfo("/diagnostics", "diagnostic_msgs/msg/DiagnosticArray", "best_effort", depth=5)


def preference_json(i: int) -> str:
    return json.dumps(
        {
            "id": f"pref-{i}",
            "preferred": {"states": [(i + k) % 25 for k in range(20)]},
            "rejected": {"states": [(i * 3 + k) % 25 for k in range(20)]},
        }
    )


def diag_cdr(i: int) -> bytes:
    t = TS.types
    msg = t["diagnostic_msgs/msg/DiagnosticArray"](
        header=t["std_msgs/msg/Header"](
            stamp=t["builtin_interfaces/msg/Time"](sec=i, nanosec=7), frame_id="base"
        ),
        status=[
            t["diagnostic_msgs/msg/DiagnosticStatus"](
                level=i % 3,
                name="learner",
                message=f"iteration {i}",
                hardware_id="",
                values=[t["diagnostic_msgs/msg/KeyValue"](key="items", value=str(i))],
            )
        ],
    )
    return bytes(TS.serialize_cdr(msg, "diagnostic_msgs/msg/DiagnosticArray"))


def write_sample_bag(path: Path, n: int = 30, **kwargs) -> list[tuple[str, int, bytes]]:
    """A bag with all three topic kinds; returns what was written, in time order."""
    written = []
    with BagWriter(path, **kwargs) as w:
        for info in (PREF, WEIGHTS, DIAG):
            w.add_topic(info)
        for i in range(n):
            t0 = 1_700_000_000_000_000_000 + i * 1_000_000
            items = [
                (PREF.name, t0, serialize_string(preference_json(i))),
                (
                    WEIGHTS.name,
                    t0 + 1,
                    serialize_float64_multiarray(np.arange(6.0).reshape(2, 3) * i, ["row", "col"]),
                ),
            ]
            if i % 5 == 0:
                items.append((DIAG.name, t0 + 2, diag_cdr(i)))
            for topic, t, cdr in items:
                w.write(topic, t, cdr)
                written.append((topic, t, cdr))
    return written
