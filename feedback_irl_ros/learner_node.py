"""The learner node: operator feedback in, reward weights and policy out.

Two layers live here:

:class:`LearnerCore` (no ROS)
    Owns the world model, the append-only :class:`~feedback_irl_ros.core.FeedbackSet`,
    the durable :class:`~feedback_irl_ros.io.store.FeedbackStore` and the
    warm-started solver state.  :meth:`LearnerCore.ingest` validates a burst of
    JSON messages, drops already-seen ids, commits the fresh ones to the store
    in one transaction and only then counts them; :meth:`LearnerCore.solve_step`
    runs one time-bounded ADMM slice on a snapshot of the feedback (appends go
    on meanwhile) and says whether its result may be published.
:class:`LearnerNode` (rclpy)
    Moves messages between DDS and the core: four raw ``std_msgs/String``
    subscriptions, the latched ``reward_weights`` / ``policy`` /
    ``learner_status`` publishers, ``feedback/rejected``, ``/diagnostics``,
    the ``~/solve_now`` service, the parameters, the optional rosbag2
    recording, and an orderly shutdown.

Threads (``MultiThreadedExecutor``): the subscriptions share one
mutually-exclusive *ingest* group (messages of a burst are drained from inside
the callback and become one store transaction), the solver timer and
``~/solve_now`` share the *solver* group (one slice at a time, never blocking
ingestion), and status, diagnostics and the bag flush run in a *housekeeping*
group.  By default the slice itself runs in a worker process
(:class:`ProcessSolver`, lower CPU priority, a replica of the feedback set kept
in step incrementally), so ingestion never competes with the solver for the
GIL; ``solver_process:=false`` solves in the solver thread instead
(:class:`InlineSolver`).

Publication rule: weights and policy are published after every solver slice
that converged, or that was cut by the time budget after at least one ADMM
iteration (the iterate is the solver's current best estimate and already
includes all feedback of the snapshot), and only when every value is finite.
A slice that fails (``INFEASIBLE``, ``NUMERICAL_ERROR`` or an exception) keeps
the last published outputs and the last good solver state, and is reported in
``learner_status`` and ``/diagnostics``; it is retried when new feedback
arrives, a solver parameter changes or ``~/solve_now`` is called.
"""

from __future__ import annotations

import collections
import contextlib
import dataclasses
import json
import math
import os
import signal
import sys
import threading
import time
import warnings
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .core.feedback import KINDS, FeedbackError, FeedbackItem, FeedbackSet, SparseCounts
from .core.maxent import policy_for_reward
from .core.mdp import MDP
from .core.solvers import (
    DEFAULT_MODEL,
    MODELS,
    Solver,
    SolveResult,
    SolverSettings,
    SolverState,
    SolveStatus,
    fits,
    make_solver,
)
from .io.messages import (
    TOPIC_FOR_KIND,
    MessageError,
    ParsedMessage,
    parse_message,
    parse_stored_message,
)
from .io.reduced import STEPS_MARKER, decode_rows, encode_item, steps_item
from .io.schemas import get_validator
from .io.store import (
    FeedbackStore,
    MDPSignature,
    StoreCorruptError,
    StoreError,
    StoreMismatchError,
    default_store_path,
)
from .node_main import StartupError, run_node
from .offline import load_mdp_spec

__all__ = [
    "NODE_NAME",
    "IngestReport",
    "InlineSolver",
    "LearnerConfig",
    "LearnerCore",
    "ProcessSolver",
    "Rejection",
    "ReloadReport",
    "SliceOutcome",
    "SolverProcessError",
    "StartupError",
    "main",
    "mdp_from_spec",
    "node_class",
    "resolve_store_path",
]

#: Default node name.
NODE_NAME = "feedback_irl"
#: Most conflicts listed by id in ``learner_status`` (the count is always complete).
MAX_LISTED_CONFLICTS = 20
#: Characters of a rejected message copied into ``feedback/rejected``.
REJECTED_PREVIEW_CHARS = 256
#: Most messages one subscription callback drains into one batch (one store transaction).
MAX_BATCH = 2000
#: ``nice`` increment of the solver worker process: the node's ingestion has CPU priority.
WORKER_NICENESS = 10
#: Stored constraint rows decoded and appended per bulk call on reload.
_RELOAD_BATCH = 50_000
#: Feedback rows per message when a (re)started solver worker receives its replica.
_SHIP_CHUNK = 50_000
#: A slice's ``state`` is the one the worker returned last (it keeps it: the pipe carries only this marker).
_SAME_STATE = "same-state"
#: ``learner_status`` / ``/diagnostics`` warn when the published weights lag the accepted feedback by more
#: than this many solve periods.
LAG_WARN_PERIODS = 5.0
#: Acceptance times kept for the lag (older ones are merged, which can only overstate the lag).
_MAX_ACCEPT_LOG = 4096
#: Stored items were validated when accepted; on reload only structural checks matter,
#: so ratings are not re-checked against a (possibly lowered) ``max_stars``.
_RELOAD_MAX_STARS = 2**31 - 1
_NO_STORE = ("", "none", "None", "NONE", "off")


# ----------------------------------------------------------------------------- world model
def mdp_from_spec(spec: str) -> MDP:
    """Load the world model named by the ``mdp`` parameter.

    Parameters
    ----------
    spec : str
        ``"gridworld"`` / ``"gridworld:N"`` (the paper's ``N x N`` gridworld) or
        the path of an ``.npz`` file written by :func:`~feedback_irl_ros.core.mdp.save_mdp`.

    Raises
    ------
    StartupError
        Malformed spec, missing or invalid file.
    """
    try:
        return load_mdp_spec(spec)
    except ValueError as exc:
        raise StartupError(str(exc)) from None


def resolve_store_path(value: str) -> Path | None:
    """The ``store_path`` parameter as a path; ``""``/``"none"`` mean no store, ``"default"`` the XDG default."""
    value = str(value).strip()
    if value in _NO_STORE:
        return None
    if value == "default":
        return default_store_path()
    return Path(value).expanduser()


def _finite(value: Any) -> float | None:
    """A float for JSON, or None when not finite (JSON has no inf/NaN)."""
    try:
        number = float(value)
    except (TypeError, ValueError):
        return None
    return number if math.isfinite(number) else None


def _peek_id(text: str) -> str | None:
    """The ``id`` of a rejected message when it can still be read (for the rejection report)."""
    try:
        obj = json.loads(text)
    except (ValueError, RecursionError):
        return None
    if isinstance(obj, dict) and isinstance(obj.get("id"), str):
        return obj["id"][:128]
    return None


# ----------------------------------------------------------------------------- results
@dataclass(frozen=True)
class Rejection:
    """A message that was not accepted.

    Attributes
    ----------
    kind : str
        Feedback kind (from the topic).
    field : str
        Where the problem is (``"preferred.states[3]"``, ``"(root)"``, ``"(store)"``).
    reason : str
        Why, for the operator.
    item_id : str or None
        The message's ``id`` if it could be read.
    preview : str
        The first :data:`REJECTED_PREVIEW_CHARS` characters of the input.
    size : int
        Length of the input in characters.
    """

    kind: str
    field: str
    reason: str
    item_id: str | None
    preview: str
    size: int

    @classmethod
    def of(
        cls, kind: str, text: str, field_name: str, reason: str, item_id: str | None = None
    ) -> Rejection:
        """Build a rejection of ``text``, reading its id if not given."""
        preview = (
            text
            if len(text) <= REJECTED_PREVIEW_CHARS
            else text[: REJECTED_PREVIEW_CHARS - 3] + "..."
        )
        return cls(
            kind,
            field_name,
            reason,
            item_id if item_id is not None else _peek_id(text),
            preview,
            len(text),
        )

    def as_dict(self, topic: str) -> dict[str, Any]:
        """The ``feedback/rejected`` JSON object."""
        return {
            "topic": topic,
            "kind": self.kind,
            "id": self.item_id,
            "field": self.field,
            "reason": self.reason,
            "input": self.preview,
            "input_chars": self.size,
            "stamp": time.time(),
        }


@dataclass(frozen=True)
class IngestReport:
    """Outcome of :meth:`LearnerCore.ingest` for one burst of one kind.

    Attributes
    ----------
    accepted : int
        Items now durable (if there is a store) and part of the feedback set.
    duplicates : int
        Valid messages whose ``id`` was already accepted (ignored).
    rejections : list of Rejection
    """

    accepted: int
    duplicates: int
    rejections: list


@dataclass(frozen=True)
class SliceOutcome:
    """Outcome of one solver slice (:meth:`LearnerCore.solve_step`).

    Attributes
    ----------
    result : SolveResult or None
        None when the solver raised.
    publish : bool
        Whether ``theta`` and ``policy`` are new outputs to publish (finite, see module docstring).
    theta : (K,) ndarray or None
    policy : (T, S, A) ndarray or None
    n_items : int
        Feedback items in the solved snapshot.
    error : str or None
        Why the slice failed, or None.
    summary : str
        One line for logs and the ``~/solve_now`` reply.
    """

    result: SolveResult | None
    publish: bool
    theta: np.ndarray | None
    policy: np.ndarray | None
    n_items: int
    error: str | None
    summary: str

    @property
    def converged(self) -> bool:
        """Whether the slice converged."""
        return self.result is not None and self.result.success and self.error is None


@dataclass(frozen=True)
class ReloadReport:
    """What :meth:`LearnerCore.reload` found in the store.

    Attributes
    ----------
    items : int
        Stored items replayed into the feedback set.
    skipped : int
        Stored items that no longer parse (reported, not learned from).
    seconds : float
    checkpoint : str
        ``"none"``, ``"loaded"`` (first solve is warm) or why it was ignored.
    counts : dict of str to int
    """

    items: int
    skipped: int
    seconds: float
    checkpoint: str
    counts: dict


