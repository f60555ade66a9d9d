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
    """

    def __init__(self, mdp: MDP, seed: int | None = None) -> None:
        self.mdp = mdp
        self._rng = np.random.default_rng(seed)
        self._lock = threading.Lock()
        self._job: SuggestionJob | None = None
        self._candidates: dict[str | None, list[QuerySegment]] = {}
        self._outstanding: set[str] = set()
        self._past: collections.OrderedDict[str, None] = collections.OrderedDict()
        self._token = os.urandom(3).hex()
        self.suggested = 0
        self.answered = 0
        self.expired = 0
        self.unknown_answers = 0
        self.rounds = 0
        self.last: Suggestions | None = None
        self.last_seconds = 0.0

    def start(self, posterior: Any, settings: SuggestionSettings) -> None:
        """A new round on ``posterior`` (a converged solution's), replacing an unfinished one."""
        with self._lock:
            station = [s for segs in self._candidates.values() for s in segs]
            self._job = SuggestionJob(
                self.mdp,
                posterior,
                settings,
                self._rng,
                station_segments=station,
                id_prefix=f"q{self._token}-",
            )

    @property
    def pending(self) -> bool:
        """Whether a round is being scored."""
        return self._job is not None

    def step(self, budget: float) -> Suggestions | None:
        """Advance the round by at most ``budget`` seconds (one bounded step past it); the batch
        when the round ends (its queries are then outstanding), else None."""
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
            out = job.result
            assert out is not None
            self.expired += len(self._outstanding)
            for qid in self._outstanding:
                self._remember(qid)
            self._outstanding = {q.query_id for q in out.queries}
            self.suggested += len(out.queries)
            self.rounds += 1
            self.last, self.last_seconds = out, job.seconds
        return out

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
                "scoring": self._job is not None,
                "last_round_seconds": round(self.last_seconds, 4),
                "last_feedback_items": None if last is None else last.feedback_items,
                "candidates_offered": sum(len(v) for v in self._candidates.values()),
            }
