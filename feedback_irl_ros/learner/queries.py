"""The learner's query suggestions: a round per published solution, scored in bounded steps.

:class:`QueryBook` holds the suggestion round of the latest solution
(:class:`~feedback_irl_ros.core.queries.SuggestionJob`), the candidates each station offered and
the counts the status reports: queries suggested, answered (a feedback message whose ``query_id``
names one) and expired (replaced by a newer batch before an answer came).  The node advances the
round from a timer of its own, at most ``query_budget`` seconds a tick, so scoring never holds up
ingestion or the solver's slices; a new solution replaces a round that has not finished.
"""

from __future__ import annotations

import collections
import contextlib
import os
import threading
from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np

from ..core.mdp import MDP
from ..core.queries import QuerySegment, SuggestionJob, Suggestions, SuggestionSettings

__all__ = ["REMEMBERED_QUERIES", "QueryBook"]

#: Ids of past suggestions remembered for counting late answers.
REMEMBERED_QUERIES = 100_000


class QueryBook:
    """Suggestion rounds and their bookkeeping (thread-safe).

    Parameters
    ----------
    mdp : MDP
    seed : int, optional
        Seed of the candidate sampling (default: fresh entropy).
    process : bool
        Score in a worker process (:mod:`.scoring_worker`): :meth:`step` then only collects a
        finished batch, and the budget applies to the worker's steps.  False: :meth:`step` scores.
    tick : float
        Seconds between the worker's steps (its share of a core is at most ``budget / tick``).
    eager : bool
        Start the worker now, in the background (else at the first round).
    """

    def __init__(
        self,
        mdp: MDP,
        seed: int | None = None,
        *,
        process: bool = False,
        tick: float = 0.1,
        eager: bool = True,
    ) -> None:
        self.mdp = mdp
        self._rng = np.random.default_rng(seed)
        self._lock = threading.Lock()
        self._job: SuggestionJob | None = None
        self._process = bool(process)
        self._tick = float(tick)
        self._proc: Any = None
        self._conn: Any = None
        self._send_lock = threading.Lock()
        self._token = 0
        self._waiting: int | None = None  # the token of the round the worker scores
        self.worker_starts = 0
        self.last_error: str | None = None
        if (
            self._process and eager
        ):  # started now, in the background: the first round need not wait
            threading.Thread(target=self._send, args=(None,), daemon=True).start()
        self._candidates: dict[str | None, list[QuerySegment]] = {}
        self._outstanding: set[str] = set()
        self._past: collections.OrderedDict[str, None] = collections.OrderedDict()
        self._id_token = os.urandom(3).hex()
        self.suggested = 0
        self.answered = 0
        self.expired = 0
        self.unknown_answers = 0
        self.rounds = 0
        self.last: Suggestions | None = None
        self.last_seconds = 0.0

    def start(self, posterior: Any, settings: SuggestionSettings, budget: float = 0.05) -> None:
        """A new round on ``posterior`` (a converged solution's), replacing an unfinished one.

        In process mode the posterior is sent from a thread of its own: a large one (8 MB at
        32x32) fills the pipe until the worker reads it, which the caller (the solver) must not
        wait for."""
        with self._lock:
            station = [s for segs in self._candidates.values() for s in segs]
            prefix = f"q{self._id_token}-"
            if not self._process:
                self._job = SuggestionJob(
                    self.mdp, posterior, settings, self._rng, station_segments=station,
                    id_prefix=prefix,
                )  # fmt: skip
                return
            self._token += 1
            self._waiting = token = self._token
            seed = int(self._rng.integers(2**63))
        request = ("round", token, posterior, settings, station, prefix, seed, float(budget))
        threading.Thread(target=self._send, args=(request,), daemon=True).start()

    def _send(self, request: tuple | None) -> None:
        """Send a request to the worker (None: only start it), starting it when it is not running."""
        with self._send_lock:
            try:
                if self._proc is None or not self._proc.is_alive():
                    self._start_worker()
                if request is not None:
                    self._conn.send(request)
            except (OSError, ValueError, EOFError) as exc:
                self.last_error = f"query scoring worker: {exc}"
                self._waiting = None  # this round is lost; the next solution starts another
                self._kill()

    def _start_worker(self) -> None:
        import multiprocessing

        from .scoring_worker import scoring_worker

        self._kill()
        ctx = multiprocessing.get_context("spawn")  # never fork a process that runs DDS threads
        parent, child = ctx.Pipe(duplex=True)
        proc = ctx.Process(
            target=scoring_worker,
            args=(child, self.mdp, self._tick),
            name="feedback-irl-queries",
            daemon=True,
        )
        from .backends import _stop_signals_blocked

        with _stop_signals_blocked():
            proc.start()
        child.close()
        if not parent.poll(60.0):
            proc.terminate()
            raise OSError("the query scoring worker did not start within 60 s")
        parent.recv()  # ("ready", pid)
        self._proc, self._conn = proc, parent
        self.worker_starts += 1

    def _kill(self) -> None:
        proc, conn = self._proc, self._conn
        self._proc = self._conn = None
        if conn is not None:
            with contextlib.suppress(OSError):
                conn.close()
        if proc is not None and proc.is_alive():
            proc.terminate()
            proc.join(timeout=2.0)

    @property
    def pending(self) -> bool:
        """Whether a round is being scored."""
        return self._job is not None or self._waiting is not None

    def step(self, budget: float) -> Suggestions | None:
        """Advance the round by at most ``budget`` seconds (one bounded step past it), or in process
        mode collect what the worker finished; the batch when the round ends (its queries are then
        outstanding), else None."""
        if self._process:
            return self._collect()
        with self._lock:
            job = self._job
        if job is None:
            return None
        if not job.run(budget):
            return None
        with self._lock:
            if self._job is not job:  # replaced meanwhile by a newer solution's round
                return None
            self._job = None
        assert job.result is not None
        return self._finish(job.result, job.seconds)

    def _collect(self) -> Suggestions | None:
        conn = self._conn
        if conn is None or self._waiting is None:
            return None
        try:
            while conn.poll():
                answer = conn.recv()
                if answer[1] != self._waiting:
                    continue  # an older round's
                self._waiting = None
                if answer[0] == "error":
                    self.last_error = f"query scoring failed: {answer[2]}"
                    return None
                return self._finish(answer[2], answer[3])
        except (OSError, EOFError) as exc:
            self.last_error = f"query scoring worker: {exc}"
            self._waiting = None
            with self._send_lock:
                self._kill()
        return None

    def _finish(self, out: Suggestions, seconds: float) -> Suggestions:
        with self._lock:
            self.expired += len(self._outstanding)
            for qid in self._outstanding:
                self._remember(qid)
            self._outstanding = {q.query_id for q in out.queries}
            self.suggested += len(out.queries)
            self.rounds += 1
            self.last, self.last_seconds = out, seconds
        return out

    def close(self, timeout: float = 2.0) -> None:
        """Stop the scoring worker, if any (idempotent), within about ``timeout`` seconds.

        A sender thread can hold the send lock for good: its request fills the pipe while the
        worker waits to send a result nobody collects (no :meth:`step` since).  Then the worker
        is terminated, which ends the sender's write with a broken pipe.
        """
        locked = self._send_lock.acquire(timeout=timeout)
        try:
            conn, proc = self._conn, self._proc
            if locked and conn is not None:
                with contextlib.suppress(OSError, ValueError):
                    conn.send(("close",))
            if proc is not None:
                if locked:
                    proc.join(timeout=timeout)
                if proc.is_alive():
                    proc.terminate()  # (first: the other end of a blocked write goes away)
                    proc.join(timeout=2.0)
            self._kill()
        finally:
            if locked:
                self._send_lock.release()

    def _remember(self, qid: str) -> None:
        self._past[qid] = None
        while len(self._past) > REMEMBERED_QUERIES:
            self._past.popitem(last=False)

    def note_answers(self, query_ids: Iterable[str]) -> None:
        """Count accepted messages carrying these ``query_id`` s."""
        with self._lock:
            for qid in query_ids:
                if qid in self._outstanding:
                    self._outstanding.discard(qid)
                    self._remember(qid)
                    self.answered += 1
                elif qid in self._past:
                    self.answered += 1  # a late answer (expired, or a second station's)
                else:
                    self.unknown_answers += 1

    def set_candidates(self, source: str | None, segments: Sequence[QuerySegment]) -> None:
        """Replace the candidates ``source`` offers (used from the next round on)."""
        with self._lock:
            self._candidates[source] = list(segments)

    def status(self) -> dict[str, Any]:
        """The ``queries`` part of ``learner_status``."""
        with self._lock:
            last = self.last
            return {
                "suggested": self.suggested,
                "answered": self.answered,
                "expired": self.expired,
                "outstanding": len(self._outstanding),
                "unknown_answers": self.unknown_answers,
                "rounds": self.rounds,
                "scoring": self._job is not None or self._waiting is not None,
                "in_process": self._process,
                "last_error": self.last_error,
                "last_round_seconds": round(self.last_seconds, 4),
                "last_feedback_items": None if last is None else last.feedback_items,
                "candidates_offered": sum(len(v) for v in self._candidates.values()),
            }