@dataclass(frozen=True)
class LearnerConfig:
    """The tunable part of the learner (node parameters).

    Attributes
    ----------
    settings : SolverSettings
        ``model``, ``l2``, ``rho``, ``multiplier_cap``, ``eps_abs``, ``eps_rel``.
    solve_time_budget : float
        Seconds one solver slice may take.
    max_stars : int
        Highest accepted star rating.
    solve_period : float
        Seconds between solver ticks (the lag warning's unit, :data:`LAG_WARN_PERIODS`).
    """

    settings: SolverSettings = field(default_factory=lambda: SolverSettings(model=DEFAULT_MODEL))
    solve_time_budget: float = 0.5
    max_stars: int = 10
    solve_period: float = 1.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.solve_time_budget) and self.solve_time_budget > 0):
            raise ValueError(
                f"solve_time_budget: must be a finite number > 0, got {self.solve_time_budget!r}"
            )
        if not (math.isfinite(self.solve_period) and self.solve_period > 0):
            raise ValueError(
                f"solve_period: must be a finite number > 0, got {self.solve_period!r}"
            )
        if (
            isinstance(self.max_stars, bool)
            or not isinstance(self.max_stars, int)
            or self.max_stars < 1
        ):
            raise ValueError(f"max_stars: must be an integer >= 1, got {self.max_stars!r}")

    @staticmethod
    def solver_settings(
        *,
        l2: float,
        rho: float,
        multiplier_cap: float,
        eps_abs: float,
        eps_rel: float,
        model: str = DEFAULT_MODEL,
    ) -> SolverSettings:
        """SolverSettings from parameter values.

        ``multiplier_cap <= 0`` means no cap (hard constraints); ``l2 < 0`` the model's
        default (:data:`~feedback_irl_ros.core.admm.MODEL_L2`).

        Raises
        ------
        ValueError
            Naming the offending field.
        """
        cap = None if multiplier_cap is None or multiplier_cap <= 0 else float(multiplier_cap)
        return SolverSettings(
            l2=None if l2 is None or l2 < 0 else float(l2),
            rho=float(rho),
            multiplier_cap=cap,
            eps_abs=float(eps_abs),
            eps_rel=float(eps_rel),
            model=str(model),
        )


def _conflict_json(conflict: Any) -> dict[str, Any]:
    """A conflict for ``learner_status``: multiplier (constraints) or probabilities (likelihood)."""
    out: dict[str, Any] = {
        "kind": conflict.kind,
        "index": conflict.index,
        "id": conflict.item_id,
        "multiplier": _finite(conflict.multiplier),
    }
    if conflict.probability is not None:
        out["probability"] = _finite(conflict.probability)
        out["error_probability"] = _finite(conflict.error_probability)
    return out


def _noise_json(estimate: Any) -> dict[str, Any]:
    """A learned :class:`~feedback_irl_ros.core.likelihood.NoiseEstimate` for ``learner_status`` (no NaN/inf)."""

    def clean(value: Any) -> Any:
        if isinstance(value, (list, tuple)):
            return [clean(v) for v in value]
        return _finite(value) if isinstance(value, float) else value

    return {k: clean(v) for k, v in estimate.as_dict().items()}


# ----------------------------------------------------------------------------- solver runners
def _wants_policy(result: SolveResult) -> bool:
    """Whether a slice's weights are new outputs: converged, or progressed, and finite (module docstring)."""
    if result.status in (SolveStatus.INFEASIBLE, SolveStatus.NUMERICAL_ERROR):
        return False
    return bool((result.success or result.iterations > 0) and np.all(np.isfinite(result.theta)))


def _named_conflicts(result: SolveResult, feedback: FeedbackSet) -> SolveResult:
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

    def __init__(self, mdp: MDP) -> None:
        self.mdp = mdp
        self._stop = threading.Event()
        self._solver: Solver | None = None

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
        if not fits(self._solver, settings):
            self._solver = make_solver(self.mdp, settings)
        result = self._solver.solve(
            snapshot,
            settings=settings,
            state=state,
            max_seconds=budget,
            callback=lambda *_: self._stop.is_set(),
        )
        policy = policy_for_reward(self.mdp, result.theta) if _wants_policy(result) else None
        return result, policy

    def stop(self) -> None:
        """Make a running slice return at its next ADMM iteration."""
        self._stop.set()

    def close(self, timeout: float = 5.0) -> None:
        """Nothing to release."""
        self.stop()


class SolverProcessError(RuntimeError):
    """The solver worker process died, hung or could not start (it is restarted on the next slice)."""


#: The signals a terminal (Ctrl-C) or a supervisor sends to a node's whole process group.
_STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


@contextlib.contextmanager
def _stop_signals_blocked() -> Iterator[None]:
    """Block SIGINT/SIGTERM in the calling thread while it spawns the solver worker.

    The worker inherits the mask through fork and exec, so a Ctrl-C that reaches
    the process group while the new interpreter is still importing cannot end it
    with a ``KeyboardInterrupt`` traceback; :func:`_leave_stop_signals_to_parent`
    then discards what arrived.  The process itself misses nothing: a signal is
    delivered to another thread, or to this one when the mask is restored.
    """
    previous = signal.pthread_sigmask(signal.SIG_BLOCK, _STOP_SIGNALS)
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, previous)


def _leave_stop_signals_to_parent() -> None:
    """First thing in the worker: leave the node's process group and drop the stop signals.

    The node decides when its worker stops (``ProcessSolver.close``): in a
    process group of its own the worker is out of reach of a terminal's Ctrl-C
    and of ``kill -- -PGID``; SIGINT stays ignored, and SIGTERM gets its default
    action back so that ``terminate()`` still ends a worker that hangs.
    """
    with contextlib.suppress(OSError):
        os.setpgid(0, 0)
    for sig in _STOP_SIGNALS:
        signal.signal(sig, signal.SIG_IGN)  # also discards one that arrived while blocked
    signal.pthread_sigmask(signal.SIG_UNBLOCK, _STOP_SIGNALS)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)


def _solver_worker(conn: Any, mdp: MDP, stop: Any) -> None:
    """Entry point of the solver worker process: a replica of the feedback set and one solver beside it.

    Requests (tuples over the pipe):

    * ``("reset", sizes, demo_sum, n_demonstrations, count_demo_sum, demo_steps)``: a new,
      empty replica with room for ``sizes[kind] = (rows, non-zeros)`` and the
      demonstrations (their count sums and the steps of those given as trajectories),
      followed by
    * ``("rows", kind, indptr, indices, data, values, (names, codes))``: one chunk of its
      rows and their sources (``names[codes[i]]``; no ids: the parent names conflicts);
    * ``("solve", items, n_items, settings, state, budget)``: append ``items`` (the
      FeedbackItems accepted since the previous request), then one slice; ``state``
      may be :data:`_SAME_STATE` (the state this worker returned last);
    * ``("close",)``.

    Only ``solve`` is answered: ``("ok", result, policy)`` or ``("error", text, resync_needed)``.
    The solver keeps its workspace across slices and settings changes; it is
    replaced only when the settings ask for another learning model.
    """
    _leave_stop_signals_to_parent()  # the parent decides when to stop
    with contextlib.suppress(OSError):
        os.nice(WORKER_NICENESS)  # when CPUs are scarce, ingestion goes first
    feedback = FeedbackSet(mdp.n_features)
    solver: Solver | None = None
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
            _, sizes, demo_sum, n_demonstrations, count_demo_sum, demo_steps = request
            feedback = FeedbackSet(mdp.n_features)
            for kind, (n_rows, nnz) in sizes.items():
                # twice the size: capacity never written is not resident, and the replica then grows for as
                # long again before a doubling holds an old and a new buffer at once
                getattr(feedback, _ROWS_ATTRIBUTE[kind]).reserve(2 * n_rows + 64, 2 * nnz + 1024)
            feedback.demo_sum[:] = demo_sum
            feedback.count_demo_sum[:] = count_demo_sum
            feedback.demo_steps = list(demo_steps)
            feedback.n_demonstrations = int(n_demonstrations)
            feedback.ids["demonstration"] = [None] * int(n_demonstrations)
            feedback.sources["demonstration"] = [None] * int(n_demonstrations)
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
            continue
        if what != "solve":
            return
        _, items, n_items, settings, state, budget = request
        try:
            if broken is not None:
                conn.send(("error", broken, True))
                continue
            feedback.extend(items)
            if len(feedback) != n_items:
                conn.send(
                    ("error", f"replica has {len(feedback)} items, expected {n_items}", True)
                )
                continue
            if isinstance(state, str) and state == _SAME_STATE:
                state = last_state
            if not fits(solver, settings):
                solver = make_solver(mdp, settings)
            result = solver.solve(
                feedback,
                settings=settings,
                state=state,
                max_seconds=budget,
                callback=lambda *_: stop.is_set(),
            )
            last_state = result.state
            policy = policy_for_reward(mdp, result.theta) if _wants_policy(result) else None
            conn.send(("ok", result, policy))
        except Exception as exc:
            try:
                conn.send(("error", f"{type(exc).__name__}: {exc}", False))
            except (OSError, ValueError):
                return


_ROWS_ATTRIBUTE = {"preference": "preferences", "star_rating": "star_ratings", "oracle": "oracle"}


def _replica_messages(snapshot: FeedbackSet, chunk_rows: int | None = None) -> Iterator[tuple]:
    """The ``reset`` and ``rows`` requests that give a worker a replica of ``snapshot`` (chunks of
    ``chunk_rows`` rows, default :data:`_SHIP_CHUNK`, so neither side holds a pickle of the whole set)."""
    chunk_rows = int(chunk_rows or _SHIP_CHUNK)
    sizes = {
        kind: (getattr(snapshot, attr).n_rows, getattr(snapshot, attr).nnz)
        for kind, attr in _ROWS_ATTRIBUTE.items()
    }
    yield (
        "reset",
        sizes,
        snapshot.demo_sum.copy(),
        snapshot.n_demonstrations,
        snapshot.count_demo_sum.copy(),
        list(snapshot.demo_steps),
    )
    for kind, attr in _ROWS_ATTRIBUTE.items():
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


