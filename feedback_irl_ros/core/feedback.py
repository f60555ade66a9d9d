"""Feedback items and the append-only feedback set that turns them into constraints.

Four kinds of feedback (paper section II-B), each about one or two *segments*
whose feature counts ``phi(segment) = sum_t phi(s_t, a_t)`` are all the learner
needs:

demonstration
    A full-horizon expert trajectory; ``phi_hat`` is the demonstrations' mean count.
preference
    ``theta . phi(preferred) >= theta . phi(rejected)``.
star_rating
    An integer rating; between each pair of consecutive *non-empty* levels a
    reward level ``eta`` separates them (levels with no items are skipped).
oracle
    ``theta . phi(segment) == reward``.

A :class:`FeedbackSet` grows by appending.  Rows live in amortised-doubling
buffers (:class:`GrowableRows`) and are exposed as zero-copy CSR views, so one
append costs O(nnz of the item), never a rebuild.  Forgetting items makes a new,
compacted set (:meth:`FeedbackSet.without`) of the next :attr:`~FeedbackSet.generation`:
a solver that holds rows of another generation rebuilds what it derived from them.
"""

from __future__ import annotations

import itertools
import sys
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from .feedback_error import FeedbackError
from .mdp import MDP
from .sparse_rows import GrowableRows, SparseCounts

__all__ = [
    "KINDS",
    "DemonstrationTotals",
    "FeedbackError",
    "FeedbackItem",
    "FeedbackSet",
    "GrowableRows",
    "SparseCounts",
    "reduced_row",
    "segment_feature_counts",
]

Kind = Literal["demonstration", "preference", "star_rating", "oracle"]
#: The feedback kinds, in a fixed order used for reporting.
KINDS: tuple[str, ...] = ("demonstration", "preference", "star_rating", "oracle")


def segment_feature_counts(
    mdp: MDP,
    states: Sequence[int] | np.ndarray,
    actions: Sequence[int] | np.ndarray | None = None,
) -> SparseCounts:
    """Feature count ``sum_t phi(s_t, a_t)`` of a state-action segment.

    Parameters
    ----------
    mdp : MDP
    states : sequence of int
        ``s_1 .. s_L``.
    actions : sequence of int, optional
        ``a_1 .. a_L``; for state-only features ``a_L`` (or all actions) may be omitted.

    Raises
    ------
    FeedbackError
        Out-of-range indices or a length mismatch, naming ``states`` or ``actions``.
    """
    s = np.asarray(states, dtype=np.int64).ravel()
    if s.size == 0:
        raise FeedbackError("states", "must not be empty")
    if s.min() < 0 or s.max() >= mdp.n_states:
        bad = int(s[(s < 0) | (s >= mdp.n_states)][0])
        raise FeedbackError("states", f"state index {bad} out of range [0, {mdp.n_states})")
    if mdp.state_only_features:
        if actions is not None:
            a = np.asarray(actions, dtype=np.int64).ravel()
            if a.size not in (s.size, s.size - 1):
                raise FeedbackError(
                    "actions",
                    f"expected {s.size} or {s.size - 1} actions for {s.size} states, got {a.size}",
                )
            if a.size and (a.min() < 0 or a.max() >= mdp.n_actions):
                raise FeedbackError("actions", f"action index out of range [0, {mdp.n_actions})")
        if _is_one_hot(mdp):
            # bincount up to the largest state (at most S, whose S x S features exist anyway) is
            # twice as fast as np.unique on 20-step segments
            cnt = np.bincount(s)
            uniq = np.flatnonzero(cnt)
            return SparseCounts(uniq.astype(np.int32), cnt[uniq].astype(np.float64))
        return SparseCounts.from_dense(mdp.features[s].sum(axis=0))
    if actions is None:
        raise FeedbackError("actions", "required: this MDP has state-action features")
    a = np.asarray(actions, dtype=np.int64).ravel()
    if a.size != s.size:
        raise FeedbackError(
            "actions", f"expected {s.size} actions for {s.size} states, got {a.size}"
        )
    if a.min() < 0 or a.max() >= mdp.n_actions:
        raise FeedbackError("actions", f"action index out of range [0, {mdp.n_actions})")
    return SparseCounts.from_dense(mdp.features[s, a].sum(axis=0))


