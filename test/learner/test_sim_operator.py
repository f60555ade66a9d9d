"""The simulated operator station without ROS: its messages are valid feedback, its evaluation is exact."""

from __future__ import annotations

import numpy as np
import pytest

from feedback_irl_ros.sim.evaluation import PolicyEvaluator
from feedback_irl_ros.sim.operator import FeedbackGenerator, true_reward

pytestmark = pytest.mark.timeout(60)

KINDS = ("demonstration", "preference", "star_rating", "oracle")


def test_generator_messages_are_valid_and_evaluator_is_zero_for_truth(grid):
    from feedback_irl_ros.io.messages import parse_message

    theta = true_reward(grid, 1)
    gen = FeedbackGenerator(
        grid, theta, np.random.default_rng(0), source="s", contradiction_fraction=0.5
    )
    ids = set()
    for kind in KINDS:
        for text in gen.make(kind, 20):
            parsed = parse_message(kind, text, grid)
            assert parsed.source == "s" and parsed.item_id not in ids
            ids.add(parsed.item_id)
    assert 20 <= gen.contradictory <= 60
    ev = PolicyEvaluator(grid, theta)
    assert ev.error(ev.true_policy)["error"] == pytest.approx(0.0)
    from feedback_irl_ros.core.sampling import uniform_policy

    assert ev.error(uniform_policy(grid))["error"] > 0.3
    with pytest.raises(ValueError, match="shape"):
        ev.error(np.zeros((1, 2, 3)))
    assert np.array_equal(true_reward(grid, 1), theta) and not np.array_equal(
        true_reward(grid, 2), theta
    )


def test_sim_needs_no_ros_and_core_needs_no_sim():
    """The floors: sim imports without ROS, and the numerical core never imports sim."""
    import subprocess
    import sys
    from pathlib import Path

    code = (
        "import importlib, pkgutil, sys\n"
        "import feedback_irl_ros.core as core\n"
        "for m in pkgutil.walk_packages(core.__path__, 'feedback_irl_ros.core.'):\n"
        "    importlib.import_module(m.name)\n"
        "assert not [m for m in sys.modules if m.startswith('feedback_irl_ros.sim')]\n"
        "for name in ('labeller', 'feedback_items', 'synthetic_messages', 'operator', 'evaluation'):\n"
        "    importlib.import_module('feedback_irl_ros.sim.' + name)\n"
        "ros = ('rclpy', 'std_msgs', 'rcl_interfaces', 'diagnostic_msgs', 'rosidl')\n"
        "assert not [m for m in sys.modules if m.startswith(ros)], 'ROS imported'\n"
    )
    repo = Path(__file__).resolve().parents[2]
    proc = subprocess.run(
        [sys.executable, "-c", code], cwd=repo, capture_output=True, text=True, timeout=120
    )
    assert proc.returncode == 0, proc.stderr