class ProcessSolver:
    """Runs solver slices in a worker process, so that ingestion keeps the parent's GIL.

    The worker holds a replica of the feedback set and one solver whose
    workspace grows with it: the first slice after a (re)start ships the whole
    snapshot (in chunks of rows), later slices only the items appended since,
    and the solver state travels only when it is not the one the worker
    returned last.  Conflicts come back without ids; they are named here from
    the snapshot.  A worker that dies or overruns its budget by far is terminated
    and restarted with a full resync on the next slice; the slice fails with
    :class:`SolverProcessError` (reported like any solver failure).

    Parameters
    ----------
    mdp : MDP
    start_timeout : float
        Seconds to wait for a new worker (it imports numpy/scipy).
    """

    def __init__(self, mdp: MDP, start_timeout: float = 60.0) -> None:
        import multiprocessing

        self.mdp = mdp
        self._ctx = multiprocessing.get_context(
            "spawn"
        )  # never fork a process that runs DDS threads
        self._stop = self._ctx.Event()
        self._start_timeout = start_timeout
        self._proc: Any = None
        self._conn: Any = None
        self._synced = False
        self._lock = threading.Lock()
        self.restarts = -1
        self._start()

    @property
    def pid(self) -> int | None:
        """The worker's pid (None when not running)."""
        return self._proc.pid if self._proc is not None else None

    def _start(self) -> None:
        parent, child = self._ctx.Pipe(duplex=True)
        proc = self._ctx.Process(
            target=_solver_worker,
            args=(child, self.mdp, self._stop),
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

    def _kill(self) -> None:
        proc, conn = self._proc, self._conn
        self._proc = self._conn = None
        self._synced = False
        self._worker_state = None
        if conn is not None:
            with contextlib.suppress(OSError):
                conn.close()
        if proc is not None and proc.is_alive():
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

    def _receive(self, timeout: float) -> Any:
        conn, proc = self._conn, self._proc
        deadline = time.monotonic() + timeout
        while True:
            if conn.poll(min(0.2, max(0.0, deadline - time.monotonic()))):
                try:
                    return conn.recv()
                except (EOFError, OSError) as exc:
                    raise SolverProcessError(f"solver worker closed the pipe ({exc})") from None
            if not proc.is_alive():
                raise SolverProcessError(f"solver worker exited with code {proc.exitcode}")
            if time.monotonic() >= deadline:
                raise SolverProcessError(f"solver worker did not answer within {timeout:.0f} s")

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
                    for message in _replica_messages(snapshot):
                        self._conn.send(message)
                    items = []
                same = state is not None and state is self._worker_state
                self._conn.send(
                    ("solve", items, n_items, settings, _SAME_STATE if same else state, budget)
                )
                self._synced = True
                answer = self._receive(2.0 * budget + 30.0)
            except SolverProcessError:
                self._kill()
                raise
            except (OSError, ValueError, EOFError) as exc:
                self._kill()
                raise SolverProcessError(f"talking to the solver worker failed: {exc}") from None
            if answer[0] == "ok":
                self._worker_state = answer[1].state
                return _named_conflicts(answer[1], snapshot), answer[2]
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


# ----------------------------------------------------------------------------- the core
class LearnerCore:
    """Feedback bookkeeping and the incremental solver, without ROS.

    Parameters
    ----------
    mdp : MDP
        The world model.
    config : LearnerConfig, optional
    store : FeedbackStore, optional
        Durable store; every accepted item is committed to it before it counts.
        Call :meth:`reload` once after construction to replay it.
    mdp_spec : str
        How the MDP was named (reported in the status).
    solver : InlineSolver or ProcessSolver, optional
        Where slices run (default: :class:`InlineSolver`, in the calling thread).
    clock : callable
        Wall clock in seconds (tests may replace it).

    Notes
    -----
    Thread-safe.  One lock orders the store commits and the feedback-set
    appends (so store ``seq`` order is feedback-row order, which a checkpoint's
    multipliers rely on); the solver works on a snapshot taken under that lock
    and never holds it while solving.  One slice runs at a time.
    """

    def __init__(
        self,
        mdp: MDP,
        config: LearnerConfig | None = None,
        *,
        store: FeedbackStore | None = None,
        mdp_spec: str = "",
        solver: Any = None,
        clock: Callable[[], float] = time.time,
    ) -> None:
        self.mdp = mdp
        self.mdp_spec = mdp_spec
        self.store = store
        self.solver = solver if solver is not None else InlineSolver(mdp)
        self._clock = clock
        self._config = config or LearnerConfig()
        self._config_version = 0
        self._started = clock()
        self._lock = threading.Lock()
        self._solve_lock = threading.Lock()
        self._stop = threading.Event()
        for kind in KINDS:
            get_validator(kind)  # compile the schemas now, not on the first message
        # feedback bookkeeping (under _lock)
        self._feedback = FeedbackSet(mdp.n_features)
        self._unsent: list = []  # items appended since the last slice (for a solver replica)
        self._seen_ids: set[str] = set()
        self._last_seq = 0
        self._duplicates = 0
        self._batches = 0
        self._largest_batch = 0
        self._rejected = {k: 0 for k in KINDS}
        self._reject_buckets: collections.deque = collections.deque()  # [second, count]
        self._reload: ReloadReport | None = None
        self._version = 0
        # solver bookkeeping (under _solve_lock, read under _lock for the status)
        self._state: SolverState | None = None
        self._state_source = "cold"
        self._resumable = False
        self._done_items = 0
        self._done_config_version = -1
        self._running_since: float | None = None
        self._solves = 0
        self._converged = 0
        self._failures = 0
        self._failed = False
        self._last_solve: dict[str, Any] | None = None
        self._last_error: dict[str, Any] | None = None
        self._published = {"count": 0, "feedback_items": 0, "stamp": None}
        self._published_theta: np.ndarray | None = None
        # (items accepted in total, when): the acceptance time of the oldest item no published weights include
        self._accept_log: collections.deque = collections.deque()
        self._checkpoint_items = 0
        self._slice_seconds = 0.0

    # ------------------------------------------------------------------ configuration
    @property
    def config(self) -> LearnerConfig:
        """The current configuration."""
        return self._config

    def configure(self, config: LearnerConfig) -> None:
        """Replace the configuration; a changed solver setting triggers a new solve.

        A change of ``settings.model`` also drops the solver state: the next solve
        starts cold (the two models' states do not describe each other's problem).
        """
        with self._lock:
            if config.settings != self._config.settings:
                self._config_version += 1
            model_changed = config.settings.model != self._config.settings.model
            self._config = config
            self._version += 1
        if model_changed:
            with self._solve_lock:
                self._state, self._state_source, self._resumable = None, "cold", False

    def request_stop(self) -> None:
        """Make a running slice return at its next ADMM iteration, and refuse new slices."""
        self._stop.set()
        self.solver.stop()

    def wait_idle(self, timeout: float) -> bool:
        """Wait until no slice is running; False on timeout."""
        if self._solve_lock.acquire(timeout=max(0.0, timeout)):
            self._solve_lock.release()
            return True
        return False

    # ------------------------------------------------------------------ properties
    @property
    def n_items(self) -> int:
        """Accepted items (reloaded ones included)."""
        with self._lock:
            return len(self._feedback)

    def counts(self) -> dict[str, int]:
        """Accepted items per kind."""
        with self._lock:
            return self._feedback.counts_by_kind()

    @property
    def version(self) -> int:
        """Increases whenever the reported status changes."""
        return self._version

    @property
    def published_theta(self) -> np.ndarray | None:
        """The last published weights (a copy), or None."""
        theta = self._published_theta
        return None if theta is None else theta.copy()

    # ------------------------------------------------------------------ reload
    def reload(self) -> ReloadReport:
        """Replay the store into the feedback set and restore the solver checkpoint.

        Items stored with their constraint row (every item this version
        accepts) are decoded and appended in bulk; older items, and any whose
        row does not decode or check, are parsed again from their payload (an
        item that no longer parses is skipped and counted).  The checkpoint is used only if the items up to
        its ``upto_seq`` rebuild exactly the per-kind counts it was saved with,
        so its multipliers line up with the feedback rows; otherwise the first
        solve is cold.

        Returns
        -------
        ReloadReport
            (also part of :meth:`status`).
        """
        t0 = time.perf_counter()
        if self.store is None:
            self._reload = ReloadReport(0, 0, 0.0, "none", {k: 0 for k in KINDS})
            return self._reload
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            checkpoint = self.store.load_checkpoint()
        note = "none" if checkpoint is None else "pending"
        if caught:
            note = "ignored: " + "; ".join(str(w.message) for w in caught)
        upto = checkpoint[2] if checkpoint is not None else -1
        counts_at_upto: dict[str, int] | None = {k: 0 for k in KINDS} if upto == 0 else None
        skipped = skipped_upto = 0
        items = 0
        # items with a stored constraint row are decoded and appended in bulk, per kind (rows are
        # ordered within a kind only); an item without one, or whose row does not decode, is parsed
        # from its payload after the pending rows of its kind
        pending: dict[str, list] = {
            k: [] for k in KINDS
        }  # (seq, kind, item_id, reduced, source) rows
        backfill: list[tuple[int, bytes]] = []
        upgrade: list[tuple[int, bytes]] = []
        old_demonstrations = self.store.upgraded_from is not None and self.store.upgraded_from < 3
        stored = self.store.counts_by_kind()
        reserved: set[str] = set()

        def reserve(kind: str, n_rows: int, nnz: int) -> None:
            """Room for twice the stored rows of ``kind`` (entries per row from the first chunk): the buffers
            do not double while reloading, nor soon after (a doubling holds the old and the new buffer at
            once; capacity never written is not resident)."""
            if kind in reserved or kind not in _ROWS_ATTRIBUTE or not n_rows:
                return
            reserved.add(kind)
            rows = getattr(self._feedback, _ROWS_ATTRIBUTE[kind])
            left = max(int(stored.get(kind, 0)) - rows.n_rows, n_rows)
            rows.reserve(2 * left, math.ceil(2.0 * left * nnz / n_rows) + 1024)

        def flush(kind: str) -> None:
            """Add the pending rows of one kind in order: runs with stored rows in bulk, the rest parsed."""
            nonlocal items
            batch = pending[kind]
            pending[kind] = []
            i = 0
            # a demonstration stored before version 3 kept its feature count where its steps now are
            usable = not (kind == "demonstration" and old_demonstrations)
            while i < len(batch):
                has_row = usable and batch[i][3] is not None
                j = i
                while j < len(batch) and (usable and batch[j][3] is not None) == has_row:
                    j += 1
                run = batch[i:j]
                i = j
                if has_row:
                    ok, indptr, indices, data, values = decode_rows([row[3] for row in run])
                    if ok.all():
                        reserve(kind, len(run), int(indices.size))
                        try:
                            if kind == "demonstration":
                                add_demonstrations(run, indptr, indices, data, values)
                            else:
                                self._feedback.add_reduced(
                                    kind,
                                    indptr,
                                    indices,
                                    data,
                                    values,
                                    [r[2] for r in run],
                                    [r[4] for r in run],
                                )
                            items += len(run)
                            continue
                        except FeedbackError:
                            pass
                parse_run(run)  # no row, or something did not decode or check: from the payloads

        def add_demonstrations(
            run: list,
            indptr: np.ndarray,
            indices: np.ndarray,
            data: np.ndarray,
            values: np.ndarray,
        ) -> None:
            """Demonstration rows: steps (:data:`STEPS_MARKER`) or feature counts; all of them or none."""
            rebuilt = []
            for n, row in enumerate(run):
                a, b = indptr[n], indptr[n + 1]
                if values[n] == STEPS_MARKER:
                    rebuilt.append(steps_item(self.mdp, indices[a:b], data[a:b], row[2], row[4]))
                else:
                    rebuilt.append(
                        FeedbackItem(
                            "demonstration",
                            (SparseCounts(indices[a:b], data[a:b]),),
                            None,
                            row[2],
                            row[4],
                        )
                    )
            probe = FeedbackSet(self.mdp.n_features)
            probe.extend(rebuilt)  # raises FeedbackError before anything is added to the real set
            self._feedback.extend(rebuilt)

        def parse_run(run: list) -> None:
            nonlocal items, skipped, skipped_upto
            texts = self.store.payloads([row[0] for row in run])
            for seq, kind, _, reduced, _source in run:
                try:
                    payload = texts.get(seq)
                    if payload is None:
                        raise MessageError("(root)", f"stored item {seq} vanished")
                    parsed = parse_stored_message(
                        kind, payload, self.mdp, max_stars=_RELOAD_MAX_STARS
                    )
                    self._feedback.add(parsed.item)
                    items += 1
                    if reduced is None:  # from before schema 2: store its row for the next restart
                        backfill.append((seq, encode_item(parsed.item)))
                    elif (
                        kind == "demonstration" and old_demonstrations
                    ):  # its steps, instead of its count
                        upgrade.append((seq, encode_item(parsed.item)))
                except (MessageError, FeedbackError):
                    skipped += 1
                    skipped_upto += seq <= upto

        with self._lock:
            seen = self._seen_ids
            for row in self.store.iter_rows():
                seq, kind, item_id, reduced, _ = row
                if item_id is not None:
                    seen.add(item_id)
                if kind in pending:
                    rows_of_kind = pending[kind]
                    rows_of_kind.append(row)
                    if len(rows_of_kind) >= _RELOAD_BATCH:
                        flush(kind)
                else:  # not a feedback kind this version knows
                    skipped += 1
                    skipped_upto += seq <= upto
                if seq == upto:
                    for k in KINDS:
                        flush(k)
                    counts_at_upto = self._feedback.counts_by_kind()
                self._last_seq = seq
            for k in KINDS:
                flush(k)
            if backfill:
                try:
                    self.store.fill_reduced(backfill)
                except StoreError as exc:  # only the next restart's speed is at stake
                    self._error(
                        "store",
                        f"could not store the constraint rows of {len(backfill)} old items: {exc}",
                    )
            if upgrade:
                try:
                    self.store.replace_reduced(upgrade)
                except StoreError as exc:
                    self._error(
                        "store",
                        f"could not store the steps of {len(upgrade)} old demonstrations: {exc}",
                    )
            self._last_seq = max(self._last_seq, self.store.last_seq)
            self._unsent = []  # the first slice ships the whole snapshot to a solver replica
            counts = self._feedback.counts_by_kind()
            self._done_items = 0
            self._accept_log.clear()
            self._note_accepted()
            self._version += 1
        if checkpoint is not None and note == "pending":
            arrays, meta, _ = checkpoint
            note = self._restore_checkpoint(arrays, meta, counts_at_upto, skipped_upto)
        self._reload = ReloadReport(items, skipped, time.perf_counter() - t0, note, counts)
        return self._reload

    def _restore_checkpoint(
        self,
        arrays: Mapping[str, np.ndarray],
        meta: Mapping[str, Any],
        counts_at_upto: dict[str, int] | None,
        skipped_upto: int,
    ) -> str:
        if skipped_upto:
            return f"ignored: {skipped_upto} stored items before it no longer parse"
        if counts_at_upto is None or dict(meta.get("counts", {})) != counts_at_upto:
            return (
                f"ignored: it was saved for counts {meta.get('counts')}, the store rebuilds "
                f"{counts_at_upto}"
            )
        try:
            state = SolverState.from_arrays(dict(arrays))
        except (KeyError, ValueError, TypeError) as exc:
            return f"ignored: unreadable solver state ({exc})"
        if state.theta.shape != (self.mdp.n_features,) or not np.all(np.isfinite(state.theta)):
            return f"ignored: theta of shape {state.theta.shape} does not fit K = {self.mdp.n_features}"
        if state.model != self._config.settings.model:
            return (
                f"ignored: it was saved by the {state.model} model, "
                f"the learner runs the {self._config.settings.model}"
            )
        with self._solve_lock:
            self._state = state
            self._state_source = "checkpoint"
            self._resumable = True
            self._checkpoint_items = sum(counts_at_upto.values())
        return "loaded"

    def checkpoint_outputs(self) -> tuple[np.ndarray, np.ndarray] | None:
        """``(theta, policy)`` of a restored checkpoint, to publish at start-up, or None."""
        state = self._state
        if state is None or self._state_source != "checkpoint":
            return None
        policy = policy_for_reward(self.mdp, state.theta)
        if not (np.all(np.isfinite(state.theta)) and np.all(np.isfinite(policy))):
            return None
        self._mark_published(
            state.theta, self._checkpoint_items
        )  # the items its multipliers line up with
        return state.theta.copy(), policy

    # ------------------------------------------------------------------ ingestion
    def reject(self, kind: str, text: str, field_name: str, reason: str) -> Rejection:
        """Count and return a rejection decided outside :meth:`ingest` (e.g. undecodable CDR)."""
        rejection = Rejection.of(kind, text, field_name, reason)
        with self._lock:
            self._count_rejections(kind, 1)
        return rejection

    def _count_rejections(self, kind: str, n: int) -> None:
        if not n:
            return
        self._rejected[kind] += n
        second = int(self._clock())
        buckets = self._reject_buckets
        if buckets and buckets[-1][0] == second:
            buckets[-1][1] += n
        else:
            buckets.append([second, n])
            while buckets and buckets[0][0] < second - 60:
                buckets.popleft()
        self._version += 1

    def ingest(self, kind: str, messages: Sequence[tuple[str, int]]) -> IngestReport:
        """Validate, de-duplicate, store and add a burst of messages of one kind.

        Parameters
        ----------
        kind : str
            Feedback kind (the topic the messages came from).
        messages : sequence of (str, int)
            JSON text and receive time (ns since the epoch) of each message, in
            arrival order.

        Returns
        -------
        IngestReport
            An item counts as accepted only after the store committed it.  If
            the store fails, the valid messages of the burst are rejected with
            field ``"(store)"`` and nothing of the burst is counted.
        """
        if kind not in TOPIC_FOR_KIND:
            raise ValueError(f"unknown feedback kind {kind!r}")
        config = self._config
        rejections: list[Rejection] = []
        valid: list[tuple[ParsedMessage, str, int]] = []
        for text, received_ns in messages:
            try:
                parsed = parse_message(kind, text, self.mdp, max_stars=config.max_stars)
            except MessageError as exc:
                rejections.append(Rejection.of(kind, text, exc.field, exc.reason))
                continue
            valid.append((parsed, text, int(received_ns)))
        duplicates = 0
        accepted = 0
        with self._lock:
            fresh: list[tuple[ParsedMessage, str, int]] = []
            in_burst: set[str] = set()
            for entry in valid:
                item_id = entry[0].item_id
                if item_id is not None:
                    if item_id in self._seen_ids or item_id in in_burst:
                        duplicates += 1
                        continue
                    in_burst.add(item_id)
                fresh.append(entry)
            if fresh and self.store is not None:
                try:
                    seqs = self.store.append_many(
                        [
                            (
                                kind,
                                text,
                                parsed.item_id,
                                ns,
                                encode_item(parsed.item),
                                parsed.source,
                            )
                            for parsed, text, ns in fresh
                        ]
                    )
                except (StoreError, ValueError, TypeError) as exc:
                    self._error(
                        "store", f"append failed, {len(fresh)} {kind} messages not accepted: {exc}"
                    )
                    rejections += [
                        Rejection.of(
                            kind,
                            text,
                            "(store)",
                            f"not stored, please re-send: {exc}",
                            parsed.item_id,
                        )
                        for parsed, text, _ in fresh
                    ]
                    fresh = []
                    seqs = []
                kept = []
                for entry, seq in zip(fresh, seqs):
                    if seq is None:  # already in the store (another writer); idempotent
                        duplicates += 1
                    else:
                        kept.append(entry)
                        self._last_seq = max(self._last_seq, seq)
                fresh = kept
            elif fresh:
                self._last_seq += len(fresh)
            for parsed, text, _ in fresh:
                try:
                    self._feedback.add(parsed.item)
                except FeedbackError as exc:  # parse_message guarantees this does not happen
                    rejections.append(
                        Rejection.of(kind, text, exc.field, exc.reason, parsed.item_id)
                    )
                    continue
                if parsed.item_id is not None:
                    self._seen_ids.add(parsed.item_id)
                self._unsent.append(parsed.item)
                accepted += 1
            if accepted:
                self._note_accepted()
            self._duplicates += duplicates
            self._batches += 1
            self._largest_batch = max(self._largest_batch, len(messages))
            self._count_rejections(kind, len(rejections))
            if accepted or duplicates:
                self._version += 1
        return IngestReport(accepted, duplicates, rejections)

    # ------------------------------------------------------------------ solving
    def has_work(self) -> bool:
        """Whether a slice would do something: new feedback, changed settings, or a resumable solve."""
        with self._lock:
            n = len(self._feedback)
            version = self._config_version
        if n == 0:
            return False
        return self._resumable or n != self._done_items or version != self._done_config_version

    def solve_step(self, *, force: bool = False) -> SliceOutcome | None:
        """Run one solver slice bounded by ``solve_time_budget``.

        Parameters
        ----------
        force : bool
            Solve even if nothing changed since the last converged solve (``~/solve_now``).

        Returns
        -------
        SliceOutcome or None
            None when there is nothing to do (no feedback, nothing changed, or stopping).
        """
        if self._stop.is_set():
            return None
        with self._solve_lock:
            if not force and not self.has_work():
                return None
            with self._lock:
                n_items = len(self._feedback)
                if n_items == 0:
                    return None
                snapshot = self._feedback.snapshot()
                new_items, self._unsent = self._unsent, []
                upto_seq = self._last_seq
                counts = snapshot.counts_by_kind()
                config = self._config
                config_version = self._config_version
                self._running_since = self._clock()
                self._version += 1
            state, source = self._state, self._state_source
            if state is not None and state.model != config.settings.model:
                state, source = None, "cold"  # the model changed since: a clean re-solve
            try:
                return self._run_slice(
                    snapshot,
                    new_items,
                    n_items,
                    upto_seq,
                    counts,
                    config,
                    config_version,
                    state,
                    source,
                )
            finally:
                with self._lock:
                    self._running_since = None
                    self._version += 1

    def _run_slice(
        self,
        snapshot: FeedbackSet,
        new_items: list,
        n_items: int,
        upto_seq: int,
        counts: dict[str, int],
        config: LearnerConfig,
        config_version: int,
        state: SolverState | None,
        source: str,
    ) -> SliceOutcome:
        warm = "cold" if state is None else source
        t0 = time.perf_counter()
        try:
            result, policy = self.solver.run(
                snapshot, new_items, n_items, config.settings, state, config.solve_time_budget
            )
            self._slice_seconds = time.perf_counter() - t0
        except (
            SolverProcessError
        ) as exc:  # the worker died or hung: it restarts, retry on the next tick
            return self._failure(
                None, n_items, config_version, warm, f"solver worker failed: {exc}", retry=True
            )
        except Exception as exc:
            self._state, self._state_source = (
                None,
                "cold",
            )  # e.g. a state that no longer fits: retry cold
            return self._failure(
                None, n_items, config_version, warm, f"solver raised {type(exc).__name__}: {exc}"
            )
        if result.status in (SolveStatus.INFEASIBLE, SolveStatus.NUMERICAL_ERROR):
            return self._failure(result, n_items, config_version, warm, result.message)
        theta = result.theta
        if not np.all(np.isfinite(theta)):
            return self._failure(
                result, n_items, config_version, warm, "non-finite weights; nothing published"
            )
        publish = policy is not None
        if publish and (
            policy.shape != (self.mdp.horizon, self.mdp.n_states, self.mdp.n_actions)
            or not np.all(np.isfinite(policy))
        ):
            return self._failure(
                result, n_items, config_version, warm, "non-finite policy; nothing published"
            )
        self._state, self._state_source = result.state, "previous"
        self._resumable = (
            not result.success and not self._stop.is_set()
        )  # resume even after 0 iterations
        if result.success:
            self._done_items, self._done_config_version = n_items, config_version
        self._failed = False
        self._record_slice(result, n_items, upto_seq, warm, publish, None)
        if result.success:
            self._save_checkpoint(result, counts, upto_seq, config)
        if publish:
            self._mark_published(theta, n_items)
        return SliceOutcome(
            result,
            publish,
            theta if publish else None,
            policy,
            n_items,
            None,
            self._summary(result, n_items, warm, publish),
        )

    def _failure(
        self,
        result: SolveResult | None,
        n_items: int,
        config_version: int,
        warm: str,
        reason: str,
        retry: bool = False,
    ) -> SliceOutcome:
        """Record a failed slice; unless ``retry``, it is not retried before something changes."""
        self._resumable = retry and not self._stop.is_set()
        if not retry:
            self._done_items, self._done_config_version = n_items, config_version
        self._failed = True
        self._error("solve", reason)
        self._record_slice(result, n_items, 0, warm, False, reason)
        kept = (
            "kept the last published outputs"
            if self._published_theta is not None
            else "nothing published yet"
        )
        return SliceOutcome(
            result,
            False,
            None,
            None,
            n_items,
            reason,
            f"solve failed on {n_items} items: {reason}; {kept}",
        )

    def _record_slice(
        self,
        result: SolveResult | None,
        n_items: int,
        upto_seq: int,
        warm: str,
        published: bool,
        error: str | None,
    ) -> None:
        info: dict[str, Any] = {
            "status": "EXCEPTION" if result is None else result.status.name,
            "feedback_items": n_items,
            "warm": warm != "cold",
            "warm_source": warm,
            "published": published,
            "error": error,
            "stamp": self._clock(),
        }
        if result is not None:
            conflicts = list(result.conflicts)
            info.update(
                {
                    "message": result.message,
                    "iterations": result.iterations,
                    "total_iterations": result.state.total_iterations,
                    "primal_residual": _finite(result.primal_residual),
                    "dual_residual": _finite(result.dual_residual),
                    "objective": _finite(result.objective),
                    "penalty": _finite(result.penalty),
                    "max_violation": {k: _finite(v) for k, v in result.max_violation.items()},
                    "n_conflicts": len(conflicts),
                    "conflicts": [_conflict_json(c) for c in conflicts[:MAX_LISTED_CONFLICTS]],
                    "model": result.model,
                    "noise": [_noise_json(n) for n in result.noise],
                    "seconds": round(result.seconds, 6),
                    "rho": _finite(result.rho),
                    # where the slice's time went: workspace set-up (appending the new feedback), iterations, and
                    # the whole slice as the learner saw it (worker transfer and policy included)
                    "setup_seconds": round(result.setup_seconds, 6),
                    "iteration_seconds": round(result.iteration_seconds, 6),
                    "slice_seconds": round(self._slice_seconds, 6),
                    "appended_rows": result.appended_rows,
                    "workspace_rebuilt": result.rebuilt,
                    "continued_iteration": result.continued,
                }
            )
        with self._lock:
            self._solves += 1
            if result is not None:
                self._converged += int(result.success and error is None)
            self._failures += int(error is not None)
            self._last_solve = info
            self._version += 1

    def _save_checkpoint(
        self, result: SolveResult, counts: dict[str, int], upto_seq: int, config: LearnerConfig
    ) -> None:
        if self.store is None:
            return
        s = config.settings
        meta = {
            "counts": counts,
            "n_items": sum(counts.values()),
            "mdp": self.mdp_spec,
            "saved": self._clock(),
            "settings": {
                "model": s.model,
                "l2": s.l2,
                "rho": s.rho,
                "multiplier_cap": s.multiplier_cap,
                "eps_abs": s.eps_abs,
                "eps_rel": s.eps_rel,
            },
            "objective": _finite(result.objective),
        }
        try:
            self.store.save_checkpoint(result.state.to_arrays(), meta, upto_seq)
        except (StoreError, ValueError, TypeError) as exc:
            self._error("checkpoint", f"saving the solver checkpoint failed: {exc}")

    def _mark_published(self, theta: np.ndarray, n_items: int) -> None:
        with self._lock:
            self._published_theta = np.array(theta, dtype=np.float64)
            self._published = {
                "count": self._published["count"] + 1,
                "feedback_items": n_items,
                "stamp": self._clock(),
            }
            log = self._accept_log
            while log and log[0][0] <= n_items:
                log.popleft()
            self._version += 1

    def _note_accepted(self) -> None:
        """Log the acceptance time of the items accepted so far (under ``_lock``)."""
        total = len(self._feedback)
        log = self._accept_log
        if not total or (log and log[-1][0] >= total):
            return
        log.append((total, self._clock()))
        if (
            len(log) > _MAX_ACCEPT_LOG
        ):  # merge neighbours, keeping the older time: the lag can only be overstated
            merged = list(log)
            log.clear()
            log.extend(
                (merged[i + 1][0] if i + 1 < len(merged) else merged[i][0], merged[i][1])
                for i in range(0, len(merged), 2)
            )

    def _lag(self, accepted: int) -> dict[str, Any]:
        """How far the published weights trail the accepted feedback (under ``_lock``)."""
        items = max(accepted - int(self._published["feedback_items"]), 0)
        since = self._accept_log[0][1] if items and self._accept_log else None
        seconds = max(self._clock() - since, 0.0) if since is not None else 0.0
        threshold = LAG_WARN_PERIODS * self._config.solve_period
        return {
            "items": items,
            "seconds": round(seconds, 3),
            "warn_after_seconds": threshold,
            "warn": bool(items and seconds > threshold),
        }

    def _error(self, where: str, message: str) -> None:
        self._last_error = {"where": where, "message": message, "stamp": self._clock()}
        self._version += 1

    @staticmethod
    def _summary(result: SolveResult, n_items: int, warm: str, published: bool) -> str:
        what = {
            SolveStatus.CONVERGED: "converged",
            SolveStatus.TIME_LIMIT: "time budget used up",
            SolveStatus.ITERATION_LIMIT: "stopped",
        }.get(result.status, result.status.name.lower())
        text = (
            f"{what} after {result.iterations} ADMM iterations ({result.seconds:.3f} s, {warm} start) "
            f"on {n_items} items; primal {result.primal_residual:.3g}, dual {result.dual_residual:.3g}"
        )
        if result.conflicts:
            text += f"; {len(result.conflicts)} conflicting items"
        text += "; published" if published else "; nothing new to publish"
        if result.resumable:
            text += "; continuing on the next tick"
        return text

    # ------------------------------------------------------------------ reporting
    def rejected_recently(self, window: float) -> int:
        """Messages rejected during the last ``window`` seconds (1 s resolution, at most 60 s)."""
        since = int(self._clock() - window)
        with self._lock:
            return sum(n for second, n in self._reject_buckets if second >= since)

    def status(self) -> dict[str, Any]:
        """The ``learner_status`` report (JSON-serialisable, no NaN/inf)."""
        with self._lock:
            counts = self._feedback.counts_by_kind()
            config = self._config
            s = config.settings
            reload = self._reload
            out: dict[str, Any] = {
                "stamp": self._clock(),
                "uptime": round(self._clock() - self._started, 3),
                "mdp": {
                    "spec": self.mdp_spec,
                    "n_states": self.mdp.n_states,
                    "n_actions": self.mdp.n_actions,
                    "n_features": self.mdp.n_features,
                    "horizon": self.mdp.horizon,
                },
                "counts": counts,
                "accepted": sum(counts.values()),
                "rejected": sum(self._rejected.values()),
                "rejected_by_kind": dict(self._rejected),
                "duplicates": self._duplicates,
                "ingest": {"batches": self._batches, "largest_batch": self._largest_batch},
                "store": None
                if self.store is None
                else {
                    "path": str(self.store.path),
                    "last_seq": self._last_seq,
                    "reloaded": reload.items if reload else 0,
                    "reload_skipped": reload.skipped if reload else 0,
                    "reload_seconds": round(reload.seconds, 3) if reload else 0.0,
                    "checkpoint": reload.checkpoint if reload else "none",
                },
                "solver": {
                    "backend": "process" if isinstance(self.solver, ProcessSolver) else "thread",
                    "running": self._running_since is not None,
                    "running_for": (
                        None
                        if self._running_since is None
                        else round(self._clock() - self._running_since, 3)
                    ),
                    "solves": self._solves,
                    "converged": self._converged,
                    "failures": self._failures,
                    "total_iterations": self._state.total_iterations
                    if self._state is not None
                    else 0,
                    "state": self._state_source if self._state is not None else "cold",
                    "settings": {
                        "model": s.model,
                        "l2": s.l2,
                        "rho": s.rho,
                        "multiplier_cap": s.multiplier_cap,
                        "eps_abs": s.eps_abs,
                        "eps_rel": s.eps_rel,
                        "solve_time_budget": config.solve_time_budget,
                        "max_stars": config.max_stars,
                    },
                },
                "last_solve": self._last_solve,
                "published": dict(self._published),
                "lag": self._lag(sum(counts.values())),
                "last_error": self._last_error,
            }
        return out

    def health(self) -> tuple[str, str, dict[str, Any]]:
        """``(level, message, key values)`` for ``/diagnostics``.

        ERROR when the last solve failed or the store failed since the last
        good solve; WARN when there is no feedback yet, the published weights
        lag the accepted feedback by more than :data:`LAG_WARN_PERIODS` solve
        periods, conflicts are reported or messages were rejected in the last
        10 s; OK otherwise.
        """
        st = self.status()
        last = st["last_solve"] or {}
        err = st["last_error"]
        values: dict[str, Any] = {
            "accepted": st["accepted"],
            "rejected": st["rejected"],
            "duplicates": st["duplicates"],
        }
        values.update({f"count.{k}": v for k, v in st["counts"].items()})
        values.update(
            {
                "solves": st["solver"]["solves"],
                "converged": st["solver"]["converged"],
                "failures": st["solver"]["failures"],
                "solver_running": st["solver"]["running"],
                "last_status": last.get("status", "none"),
                "iterations": last.get("iterations", 0),
                "total_iterations": st["solver"]["total_iterations"],
                "primal_residual": last.get("primal_residual"),
                "dual_residual": last.get("dual_residual"),
                "conflicts": last.get("n_conflicts", 0),
                "solve_seconds": last.get("seconds", 0.0),
                "warm": last.get("warm", False),
                "published": st["published"]["count"],
                "published_items": st["published"]["feedback_items"],
                "lag_items": st["lag"]["items"],
                "lag_seconds": st["lag"]["seconds"],
                "setup_seconds": last.get("setup_seconds", 0.0),
                "iteration_seconds": last.get("iteration_seconds", 0.0),
                "last_error": err["message"] if err else "",
            }
        )
        for kind, v in (last.get("max_violation") or {}).items():
            values[f"max_violation.{kind}"] = v
        values["model"] = st["solver"]["settings"]["model"]
        for est in last.get("noise") or []:
            where = f"noise.{est['kind']}[{est['source']}]"
            for key in ("rationality", "error_rate", "noise_scale"):
                if est.get(key) is not None:
                    values[f"{where}.{key}"] = est[key]
        if st["store"] is not None:
            values["store_items"] = st["store"]["last_seq"]
            values["store_path"] = st["store"]["path"]
        recent = self.rejected_recently(10.0)
        if self._failed:
            return (
                "ERROR",
                f"last solve failed: {last.get('error') or last.get('message')}",
                values,
            )
        if (
            err is not None
            and err["where"] == "store"
            and err["stamp"] >= (last.get("stamp") or 0)
        ):
            return "ERROR", f"store: {err['message']}", values
        if st["accepted"] == 0:
            return "WARN", "waiting for feedback", values
        lag = st["lag"]
        if lag["warn"]:
            return (
                "WARN",
                (
                    f"learner falling behind: the weights lag the accepted feedback by {lag['items']} items "
                    f"and {lag['seconds']:.1f} s (more than {LAG_WARN_PERIODS:g} solve periods)"
                ),
                values,
            )
        if last.get("n_conflicts") and last.get("model") != "likelihood":
            # a noise model expects some wrong answers: under it conflicts are listed for review, not a warning
            return (
                "WARN",
                f"{last['n_conflicts']} conflicting feedback items (multipliers at the cap)",
                values,
            )
        if recent:
            return "WARN", f"{recent} messages rejected in the last 10 s", values
        state = (
            "converged"
            if last.get("status") == "CONVERGED"
            else (last.get("status") or "no solve yet").lower()
        )
        surprising = (
            f"; {last['n_conflicts']} surprising answers" if last.get("n_conflicts") else ""
        )
        return (
            "OK",
            f"learning from {st['accepted']} items; last solve {state}{surprising}",
            values,
        )

    def close(self, timeout: float = 5.0) -> None:
        """Stop solving, shut the solver down and close the store (idempotent)."""
        self.request_stop()
        self.solver.close(timeout)
        if self.store is not None:
            self.store.close()


# ----------------------------------------------------------------------------- the node
def _make_node_class() -> type:
    """Define :class:`LearnerNode` lazily so :class:`LearnerCore` imports without rclpy."""
    from diagnostic_msgs.msg import DiagnosticArray
    from rcl_interfaces.msg import (
        FloatingPointRange,
        IntegerRange,
        ParameterDescriptor,
        SetParametersResult,
    )
    from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
    from rclpy.exceptions import InvalidHandle
    from rclpy.node import Node
    from rclpy.serialization import serialize_message
    from std_msgs.msg import Float64MultiArray, String
    from std_srvs.srv import Trigger

    from .io.bag import BagWriter, TopicInfo
    from .ros_conversions import (
        DIAGNOSTICS_QOS,
        EVENT_QOS,
        FEEDBACK_QOS,
        FEEDBACK_QUEUE_DEPTH,
        LATCHED_QOS,
        array_to_multiarray,
        diagnostic_array,
        diagnostic_status,
        string_from_cdr,
        take_pending,
    )

    def _double(description: str, low: float, high: float, extra: str = "") -> ParameterDescriptor:
        return ParameterDescriptor(
            description=description,
            additional_constraints=extra
            or f"a number in [{low:g}, {high:g}] (integers are accepted)",
            floating_point_range=[FloatingPointRange(from_value=low, to_value=high)],
            dynamic_typing=True,
        )

    # name -> (default, descriptor, kind for validation)
    specs: dict[str, tuple[Any, ParameterDescriptor, str]] = {
        "mdp": (
            "gridworld:8",
            ParameterDescriptor(
                description="World model: 'gridworld:N' (the paper's N x N gridworld) or the path of an MDP .npz file",
                additional_constraints="read-only after start",
                read_only=True,
            ),
            "string",
        ),
        "solve_period": (
            1.0,
            _double(
                "Seconds between solver ticks (one time-bounded slice per tick)", 0.01, 3600.0
            ),
            "double",
        ),
        "solve_time_budget": (
            0.5,
            _double(
                "Seconds one solver slice may take; an unfinished solve resumes "
                "warm on the next tick",
                0.001,
                600.0,
            ),
            "double",
        ),
        "model": (
            DEFAULT_MODEL,
            ParameterDescriptor(
                description="Learning model: 'likelihood' (probabilistic feedback model with learned operator noise) "
                "or 'constraints' (the paper's hard constraints, solved by ADMM); a change re-solves "
                "from scratch",
                additional_constraints="one of: " + ", ".join(MODELS),
            ),
            "string",
        ),
        "l2": (
            -1.0,
            _double(
                "Weight of the l2/2 |theta|^2 regulariser (the likelihood model's prior precision); "
                "negative = the model's default (constraints 0.01, likelihood 0.001)",
                -1.0,
                1e6,
                "a number in [0, 1e6], or negative for the model's default",
            ),
            "double",
        ),
        "rho": (
            SolverSettings().rho,
            _double("Initial ADMM penalty (adapted during the solve)", 1e-6, 1e6),
            "double",
        ),
        "multiplier_cap": (
            10.0,
            _double(
                "Cap C on the constraint multipliers: a finite C fits contradictory feedback with an exact L1 "
                "penalty and reports items at the cap as conflicts; 0 or negative = no cap (hard constraints)",
                -1e12,
                1e12,
                "any number; <= 0 means hard constraints",
            ),
            "double",
        ),
        "eps_abs": (1e-4, _double("Absolute tolerance on the KKT residuals", 0.0, 1.0), "double"),
        "eps_rel": (1e-4, _double("Relative tolerance on the KKT residuals", 0.0, 1.0), "double"),
        "max_stars": (
            10,
            ParameterDescriptor(
                description="Highest accepted star rating (the lowest is 1)",
                integer_range=[IntegerRange(from_value=1, to_value=1000, step=1)],
            ),
            "integer",
        ),
        "store_path": (
            "default",
            ParameterDescriptor(
                description="SQLite feedback store; 'default' = $XDG_DATA_HOME/feedback_irl_ros/feedback.sqlite3, "
                "'' or 'none' = no store (nothing survives a restart)",
                additional_constraints="read-only after start",
                read_only=True,
            ),
            "string",
        ),
        "solver_process": (
            True,
            ParameterDescriptor(
                description="Run the solver in a worker process (true: ingestion never competes with the solver for "
                "the Python GIL) or in a thread of the node (false)",
                additional_constraints="read-only after start",
                read_only=True,
            ),
            "bool",
        ),
        "record_path": (
            "",
            ParameterDescriptor(
                description="rosbag2 (MCAP) directory to record inputs and outputs into; '' = no recording. "
                "An existing directory is not overwritten: a numbered sibling is used",
                additional_constraints="read-only after start",
                read_only=True,
            ),
            "string",
        ),
    }
    solver_keys = ("l2", "rho", "multiplier_cap", "eps_abs", "eps_rel")
    # the parameters that make up the LearnerConfig (numbers, and the model)
    config_keys = [k for k in specs if specs[k][2] in ("double", "integer")] + ["model"]

    class LearnerNode(Node):
        """ROS 2 adapter of :class:`LearnerCore` (see the module docstring for the interface).

        Parameters
        ----------
        node_name : str
        **kwargs
            Passed to :class:`rclpy.node.Node` (``context``, ``namespace``, ``parameter_overrides`` ...).

        Raises
        ------
        StartupError
            Bad MDP, store for another MDP, corrupt or unusable store, bad parameter value.
        """

        def __init__(self, node_name: str = NODE_NAME, **kwargs: Any) -> None:
            super().__init__(node_name, **kwargs)
            self._closed = False
            self._busy_count = 0
            self._busy_cond = threading.Condition()
            self._bag: BagWriter | None = None
            self._record_dir: Path | None = None
            self._last_status_version = -1
            self._warn_next = 0.0
            self._warn_suppressed = 0
            self.add_on_set_parameters_callback(self._validate_parameters)
            try:
                for name, (default, descriptor, _) in specs.items():
                    self.declare_parameter(name, default, descriptor)
            except Exception as exc:  # InvalidParameterValueException & co carry the reason
                raise StartupError(f"invalid parameter: {exc}") from None
            self._core = self._build_core()
            try:
                self._groups = {
                    "ingest": MutuallyExclusiveCallbackGroup(),
                    "solver": MutuallyExclusiveCallbackGroup(),
                    "housekeeping": MutuallyExclusiveCallbackGroup(),
                }
                self._topics = {
                    name: self.resolve_topic_name(name)
                    for name in [
                        *TOPIC_FOR_KIND.values(),
                        "reward_weights",
                        "policy",
                        "learner_status",
                        "feedback/rejected",
                        "/diagnostics",
                    ]
                }
                self._pub = {
                    "reward_weights": self.create_publisher(
                        Float64MultiArray, "reward_weights", LATCHED_QOS
                    ),
                    "policy": self.create_publisher(Float64MultiArray, "policy", LATCHED_QOS),
                    "learner_status": self.create_publisher(String, "learner_status", LATCHED_QOS),
                    "feedback/rejected": self.create_publisher(
                        String, "feedback/rejected", EVENT_QOS
                    ),
                    "/diagnostics": self.create_publisher(
                        DiagnosticArray, "/diagnostics", DIAGNOSTICS_QOS
                    ),
                }
                self._start_recording()
                self._subs: dict[str, Any] = {}
                for kind, topic in TOPIC_FOR_KIND.items():
                    self._subs[kind] = self.create_subscription(
                        String,
                        topic,
                        self._feedback_callback(kind),
                        FEEDBACK_QOS,
                        callback_group=self._groups["ingest"],
                        raw=True,
                    )
                self._solve_timer = self.create_timer(
                    self._param("solve_period"),
                    self._on_solve_tick,
                    callback_group=self._groups["solver"],
                )
                self._solve_srv = self.create_service(
                    Trigger,
                    "~/solve_now",
                    self._on_solve_now,
                    callback_group=self._groups["solver"],
                )
                self._status_timer = self.create_timer(
                    0.25, self._on_status_tick, callback_group=self._groups["housekeeping"]
                )
                self._diag_timer = self.create_timer(
                    1.0, self._on_diagnostics_tick, callback_group=self._groups["housekeeping"]
                )
                self.add_post_set_parameters_callback(self._apply_parameters)
                outputs = self._core.checkpoint_outputs()
                if outputs is not None:
                    self._publish_outputs(*outputs)
                self._publish_status(force=True)
                self.get_logger().info(
                    f"learning on {self._core.mdp_spec} (S={self._core.mdp.n_states}, A={self._core.mdp.n_actions}, "
                    f"K={self._core.mdp.n_features}, T={self._core.mdp.horizon}); "
                    f"store: {self._core.store.path if self._core.store else 'none'}; "
                    f"recording: {self._record_dir or 'off'}"
                )
            except BaseException:
                self.close(timeout=2.0)  # the solver worker, the bag and the store
                raise

        # ---------------------------------------------------------------- construction
        def _param(self, name: str) -> Any:
            return self.get_parameter(name).value

        def _config_from(self, values: Mapping[str, Any]) -> LearnerConfig:
            settings = LearnerConfig.solver_settings(
                **{k: float(values[k]) for k in solver_keys}, model=str(values["model"])
            )
            return LearnerConfig(
                settings=settings,
                solve_time_budget=float(values["solve_time_budget"]),
                max_stars=int(values["max_stars"]),
                solve_period=float(values["solve_period"]),
            )

        def _build_core(self) -> LearnerCore:
            spec = str(self._param("mdp"))
            mdp = mdp_from_spec(spec)
            config = self._config_from({k: self._param(k) for k in config_keys})
            path = resolve_store_path(self._param("store_path"))
            store = None
            if path is not None:
                try:
                    store = FeedbackStore(path, MDPSignature.from_mdp(mdp))
                except StoreMismatchError as exc:
                    raise StartupError(f"refusing the feedback store: {exc}") from None
                except StoreCorruptError as exc:
                    raise StartupError(f"corrupt feedback store: {exc}") from None
                except StoreError as exc:
                    raise StartupError(f"cannot open the feedback store: {exc}") from None
            try:
                solver = (
                    ProcessSolver(mdp)
                    if bool(self._param("solver_process"))
                    else InlineSolver(mdp)
                )
            except Exception as exc:
                if store is not None:
                    store.close()
                raise StartupError(
                    f"cannot start the solver worker process: {exc} "
                    "(set solver_process:=false to solve in a thread)"
                ) from None
            core = LearnerCore(mdp, config, store=store, mdp_spec=spec, solver=solver)
            if store is not None:
                try:
                    report = core.reload()
                except StoreError as exc:
                    core.close()
                    raise StartupError(f"cannot read the feedback store: {exc}") from None
                self.get_logger().info(
                    f"reloaded {report.items} stored items {report.counts} from {store.path} in "
                    f"{report.seconds:.2f} s; checkpoint: {report.checkpoint}"
                    + (
                        f"; {report.skipped} stored items no longer parse and were skipped"
                        if report.skipped
                        else ""
                    )
                )
            return core

        def _start_recording(self) -> None:
            value = str(self._param("record_path")).strip()
            if value in _NO_STORE:
                return
            base = Path(value).expanduser()
            directory, n = base, 0
            while directory.exists():
                n += 1
                directory = base.with_name(f"{base.name}_{n}")
            if directory != base:
                self.get_logger().warn(f"{base} exists; recording into {directory} instead")
            try:
                bag = BagWriter(
                    directory,
                    flush_interval_s=None,
                    custom_data={"recorded_by": self.get_fully_qualified_name()},
                )
            except (OSError, ValueError, RuntimeError) as exc:
                raise StartupError(f"cannot record into {directory}: {exc}") from None
            latched = {"reward_weights", "policy", "learner_status"}
            for key, name in self._topics.items():
                if key in TOPIC_FOR_KIND.values():
                    info = TopicInfo(
                        name, "std_msgs/msg/String", "reliable_volatile", FEEDBACK_QUEUE_DEPTH
                    )
                elif key in ("reward_weights", "policy"):
                    info = TopicInfo(name, "std_msgs/msg/Float64MultiArray", "latched")
                elif key == "/diagnostics":
                    info = TopicInfo(
                        name, "diagnostic_msgs/msg/DiagnosticArray", "reliable_volatile"
                    )
                else:
                    info = TopicInfo(
                        name,
                        "std_msgs/msg/String",
                        "latched" if key in latched else "reliable_volatile",
                        None if key in latched else 1000,
                    )
                bag.add_topic(info)
            self._bag, self._record_dir = bag, directory

        # ---------------------------------------------------------------- parameters
        def _validate_parameters(self, params: list) -> Any:
            """On-set callback: type, range and cross-field checks; refuse with a reason."""
            pending: dict[str, Any] = {}
            for p in params:
                spec = specs.get(p.name)
                if spec is None:
                    continue
                kind = spec[2]
                value = p.value
                if kind == "double":
                    if isinstance(value, bool) or not isinstance(value, (int, float)):
                        return SetParametersResult(
                            successful=False, reason=f"{p.name}: must be a number, got {value!r}"
                        )
                    rng = spec[1].floating_point_range[0]
                    if not (
                        math.isfinite(float(value))
                        and rng.from_value <= float(value) <= rng.to_value
                    ):
                        return SetParametersResult(
                            successful=False,
                            reason=(
                                f"{p.name}: must be in [{rng.from_value:g}, {rng.to_value:g}], got {value!r}"
                            ),
                        )
                elif kind == "integer":
                    if isinstance(value, bool) or not isinstance(value, int):
                        return SetParametersResult(
                            successful=False, reason=f"{p.name}: must be an integer, got {value!r}"
                        )
                elif kind == "bool" and not isinstance(value, bool):
                    return SetParametersResult(
                        successful=False, reason=f"{p.name}: must be a boolean, got {value!r}"
                    )
                elif kind == "string" and not isinstance(value, str):
                    return SetParametersResult(
                        successful=False, reason=f"{p.name}: must be a string, got {value!r}"
                    )
                pending[p.name] = value
            if any(k in pending for k in config_keys):
                merged = {}
                for k in config_keys:
                    if k in pending:
                        merged[k] = pending[k]
                    elif self.has_parameter(k):
                        merged[k] = self.get_parameter(k).value
                    else:
                        merged[k] = specs[k][0]
                try:
                    self._config_from(merged)
                except ValueError as exc:
                    return SetParametersResult(successful=False, reason=str(exc))
            return SetParametersResult(successful=True)

        def _apply_parameters(self, params: list) -> None:
            """Post-set callback: hand the new values to the core and the timer."""
            names = {p.name for p in params}
            try:
                if names & set(config_keys):
                    self._core.configure(
                        self._config_from({k: self._param(k) for k in config_keys})
                    )
                if "solve_period" in names:
                    self._solve_timer.timer_period_ns = int(
                        float(self._param("solve_period")) * 1e9
                    )
                self.get_logger().info(
                    "parameters changed: " + ", ".join(f"{p.name}={p.value!r}" for p in params)
                )
            except Exception as exc:
                self.get_logger().error(f"applying parameters failed: {exc}")

        # ---------------------------------------------------------------- callbacks
        @contextlib.contextmanager
        def _busy(self) -> Iterator[bool]:
            with self._busy_cond:
                if self._closed:
                    yield False
                    return
                self._busy_count += 1
            try:
                yield True
            finally:
                with self._busy_cond:
                    self._busy_count -= 1
                    self._busy_cond.notify_all()

        def _feedback_callback(self, kind: str) -> Callable[[bytes, Any], None]:
            def on_feedback(raw: bytes, info: Any) -> None:
                with self._busy() as ok:
                    if not ok:
                        return
                    try:
                        batch = [(raw, info)] + take_pending(self._subs[kind], MAX_BATCH - 1)
                        self._ingest(kind, batch)
                    except InvalidHandle:
                        pass
                    except Exception as exc:
                        self.get_logger().error(
                            f"ingesting {kind} feedback failed: {type(exc).__name__}: {exc}"
                        )

            return on_feedback

        def _ingest(self, kind: str, batch: list) -> None:
            topic = self._topics[TOPIC_FOR_KIND[kind]]
            messages: list[tuple[str, int]] = []
            rejections: list[Rejection] = []
            for raw, info in batch:
                received = _received_ns(info)
                self._record(topic, received, raw)
                try:
                    messages.append((string_from_cdr(raw), received))
                except ValueError as exc:
                    rejections.append(
                        self._core.reject(kind, repr(bytes(raw)[:200]), "(root)", str(exc))
                    )
            report = self._core.ingest(kind, messages)
            for rejection in rejections + report.rejections:
                self._publish(
                    "feedback/rejected", String(data=json.dumps(rejection.as_dict(topic)))
                )
                self._warn_rejection(topic, rejection)

        def _warn_rejection(self, topic: str, rejection: Rejection) -> None:
            now = time.monotonic()
            if now < self._warn_next:
                self._warn_suppressed += 1
                return
            more = (
                f" (+{self._warn_suppressed} more rejected since the last warning)"
                if self._warn_suppressed
                else ""
            )
            self._warn_suppressed = 0
            self._warn_next = now + 1.0
            ident = f" id={rejection.item_id!r}" if rejection.item_id else ""
            self.get_logger().warn(
                f"rejected a message on {topic}{ident}: {rejection.field}: {rejection.reason}{more}"
            )

        def _on_solve_tick(self) -> None:
            with self._busy() as ok:
                if ok:
                    self._solve(force=False)

        def _on_solve_now(self, request: Any, response: Any) -> Any:
            with self._busy() as ok:
                if not ok:
                    response.success, response.message = False, "shutting down"
                    return response
                outcome = self._solve(force=True)
                if outcome is None:
                    response.success = False
                    response.message = (
                        "no feedback yet: nothing to solve"
                        if self._core.n_items == 0
                        else "not solved: the learner is shutting down"
                    )
                else:
                    response.success = outcome.error is None
                    response.message = outcome.summary
            return response

        def _solve(self, force: bool) -> SliceOutcome | None:
            try:
                outcome = self._core.solve_step(force=force)
            except Exception as exc:
                self.get_logger().error(f"solver tick failed: {type(exc).__name__}: {exc}")
                return None
            if outcome is None:
                return None
            if outcome.publish and outcome.theta is not None and outcome.policy is not None:
                self._publish_outputs(outcome.theta, outcome.policy)
            if outcome.error is not None:
                self.get_logger().error(outcome.summary, throttle_duration_sec=5.0)
            elif outcome.converged:
                self.get_logger().info(outcome.summary, throttle_duration_sec=2.0)
            else:
                self.get_logger().debug(outcome.summary)
            self._publish_status(force=True)
            return outcome

        def _on_status_tick(self) -> None:
            with self._busy() as ok:
                if ok:
                    self._publish_status(force=False)

        def _on_diagnostics_tick(self) -> None:
            with self._busy() as ok:
                if not ok:
                    return
                try:
                    level, message, values = self._core.health()
                    if self._bag is not None:
                        values["recorded_messages"] = self._bag.message_count
                    status = diagnostic_status(
                        level,
                        f"{self.get_name()}: feedback learner",
                        message,
                        self.get_fully_qualified_name(),
                        values,
                    )
                    self._publish("/diagnostics", diagnostic_array([status], time.time_ns()))
                    if self._bag is not None:
                        self._bag.flush()
                except Exception as exc:
                    self.get_logger().error(
                        f"diagnostics/bag flush failed: {exc}", throttle_duration_sec=10.0
                    )

        # ---------------------------------------------------------------- publishing
        def _record(self, topic: str, stamp_ns: int, cdr: bytes) -> None:
            bag = self._bag
            if bag is None:
                return
            try:
                bag.write(topic, stamp_ns, cdr)
            except Exception as exc:
                self.get_logger().error(f"recording stopped: {exc}")
                self._bag = None

        def _publish(self, key: str, msg: Any) -> None:
            try:
                self._pub[key].publish(msg)
            except Exception as exc:
                if self.context.ok():
                    self.get_logger().error(
                        f"publishing on {self._topics[key]} failed: {exc}",
                        throttle_duration_sec=5.0,
                    )
                return
            if self._bag is not None:
                self._record(self._topics[key], time.time_ns(), serialize_message(msg))

        def _publish_outputs(self, theta: np.ndarray, policy: np.ndarray) -> None:
            if not (np.all(np.isfinite(theta)) and np.all(np.isfinite(policy))):
                self.get_logger().error("refusing to publish non-finite weights or policy")
                return
            self._publish("reward_weights", array_to_multiarray(theta, ("feature",)))
            self._publish("policy", array_to_multiarray(policy, ("t", "s", "a")))

        def _publish_status(self, force: bool) -> None:
            version = self._core.version
            if not force and version == self._last_status_version:
                return
            self._last_status_version = version
            status = self._core.status()
            status["node"] = self.get_fully_qualified_name()
            status["recording"] = (
                None
                if self._record_dir is None
                else {
                    "path": str(self._record_dir),
                    "messages": self._bag.message_count if self._bag else None,
                }
            )
            self._publish("learner_status", String(data=json.dumps(status, allow_nan=False)))

        # ---------------------------------------------------------------- lifecycle
        @property
        def core(self) -> LearnerCore:
            """The wrapped :class:`LearnerCore`."""
            return self._core

        def close(self, timeout: float = 5.0) -> bool:
            """Stop solving, wait for running callbacks, close the bag and the store (idempotent).

            Call once the executor no longer dispatches callbacks (spinning stopped) and before
            ``destroy_node()``; callbacks that still start afterwards return at once.

            Returns
            -------
            bool
                False when callbacks were still running after ``timeout`` seconds.
            """
            self._core.request_stop()
            deadline = time.monotonic() + timeout
            with self._busy_cond:
                self._closed = True
                while self._busy_count and time.monotonic() < deadline:
                    self._busy_cond.wait(timeout=max(0.0, deadline - time.monotonic()))
                idle = self._busy_count == 0
            if self._bag is not None:
                try:
                    self._bag.close()
                except Exception as exc:
                    self.get_logger().error(f"closing the bag failed: {exc}")
                self._bag = None
            self._core.close(timeout=max(1.0, deadline - time.monotonic()))
            return idle

    return LearnerNode


def _received_ns(info: Any) -> int:
    """Receive time from rmw message info (ns since the epoch), else now."""
    if isinstance(info, Mapping):
        stamp = info.get("received_timestamp") or info.get("source_timestamp")
        if isinstance(stamp, int) and stamp > 0:
            return stamp
    return time.time_ns()


_NODE_CLASS: type | None = None


def node_class() -> type:
    """The :class:`LearnerNode` class (defined on first use, so the core imports without rclpy)."""
    global _NODE_CLASS
    if _NODE_CLASS is None:
        _NODE_CLASS = _make_node_class()
    return _NODE_CLASS


def __getattr__(name: str) -> Any:
    """``from feedback_irl_ros.learner_node import LearnerNode`` builds the class on first access."""
    if name == "LearnerNode":
        return node_class()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


# ----------------------------------------------------------------------------- entry point
_USAGE = """usage: learner [-h] [--ros-args ...]

Feedback IRL learner node '{name}'.  Configure it with ROS parameters, e.g.

  learner --ros-args -p mdp:=gridworld:8 -p store_path:=/tmp/feedback.sqlite3 -p record_path:=/tmp/bag

Exit status: 0 after a clean shutdown (SIGINT/SIGTERM), 2 when it cannot start
(bad parameter, MDP, or a store that is corrupt or was written for another MDP), 1 on an unexpected error.
"""


def main(argv: list[str] | None = None) -> int:
    """Run the learner node until SIGINT/SIGTERM.

    Parameters
    ----------
    argv : list of str, optional
        Arguments after the program name (``--ros-args ...`` included); default ``sys.argv[1:]``.

    Returns
    -------
    int
        Exit status (see ``--help``).
    """
    from rclpy.executors import MultiThreadedExecutor

    return run_node(
        "learner",
        list(sys.argv[1:] if argv is None else argv),
        _USAGE.format(name=NODE_NAME),
        lambda: MultiThreadedExecutor(num_threads=4),
        lambda: node_class()(),
        _shutdown,
    )


def _shutdown(node: Any, executor: Any) -> None:
    """Ordered teardown, once the main thread has stopped spinning (see :mod:`.node_main`).

    1. ``node.close()``: the solver is asked to stop, every callback becomes a no-op
       (ingestion stops), the running ones are awaited, the solver worker is joined
       and the bag and the store are closed;
    2. the executor's thread pool runs what was dispatched before spinning stopped
       (each such callback returns at once) and its threads end: rclpy's
       ``MultiThreadedExecutor.shutdown`` waits only for callbacks that have started,
       and one starting after it would trigger a destroyed guard condition;
    3. ``executor.shutdown()``: nothing is in flight any more, so its guard
       conditions are destroyed while nothing uses them;
    4. ``destroy_node()``; ``run_node`` then shuts the context down.
    """
    if node is not None and not node.close(timeout=10.0):
        print("learner: callbacks still running at shutdown", file=sys.stderr)
    pool = getattr(
        executor, "_executor", None
    )  # the MultiThreadedExecutor's ThreadPoolExecutor (no public accessor)
    if pool is not None:
        pool.shutdown(wait=True)
    if executor is not None:
        executor.shutdown(timeout_sec=5.0)
    if node is not None:
        node.destroy_node()


if __name__ == "__main__":
    sys.exit(main())
