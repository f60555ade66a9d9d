"""The solver worker process and the requests it understands.

The worker holds a replica of the learner's feedback set and one solver beside
it (:func:`solver_worker` is the process's entry point).
:class:`~feedback_irl_ros.learner.backends.ProcessSolver` starts it with the
``spawn`` method, ships it the replica in chunks (:func:`replica_messages`) and
then only the items accepted since the previous slice.  The worker leaves the
node's process group and ignores the stop signals: the node decides when it
stops.
"""

from __future__ import annotations

import contextlib
import os
import signal
import threading
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..core.feedback import DemonstrationTotals, FeedbackError, FeedbackSet
from ..core.mdp import MDP
from ..core.solvers import SolverState
from .slice_runner import SliceRunner

__all__ = [
    "HEARTBEAT_PERIOD",
    "ROWS_ATTRIBUTE",
    "SAME_STATE",
    "STOP_SIGNALS",
    "WORKER_NICENESS",
    "Heartbeat",
    "Removal",
    "apply_changes",
    "leave_stop_signals_to_parent",
    "replica_messages",
    "solver_worker",
]

#: ``nice`` increment of the solver worker process: the node's ingestion has CPU priority.
WORKER_NICENESS = 10
#: Seconds between the ``("alive", ...)`` messages a worker sends while it runs a slice: the parent
#: tells a slow slice (messages keep coming) from a hung or frozen worker (they stop).
HEARTBEAT_PERIOD = 1.0
#: Feedback rows per message when a (re)started solver worker receives its replica.
_SHIP_CHUNK = 50_000
#: A slice's ``state`` is the one the worker returned last (it keeps it: the pipe carries only this marker).
SAME_STATE = "same-state"
#: The feedback-set attribute that holds the constraint rows of each kind that has rows.
ROWS_ATTRIBUTE = {"preference": "preferences", "star_rating": "star_ratings", "oracle": "oracle"}
#: The signals a terminal (Ctrl-C) or a supervisor sends to a node's whole process group.
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


@dataclass(frozen=True)
class Removal:
    """Items forgotten since the previous slice, as a replica applies them between appended items.

    Attributes
    ----------
    removed : dict of str to ndarray
        Positions, within each kind, in the set as it was right before the removal.
    totals : DemonstrationTotals
        The demonstrations' sums afterwards (a replica does not keep their counts).
    generation : int
        The set's :attr:`~feedback_irl_ros.core.feedback.FeedbackSet.generation` afterwards.
    """

    removed: dict[str, Any]
    totals: DemonstrationTotals
    generation: int


def apply_changes(feedback: FeedbackSet, changes: Sequence[Any]) -> FeedbackSet:
    """``feedback`` with ``changes`` applied in order: items appended (in place), :class:`Removal` s
    made (each a new, compacted set).  Returns the set to go on with."""
    run: list = []
    for change in changes:
        if isinstance(change, Removal):
            feedback.extend(run)
            run = []
            # the replica is the worker's alone: compress it in its own buffers
            feedback = feedback.without(change.removed, change.totals, in_place=True)
            feedback.generation = change.generation
        else:
            run.append(change)
    feedback.extend(run)
    return feedback


def leave_stop_signals_to_parent() -> None:
    """First thing in the worker: leave the node's process group and drop the stop signals.

    The node decides when its worker stops (``ProcessSolver.close``): in a
    process group of its own the worker is out of reach of a terminal's Ctrl-C
    and of ``kill -- -PGID``; SIGINT stays ignored, and SIGTERM gets its default
    action back so that ``terminate()`` still ends a worker that hangs.
    """
    with contextlib.suppress(OSError):
        os.setpgid(0, 0)
    for sig in STOP_SIGNALS:
        signal.signal(sig, signal.SIG_IGN)  # also discards one that arrived while blocked
    signal.pthread_sigmask(signal.SIG_UNBLOCK, STOP_SIGNALS)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)


