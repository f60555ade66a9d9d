"""The learner without ROS: feedback in, reward weights, policy and status out.

:class:`LearnerCore` owns the world model, the append-only
:class:`~feedback_irl_ros.core.FeedbackSet`, the durable
:class:`~feedback_irl_ros.io.store.FeedbackStore` and the warm-started solver
state.  :meth:`LearnerCore.ingest` validates a burst of JSON messages, drops
already-seen ids, commits the fresh ones to the store in one transaction and
only then counts them; :meth:`LearnerCore.solve_step` runs one time-bounded
slice on a snapshot of the feedback (appends go on meanwhile) on a solver
backend (:mod:`.backends`) and says whether its result may be published
(:func:`~.reports.publishable`); :meth:`LearnerCore.reload` replays the store
after a restart (:mod:`.reload`); :meth:`LearnerCore.status` and
:meth:`LearnerCore.health` report (:mod:`.status`).

A slice that fails (``INFEASIBLE``, ``NUMERICAL_ERROR`` or an exception) keeps
the last published outputs and the last good solver state, and is reported in
the status; it is retried when new feedback arrives, a solver parameter
changes or a solve is forced.  The ROS node (:mod:`feedback_irl_ros.nodes.learner_node`)
only moves messages between DDS and this class.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np

from ..core.feedback import KINDS, FeedbackError, FeedbackSet
from ..core.maxent import policy_for_reward
from ..core.mdp import MDP
from ..core.queries import SuggestionSettings
from ..core.solvers import SolveResult, SolverState, SolveStatus
from ..io.forget import ForgetRequest
from ..io.messages import TOPIC_FOR_KIND
from ..io.schemas import get_validator
from ..io.signing import SignaturePolicy
from ..io.store import FeedbackStore, StoreError
from . import status as reporting
from .acceptance_log import AcceptanceLog
from .backends import InlineSolver, ProcessSolver, SolverBackend, SolverProcessError
from .config import LearnerConfig
from .intake import MessageIntake, commit_burst, unseen
from .item_positions import ItemPositions
from .queries import QueryBook
from .reload import checkpoint_state, load_checkpoint, preview_checkpoint, replay_store
from .reports import ForgetReport, IngestReport, Rejection, ReloadReport, SliceOutcome
from .status import LAG_WARN_PERIODS, finite
from .tallies import ForgetTally, IngestTally
from .worker import Removal

__all__ = ["MAX_BATCH", "LearnerCore"]

#: Most messages one burst should hold (the node drains at most this many into one store transaction).
MAX_BATCH = 2000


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
    signatures : SignaturePolicy, optional
        Which signatures a message must carry (:mod:`feedback_irl_ros.io.signing`); default: none
        required, none checked.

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
        solver: SolverBackend | None = None,
        clock: Callable[[], float] = time.time,
        signatures: SignaturePolicy | None = None,
    ) -> None:
        self.mdp = mdp
        self.signatures = signatures if signatures is not None else SignaturePolicy(None, False)
        self._intake = MessageIntake(mdp, self.signatures)
        self.mdp_spec = mdp_spec
        self.store = store
        self.solver: SolverBackend = solver if solver is not None else InlineSolver(mdp)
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
        self._unsent: list = []  # items appended (and Removals) since the last slice, for a replica
        # per kind, in feedback order: each item's store position (a forget maps the store's to rows)
        # and receive time (ns; a learner without a store selects by it itself)
        self._positions = ItemPositions()
        self._forgets = ForgetTally()
        self._seen_ids: set[str] = set()
        self._last_seq = 0
        self._tally = IngestTally()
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
        self._published: dict[str, Any] = {"count": 0, "feedback_items": 0, "stamp": None}
        self._published_theta: np.ndarray | None = None
        # the acceptance time of the oldest item no published weights include
        self._accepted_at = AcceptanceLog()
        self._checkpoint_items = 0
        self._saved_upto: int | None = None  # the store position of the last checkpoint saved
        self._checkpoint_published = False  # handed to reload's on_checkpoint
        self._slice_seconds = 0.0
        self.queries = QueryBook(
            mdp,
            process=isinstance(self.solver, ProcessSolver),
            eager=self._config.query_count > 0 and self._config.settings.model == "likelihood",
        )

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
    def reload(
        self, on_checkpoint: Callable[[np.ndarray, np.ndarray], None] | None = None
    ) -> ReloadReport:
        """Replay the store into the feedback set and restore the solver checkpoint.

        ``on_checkpoint(theta, policy)``, if given, receives the checkpointed weights
        and their policy *before* the replay (at 1,000,000 items the replay takes
        7-14 s, and a restarted learner should show its last weights at once); the node
        publishes them.  Only checks that need no replay are made for that
        (:func:`~.reload.preview_checkpoint`); the weights count as published either way.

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
        checkpoint, note = load_checkpoint(self.store)
        upto = checkpoint[2] if checkpoint is not None else -1
        early = None
        if on_checkpoint is not None and checkpoint is not None and note == "pending":
            early = preview_checkpoint(
                checkpoint[0], checkpoint[1], self.mdp, self._config.settings.model
            )
            if early is not None:
                on_checkpoint(early[0].copy(), early[2])
        with self._lock:
            replay = replay_store(
                self.store, self._feedback, self.mdp, self._seen_ids, upto, self._last_seq
            )
            for where, message in replay.errors:
                self._error(where, message)
            self._last_seq = replay.last_seq
            for kind in KINDS:
                self._positions.extend(kind, np.asarray(replay.seqs.get(kind, []), np.int64))
            self._unsent = []  # the first slice ships the whole snapshot to a solver replica
            counts = self._feedback.counts_by_kind()
            self._done_items = 0
            self._accepted_at.clear()
            self._note_accepted()
            self._version += 1
        if checkpoint is not None and note == "pending":
            arrays, meta, _ = checkpoint
            note = self._restore_checkpoint(
                arrays, meta, replay.counts_at_upto, replay.skipped_upto
            )
        if early is not None:
            self._mark_published(*early[:2])  # after the replay: it resets the acceptance log
            self._checkpoint_published = True
        self._reload = ReloadReport(
            replay.items, replay.skipped, time.perf_counter() - t0, note, counts
        )
        return self._reload

    def _restore_checkpoint(
        self,
        arrays: Mapping[str, np.ndarray],
        meta: Mapping[str, Any],
        counts_at_upto: dict[str, int] | None,
        skipped_upto: int,
    ) -> str:
        """Adopt the checkpoint's solver state if it lines up with the replayed feedback; the note."""
        state = checkpoint_state(
            arrays,
            meta,
            counts_at_upto,
            skipped_upto,
            self.mdp.n_features,
            self._config.settings.model,
        )
        if isinstance(state, str):
            return state
        with self._solve_lock:
            self._state = state
            self._state_source = "checkpoint"
            self._resumable = True
            self._checkpoint_items = sum((counts_at_upto or {}).values())
        return "loaded"

    def checkpoint_outputs(self) -> tuple[np.ndarray, np.ndarray] | None:
        """``(theta, policy)`` of a restored checkpoint, to publish at start-up, or None (also when
        :meth:`reload` has handed it to its ``on_checkpoint`` already)."""
        state = self._state
        if state is None or self._state_source != "checkpoint" or self._checkpoint_published:
            return None
        policy = policy_for_reward(self.mdp, state.theta)
        if not (np.all(np.isfinite(state.theta)) and np.all(np.isfinite(policy))):
            return None
        self._mark_published(
            state.theta, self._checkpoint_items
        )  # what its multipliers line up with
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
        self._tally.reject(kind, n, self._clock())
        self._version += 1

    def offer_candidates(self, text: str | bytes) -> int:
        """Take a station's ``query_candidates`` message; returns the segments it offers.

        Raises
        ------
        MessageError
            Not of the schema, or a segment that does not fit the MDP.
        """
        from ..io.queries import parse_query_candidates

        segments = parse_query_candidates(text, self.mdp)
        self.queries.set_candidates(segments[0].source if segments else None, segments)
        return len(segments)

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
        intake = self._intake.check(kind, messages, config.max_stars)
        valid, rejected, verdicts = intake.valid, intake.rejected, intake.verdicts
        rejections = [rejected[i] for i in sorted(rejected)]
        accepted = 0
        with self._lock:
            fresh, duplicates = unseen(valid, self._seen_ids)
            if fresh and self.store is not None:
                stored = commit_burst(self.store, kind, fresh)
                if stored.error is not None:
                    self._error("store", stored.error)
                rejections += stored.rejections
                duplicates += stored.duplicates
                fresh, kept_seqs = stored.kept, stored.seqs
                self._last_seq = max([self._last_seq, *kept_seqs])
            else:
                kept_seqs = list(range(self._last_seq + 1, self._last_seq + 1 + len(fresh)))
                self._last_seq += len(fresh)
            answers: list[str] = []
            added: list[tuple[int, int]] = []
            for (parsed, text, received_ns), seq in zip(fresh, kept_seqs):
                try:
                    self._feedback.add(parsed.item)
                except FeedbackError as exc:  # parse_message guarantees this does not happen
                    rejections.append(
                        Rejection.of(kind, text, exc.field, exc.reason, parsed.item_id)
                    )
                    continue
                if parsed.item_id is not None:
                    self._seen_ids.add(parsed.item_id)
                added.append((seq, received_ns))
                self._unsent.append(parsed.item)
                accepted += 1
                if parsed.query_id is not None:
                    answers.append(parsed.query_id)
            if answers:
                self.queries.note_answers(answers)
            if added:
                pairs = np.array(added, dtype=np.int64).reshape(-1, 2)
                self._positions.extend(kind, pairs[:, 0], pairs[:, 1])
            if accepted:
                self._note_accepted()
            self._tally.burst(len(messages), duplicates, verdicts)
            self._count_rejections(kind, len(rejections))
            if accepted or duplicates:
                self._version += 1
        return IngestReport(accepted, duplicates, rejections)

    # ------------------------------------------------------------------ forgetting
    def forget(self, request: ForgetRequest) -> ForgetReport:
        """Forget the items ``request`` selects: tombstoned in the store, then out of the learning.

        The store commits the tombstones (and the request's record) in one transaction
        first (:meth:`~feedback_irl_ros.io.store.FeedbackStore.forget`); only then do the
        items leave the feedback set, which becomes its compacted next generation
        (:meth:`~feedback_irl_ros.core.feedback.FeedbackSet.without`).  A slice that runs
        is waited for (at most one ``solve_time_budget``), so that the solver state then
        lines up with the rows and is compacted with them
        (:meth:`~feedback_irl_ros.core.solvers.SolverState.without`): the next slice starts
        warm from it on a rebuilt workspace, and a solver replica applies the same removal
        in order with the items appended before it (:class:`~.worker.Removal`).  The ids
        stay seen: a replay of a forgotten item is a duplicate.  Without a store, the
        items are selected here (ids, sources, receive times).

        Returns
        -------
        ForgetReport
            With ``error`` set (and nothing forgotten) when the store failed.
        """
        t0 = time.perf_counter()

        def report(
            counts: Mapping[str, int],
            forget_id: int | None = None,
            repeated: bool = False,
            error: str | None = None,
        ) -> ForgetReport:
            seconds = time.perf_counter() - t0
            return ForgetReport.of(
                request, counts, forget_id, repeated, error, self._clock(), seconds
            )

        forget_id: int | None = None
        repeated = False
        with self._solve_lock, self._lock:
            removed: dict[str, np.ndarray] = {}
            if self.store is not None:
                try:
                    outcome = self.store.forget(
                        request.selection,
                        reason=request.reason,
                        requested_by=request.requested_by,
                        request_id=request.request_id,
                        purge=request.purge,
                    )
                except StoreError as exc:
                    self._error("forget", f"forget failed, nothing forgotten: {exc}")
                    return report({}, error=str(exc))
                forget_id, repeated, counts = outcome.forget_id, outcome.repeated, outcome.counts
                removed = self._positions.rows_of(outcome.seqs)
            else:
                try:
                    removed = self._positions.select(request.selection, self._feedback)
                except ValueError as exc:
                    return report({}, error=str(exc))
                counts = {k: int(v.size) for k, v in removed.items() if v.size}
            removed = {k: v for k, v in removed.items() if v.size}
            if removed:
                # in place when no solver here holds views of the rows (the worker has its replica)
                self._feedback = self._feedback.without(
                    removed, in_place=isinstance(self.solver, ProcessSolver)
                )
                self._positions.delete(removed)
                self._unsent.append(
                    Removal(
                        removed, self._feedback.demonstration_totals(), self._feedback.generation
                    )
                )
                # the published weights include what was forgotten: they lag every item now
                self._published["feedback_items"] = 0
                self._accepted_at.clear()
                self._note_accepted()
                self._done_items = -1
                self._saved_upto = None
            self._version += 1
            if removed and self._state is not None:
                self._state = self._state.without(removed)
            done = report({} if repeated else counts, forget_id, repeated)
            self._forgets.request(done.counts.items(), done.as_json())
        return done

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
                snapshot,
                new_items,
                n_items,
                config.slice_settings(),
                state,
                config.solve_time_budget,
            )
            self._slice_seconds = time.perf_counter() - t0
        except SolverProcessError as exc:  # the worker died or hung: it restarts; retry next tick
            return self._failure(
                None, n_items, config_version, warm, f"solver worker failed: {exc}", retry=True
            )
        except Exception as exc:
            # e.g. a state that no longer fits: retry cold
            self._state, self._state_source = None, "cold"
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
        if policy is not None and (
            policy.shape != (self.mdp.horizon, self.mdp.n_states, self.mdp.n_actions)
            or not np.all(np.isfinite(policy))
        ):
            return self._failure(
                result, n_items, config_version, warm, "non-finite policy; nothing published"
            )
        self._state, self._state_source = result.state, "previous"
        # resume even after 0 iterations
        self._resumable = not result.success and not self._stop.is_set()
        if result.success:
            self._done_items, self._done_config_version = n_items, config_version
        self._failed = False
        self._record_slice(result, n_items, upto_seq, warm, publish, None)
        if result.success or (result.chain_converged and upto_seq != self._saved_upto):
            # also while a cold restart runs beside a converged chain (the likelihood model), which
            # can take many slices on a large store: the chain's state, once per store position
            self._save_checkpoint(result, counts, upto_seq, config)
        if publish:
            self._mark_published(theta, n_items)
            if result.posterior is not None and config.query_count > 0:
                self.queries.start(
                    result.posterior,
                    SuggestionSettings(k=config.query_count, scorer=config.query_scorer),
                    config.query_budget,
                )
        return SliceOutcome(
            result,
            publish,
            theta if publish else None,
            policy,
            n_items,
            None,
            reporting.slice_summary(result, n_items, warm, publish),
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
        info = reporting.slice_record(
            result, n_items, warm, published, error, self._clock(), self._slice_seconds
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
        meta = {
            "counts": counts,
            "n_items": sum(counts.values()),
            "mdp": self.mdp_spec,
            "saved": self._clock(),
            "settings": reporting.settings_json(config.settings),
            "objective": finite(result.objective),
        }
        try:
            self.store.save_checkpoint(result.state.to_arrays(), meta, upto_seq)
            self._saved_upto = upto_seq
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
            self._accepted_at.published(n_items)
            self._version += 1

    def _note_accepted(self) -> None:
        """Log the acceptance time of the items accepted so far (under ``_lock``)."""
        self._accepted_at.note(len(self._feedback), self._clock())

    def _lag(self, accepted: int) -> dict[str, Any]:
        """How far the published weights trail the accepted feedback (under ``_lock``)."""
        return self._accepted_at.lag(
            accepted,
            int(self._published["feedback_items"]),
            self._clock(),
            LAG_WARN_PERIODS * self._config.solve_period,
        )

    def _error(self, where: str, message: str) -> None:
        self._last_error = {"where": where, "message": message, "stamp": self._clock()}
        self._version += 1

    # ------------------------------------------------------------------ reporting
    def rejected_recently(self, window: float) -> int:
        """Messages rejected during the last ``window`` seconds (1 s resolution, at most 60 s)."""
        with self._lock:
            return self._tally.recent_rejections.since(self._clock() - window)

    def status(self) -> dict[str, Any]:
        """The ``learner_status`` report (JSON-serialisable, no NaN/inf)."""
        with self._lock:
            counts = self._feedback.counts_by_kind()
            config = self._config
            out: dict[str, Any] = {
                "stamp": self._clock(),
                "uptime": round(self._clock() - self._started, 3),
                "mdp": reporting.mdp_json(self.mdp, self.mdp_spec),
                "counts": counts,
                "accepted": sum(counts.values()),
                **self._tally.as_json(self.signatures.describe()),
                "forgotten": self._forgets.as_json(),
                "ingest": self._tally.bursts_json(),
                "store": None
                if self.store is None
                else reporting.store_json(self.store.path, self._last_seq, self._reload),
                "solver": {
                    "backend": self.solver.name,
                    "worker_restarts": self.solver.restarts,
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
                    "settings": reporting.config_json(config),
                },
                "last_solve": self._last_solve,
                "published": dict(self._published),
                "lag": self._lag(sum(counts.values())),
                "last_error": self._last_error,
                "queries": self.queries.status(),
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
        return reporting.health(self.status(), self._failed, self.rejected_recently(10.0))

    def close(self, timeout: float = 5.0) -> None:
        """Stop solving, shut the solver down and close the store (idempotent)."""
        self.request_stop()
        self.solver.close(timeout)
        self._intake.close()
        self.queries.close()
        if self.store is not None:
            self.store.close()
