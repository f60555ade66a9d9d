"""The executables' start: a signal during the imports, one plain line for a start-up error (child processes).

A Ctrl-C during the 1.4-6 s of imports is made deterministic: a meta-path hook in
the child sends the signal to its own process when a given module (numpy, rclpy)
starts to import, that is, in the middle of the node's imports.  The control
case shows the hook does hit the imports: without the executables' entry point
the same signal is a ``KeyboardInterrupt``.
"""

from __future__ import annotations

import signal
import subprocess
import sys

import pytest
from conftest import REPO, ros_env

pytestmark = pytest.mark.timeout(120)

_SIGNAL_DURING_IMPORT = """
import os, signal, sys
module, signum, entry = sys.argv[1], int(sys.argv[2]), sys.argv[3]
# as in a terminal, whatever the test runner's parent did (a background shell job ignores SIGINT)
signal.signal(signal.SIGINT, signal.default_int_handler)
signal.signal(signal.SIGTERM, signal.SIG_DFL)
class SignalOnImport:
    def find_spec(self, name, path=None, target=None):
        if name == module:
            sys.meta_path.remove(self)
            os.kill(os.getpid(), signum)  # handled before the import goes on
        return None
sys.meta_path.insert(0, SignalOnImport())
args = ["--ros-args", "-p", "store_path:=none", "-p", "solver_process:=false"]
if entry == "direct":  # the node module itself: its imports run before any of its code
    from feedback_irl_ros.nodes import learner_node
    sys.exit(learner_node.main(args))
from feedback_irl_ros.nodes import executables
sys.exit(getattr(executables, entry)(args))
"""


def _run(*args: str, timeout: float = 60) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=ros_env(),
        cwd=str(REPO),
    )


@pytest.mark.parametrize(
    "entry,module,signum",
    [
        ("learner", "numpy", signal.SIGINT),
        ("learner", "rclpy", signal.SIGTERM),
        ("operator_sim", "numpy", signal.SIGINT),
    ],
)
def test_a_signal_during_the_imports_ends_the_executable_cleanly(entry, module, signum):
    out = _run("-c", _SIGNAL_DURING_IMPORT, module, str(int(signum)), entry)
    assert out.returncode == 0, out.stderr
    assert out.stderr == f"{entry}: {signum.name} received while starting: exiting\n"
    assert out.stdout == ""  # nothing started: no node, no log line


def test_without_the_entry_point_the_same_signal_is_a_traceback():
    out = _run("-c", _SIGNAL_DURING_IMPORT, "numpy", str(int(signal.SIGINT)), "direct")
    assert out.returncode != 0
    assert "KeyboardInterrupt" in out.stderr and "Traceback" in out.stderr


def test_a_start_up_error_is_one_plain_line_under_the_node_name():
    out = _run(
        "-m",
        "feedback_irl_ros.nodes.learner_node",
        "--ros-args",
        "-r",
        "__ns:=/robot1",
        "-p",
        "l2:=-5.0",
        "-p",
        "store_path:=none",
        "-p",
        "solver_process:=false",
    )
    assert out.returncode == 2
    lines = [line for line in (out.stdout + out.stderr).splitlines() if "l2" in line]
    (line,) = lines  # once
    assert line.startswith("[FATAL]") and "[robot1.feedback_irl]: " in line
    assert line.endswith("invalid parameter l2: must be -1 or in [0, 1e6], got -5.0")


def test_a_stop_requested_before_rclpy_starts_ends_with_status_0(capsys):
    from feedback_irl_ros.nodes.run import StopSignals, run_node

    previous = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    started = []
    try:
        stop = StopSignals()
        stop.install()
        signal.raise_signal(signal.SIGINT)  # recorded, as after the imports of an executable
        code = run_node(
            "learner", [], "usage", lambda: started.append("executor"), lambda: None, print, stop
        )
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    assert code == 0 and started == []
    assert capsys.readouterr().err == "learner: SIGINT received while starting: exiting\n"
