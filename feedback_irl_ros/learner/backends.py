"""Where a solver slice runs: in the calling thread or in a worker process.

Both backends hold one solver (:func:`~feedback_irl_ros.core.solvers.make_solver`)
whose workspace grows with the feedback, and answer ``run(...)`` with the
slice's result and, when it is publishable (:func:`~.reports.publishable`), its
policy:

:class:`InlineSolver`
    In the calling thread (shares the GIL with ingestion; ``solver_process:=false``).
:class:`ProcessSolver`
    In the worker process of :mod:`.worker` (lower CPU priority, a replica of the
    feedback set kept in step incrementally), so ingestion never competes with
    the solver for the GIL.  The node's default.
"""

from __future__ import annotations

import contextlib
import dataclasses
import signal
import threading
import time
from collections.abc import Iterator, Sequence
from typing import Any, Protocol

import numpy as np

from ..core.feedback import FeedbackSet
from ..core.mdp import MDP
from ..core.solvers import SolveResult, SolverSettings, SolverState
from .slice_runner import SliceRunner
from .worker import (
    HEARTBEAT_PERIOD,
    SAME_STATE,
    STOP_SIGNALS,
    replica_messages,
    solver_worker,
)

__all__ = [
    "HUNG_AFTER",
    "InlineSolver",
    "ProcessSolver",
    "SolverBackend",
    "SolverHungError",
    "SolverProcessError",
]


class SolverBackend(Protocol):
    """What :class:`~feedback_irl_ros.learner.core.LearnerCore` needs of a backend."""

    #: Where slices run, for the status: ``"thread"`` or ``"process"``.
    name: str
    #: Workers replaced after dying or hanging (a thread backend has none).
    restarts: int

    def run(
        self,
        snapshot: FeedbackSet,
        new_items: Sequence[Any],
        n_items: int,
        settings: SolverSettings,
        state: SolverState | None,
        budget: float,
    ) -> tuple[SolveResult, np.ndarray | None]:
        """One slice of at most ``budget`` seconds on ``snapshot``."""
        ...

    def stop(self) -> None:
        """Make a running slice return at its next iteration."""
        ...

    def close(self, timeout: float = 5.0) -> None:
        """Release what the backend holds."""
        ...


def named_conflicts(result: SolveResult, feedback: FeedbackSet) -> SolveResult:
    """``result`` with the ids of its conflicts filled in from ``feedback`` (a worker's replica has none)."""
    if not any(c.item_id is None for c in result.conflicts):
        return result
    named = []
    for c in result.conflicts:
        ids = feedback.ids.get(c.kind, [])
        named.append(
            c
            if c.item_id is not None or c.index >= len(ids)
            else dataclasses.replace(c, item_id=ids[c.index])
        )
    return dataclasses.replace(result, conflicts=tuple(named))


class InlineSolver:
    """Runs solver slices in the calling thread (shares the GIL with ingestion).

    Holds one solver (:func:`~feedback_irl_ros.core.solvers.make_solver`), whose
    workspace grows with the snapshots it is given; it is replaced only when the
    settings ask for another learning model.

    Parameters
    ----------
    mdp : MDP
    """

    name = "thread"
    restarts = 0

    def __init__(self, mdp: MDP) -> None:
        self.mdp = mdp
        self._stop = threading.Event()
        self._slices = SliceRunner(mdp, self._stop)

    def run(
        self,
        snapshot: FeedbackSet,
        new_items: Sequence[Any],
        n_items: int,
        settings: SolverSettings,
        state: SolverState | None,
        budget: float,
    ) -> tuple[SolveResult, np.ndarray | None]:
        """One slice on ``snapshot``; returns the result and, if it is publishable, its policy."""
        return self._slices.run(snapshot, settings, state, budget)

    def stop(self) -> None:
        """Make a running slice return at its next ADMM iteration."""
        self._stop.set()

    def close(self, timeout: float = 5.0) -> None:
        """Nothing to release."""
        self.stop()


#: Seconds without a message (a heartbeat every :data:`~.worker.HEARTBEAT_PERIOD`) after which a
#: worker that runs a slice is taken for hung: a slow slice keeps beating, a frozen process does not.
HUNG_AFTER = 30.0