class Heartbeat:
    """``("alive", seconds)`` on ``conn`` every ``period`` seconds from a thread, while a slice runs.

    The answer and the heartbeats share the connection, which is not thread-safe: every send
    goes through :meth:`send`, under one lock, and the thread stops before the answer is sent
    (so that nothing follows the answer).  A frozen process (SIGSTOP, swapped out, a C call that
    holds the GIL for good) sends nothing: that is what the parent calls hung.
    """

    def __init__(self, conn: Any, period: float = HEARTBEAT_PERIOD) -> None:
        self._conn = conn
        self._period = float(period)
        self._lock = threading.Lock()
        self._beating = threading.Event()
        self._thread: threading.Thread | None = None

    def send(self, message: Any) -> None:
        """Send ``message`` on the connection (serialised with the heartbeats)."""
        with self._lock:
            self._conn.send(message)

    def __enter__(self) -> Heartbeat:
        self._beating.set()
        started = time.monotonic()

        def beat() -> None:
            while not self._stopped.wait(self._period):
                with self._lock:
                    if not self._beating.is_set():
                        return
                    try:
                        self._conn.send(("alive", time.monotonic() - started))
                    except (OSError, ValueError):
                        return

        self._stopped = threading.Event()
        self._thread = threading.Thread(target=beat, name="solver-heartbeat", daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        with self._lock:  # no heartbeat after this: the answer comes next
            self._beating.clear()
        self._stopped.set()
        if self._thread is not None:
            self._thread.join()


def solver_worker(
    conn: Any, mdp: MDP, stop: Any, heartbeat_period: float = HEARTBEAT_PERIOD
) -> None:
    """Entry point of the solver worker process: a replica of the feedback set and one solver beside it.

    Requests (tuples over the pipe):

    * ``("reset", sizes, demo_sum, n_demonstrations, count_demo_sum, demo_steps, (demo_step_items,
      demo_sources), generation)``: a new, empty replica of the set's ``generation`` with room for
      ``sizes[kind] = (rows, non-zeros)`` and the demonstrations (their count sums, the steps of
      those given as trajectories, which demonstration each steps entry is, and every
      demonstration's source: its noise group), followed by
    * ``("rows", kind, indptr, indices, data, values, (names, codes))``: one chunk of its
      rows and their sources (``names[codes[i]]``; no ids: the parent names conflicts);
    * ``("solve", items, n_items, settings, state, budget)``: apply ``items`` (the
      FeedbackItems accepted since the previous request, and :class:`Removal` s between them:
      :func:`apply_changes`), then one slice; ``state``
      may be :data:`SAME_STATE` (the state this worker returned last);
    * ``("close",)``.

    Only ``solve`` is answered: ``("ok", result, policy)`` or ``("error", text, resync_needed)``,
    preceded by ``("alive", seconds)`` every ``heartbeat_period`` seconds while the slice runs
    (:class:`Heartbeat`).  The solver keeps its workspace across slices and settings changes; it is
    replaced only when the settings ask for another learning model.
    """
    leave_stop_signals_to_parent()  # the parent decides when to stop
    with contextlib.suppress(OSError):
        os.nice(WORKER_NICENESS)  # when CPUs are scarce, ingestion goes first
    feedback = FeedbackSet(mdp.n_features)
    slices = SliceRunner(mdp, stop)
    last_state: SolverState | None = None
    broken: str | None = None  # why the replica cannot be trusted (a chunk failed)
    conn.send(("ready", os.getpid()))
    while True:
        try:
            request = conn.recv()
        except (EOFError, OSError):  # the parent is gone
            return
        what = request[0]
        if what == "reset":
            (
                _,
                sizes,
                demo_sum,
                n_demonstrations,
                count_demo_sum,
                demo_steps,
                demo_meta,
                generation,
            ) = request
            feedback = FeedbackSet(mdp.n_features)
            feedback.generation = int(generation)
            for kind, (n_rows, nnz) in sizes.items():
                # twice the size: capacity never written is not resident, and the replica then grows for as
                # long again before a doubling holds an old and a new buffer at once
                getattr(feedback, ROWS_ATTRIBUTE[kind]).reserve(2 * n_rows + 64, 2 * nnz + 1024)
            feedback.demo_sum[:] = demo_sum
            feedback.count_demo_sum[:] = count_demo_sum
            feedback.demo_steps = list(demo_steps)
            feedback.n_demonstrations = int(n_demonstrations)
            feedback.ids["demonstration"] = [None] * int(n_demonstrations)
            feedback.demo_step_items = list(demo_meta[0])
            feedback.sources["demonstration"] = list(demo_meta[1])
            broken = None
            continue
        if what == "rows":
            _, kind, indptr, indices, data, values, (names, codes) = request
            try:
                feedback.add_reduced(
                    kind,
                    indptr,
                    indices,
                    data,
                    values,
                    [None] * int(values.size),
                    [names[c] for c in codes.tolist()],
                )
            except FeedbackError as exc:
                broken = f"replica chunk of {kind} rows rejected: {exc}"
            with contextlib.suppress(OSError, ValueError):
                conn.send(("alive", 0.0))  # taking in a large replica is work too
            continue
        if what != "solve":
            return
        _, items, n_items, settings, state, budget = request
        heartbeat = Heartbeat(conn, heartbeat_period)
        try:
            if broken is not None:
                heartbeat.send(("error", broken, True))
                continue
            with heartbeat:
                feedback = apply_changes(feedback, items)
                answer: tuple
                if len(feedback) != n_items:
                    answer = (
                        "error",
                        f"replica has {len(feedback)} items, expected {n_items}",
                        True,
                    )
                else:
                    if isinstance(state, str) and state == SAME_STATE:
                        state = last_state
                    result, policy = slices.run(feedback, settings, state, budget)
                    last_state = result.state
                    answer = ("ok", result, policy)
            heartbeat.send(answer)
        except Exception as exc:
            try:
                heartbeat.send(("error", f"{type(exc).__name__}: {exc}", False))
            except (OSError, ValueError):
                return


def replica_messages(snapshot: FeedbackSet, chunk_rows: int | None = None) -> Iterator[tuple]:
    """The ``reset`` and ``rows`` requests that give a worker a replica of ``snapshot`` (chunks of
    ``chunk_rows`` rows, default :data:`_SHIP_CHUNK`, so neither side holds a pickle of the whole set)."""
    chunk_rows = int(chunk_rows or _SHIP_CHUNK)
    sizes = {
        kind: (getattr(snapshot, attr).n_rows, getattr(snapshot, attr).nnz)
        for kind, attr in ROWS_ATTRIBUTE.items()
    }
    yield (
        "reset",
        sizes,
        snapshot.demo_sum.copy(),
        snapshot.n_demonstrations,
        snapshot.count_demo_sum.copy(),
        list(snapshot.demo_steps),
        (list(snapshot.demo_step_items), list(snapshot.sources["demonstration"])),
        snapshot.generation,
    )
    for kind, attr in ROWS_ATTRIBUTE.items():
        rows = getattr(snapshot, attr)
        if not rows.n_rows:
            continue
        mat = rows.matrix()
        ip = mat.indptr
        sources = snapshot.sources[kind]
        for start in range(0, rows.n_rows, chunk_rows):
            stop = min(start + chunk_rows, rows.n_rows)
            lo, hi = int(ip[start]), int(ip[stop])
            names: dict = {}
            codes = np.fromiter(
                (names.setdefault(src, len(names)) for src in sources[start:stop]),
                dtype=np.int32,
                count=stop - start,
            )
            yield (
                "rows",
                kind,
                (ip[start : stop + 1] - lo).astype(np.int64),
                mat.indices[lo:hi],
                mat.data[lo:hi],
                rows.values[start:stop].copy(),
                (list(names), codes),
            )