_ONE_HOT_CACHE: dict[int, tuple[MDP, bool]] = {}


def _is_one_hot(mdp: MDP) -> bool:
    hit = _ONE_HOT_CACHE.get(id(mdp))
    if hit is None or hit[0] is not mdp:
        f = mdp.features
        one_hot = bool(
            f.ndim == 2 and f.shape[0] == f.shape[1] and np.array_equal(f, np.eye(f.shape[0]))
        )
        hit = (mdp, one_hot)
        _ONE_HOT_CACHE[id(mdp)] = hit
    return hit[1]


@dataclass(frozen=True)
class FeedbackItem:
    """One validated piece of feedback, reduced to feature counts.

    Attributes
    ----------
    kind : {"demonstration", "preference", "star_rating", "oracle"}
    counts : tuple of SparseCounts
        One segment, or ``(preferred, rejected)`` for a preference.
    value : float or None
        Stars (int) for a rating, reward for an oracle value, else None.
    item_id : str or None
        The message's ``id``; used to report conflicts.
    source : str or None
        The station that sent it (the probabilistic model learns each source's noise).
    steps : (L, 3) int ndarray or None
        For a demonstration given as states and actions: its ``(t, s_t, a_t)``
        triples (0-based ``t``; ``a_t = -1`` where a state-only trajectory omitted its
        final action), which the causal trajectory likelihood needs.  None for a
        demonstration given as a feature count.
    """

    kind: str
    counts: tuple[SparseCounts, ...]
    value: float | None = None
    item_id: str | None = None
    source: str | None = None
    steps: np.ndarray | None = field(default=None, compare=False, repr=False)

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise FeedbackError("kind", f"unknown feedback kind {self.kind!r}")
        expected = 2 if self.kind == "preference" else 1
        if len(self.counts) != expected:
            raise FeedbackError(
                "counts", f"{self.kind} needs {expected} segment(s), got {len(self.counts)}"
            )
        if self.steps is not None:
            if self.kind != "demonstration":
                raise FeedbackError(
                    "steps", "only a demonstration carries its (step, state, action) triples"
                )
            steps = np.asarray(self.steps)
            if (
                steps.ndim != 2
                or steps.shape[1] != 3
                or not np.issubdtype(steps.dtype, np.integer)
            ):
                raise FeedbackError(
                    "steps", f"expected an (L, 3) integer array, got shape {steps.shape}"
                )


def _difference(a: SparseCounts, b: SparseCounts) -> tuple[np.ndarray, np.ndarray]:
    idx = np.concatenate([a.indices, b.indices])
    val = np.concatenate([a.values, -b.values])
    uniq, inv = np.unique(idx, return_inverse=True)
    out = np.zeros(uniq.size)
    np.add.at(out, inv, val)
    keep = out != 0
    return uniq[keep].astype(np.int32), out[keep]


def reduced_row(item: FeedbackItem) -> tuple[np.ndarray, np.ndarray, float]:
    """The row an item adds to its kind's constraint rows: ``(indices, data, value)``.

    Demonstration: its counts; preference: ``phi(preferred) - phi(rejected)``;
    star rating: its counts and the stars; oracle value: its counts and the
    reward.  :meth:`FeedbackSet.add_reduced` appends such rows in bulk (a store
    keeps them beside the payload so that a restart need not parse it again).
    """
    if item.kind == "preference":
        idx, val = _difference(item.counts[0], item.counts[1])
        return idx, val, 0.0
    counts = item.counts[0]
    value = 0.0 if item.value is None else float(item.value)
    return counts.indices.astype(np.int32), counts.values.astype(np.float64), value


