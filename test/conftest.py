"""What every test needs: the repository root.

The tests are split by the floor they exercise: ``test/core`` (numerics),
``test/io`` (messages, schemas, store, bags), ``test/learner`` (the ROS-free
learner and simulator, no DDS) and ``test/ros`` (everything that needs rclpy or
DDS: node processes, the in-process ROS client, launch files, stop stress).  Only
``test/ros/conftest.py`` sets up the DDS isolation (a private ROS domain per
session, discovery on this host only), so the other tests run without ROS.

Test modules have no ``__init__.py`` (pytest's default ``prepend`` import mode):
basenames must be unique across the tree, and only ``test/ros`` modules import
from a conftest (``from conftest import ...`` resolves to ``test/ros/conftest.py``).
"""

from __future__ import annotations

from pathlib import Path

#: The repository root.
REPO = Path(__file__).resolve().parents[1]
