"""End-to-end: nodes stopped at random moments by SIGINT, SIGTERM or a double SIGINT are stopped cleanly.

Runs ``scripts/stop_stress.py`` (see its docstring for what one run checks:
exit status 0, no traceback, no leaked semaphore, nothing left behind) with a
small count per node and mode, in this session's private ROS domain.  The
large counts of the closing note of issue 12 come from the same script run by
hand (``--count 100``).  ``FEEDBACK_IRL_STOP_STRESS_COUNT`` changes the count.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import REPO, ros_env

COUNT = int(os.environ.get("FEEDBACK_IRL_STOP_STRESS_COUNT", "1"))

pytestmark = [pytest.mark.slow, pytest.mark.timeout(120 + 30 * COUNT)]


def _stress_domain() -> int:
    """A ROS domain of the stress's own, derived from the session's (as the demo test does).

    Dozens of participants come and go during the stress; kept out of the session's domain, they cannot
    load the session's own participant (Fast DDS 2.14 can deadlock deleting a writer while a remote
    participant's liveliness timer fires) and the other tests see none of them.
    """
    session = int(os.environ["ROS_DOMAIN_ID"])
    return 100 + (session - 100 + 25) % 101


def test_every_stop_is_clean(tmp_path: Path):
    report = tmp_path / "stress.json"
    proc = subprocess.run(
        [
            sys.executable,
            str(REPO / "scripts" / "stop_stress.py"),
            "--node",
            "both",
            "--mode",
            "all",
            "--count",
            str(COUNT),
            "--jobs",
            "3",
            "--quiet",
            "--workdir",
            str(tmp_path / "work"),
            "--json",
            str(report),
        ],
        env=ros_env(ROS_DOMAIN_ID=str(_stress_domain())),
        cwd=str(REPO),
        stdin=subprocess.DEVNULL,
        capture_output=True,
        text=True,
        timeout=60 + 25 * COUNT,
    )
    output = proc.stdout + proc.stderr
    runs = json.loads(report.read_text())["runs"] if report.exists() else []
    failed = [
        f"{r['node']} {r['mode']} #{r['index']}: {r['problems']}\n"
        + (Path(r["log"]).read_text(errors="replace")[-3000:] if r["log"] else "")
        for r in runs
        if r["problems"]
    ]
    assert not failed, "\n\n".join(failed)
    assert proc.returncode == 0, output
    assert len(runs) == 2 * 3 * COUNT  # two nodes, three modes
    assert {(r["node"], r["mode"]) for r in runs} == {
        (n, m) for n in ("learner", "operator_sim") for m in ("sigint", "sigterm", "double-sigint")
    }
    assert all(r["returncode"] == 0 and r["stop_seconds"] is not None for r in runs)
