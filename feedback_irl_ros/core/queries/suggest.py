"""Query suggestions: candidates, scores and a diverse batch, as a job a budget can interrupt.

:class:`SuggestionJob` goes through the steps of one suggestion round (invert the posterior's
curvature, sample the candidate segments, score the pairs and the ratings a chunk at a time,
select the batch) and :meth:`SuggestionJob.run` advances it for at most a given number of
seconds, so that a node can score in the gaps of its other work.  :func:`suggest_queries` runs
one to the end.  The result, :class:`Suggestions`, has the JSON form of the ``query_suggestions``
topic (``msg_schemas/query_suggestions.schema.json``).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..mdp import MDP
from ..solvers.likelihood.posterior import LaplacePosterior
from .candidates import QuerySegment, count_matrix, sample_segments
from .scoring import pair_moments, score_pairs, score_ratings
from .selection import select_diverse

__all__ = [
    "DEFAULT_SCORER",
    "MIN_GAIN",
    "SCORERS",
    "Query",
    "SuggestionJob",
    "SuggestionSettings",
    "Suggestions",
    "suggest_queries",
]

#: The scorers: expected information gain (bits) and APReL's volume removal.
SCORERS: tuple[str, ...] = ("information_gain", "volume_removal")
#: The default scorer: volume removal left a lower error than information gain after as many answers
#: in 3 of the 4 grid sizes and noise levels measured (docs/decisions/008-active-queries-scorer.md).
DEFAULT_SCORER = "volume_removal"
#: A query whose answer is expected to teach at most this many bits is not asked, whichever the
#: scorer: its answer is as good as known.
MIN_GAIN = 1e-3
#: Steps of a sampled candidate segment, and segments per start state: after 150 answers at 8x8 these
#: left 0.191 where whole-horizon segments with independent starts left 0.335 (tuning seeds 100-102).
SEGMENT_LENGTH = 5
PER_START = 8
#: Pairs scored in one step of a job.
_PAIR_CHUNK = 1024


@dataclass(frozen=True)
class SuggestionSettings:
    """How one suggestion round is made.

    Attributes
    ----------
    k : int
        Queries in the batch.
    scorer : {"information_gain", "volume_removal"}
    kinds : tuple of str
        Query kinds offered: ``"preference"`` and/or ``"star_rating"`` (ratings need at least two
        non-empty star levels in the feedback).
    pool : int
        Segments sampled from the policies (besides the candidates a station offers).
    segment_length : int or None
        Steps of a sampled segment (at most the horizon; None: the horizon).  Short segments that
        share their start state ask which way to go from there, what a policy's error is made of
        (docs/decisions/008-active-queries-scorer.md).
    max_pairs : int
        Pairs scored at most (an even random subset of all pairs of the pool beyond).
    min_gain : float
        See :data:`MIN_GAIN`.
    per_start : int
        Sampled segments per start state (see
        :func:`~feedback_irl_ros.core.queries.candidates.sample_segments`).
    """

    k: int = 10
    scorer: str = DEFAULT_SCORER
    kinds: tuple[str, ...] = ("preference", "star_rating")
    pool: int = 120
    segment_length: int | None = SEGMENT_LENGTH
    max_pairs: int = 20_000
    min_gain: float = MIN_GAIN
    per_start: int = PER_START

    def __post_init__(self) -> None:
        if self.scorer not in SCORERS:
            raise ValueError(f"scorer: must be one of {', '.join(SCORERS)}, got {self.scorer!r}")
        if int(self.k) < 1:
            raise ValueError(f"k: must be >= 1, got {self.k!r}")
        bad = [kind for kind in self.kinds if kind not in ("preference", "star_rating")]
        if bad or not self.kinds:
            raise ValueError(f"kinds: preference and/or star_rating, got {list(self.kinds)!r}")
        if int(self.pool) < 0 or int(self.max_pairs) < 1:
            raise ValueError("pool, max_pairs: must be >= 0 and >= 1")
        if self.segment_length is not None and int(self.segment_length) < 1:
            raise ValueError(f"segment_length: must be >= 1, got {self.segment_length!r}")
        if int(self.per_start) < 1:
            raise ValueError(f"per_start: must be >= 1, got {self.per_start!r}")


@dataclass(frozen=True)
class Query:
    """One suggested query.

    Attributes
    ----------
    query_id : str
        Echoed as ``query_id`` in the answer.
    kind : {"preference", "star_rating"}
    segments : tuple of QuerySegment
        Two for a preference, one for a rating.
    score : float
        The scorer's value (discounted for redundancy within the batch: see :mod:`.selection`).
    information_gain, volume_removal : float
        Both scores, undiscounted.
    probabilities : tuple of float
        Predicted answer probabilities (a preference: the first segment preferred, then the second;
        a rating: each star level in ``levels``).
    source : str or None
        The station whose noise scored it (None: the station with most answers).
    """

    query_id: str
    kind: str
    segments: tuple[QuerySegment, ...]
    score: float
    information_gain: float
    volume_removal: float
    probabilities: tuple[float, ...]
    source: str | None = None

    def as_dict(self) -> dict[str, Any]:
        """The JSON object of the query in ``query_suggestions``."""
        out: dict[str, Any] = {
            "id": self.query_id,
            "kind": self.kind,
            "segments": [s.payload for s in self.segments],
            "segment_ids": [s.segment_id for s in self.segments],
            "score": round(float(self.score), 6),
            "information_gain": round(float(self.information_gain), 6),
            "volume_removal": round(float(self.volume_removal), 6),
            "probabilities": [round(float(p), 6) for p in self.probabilities],
        }
        if self.source is not None:
            out["source"] = self.source
        return out


@dataclass(frozen=True)
class Suggestions:
    """The best queries of one round, computed from the solution of ``feedback_items`` items."""

    queries: tuple[Query, ...]
    feedback_items: int
    scorer: str
    levels: tuple[int, ...] = ()
    candidates: int = 0
    seconds: float = 0.0
    stamp: float = field(default_factory=time.time)

    def as_dict(self) -> dict[str, Any]:
        """The ``query_suggestions`` JSON object."""
        return {
            "queries": [q.as_dict() for q in self.queries],
            "feedback_items": int(self.feedback_items),
            "scorer": self.scorer,
            "levels": [int(v) for v in self.levels],
            "candidates": int(self.candidates),
            "seconds": round(float(self.seconds), 4),
            "stamp": float(self.stamp),
        }


class SuggestionJob:
    """One suggestion round as resumable steps (see the module docstring).

    Parameters
    ----------
    mdp : MDP
    posterior : LaplacePosterior
    settings : SuggestionSettings
    rng : numpy Generator
    station_segments : sequence of QuerySegment
        Candidates a station offered (scored with that station's noise), besides the sampled pool.
    id_prefix : str
        Query ids are ``<id_prefix><feedback_items>-<n>``.
    """

    def __init__(
        self,
        mdp: MDP,
        posterior: LaplacePosterior,
        settings: SuggestionSettings,
        rng: np.random.Generator,
        *,
        station_segments: Sequence[QuerySegment] = (),
        id_prefix: str = "q",
    ) -> None:
        self.mdp, self.posterior, self.settings, self.rng = mdp, posterior, settings, rng
        self.station_segments = list(station_segments)
        self.id_prefix = id_prefix
        self.result: Suggestions | None = None
        self.steps = 0
        self.seconds = 0.0
        self._steps = self._run()

    @property
    def done(self) -> bool:
        """Whether :attr:`result` is ready."""
        return self.result is not None

    def run(self, budget: float | None = None) -> bool:
        """Advance by steps until done or ``budget`` seconds have passed (None: to the end); returns
        :attr:`done`.  A step is bounded (a block of covariance columns, a chunk of pairs), so a
        call overruns its budget by at most one step."""
        start = time.perf_counter()
        deadline = None if budget is None else start + max(0.0, float(budget))
        try:
            while self.result is None:
                next(self._steps)
                self.steps += 1
                if deadline is not None and time.perf_counter() >= deadline:
                    break
        except StopIteration:
            pass
        finally:
            self.seconds += time.perf_counter() - start
        if self.result is not None and self.result.seconds != self.seconds:
            self.result = dataclasses.replace(self.result, seconds=self.seconds)
        return self.done

    def _run(self) -> Iterator[None]:
        post, cfg = self.posterior, self.settings
        yield from post.covariance_steps()
        pool = sample_segments(
            self.mdp,
            post.theta,
            int(cfg.pool),
            self.rng,
            length=None
            if cfg.segment_length is None
            else min(int(cfg.segment_length), self.mdp.horizon),
            prefix=f"s{post.n_items}-",
            per_start=int(cfg.per_start),
        )
        segments = self.station_segments + pool
        yield
        if not segments:
            self.result = Suggestions((), post.n_items, cfg.scorer, tuple(post.levels), 0)
            return
        counts = count_matrix(segments, post.n_features)
        cov_theta = post.covariance()[: post.n_features, : post.n_features]
        gram = counts @ cov_theta
        yield
        gram = gram @ counts.T
        yield
        firsts: list[np.ndarray] = []
        seconds: list[np.ndarray] = []
        kinds: list[np.ndarray] = []
        scores: list[np.ndarray] = []
        gains: list[np.ndarray] = []
        removals: list[np.ndarray] = []
        sources: list[str | None] = []
        probs: list[tuple[float, ...]] = []

        def scored(first: np.ndarray, second: np.ndarray, source, kind: int, got) -> None:
            """Record one scored chunk of queries (kind 0: pairs, 1: ratings; second -1 for a rating)."""
            firsts.append(first)
            seconds.append(second)
            sources.extend([source] * first.size)
            kinds.append(np.full(first.size, kind, np.int8))
            gains.append(got.information_gain)
            removals.append(got.volume_removal)
            scores.append(got.by(cfg.scorer))
            probs.extend(map(tuple, got.probabilities))

        by_source: dict[str | None, list[int]] = {}
        for i, seg in enumerate(segments):
            by_source.setdefault(seg.source, []).append(i)
        yield
        if "preference" in cfg.kinds and len(segments) >= 2:
            a, b = np.triu_indices(len(segments), k=1)
            same = np.unique(counts, axis=0, return_inverse=True)[1].ravel()
            differs = same[a] != same[b]  # equal counts: no question
            a, b = a[differs], b[differs]
            if a.size > cfg.max_pairs:
                keep = np.sort(self.rng.choice(a.size, size=int(cfg.max_pairs), replace=False))
                a, b = a[keep], b[keep]
            names = [seg.source for seg in segments]
            codes = {name: n for n, name in enumerate(dict.fromkeys(names))}
            code = np.array([codes[name] for name in names], dtype=np.int64)
            # a pair is asked of the station that offered either segment (the first one's if both)
            first_code = np.where(code[a] != codes.get(None, -1), code[a], code[b])
            yield
            for source, c in codes.items():
                mask = first_code == c
                if not mask.any():
                    continue
                sa, sb = a[mask], b[mask]
                moments = pair_moments(post, counts, source, gram)
                yield
                for start in range(0, sa.size, _PAIR_CHUNK):
                    ca, cb = sa[start : start + _PAIR_CHUNK], sb[start : start + _PAIR_CHUNK]
                    scored(
                        ca,
                        cb,
                        source,
                        0,
                        score_pairs(post, counts, ca, cb, source, moments=moments),
                    )
                    yield
        if "star_rating" in cfg.kinds and post.n_eta:
            for source, idx in by_source.items():
                which = np.asarray(idx, dtype=np.int64)
                no_second = np.full(which.size, -1, np.int64)
                scored(which, no_second, source, 1, score_ratings(post, counts, which, source))
                yield
        if not scores:
            self.result = Suggestions((), post.n_items, cfg.scorer, tuple(post.levels), 0)
            return
        first, second = np.concatenate(firsts), np.concatenate(seconds)
        gain, removal, score = (
            np.concatenate(gains),
            np.concatenate(removals),
            np.concatenate(scores),
        )
        kind = np.concatenate(kinds)
        eligible = np.where(gain > cfg.min_gain, score, -np.inf)  # certain answers are not asked
        picked, discount = select_diverse(eligible, first, second, gram, int(cfg.k))
        queries = []
        for n, q in enumerate(picked):
            segs = (segments[first[q]],) if kind[q] else (segments[first[q]], segments[second[q]])
            queries.append(
                Query(
                    f"{self.id_prefix}{post.n_items}-{n}",
                    "star_rating" if kind[q] else "preference",
                    segs,
                    float(discount[n]),
                    float(gain[q]),
                    float(removal[q]),
                    tuple(float(p) for p in probs[q]),
                    sources[q],
                )
            )
        self.result = Suggestions(
            tuple(queries),
            post.n_items,
            cfg.scorer,
            tuple(int(v) for v in post.levels),
            int(score.size),
            self.seconds,
        )


def suggest_queries(
    mdp: MDP,
    posterior: LaplacePosterior,
    settings: SuggestionSettings | None = None,
    rng: np.random.Generator | None = None,
    *,
    station_segments: Sequence[QuerySegment] = (),
    id_prefix: str = "q",
) -> Suggestions:
    """One suggestion round to the end (see :class:`SuggestionJob`)."""
    job = SuggestionJob(
        mdp,
        posterior,
        settings or SuggestionSettings(),
        rng if rng is not None else np.random.default_rng(),
        station_segments=station_segments,
        id_prefix=id_prefix,
    )
    job.run(None)
    assert job.result is not None
    return job.result