@dataclass(frozen=True)
class DemonstrationTotals:
    """What a set keeps of its demonstrations besides their ids: what a solver replica is sent.

    Attributes
    ----------
    demo_sum, count_demo_sum : (K,) ndarray
        Count sums of all of them and of those known only by their count.
    n_demonstrations : int
    demo_steps : list of ndarray
        The ``(t, s, a)`` triples of those given as trajectories, in order.
    demo_step_items : list of int
        Which demonstration (its position among all of them) each ``demo_steps`` entry is.
    """

    demo_sum: np.ndarray
    n_demonstrations: int
    count_demo_sum: np.ndarray
    demo_steps: list[np.ndarray]
    demo_step_items: list[int] = field(default_factory=list)


@dataclass
class FeedbackSet:
    """All accepted feedback for one MDP, stored as sparse constraint rows.

    Parameters
    ----------
    n_features : int
        ``K``; every count vector must have indices in ``[0, K)``.

    Notes
    -----
    * ``preferences`` rows are ``phi(preferred) - phi(rejected)`` (the paper's ``Phi_P``).
    * ``star_ratings`` rows are item counts with ``values`` = stars.
    * ``oracle`` rows are counts with ``values`` = reward.
    * Demonstrations keep their running count sum and number (the paper's mean
      count); those given as states and actions also keep their ``(t, s, a)``
      triples (:attr:`demo_steps`) for the causal trajectory likelihood, and
      :attr:`count_demo_sum` sums the count-only ones.
    * ``ids`` and ``sources`` hold every item's ``id`` and ``source``, per kind.
    * ``demo_rows`` holds each demonstration's count (value 1 when it has steps), so
      that :meth:`without` can take one out of the sums.
    * ``generation`` counts the removals this set descends from (0: only ever appended).
    """

    n_features: int
    demo_sum: np.ndarray = field(init=False)
    n_demonstrations: int = field(init=False, default=0)
    count_demo_sum: np.ndarray = field(init=False)
    demo_steps: list[np.ndarray] = field(init=False)
    #: The demonstration (its row among the demonstrations) of each entry of :attr:`demo_steps`.
    demo_step_items: list[int] = field(init=False)
    preferences: GrowableRows = field(init=False)
    star_ratings: GrowableRows = field(init=False)
    oracle: GrowableRows = field(init=False)
    ids: dict[str, list[str | None]] = field(init=False)
    sources: dict[str, list[str | None]] = field(init=False)
    demo_rows: GrowableRows = field(init=False, repr=False)
    generation: int = field(init=False, default=0)

    def __post_init__(self) -> None:
        self.demo_sum = np.zeros(self.n_features)
        self.count_demo_sum = np.zeros(self.n_features)
        self.demo_steps = []
        self.demo_step_items = []
        self.preferences = GrowableRows(self.n_features)
        self.star_ratings = GrowableRows(self.n_features)
        self.oracle = GrowableRows(self.n_features)
        self.demo_rows = GrowableRows(self.n_features)
        self.ids = {k: [] for k in KINDS}
        self.sources = {k: [] for k in KINDS}

    # ---------------------------------------------------------------- append
    def _check(self, counts: SparseCounts, field_name: str) -> None:
        if counts.indices.size and (
            counts.indices.min() < 0 or counts.indices.max() >= self.n_features
        ):
            raise FeedbackError(field_name, f"feature index out of range [0, {self.n_features})")
        if not np.all(np.isfinite(counts.values)):
            raise FeedbackError(field_name, "feature counts must be finite")

    def _meta(self, kind: str, item_id: str | None, source: str | None) -> None:
        self.ids[kind].append(item_id)
        # interned: a station sends thousands of items, which then share one string
        self.sources[kind].append(sys.intern(source) if source else source)

    def add_demonstration(
        self,
        counts: SparseCounts,
        *,
        item_id: str | None = None,
        source: str | None = None,
        steps: np.ndarray | None = None,
    ) -> None:
        """Add one demonstration's feature count (a full-horizon trajectory) and, if known, its steps."""
        self._check(counts, "trajectory")
        if steps is not None:
            steps = np.asarray(steps, dtype=np.int32).reshape(-1, 3)
            if steps.size and (steps[:, :2].min() < 0 or steps[:, 2].min() < -1):
                raise FeedbackError(
                    "steps", "steps and states must be >= 0, actions >= -1 (omitted)"
                )
        np.add.at(self.demo_sum, counts.indices, counts.values)
        if steps is None:
            np.add.at(self.count_demo_sum, counts.indices, counts.values)
        else:
            self.demo_steps.append(steps)
            self.demo_step_items.append(self.n_demonstrations)
        self.demo_rows.append(
            counts.indices.astype(np.int32), counts.values, 0.0 if steps is None else 1.0
        )
        self.n_demonstrations += 1
        self._meta("demonstration", item_id, source)

    def add_preference(
        self,
        preferred: SparseCounts,
        rejected: SparseCounts,
        *,
        item_id: str | None = None,
        source: str | None = None,
    ) -> None:
        """Add ``preferred >= rejected``."""
        self._check(preferred, "preferred")
        self._check(rejected, "rejected")
        idx, val = _difference(preferred, rejected)
        self.preferences.append(idx, val)
        self._meta("preference", item_id, source)

    def add_star_rating(
        self,
        counts: SparseCounts,
        stars: int,
        *,
        item_id: str | None = None,
        source: str | None = None,
    ) -> None:
        """Add a segment rated ``stars`` (an integer)."""
        self._add_valued_segment("star_rating", counts, stars, item_id, source)

    def add_oracle(
        self,
        counts: SparseCounts,
        reward: float,
        *,
        item_id: str | None = None,
        source: str | None = None,
    ) -> None:
        """Add ``theta . phi(segment) == reward``."""
        self._add_valued_segment("oracle", counts, reward, item_id, source)

    def _add_valued_segment(
        self,
        kind: Literal["star_rating", "oracle"],
        counts: SparseCounts,
        value: float,
        item_id: str | None,
        source: str | None,
    ) -> None:
        """Append one segment with its value: a star rating (an integer) or an oracle reward.

        Raises
        ------
        FeedbackError
            Counts out of range or not finite, stars not an integer, a reward not finite.
        """
        self._check(counts, "segment")
        if kind == "star_rating":
            if int(value) != value:
                raise FeedbackError("stars", f"must be an integer, got {value!r}")
            rows = self.star_ratings
        else:
            if not np.isfinite(value):
                raise FeedbackError("reward", "must be finite")
            rows = self.oracle
        rows.append(counts.indices, counts.values, float(value))
        self._meta(kind, item_id, source)

    def add(self, item: FeedbackItem) -> None:
        """Append a :class:`FeedbackItem` of any kind."""
        meta = {"item_id": item.item_id, "source": item.source}
        if item.kind == "demonstration":
            self.add_demonstration(item.counts[0], steps=item.steps, **meta)
        elif item.kind == "preference":
            self.add_preference(item.counts[0], item.counts[1], **meta)
        elif item.value is None:
            raise FeedbackError("value", f"a {item.kind} item needs its value")
        elif item.kind == "star_rating":
            self.add_star_rating(item.counts[0], int(item.value), **meta)
        else:
            self.add_oracle(item.counts[0], float(item.value), **meta)

    def extend(self, items: Iterable[FeedbackItem]) -> None:
        """Append many items."""
        for item in items:
            self.add(item)

    def add_reduced(
        self,
        kind: str,
        indptr: np.ndarray,
        indices: np.ndarray,
        data: np.ndarray,
        values: np.ndarray,
        ids: Sequence[str | None],
        sources: Sequence[str | None] | None = None,
    ) -> None:
        """Append many items of one kind given as their :func:`reduced_row` s (CSR pieces).

        The same checks as the one-item methods run, vectorised; on a failure
        nothing is appended.

        Raises
        ------
        FeedbackError
            An index outside ``[0, K)``, a non-finite number, or non-integer stars.
        """
        if kind not in KINDS:
            raise FeedbackError("kind", f"unknown feedback kind {kind!r}")
        n = int(values.size)
        if (
            len(ids) != n
            or indptr.size != n + 1
            or int(indptr[-1]) != indices.size
            or indices.size != data.size
        ):
            raise FeedbackError("rows", "inconsistent CSR pieces")
        if indices.size and (int(indices.min()) < 0 or int(indices.max()) >= self.n_features):
            raise FeedbackError("rows", f"feature index out of range [0, {self.n_features})")
        if not (np.all(np.isfinite(data)) and np.all(np.isfinite(values))):
            raise FeedbackError("rows", "feature counts and values must be finite")
        if kind == "star_rating" and np.any(values != np.round(values)):
            raise FeedbackError("stars", "must be integers")
        if sources is not None and len(sources) != n:
            raise FeedbackError("sources", f"{len(sources)} sources for {n} rows")
        if kind == "demonstration":  # counts only: these rows carry no steps
            if np.any(values != 0):
                raise FeedbackError(
                    "rows",
                    "a demonstration row with a value holds steps, not a feature count "
                    "(see io.reduced.steps_item)",
                )
            np.add.at(self.demo_sum, indices, data)
            np.add.at(self.count_demo_sum, indices, data)
            self.n_demonstrations += n
            self.demo_rows.append_rows(np.asarray(indptr, dtype=np.int64), indices, data, values)
        else:
            rows = {
                "preference": self.preferences,
                "star_rating": self.star_ratings,
                "oracle": self.oracle,
            }[kind]
            rows.append_rows(
                np.asarray(indptr, dtype=np.int64),
                indices,
                data,
                np.zeros(n) if kind == "preference" else values,
            )
        self.ids[kind].extend(ids)
        self.sources[kind].extend(
            [sys.intern(x) if x else x for x in sources] if sources is not None else [None] * n
        )

    # ----------------------------------------------------------------- views
    @property
    def phi_hat(self) -> np.ndarray:
        """Mean demonstration feature count (zeros when there are none)."""
        if self.n_demonstrations == 0:
            return np.zeros(self.n_features)
        return self.demo_sum / self.n_demonstrations

    @property
    def n_count_demonstrations(self) -> int:
        """Demonstrations known only by their feature count (no steps)."""
        return self.n_demonstrations - len(self.demo_steps)

    def counts_by_kind(self) -> dict[str, int]:
        """Number of items of each kind."""
        return {
            "demonstration": self.n_demonstrations,
            "preference": self.preferences.n_rows,
            "star_rating": self.star_ratings.n_rows,
            "oracle": self.oracle.n_rows,
        }

    def __len__(self) -> int:
        return sum(self.counts_by_kind().values())

    @property
    def n_constraint_rows(self) -> int:
        """Rows the solver carries multipliers for (preferences + 2 x ratings + oracle)."""
        return self.preferences.n_rows + 2 * self.star_ratings.n_rows + self.oracle.n_rows

    def snapshot(self) -> FeedbackSet:
        """A frozen copy-on-nothing view for a solver thread while appends continue.

        The caller must not append concurrently *during* this call (hold the same
        lock that guards appends); afterwards both objects are independent.
        """
        snap = FeedbackSet.__new__(FeedbackSet)
        snap.n_features = self.n_features
        snap.demo_sum = self.demo_sum.copy()
        snap.count_demo_sum = self.count_demo_sum.copy()
        snap.demo_steps = self.demo_steps[:]
        snap.demo_step_items = self.demo_step_items[:]
        snap.n_demonstrations = self.n_demonstrations
        snap.preferences = self.preferences.snapshot()
        snap.star_ratings = self.star_ratings.snapshot()
        snap.oracle = self.oracle.snapshot()
        snap.demo_rows = self.demo_rows.snapshot()
        snap.generation = self.generation
        snap.ids = {k: v[:] for k, v in self.ids.items()}
        snap.sources = {k: v[:] for k, v in self.sources.items()}
        return snap

    def demonstration_totals(self) -> DemonstrationTotals:
        """The demonstrations' sums and steps (copies)."""
        return DemonstrationTotals(
            self.demo_sum.copy(),
            self.n_demonstrations,
            self.count_demo_sum.copy(),
            list(self.demo_steps),
            list(self.demo_step_items),
        )

    def without(
        self,
        removed: dict[str, np.ndarray],
        demonstrations: DemonstrationTotals | None = None,
        *,
        in_place: bool = False,
    ) -> FeedbackSet:
        """A new set without the items at ``removed[kind]`` (positions within each kind), next generation.

        The rows kept keep their order; this set is left as it is (a solver may hold its
        snapshot), unless ``in_place``.  Cost: one pass over the rows of each kind with removals.

        Parameters
        ----------
        removed : dict of str to array of int
            Positions, within each kind, of the items to leave out.
        demonstrations : DemonstrationTotals, optional
            The demonstrations' totals after the removal, for a set that does not keep
            their counts (a solver worker's replica); default: computed from ``demo_rows``.
        in_place : bool
            Compress the rows within this set's buffers (:meth:`GrowableRows.select`),
            which the new set then owns: this set and its snapshots must not be used
            again.  For a set whose buffers nothing else reads (a solver worker's replica,
            the learner's set while its solver runs in another process).

        Raises
        ------
        FeedbackError
            A position outside its kind, or demonstrations to remove whose counts are not kept.
        """
        counts = self.counts_by_kind()
        keep: dict[str, np.ndarray] = {}
        for kind in KINDS:
            pos = np.asarray(removed.get(kind, ()), dtype=np.int64).ravel()
            mask = np.ones(counts[kind], dtype=bool)
            if pos.size:
                if pos.min() < 0 or pos.max() >= counts[kind]:
                    raise FeedbackError(kind, f"position outside the {counts[kind]} items held")
                mask[pos] = False
            keep[kind] = mask
        out = FeedbackSet(self.n_features)
        out.generation = self.generation + 1
        for kind in KINDS:
            flags = keep[kind].tolist()
            out.ids[kind] = list(itertools.compress(self.ids[kind], flags))
            out.sources[kind] = list(itertools.compress(self.sources[kind], flags))
        for kind, attr in (
            ("preference", "preferences"),
            ("star_rating", "star_ratings"),
            ("oracle", "oracle"),
        ):
            src, mask = getattr(self, attr), keep[kind]
            if mask.all():
                setattr(out, attr, src if in_place else src.snapshot())
            else:
                setattr(out, attr, src.select(mask, in_place=in_place))
        mask = keep["demonstration"]
        if demonstrations is not None:
            out.demo_sum = demonstrations.demo_sum.copy()
            out.count_demo_sum = demonstrations.count_demo_sum.copy()
            out.n_demonstrations = int(demonstrations.n_demonstrations)
            out.demo_steps = list(demonstrations.demo_steps)
            out.demo_step_items = list(demonstrations.demo_step_items)
            if out.n_demonstrations != int(mask.sum()):
                raise FeedbackError("demonstration", "totals do not match the demonstrations kept")
            return out
        if mask.all():
            out.demo_sum, out.count_demo_sum = self.demo_sum.copy(), self.count_demo_sum.copy()
            out.n_demonstrations, out.demo_steps = self.n_demonstrations, list(self.demo_steps)
            out.demo_step_items = list(self.demo_step_items)
            out.demo_rows = self.demo_rows if in_place else self.demo_rows.snapshot()
            return out
        rows = self.demo_rows
        if rows.n_rows != self.n_demonstrations:
            raise FeedbackError(
                "demonstration", "this set does not keep its demonstrations' counts"
            )
        has_steps = rows.values != 0
        step_of = np.cumsum(has_steps) - 1
        kept_steps = step_of[mask & has_steps].tolist()
        out.demo_steps = [self.demo_steps[j] for j in kept_steps]
        # each kept steps entry names its demonstration by its new position among those kept
        position = np.cumsum(mask) - 1
        out.demo_step_items = [int(position[self.demo_step_items[j]]) for j in kept_steps]
        out.demo_rows = rows.select(mask, in_place=in_place)
        mat = out.demo_rows.matrix()
        out.n_demonstrations = int(mask.sum())
        out.demo_sum = np.asarray(mat.sum(axis=0)).ravel()
        out.count_demo_sum = np.asarray(mat[~has_steps[mask]].sum(axis=0)).ravel()
        return out

    def nbytes(self) -> int:
        """Approximate memory held by the numeric buffers (excludes the id lists)."""
        return (
            self.demo_sum.nbytes
            + self.preferences.nbytes()
            + self.star_ratings.nbytes()
            + self.oracle.nbytes()
        )
