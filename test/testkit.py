"""Helpers shared by tests in more than one of ``test/core``, ``test/io``, ``test/learner``, ``test/ros``.

Not a test module: importable as ``testkit`` from any test because loading
``test/conftest.py`` puts ``test/`` on ``sys.path`` (pytest's default ``prepend``
import mode).  Shared fixtures live in ``test/conftest.py``.
"""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np

from feedback_irl_ros.core import FeedbackSet

#: The repository root.
REPO = Path(__file__).resolve().parents[1]


def run_python(script: str, *args: str, timeout: float = 60) -> subprocess.CompletedProcess[str]:
    """Run a dedented ``script`` in a fresh interpreter that imports this checkout's package."""
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]),
    }
    return subprocess.run(
        [sys.executable, "-c", textwrap.dedent(script), *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=env,
    )


def reap(proc: subprocess.Popen) -> None:
    """Kill ``proc`` if it still runs, wait for it and close its output pipes."""
    if proc.poll() is None:
        proc.kill()
        proc.wait(timeout=10)
    proc.stdout.close()
    proc.stderr.close()


def run_benchmark_quick(name: str, timeout: float = 120) -> subprocess.CompletedProcess[str]:
    """Run ``benchmarks/<name>`` in its ``--quick`` mode and check that it exits 0."""
    res = subprocess.run(
        [sys.executable, str(REPO / "benchmarks" / name), "--quick"],
        capture_output=True,
        text=True,
        timeout=timeout,
    )
    assert res.returncode == 0, res.stderr
    return res


def assert_same_feedback(a: FeedbackSet, b: FeedbackSet) -> None:
    """The two feedback sets hold the same rows, values, norms, demonstrations, ids and sources."""
    np.testing.assert_array_equal(a.demo_sum, b.demo_sum)
    np.testing.assert_array_equal(a.count_demo_sum, b.count_demo_sum)
    assert a.n_demonstrations == b.n_demonstrations
    assert len(a.demo_steps) == len(b.demo_steps)
    for sa, sb in zip(a.demo_steps, b.demo_steps):
        np.testing.assert_array_equal(sa, sb)
    for name in ("preferences", "star_ratings", "oracle"):
        ra, rb = getattr(a, name), getattr(b, name)
        assert ra.n_rows == rb.n_rows, name
        assert (ra.matrix() != rb.matrix()).nnz == 0, name
        np.testing.assert_array_equal(ra.values, rb.values)
        np.testing.assert_array_equal(ra.norms, rb.norms)
    assert a.ids == b.ids
    assert a.sources == b.sources