class SolverProcessError(RuntimeError):
    """The solver worker process died, hung or could not start (it is restarted on the next slice)."""


@contextlib.contextmanager
def _stop_signals_blocked() -> Iterator[None]:
    """Block SIGINT/SIGTERM in the calling thread while it spawns the solver worker.

    The worker inherits the mask through fork and exec, so a Ctrl-C that reaches
    the process group while the new interpreter is still importing cannot end it
    with a ``KeyboardInterrupt`` traceback; :func:`~.worker.leave_stop_signals_to_parent`
    then discards what arrived.  The process itself misses nothing: a signal is
    delivered to another thread, or to this one when the mask is restored.
    """
    previous = signal.pthread_sigmask(signal.SIG_BLOCK, STOP_SIGNALS)
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, previous)


class SolverHungError(SolverProcessError):
    """The worker sent nothing, not even a heartbeat, for ``hung_after`` seconds."""


class ProcessSolver:
    """Runs solver slices in a worker process, so that ingestion keeps the parent's GIL.

    The worker holds a replica of the feedback set and one solver whose
    workspace grows with it: the first slice after a (re)start ships the whole
    snapshot (in chunks of rows), later slices only the items appended since,
    and the solver state travels only when it is not the one the worker
    returned last.  Conflicts come back without ids; they are named here from
    the snapshot.

    A slice is waited for as long as the worker says it is alive: it sends a
    heartbeat every ``heartbeat_period`` seconds while it works
    (:class:`~.worker.Heartbeat`), however long the slice takes (a first slice over a
    large store builds its workspace).  A worker that dies, or sends nothing for
    ``hung_after`` seconds (frozen, or stuck in a call that never returns to Python),
    is terminated and restarted on the next slice, which ships it the snapshot again
    and continues from the last state the learner holds; the slice fails with
    :class:`SolverProcessError` (reported like any solver failure).

    Parameters
    ----------
    mdp : MDP
    start_timeout : float
        Seconds to wait for a new worker (it imports numpy/scipy).
    hung_after : float
        Seconds of silence after which a worker that runs a slice is taken for hung.
    heartbeat_period : float
        Seconds between the worker's heartbeats.
    worker : callable
        The worker process's entry point (tests substitute one).
    """

    name = "process"

    def __init__(
        self,
        mdp: MDP,
        start_timeout: float = 60.0,
        *,
        hung_after: float = HUNG_AFTER,
        heartbeat_period: float = HEARTBEAT_PERIOD,
        worker: Any = solver_worker,
    ) -> None:
        import multiprocessing

        self.mdp = mdp
        self._ctx = multiprocessing.get_context(
            "spawn"
        )  # never fork a process that runs DDS threads
        self._stop = self._ctx.Event()
        self._start_timeout = start_timeout
        self._hung_after = float(hung_after)
        self._heartbeat_period = float(heartbeat_period)
        self._worker = worker
        self._proc: Any = None
        self._conn: Any = None
        self._synced = False
        self._lock = threading.Lock()
        self.restarts = -1
        #: Heartbeats received, and items shipped to workers (whole snapshots and appends).
        self.heartbeats = 0
        self.shipped_items = 0
        self._start()

    @property
    def pid(self) -> int | None:
        """The worker's pid (None when not running)."""
        return self._proc.pid if self._proc is not None else None

    def _start(self) -> None:
        parent, child = self._ctx.Pipe(duplex=True)
        proc = self._ctx.Process(
            target=self._worker,
            args=(child, self.mdp, self._stop, self._heartbeat_period),
            name="feedback-irl-solver",
            daemon=True,
        )
        with _stop_signals_blocked():
            proc.start()
        child.close()
        self._proc, self._conn, self._synced = proc, parent, False
        self._ready = False
        self._worker_state: SolverState | None = None  # the state the worker returned last
        self.restarts += 1

    def _kill(self, hung: bool = False) -> None:
        """Stop the worker: SIGTERM, then SIGKILL after 2 s; a ``hung`` one at once with SIGKILL.

        (A hung worker cannot act on SIGTERM: a stopped process only queues it, one stuck in a call
        that never returns to Python never runs its handler; its state is not worth waiting for.)
        """
        proc, conn = self._proc, self._conn
        self._proc = self._conn = None
        self._synced = False
        self._worker_state = None
        if conn is not None:
            with contextlib.suppress(OSError):
                conn.close()
        if proc is not None and proc.is_alive():
            if not hung:
                proc.terminate()
                proc.join(timeout=2.0)
            if proc.is_alive():
                proc.kill()
                proc.join(timeout=2.0)
        if proc is not None:
            with contextlib.suppress(
                ValueError
            ):  # still running (not reaped yet): the atexit handler reaps it
                proc.close()

    def _receive(self, silence: float) -> Any:
        """The worker's next message other than a heartbeat; a worker that sends nothing at all for
        ``silence`` seconds (no heartbeat either) is hung."""
        conn, proc = self._conn, self._proc
        heard = time.monotonic()
        while True:
            if conn.poll(min(0.2, max(0.0, heard + silence - time.monotonic()))):
                try:
                    message = conn.recv()
                except (EOFError, OSError) as exc:
                    raise SolverProcessError(f"solver worker closed the pipe ({exc})") from None
                heard = time.monotonic()
                if isinstance(message, tuple) and message and message[0] == "alive":
                    self.heartbeats += 1
                    continue
                return message
            if not proc.is_alive():
                raise SolverProcessError(f"solver worker exited with code {proc.exitcode}")
            if time.monotonic() - heard >= silence:
                raise SolverHungError(
                    f"solver worker sent nothing, not even a heartbeat, for {silence:.0f} s: hung"
                )

    def run(
        self,
        snapshot: FeedbackSet,
        new_items: Sequence[Any],
        n_items: int,
        settings: SolverSettings,
        state: SolverState | None,
        budget: float,
    ) -> tuple[SolveResult, np.ndarray | None]:
        """One slice in the worker; see :meth:`InlineSolver.run`.

        Raises
        ------
        SolverProcessError
            The worker died, hung or could not start; it is restarted on the next call.
        RuntimeError
            The solver raised in the worker (message forwarded).
        """
        with self._lock:
            if self._stop.is_set():
                raise SolverProcessError("solver is stopping")
            try:
                if self._proc is None or not self._proc.is_alive():
                    self._kill()
                    self._start()
                if not self._ready:
                    hello = self._receive(self._start_timeout)
                    if not (isinstance(hello, tuple) and hello and hello[0] == "ready"):
                        raise SolverProcessError(
                            f"unexpected greeting from the solver worker: {hello!r}"
                        )
                    self._ready = True
                items = list(new_items)
                if not self._synced:
                    for message in replica_messages(snapshot):
                        self._conn.send(message)
                    self.shipped_items += len(snapshot)
                    items = []
                self.shipped_items += len(items)
                same = state is not None and state is self._worker_state
                self._conn.send(
                    ("solve", items, n_items, settings, SAME_STATE if same else state, budget)
                )
                self._synced = True
                answer = self._receive(self._hung_after)
            except SolverProcessError as exc:
                self._kill(hung=isinstance(exc, SolverHungError))
                raise
            except (OSError, ValueError, EOFError) as exc:
                self._kill()
                raise SolverProcessError(f"talking to the solver worker failed: {exc}") from None
            if answer[0] == "ok":
                self._worker_state = answer[1].state
                return named_conflicts(answer[1], snapshot), answer[2]
            if answer[2]:  # the replica lost track: resync on the next slice
                self._synced = False
            raise RuntimeError(answer[1])

    def stop(self) -> None:
        """Make a running slice return at its next ADMM iteration."""
        self._stop.set()

    def close(self, timeout: float = 5.0) -> None:
        """Stop the worker: ask, wait up to ``timeout`` seconds, then terminate it (idempotent)."""
        self.stop()
        if not self._lock.acquire(timeout=timeout):
            self._kill()  # a slice is still running after its stop request: do not wait longer
            return
        try:
            if self._conn is not None:
                with contextlib.suppress(OSError, ValueError):
                    self._conn.send(("close",))
            if self._proc is not None:
                self._proc.join(timeout=timeout)
            self._kill()
        finally:
            self._lock.release()
