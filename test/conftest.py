"""What tests in more than one folder share: the default MDP, a simulated operator, feedback text.

The tests are split by the floor they exercise: ``test/core`` (numerics),
``test/io`` (messages, schemas, store, bags), ``test/learner`` (the ROS-free
learner and simulator, no DDS) and ``test/ros`` (everything that needs rclpy or
DDS: node processes, the in-process ROS client, launch files, stop stress).  Only
``test/ros/conftest.py`` sets up the DDS isolation (a private ROS domain per
session, discovery on this host only), so the other tests run without ROS.

Test modules have no ``__init__.py`` (pytest's default ``prepend`` import mode):
basenames must be unique across the tree, and only ``test/ros`` modules import
from a conftest (``from conftest import ...`` resolves to ``test/ros/conftest.py``).
Helpers that tests in several folders share are in ``test/testkit.py`` and
``test/bag_samples.py`` (importable because this file puts ``test/`` on ``sys.path``);
the fixtures they share (``grid``, ``generator``, ``texts``) are below.
"""

from __future__ import annotations

import numpy as np
import pytest

from feedback_irl_ros.core import gridworld
from feedback_irl_ros.core.feedback import KINDS
from feedback_irl_ros.sim.operator import FeedbackGenerator, true_reward


@pytest.fixture(scope="module")
def grid():
    """The default MDP of the learner tests: gridworld(4); a module may override it."""
    return gridworld(4)


@pytest.fixture
def generator(grid) -> FeedbackGenerator:
    """A seeded simulated operator on ``grid``."""
    return FeedbackGenerator(grid, true_reward(grid, 3), np.random.default_rng(7), source="unit")


@pytest.fixture(scope="module")
def texts(grid) -> dict[str, list[str]]:
    """25 feedback messages of each kind on ``grid``, as JSON text."""
    gen = FeedbackGenerator(grid, true_reward(grid, 3), np.random.default_rng(3), source="t")
    return {k: gen.make(k, 25) for k in KINDS}
