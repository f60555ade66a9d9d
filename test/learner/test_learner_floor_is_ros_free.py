"""``feedback_irl_ros.learner`` imports without ROS (no rclpy, no ROS message packages), and quickly."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
ROS_PACKAGES = (
    "rclpy",
    "rcl_interfaces",
    "std_msgs",
    "std_srvs",
    "diagnostic_msgs",
    "builtin_interfaces",
    "launch",
    "launch_ros",
)
#: Modules whose import alone slowed the start of every learner, solver worker and replay process.
SLOW_TO_IMPORT = ("scipy.optimize", "scipy.stats")


def assert_not_loaded(imports: str, packages: tuple[str, ...]) -> None:
    """Import ``imports`` in a fresh interpreter; fail if that loaded a module of ``packages``."""
    code = (
        f"import sys, {imports}\n"
        f"bad = sorted(m for m in sys.modules if any(m == p or m.startswith(p + '.') for p in {packages!r}))\n"
        "assert not bad, bad\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, cwd=REPO, timeout=120)


def test_importing_the_learner_loads_no_ros_module():
    assert_not_loaded(
        "feedback_irl_ros.learner, feedback_irl_ros.learner.parameter_docs", ROS_PACKAGES
    )


def test_the_learner_and_its_solver_worker_import_no_slow_scipy_module():
    assert_not_loaded("feedback_irl_ros.learner, feedback_irl_ros.learner.worker", SLOW_TO_IMPORT)


def test_no_learner_module_imports_ros():
    for path in sorted((REPO / "feedback_irl_ros" / "learner").glob("*.py")):
        tree = ast.parse(path.read_text(encoding="utf-8"))
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                names = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module]
            else:
                continue
            for name in names:
                assert name.split(".")[0] not in ROS_PACKAGES, f"{path.name} imports {name}"
