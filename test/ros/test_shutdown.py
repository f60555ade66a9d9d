"""Stopping a node: the process owns SIGINT/SIGTERM, the solver worker is out of their reach.

These tests run in the test process and send real signals to it (the handlers
are restored afterwards) or to a real solver worker process.  The end-to-end
check (nodes stopped at random moments, by one or two signals to their process
group) is ``test_stop_stress.py``.
"""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path

import numpy as np
import pytest

from feedback_irl_ros.core import gridworld
from feedback_irl_ros.learner import LearnerConfig, LearnerCore, ProcessSolver
from feedback_irl_ros.nodes.run import StopSignals, spin_until_stopped
from feedback_irl_ros.sim.operator import FeedbackGenerator, true_reward

pytestmark = pytest.mark.timeout(90)

KINDS = ("demonstration", "preference", "star_rating", "oracle")


@pytest.fixture
def restore_signal_handlers():
    """Whatever a test does to SIGINT/SIGTERM, the session gets its handlers back."""
    saved = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    yield
    for sig, handler in saved.items():
        signal.signal(sig, handler)


def _deliver(sig: int) -> None:
    """Send ``sig`` to this process and let the interpreter run the Python handler."""
    os.kill(os.getpid(), sig)
    for _ in range(100):  # the handler runs between two bytecodes of the main thread
        time.sleep(0.001)


def test_stop_signals_only_record_and_a_second_signal_is_harmless(restore_signal_handlers):
    stop = StopSignals()
    stop.install()
    assert not stop.requested and stop.first_name() is None
    _deliver(signal.SIGINT)  # no KeyboardInterrupt
    assert stop.requested and stop.first_name() == "SIGINT"
    _deliver(signal.SIGINT)
    _deliver(signal.SIGTERM)  # the default action would end the test process
    assert stop.received == [signal.SIGINT, signal.SIGINT, signal.SIGTERM]
    stop.release()
    # a stopping process ignores later stop signals until it has exited
    assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_IGN
    _deliver(signal.SIGINT)


def test_stop_signals_released_without_a_stop_give_back_the_previous_handlers(
    restore_signal_handlers,
):
    def mine(signum, frame):
        raise AssertionError("not expected")

    signal.signal(signal.SIGTERM, mine)
    before = signal.getsignal(
        signal.SIGINT
    )  # default_int_handler, or SIG_IGN when started in the background
    stop = StopSignals()
    stop.install()
    assert signal.getsignal(signal.SIGTERM) == stop._record == signal.getsignal(signal.SIGINT)
    stop.release()
    assert signal.getsignal(signal.SIGTERM) is mine
    assert signal.getsignal(signal.SIGINT) is before


def test_stop_signals_also_own_a_sigint_the_shell_ignored(restore_signal_handlers):
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # what `node &` in a non-interactive shell does
    stop = StopSignals()
    stop.install()
    _deliver(signal.SIGINT)
    assert stop.requested


class _Context:
    def __init__(self) -> None:
        self.alive = True

    def ok(self) -> bool:
        return self.alive


class _Executor:
    """Counts slices; a signal arrives during the third one."""

    def __init__(self) -> None:
        self.context = _Context()
        self.slices: list[float] = []

    def spin_once(self, timeout_sec: float) -> None:
        self.slices.append(timeout_sec)
        if len(self.slices) == 3:
            os.kill(os.getpid(), signal.SIGINT)
        time.sleep(0.01)
        if len(self.slices) > 50:
            self.context.alive = (
                False  # a stop that was never seen: end the test instead of hanging
            )


def test_spinning_stops_at_the_first_slice_after_a_signal(restore_signal_handlers):
    stop = StopSignals()
    stop.install()
    executor = _Executor()
    spin_until_stopped(executor, stop, slice_seconds=0.05)
    assert stop.requested and len(executor.slices) == 3 and set(executor.slices) == {0.05}


def test_spinning_stops_when_the_context_is_shut_down(restore_signal_handlers):
    stop = StopSignals()
    stop.install()
    executor = _Executor()
    executor.context.alive = False
    spin_until_stopped(executor, stop)
    assert executor.slices == [] and not stop.requested


def _proc_status(pid: int) -> dict[str, str]:
    lines = Path(f"/proc/{pid}/status").read_text().splitlines()
    return dict(line.split(":\t", 1) for line in lines if ":\t" in line)


def _in_mask(mask_hex: str, sig: int) -> bool:
    return bool(int(mask_hex, 16) >> (sig - 1) & 1)


@pytest.mark.skipif(not Path("/proc/self/status").exists(), reason="reads signal masks from /proc")
def test_solver_worker_leaves_stop_signals_to_the_node():
    mdp = gridworld(4)
    gen = FeedbackGenerator(mdp, true_reward(mdp, 1), np.random.default_rng(1))
    solver = ProcessSolver(mdp)
    try:
        worker = solver.pid
        # a Ctrl-C while the new interpreter still imports: blocked since the fork, then discarded
        os.kill(worker, signal.SIGINT)
        # the spawning thread got its mask back
        assert signal.SIGINT not in signal.pthread_sigmask(signal.SIG_BLOCK, [])
        core = LearnerCore(mdp, LearnerConfig(solve_time_budget=20.0), solver=solver)
        for kind in KINDS:
            core.ingest(kind, [(text, time.time_ns()) for text in gen.make(kind, 2)])
        outcome = core.solve_step()
        assert outcome.error is None and outcome.converged
        assert solver.pid == worker and solver.restarts == 0  # the same worker answered
        # a process group of its own: signals to the node's group do not reach it
        assert os.getpgid(worker) == worker != os.getpgrp()
        status = _proc_status(worker)
        assert _in_mask(status["SigIgn"], signal.SIGINT)  # SIGINT is ignored for good
        assert not _in_mask(
            status["SigIgn"], signal.SIGTERM
        )  # terminate() still works on a hung worker
        assert not _in_mask(status["SigBlk"], signal.SIGINT) and not _in_mask(
            status["SigBlk"], signal.SIGTERM
        )
        os.kill(worker, signal.SIGINT)  # sent to the worker itself: ignored, it keeps serving
        core.ingest("oracle", [(gen.make("oracle", 1)[0], time.time_ns())])
        assert core.solve_step().error is None and solver.pid == worker
    finally:
        solver.close()
    assert solver.pid is None
    with pytest.raises(ProcessLookupError):
        os.kill(worker, 0)  # joined, not left behind
