"""The solver worker's heartbeat: a slow slice is waited for, a frozen worker is restarted once.

:class:`~feedback_irl_ros.learner.ProcessSolver` takes a worker for hung only when it sends
nothing, not even a heartbeat, for ``hung_after`` seconds.  These tests run a real worker process
with a slice made slow on purpose (:func:`slow_worker`, importable so that a spawned process can
start it), a short heartbeat period and a short ``hung_after``; and, beside them, the bounded
slices of a cold start over a large feedback set, which must each make progress.
"""

from __future__ import annotations

import itertools
import os
import signal
import threading
import time

import numpy as np
import pytest

from feedback_irl_ros.core import FeedbackSet, SolverSettings, SolveStatus, gridworld
from feedback_irl_ros.core.feedback import SparseCounts
from feedback_irl_ros.learner import LearnerConfig, LearnerCore, ProcessSolver, worker
from feedback_irl_ros.learner.slice_runner import SliceRunner
from feedback_irl_ros.sim.operator import FeedbackGenerator, true_reward

pytestmark = pytest.mark.timeout(120)

#: Seconds a slice of :func:`slow_worker` sleeps before it solves: several times ``HUNG``.
SLOW = 3.0
#: ``hung_after`` of these tests, and their heartbeat period.
HUNG, BEAT = 1.0, 0.1


def slow_worker(conn, mdp, stop, heartbeat_period):
    """:func:`~feedback_irl_ros.learner.worker.solver_worker` whose slices first sleep :data:`SLOW` s.

    The sleep stands for a slice that works long without returning (a first slice over a large
    store); it holds no lock, so the heartbeat thread beats on.
    """
    run = SliceRunner.run

    def slow_run(self, *args, **kwargs):
        time.sleep(SLOW)
        return run(self, *args, **kwargs)

    SliceRunner.run = slow_run  # (in the worker process only)
    worker.solver_worker(conn, mdp, stop, heartbeat_period)


def _feed(core: LearnerCore, generator: FeedbackGenerator, kind: str, n: int) -> None:
    core.ingest(kind, [(text, time.time_ns()) for text in generator.make(kind, n)])


@pytest.fixture
def slow_core(grid):
    process = ProcessSolver(grid, hung_after=HUNG, heartbeat_period=BEAT, worker=slow_worker)
    core = LearnerCore(grid, LearnerConfig(solve_time_budget=10.0), solver=process)
    yield core, process
    process.close()


def test_a_slow_but_alive_worker_is_waited_for(slow_core, generator):
    core, process = slow_core
    for kind in ("demonstration", "preference", "star_rating"):
        _feed(core, generator, kind, 4)
    outcome = core.solve_step()
    assert outcome is not None and outcome.error is None and outcome.publish
    assert process.restarts == 0  # silent for SLOW > HUNG seconds would have been a restart
    assert process.heartbeats >= 2  # (SLOW / BEAT of them, less on a loaded machine)
    assert process.shipped_items == 12


def test_a_frozen_worker_is_restarted_once_and_resynced_once(slow_core, generator):
    core, process = slow_core
    for kind in ("demonstration", "preference", "star_rating"):
        _feed(core, generator, kind, 4)
    outcome: list = []
    thread = threading.Thread(target=lambda: outcome.append(core.solve_step()))
    thread.start()
    deadline = time.monotonic() + 60
    while process.heartbeats == 0 and time.monotonic() < deadline:
        time.sleep(0.02)  # the slice has started: the worker beats
    pid = process.pid
    assert pid is not None
    frozen, asked = process._proc, []
    # a frozen worker is killed at once: a SIGTERM would only wait in its queue
    frozen.terminate = lambda: asked.append("SIGTERM")
    os.kill(pid, signal.SIGSTOP)  # frozen: no heartbeat, no answer, but alive
    try:
        thread.join(timeout=60)
    finally:
        if process.pid == pid:
            os.kill(pid, signal.SIGCONT)
    assert outcome and outcome[0].error and "hung" in outcome[0].error
    assert not outcome[0].publish
    assert asked == []
    assert process.shipped_items == 12  # the first sync
    # the next slice restarts the worker, ships the snapshot once more, and solves
    again = core.solve_step()
    assert again is not None and again.error is None and again.publish
    assert process.restarts == 1 and process.shipped_items == 24
    assert core.status()["solver"]["worker_restarts"] == 1
    # later slices ship only what was appended
    _feed(core, generator, "preference", 2)
    assert core.solve_step().publish
    assert process.restarts == 1 and process.shipped_items == 26


@pytest.mark.slow
def test_a_cold_start_over_a_large_set_progresses_in_every_bounded_slice():
    """Bounded slices from cold over 60,000 items: each one steps, the first gives weights.

    (A first slice over a large store used to spend its whole budget, and more, setting up before
    its first step; the node's worker was then killed as unresponsive and started from nothing.)
    """
    mdp = gridworld(12)
    rng = np.random.default_rng(11)
    theta = true_reward(mdp, 4)
    n = mdp.n_features
    feedback = FeedbackSet(n_features=n)

    def segment() -> tuple[np.ndarray, np.ndarray]:
        idx = np.unique(rng.integers(0, n, size=5))
        return idx, np.full(idx.size, 1.0)

    for _ in range(55_000):
        (a, va), (b, vb) = segment(), segment()
        first = float(theta[a] @ va) > float(theta[b] @ vb)
        if rng.random() < 0.05:
            first = not first  # a contradictory answer now and then
        win, lose = ((a, va), (b, vb)) if first else ((b, vb), (a, va))
        feedback.add_preference(SparseCounts(*win), SparseCounts(*lose))
    for _ in range(5_000):
        idx, val = segment()
        stars = int(np.clip(np.round(2.5 + float(theta[idx] @ val)), 1, 5))
        feedback.add_star_rating(SparseCounts(idx, val), stars)
    runner = SliceRunner(mdp, threading.Event())
    settings = SolverSettings(model="likelihood", eps_abs=1e-5, eps_rel=1e-5)
    state, totals = None, []
    for i in range(6):
        result, policy = runner.run(feedback, settings, state, budget=0.01)
        if i == 0:
            assert np.isfinite(result.theta).all() and policy is not None
        totals.append(result.state.total_iterations)
        state = result.state
        if result.status == SolveStatus.CONVERGED:
            break
    assert totals[0] >= 1 and all(b > a for a, b in itertools.pairwise(totals)), totals
