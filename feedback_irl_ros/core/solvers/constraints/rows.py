"""The scaled constraint rows of a growing feedback set, kept by the solver across calls.

The rows are those of :mod:`.system` (same scaling, same blocks, same
reward-level coupling), but stored so that a call pays for the feedback that is
new since the previous one, not for the whole lifetime of the store:

* **Append order.**  Every row gets an internal id when it is appended and keeps
  it: a preference, an oracle value and the two rows of a star rating (under,
  over) each go to the end.  Solver vectors (multipliers, residuals, the
  screening and penalty-model row sets) are indexed by these ids, so nothing
  already held moves when feedback arrives.  Per block, :meth:`block_rows` maps
  the block's rows, in feedback order, to their ids: that is how multipliers
  travel in and out per block (:class:`~feedback_irl_ros.core.solvers.types.SolverState`).
* **No copy of the matrix.**  ``A`` is the feedback's own rows (zero-copy CSR
  views of :class:`~feedback_irl_ros.core.sparse_rows.GrowableRows`) times a per-row factor
  ``sign / |phi_i|``: ``A theta`` is one product per kind, scaled and scattered
  to the ids; ``A^T mu`` gathers, scales and multiplies the transposed views.
  Rows are materialised only for small subsets (:meth:`take`: the working rows
  of a screen, the penalty model's quadratic-region rows).
* **Per-row arrays grow** (:class:`~feedback_irl_ros.core.buffers.GrowableArray`): scale, factor,
  offset, level coupling, activity, equality, 1-norm.  An append writes its
  own rows (:attr:`SyncReport.rows_written`); buffers double when full
  (:attr:`SyncReport.entries_moved`, amortised O(1) per row).
* **New star levels** renumber the reward levels of every rating (a rating's
  threshold index is its level's rank), so the star coupling is rewritten for
  all ratings then: at most once per distinct star value in a lifetime.

:meth:`sync` detects a feedback set that is not an extension of the rows held
(fewer rows, or a prefix that differs in its non-zero count or in probed rows)
and rebuilds from scratch.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from ...buffers import GrowableArray
from ...feedback import FeedbackSet, GrowableRows
from ..types import BLOCKS
from .reward_levels import AppendableGroupIndex

__all__ = ["ROW_KINDS", "ConstraintRows", "SyncReport"]

#: Feedback kinds that carry constraint rows, with the block codes of their rows.
ROW_KINDS: tuple[str, ...] = ("preference", "oracle", "star_rating")
_CODE = {b: i for i, b in enumerate(BLOCKS)}  # preference 0, oracle 1, star_under 2, star_over 3
#: Use the rows with a non-zero multiplier for ``A^T mu`` when they are fewer than this fraction of all rows.
_SPARSE_FRACTION = 1.0 / 32.0
#: Feedback rows appended per vectorised pass: bounds the temporaries of a large first sync (1M rows of 37
#: entries at once took 600 MB of them).
_APPEND_CHUNK = 65_536


@dataclass(frozen=True)
class SyncReport:
    """What :meth:`ConstraintRows.sync` did.

    Attributes
    ----------
    appended : dict of str to int
        Feedback rows appended per kind.
    appended_rows : int
        Constraint rows appended (a star rating has two).
    rebuilt : bool
        The feedback was not an extension of the rows held: everything was rebuilt.
    levels_changed : bool
        A new star level renumbered the reward levels (the star coupling was rewritten).
    rows_written : int
        Per-row entries computed (appended rows, plus every star row on a level change,
        plus every row on a rebuild).
    entries_moved : int
        Entries copied because buffers grew, or re-sorted by the group index (amortised).
    """

    appended: dict
    appended_rows: int
    rebuilt: bool
    levels_changed: bool
    rows_written: int
    entries_moved: int

    @property
    def changed(self) -> bool:
        """Whether any row, level or id changed."""
        return self.rebuilt or self.levels_changed or self.appended_rows > 0


def _row_sums(values: np.ndarray, indptr: np.ndarray) -> np.ndarray:
    """Per-row sums of a CSR piece (``indptr`` relative, starting at 0); 0 for empty rows."""
    n = indptr.size - 1
    out = np.zeros(n)
    lengths = np.diff(indptr)
    nonempty = lengths > 0
    if values.size and nonempty.any():
        out[nonempty] = np.add.reduceat(values, indptr[:-1][nonempty])
    return out


class ConstraintRows:
    """Scaled constraint rows in append order, grown call by call from a :class:`FeedbackSet`.

    Parameters
    ----------
    n_features : int
        ``K``.
    """

    def __init__(self, n_features: int) -> None:
        self.n_features = int(n_features)
        self._probe = np.random.default_rng(0x5EED).uniform(0.5, 1.5, self.n_features)
        #: The :attr:`FeedbackSet.generation` of the rows held: another one (items were forgotten) rebuilds.
        self.generation = 0
        self._clear()
        self.total_rows_written = 0

    # ------------------------------------------------------------------ storage
    def _clear(self) -> None:
        f8, i8, b1 = np.float64, np.int64, np.bool_
        self._block = GrowableArray(np.int8)  # block code of every row
        self._local = GrowableArray(
            i8
        )  # row of its kind in the feedback (the rating, for star rows)
        self._scale = GrowableArray(f8)  # |phi_i| (1 for an empty row)
        self._c = GrowableArray(f8)  # scaled offset (oracle reward / scale)
        self._eta_index = GrowableArray(i8)  # reward level coupled to (-1: none)
        self._eta_coef = GrowableArray(f8)  # its coefficient (0: none)
        self._active = GrowableArray(b1)  # False for a star side without a threshold
        self._equality = GrowableArray(b1)  # oracle rows
        self._norm_1 = GrowableArray(f8)  # |a_i|_1
        self._norm_2 = GrowableArray(b1)  # |a_i|_2: exactly 1 (True), or 0 for an empty row
        # phi_i . w (a fixed random w) of the probed feedback rows of each kind: rows 2**k and the last one
        self._signatures: dict[str, dict[int, float]] = {k: {} for k in ROW_KINDS}
        self._pos = {
            b: GrowableArray(i8) for b in BLOCKS
        }  # ids of each block's rows, in feedback order
        self._kind_factor = {
            k: GrowableArray(f8) for k in ROW_KINDS
        }  # 1 / scale, in feedback order
        self._inactive = GrowableArray(i8)  # ids of inactive rows
        self._star_level = GrowableArray(i8)  # level index of every rating
        self.levels = np.zeros(0)
        # terms of the eta-step: rows coupled to a reward level, in id order
        self._eta_rows = GrowableArray(i8)
        self._eta_item = GrowableArray(i8)
        self._eta_group = GrowableArray(i8)
        self._eta_coef_terms = GrowableArray(f8)
        self._eta_scale_terms = GrowableArray(f8)
        self._eta_group_index = AppendableGroupIndex(0)
        self._held = {k: (0, 0) for k in ROW_KINDS}  # feedback rows and non-zeros held per kind
        self._mats: dict[str, sp.csr_matrix] = {}
        self.phi_hat = np.zeros(self.n_features)

    def _buffers(self) -> list:
        return [
            self._block,
            self._local,
            self._scale,
            self._c,
            self._eta_index,
            self._eta_coef,
            self._active,
            self._equality,
            self._norm_1,
            self._norm_2,
            self._inactive,
            self._star_level,
            self._eta_rows,
            self._eta_item,
            self._eta_group,
            self._eta_coef_terms,
            self._eta_scale_terms,
            *self._pos.values(),
            *self._kind_factor.values(),
        ]

    def _moved(self) -> int:
        return sum(b.moved for b in self._buffers()) + self._eta_group_index.moved

    # ------------------------------------------------------------------ views
    @property
    def n_rows(self) -> int:
        """Constraint rows ``m``."""
        return len(self._block)

    @property
    def shape(self) -> tuple[int, int]:
        """``(m, K)`` of ``A``."""
        return self.n_rows, self.n_features

    @property
    def n_thresholds(self) -> int:
        """Reward levels ``eta``."""
        return max(int(self.levels.size) - 1, 0)

    @property
    def block(self) -> np.ndarray:
        """(m,) int8: block code of every row (index into :data:`.constraints.BLOCKS`)."""
        return self._block.view

    @property
    def scale(self) -> np.ndarray:
        """(m,): row scale ``s`` (to report violations in natural units)."""
        return self._scale.view

    @property
    def c(self) -> np.ndarray:
        """(m,): scaled offsets."""
        return self._c.view

    @property
    def eta_index(self) -> np.ndarray:
        """(m,) int: reward level each row couples to, -1 for none."""
        return self._eta_index.view

    @property
    def eta_coef(self) -> np.ndarray:
        """(m,): coefficient of that level (``+-1/s``), 0 for none."""
        return self._eta_coef.view

    @property
    def active(self) -> np.ndarray:
        """(m,) bool: False for star rows without a threshold on that side."""
        return self._active.view

    @property
    def equality(self) -> np.ndarray:
        """(m,) bool: oracle rows."""
        return self._equality.view

    @property
    def norm_1(self) -> np.ndarray:
        """(m,): ``|a_i|_1``."""
        return self._norm_1.view

    @property
    def norm_2(self) -> np.ndarray:
        """(m,) bool: ``|a_i|_2``, which is 1 by construction (0 for an empty row)."""
        return self._norm_2.view

    @property
    def inactive_rows(self) -> np.ndarray:
        """Ids of the inactive rows."""
        return self._inactive.view

    @property
    def eta_rows(self) -> np.ndarray:
        """Ids of the rows coupled to a reward level, ascending (the eta-step's terms)."""
        return self._eta_rows.view

    @property
    def eta_item(self) -> np.ndarray:
        """The rating of every eta-step term (row of ``feedback.star_ratings``)."""
        return self._eta_item.view

    @property
    def eta_group(self) -> np.ndarray:
        """The reward level of every eta-step term."""
        return self._eta_group.view

    @property
    def eta_coef_terms(self) -> np.ndarray:
        """The level coefficient of every eta-step term (``-1/s`` below the level, ``+1/s`` above)."""
        return self._eta_coef_terms.view

    @property
    def eta_scale_terms(self) -> np.ndarray:
        """The row scale of every eta-step term."""
        return self._eta_scale_terms.view

    @property
    def eta_index_of_terms(self) -> AppendableGroupIndex:
        """Group index of the eta-step terms by reward level."""
        return self._eta_group_index

    def block_rows(self, block: str) -> np.ndarray:
        """Ids of ``block``'s rows, in feedback order."""
        return self._pos[block].view

    def block_sizes(self) -> dict[str, int]:
        """Rows per block, in :data:`.constraints.BLOCKS` order."""
        return {b: len(self._pos[b]) for b in BLOCKS}

    def nbytes(self) -> int:
        """Bytes held by the per-row buffers (capacity included; the matrix is the feedback's)."""
        return sum(b.nbytes() for b in self._buffers())

    # ------------------------------------------------------------------ sync
    def _extends(self, feedback: FeedbackSet) -> bool:
        """Whether ``feedback`` starts with the rows held.

        Checked: the row counts, the non-zeros of the rows held, and the scale, value
        and content signature of the probed rows (rows ``2**k`` and the last one held,
        O(log n)).  A set that is not an extension yet agrees in all of these is not
        detected; a FeedbackSet only ever grows, so that takes a caller handing over a
        different set of exactly the same shape (:meth:`ConstraintSolver.reset` then).
        """
        if feedback.n_features != self.n_features:
            return False
        if feedback.generation != self.generation:
            return False  # items were removed: the rows held are not a prefix of these
        for kind, rows in self._kinds(feedback):
            n, nnz = self._held[kind]
            if rows.n_rows < n:
                return False
            if n == 0:
                continue
            if int(rows.matrix().indptr[n]) != nnz:
                return False
            first_block = "star_under" if kind == "star_rating" else kind
            mat = rows.matrix()
            for i, signature in self._signatures[kind].items():
                row_id = self._pos[first_block].view[i]
                if rows.norms[i] != self._scale.view[row_id]:
                    return False
                if self._signature_of(mat, i) != signature:
                    return False
                value = rows.values[i]
                if kind == "oracle" and value / rows.norms[i] != self._c.view[row_id]:
                    return False
                if kind == "star_rating" and value != self.levels[self._star_level.view[i]]:
                    return False
        return True

    @staticmethod
    def _kinds(feedback: FeedbackSet) -> tuple[tuple[str, GrowableRows], ...]:
        return (
            ("preference", feedback.preferences),
            ("oracle", feedback.oracle),
            ("star_rating", feedback.star_ratings),
        )

    def sync(self, feedback: FeedbackSet) -> SyncReport:
        """Append the rows of ``feedback`` beyond those held (or rebuild if it is not an extension).

        Afterwards the products use ``feedback``'s buffers (views; the caller keeps
        ``feedback`` alive while it uses this object).  Cost: the new rows (and their
        non-zeros), plus every star row when a new star level appears.
        """
        moved_before = self._moved()
        held_before = self.n_rows
        rebuilt = not self._extends(feedback)
        if rebuilt:
            self._clear()
            moved_before = 0
        written = 0
        appended = {}
        m_before = self.n_rows
        levels_changed = False
        star = feedback.star_ratings
        n_star_held = self._held["star_rating"][0]
        if star.n_rows > n_star_held:
            new_levels = np.unique(star.values[n_star_held:])
            if not np.isin(new_levels, self.levels).all():
                levels_changed = n_star_held > 0
                self.levels = np.union1d(self.levels, new_levels)
        for kind, rows in self._kinds(feedback):
            n0 = self._held[kind][0]
            n1 = rows.n_rows
            appended[kind] = n1 - n0
            for start in range(n0, n1, _APPEND_CHUNK):
                written += self._append(kind, rows, start, min(start + _APPEND_CHUNK, n1))
            self._held[kind] = (n1, int(rows.matrix().indptr[n1]) if n1 else 0)
            self._mats[kind] = rows.matrix()
        if levels_changed:
            written += self._recouple_stars(star)
        self.phi_hat = feedback.phi_hat
        self.generation = feedback.generation
        self.total_rows_written += written
        return SyncReport(
            appended=appended,
            appended_rows=self.n_rows - m_before,
            rebuilt=rebuilt and held_before > 0,
            levels_changed=levels_changed,
            rows_written=written,
            entries_moved=self._moved() - moved_before,
        )

    def _star_coupling(self, level: np.ndarray, scale: np.ndarray) -> tuple:
        """(eta_index, eta_coef, active) of the under and the over rows of ratings at ``level``."""
        top = self.levels.size - 1
        has_under = level < top
        has_over = level > 0
        under = (np.where(has_under, level, -1), np.where(has_under, -1.0 / scale, 0.0), has_under)
        over = (np.where(has_over, level - 1, -1), np.where(has_over, 1.0 / scale, 0.0), has_over)
        return under, over

    def _append(self, kind: str, rows: GrowableRows, n0: int, n1: int) -> int:
        """Append feedback rows ``n0:n1`` of one kind; returns the constraint rows written."""
        mat = rows.matrix()
        ip = mat.indptr[n0 : n1 + 1].astype(np.int64)
        lo, hi = int(ip[0]), int(ip[-1])
        rel = ip - lo
        scale = rows.norms[n0:n1]
        inv = 1.0 / scale
        norm_1 = _row_sums(np.abs(mat.data[lo:hi]), rel) * inv
        norm_2 = np.diff(rel) > 0
        self._add_probes(kind, mat, n0, n1)
        k = n1 - n0
        local = np.arange(n0, n1, dtype=np.int64)
        self._kind_factor[kind].extend(inv)
        start = self.n_rows
        if kind != "star_rating":
            code = _CODE[kind]
            oracle = kind == "oracle"
            self._pos[kind].extend(np.arange(start, start + k, dtype=np.int64))
            self._block.extend(np.full(k, code, np.int8))
            self._local.extend(local)
            self._scale.extend(scale)
            self._c.extend(rows.values[n0:n1] / scale if oracle else np.zeros(k))
            self._eta_index.extend(np.full(k, -1, np.int64))
            self._eta_coef.extend(np.zeros(k))
            self._active.extend(np.ones(k, bool))
            self._equality.extend(np.full(k, oracle))
            self._norm_1.extend(norm_1)
            self._norm_2.extend(norm_2)
            return k
        # ratings: two rows each, (under, over) side by side
        level = np.searchsorted(self.levels, rows.values[n0:n1]).astype(np.int64)
        self._star_level.extend(level)
        under, over = self._star_coupling(level, scale)
        ids = start + 2 * np.arange(k, dtype=np.int64)
        self._pos["star_under"].extend(ids)
        self._pos["star_over"].extend(ids + 1)

        def pairs(a: np.ndarray, b: np.ndarray) -> np.ndarray:
            return np.stack([a, b], axis=1).ravel()

        self._block.extend(
            pairs(
                np.full(k, _CODE["star_under"], np.int8), np.full(k, _CODE["star_over"], np.int8)
            )
        )
        self._local.extend(pairs(local, local))
        self._scale.extend(pairs(scale, scale))
        self._c.extend(np.zeros(2 * k))
        eta_index = pairs(under[0], over[0])
        eta_coef = pairs(under[1], over[1])
        active = pairs(under[2], over[2])
        self._eta_index.extend(eta_index)
        self._eta_coef.extend(eta_coef)
        self._active.extend(active)
        self._equality.extend(np.zeros(2 * k, bool))
        self._norm_1.extend(pairs(norm_1, norm_1))
        self._norm_2.extend(pairs(norm_2, norm_2))
        all_ids = pairs(ids, ids + 1)
        self._inactive.extend(all_ids[~active])
        coupled = eta_index >= 0
        self._eta_rows.extend(all_ids[coupled])
        self._eta_item.extend(pairs(local, local)[coupled])
        self._eta_group.extend(eta_index[coupled])
        self._eta_coef_terms.extend(eta_coef[coupled])
        self._eta_scale_terms.extend(pairs(scale, scale)[coupled])
        self._eta_group_index.n_groups = self.n_thresholds
        self._eta_group_index.extend(eta_index[coupled])
        return 2 * k

    def _signature_of(self, mat: sp.csr_matrix, i: int) -> float:
        """``phi_i . w`` of feedback row ``i`` (the fixed random ``w``): a probe of the row's content.

        ``math.fsum`` of the elementwise products is exactly rounded, so the value
        does not depend on summation order or buffer alignment (a replica's rows
        give the same bits as the original's).
        """
        lo, hi = int(mat.indptr[i]), int(mat.indptr[i + 1])
        return math.fsum((mat.data[lo:hi] * self._probe[mat.indices[lo:hi]]).tolist())

    def _add_probes(self, kind: str, mat: sp.csr_matrix, n0: int, n1: int) -> None:
        """Probe rows of feedback rows ``n0:n1``: every power of two and the new last row (O(log n) kept)."""
        probes = self._signatures[kind]
        last = n0 - 1
        if last > 0 and last & (
            last - 1
        ):  # the previous last row, unless it is a power of two (kept for good)
            probes.pop(last, None)
        rows = {n1 - 1} | ({0} if n0 == 0 else set())
        p = 1
        while p < n1:
            if p >= n0:
                rows.add(p)
            p <<= 1
        for i in sorted(rows):
            probes[i] = self._signature_of(mat, i)

    def _recouple_stars(self, star: GrowableRows) -> int:
        """Renumber every rating's reward levels after new ones appeared; returns the rows written."""
        n = star.n_rows
        level = np.searchsorted(self.levels, star.values[:n]).astype(np.int64)
        self._star_level.clear()
        self._star_level.extend(level)
        scale = star.norms[:n]
        under, over = self._star_coupling(level, scale)
        eta_index, eta_coef, active = self._eta_index.view, self._eta_coef.view, self._active.view
        for ids, (idx, coef, act) in (
            (self._pos["star_under"].view, under),
            (self._pos["star_over"].view, over),
        ):
            eta_index[ids] = idx
            eta_coef[ids] = coef
            active[ids] = act
        self._inactive.clear()
        self._inactive.extend(np.flatnonzero(~active))
        rows = np.flatnonzero(eta_index >= 0)
        self._eta_rows.clear()
        self._eta_rows.extend(rows)
        for buffer, values in (
            (self._eta_item, self._local.view[rows]),
            (self._eta_group, eta_index[rows]),
            (self._eta_coef_terms, eta_coef[rows]),
            (self._eta_scale_terms, self._scale.view[rows]),
        ):
            buffer.clear()
            buffer.extend(values)
        self._eta_group_index.reset(eta_index[rows], self.n_thresholds)
        return 2 * n

    # ------------------------------------------------------------------ products
    def products(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(A @ theta, phi_star @ theta)``: every row's scaled product, and every rating's reward."""
        y = np.empty(self.n_rows)
        x_star = np.zeros(0)
        for kind in ROW_KINDS:
            mat = self._mats.get(kind)
            if mat is None or mat.shape[0] == 0:
                continue
            x = mat @ theta
            t = x * self._kind_factor[kind].view
            if kind == "star_rating":
                x_star = x
                y[self._pos["star_under"].view] = t
                y[self._pos["star_over"].view] = -t
            else:
                y[self._pos[kind].view] = -t if kind == "preference" else t
        return y, x_star

    def held(self) -> dict[str, int]:
        """Feedback rows held per kind (``preference``, ``oracle``, ``star_rating``)."""
        return {k: n for k, (n, _) in self._held.items()}

    def products_since(
        self, theta: np.ndarray, held: dict[str, int], first_row: int
    ) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`products` of the rows appended since the rows of each kind were ``held`` (ids from
        ``first_row`` on): ``(A @ theta of those rows, rewards of the new ratings)``, computed exactly as
        :meth:`products` computes them.  Cost: the new rows."""
        y = np.empty(self.n_rows - first_row)
        x_star = np.zeros(0)
        for kind in ROW_KINDS:
            mat = self._mats.get(kind)
            n0 = held.get(kind, 0)
            if mat is None or mat.shape[0] <= n0:
                continue
            x = mat[n0:] @ theta
            t = x * self._kind_factor[kind].view[n0:]
            if kind == "star_rating":
                x_star = x
                y[self._pos["star_under"].view[n0:] - first_row] = t
                y[self._pos["star_over"].view[n0:] - first_row] = -t
            else:
                y[self._pos[kind].view[n0:] - first_row] = -t if kind == "preference" else t
        return y, x_star

    def rmatvec(self, mu: np.ndarray) -> np.ndarray:
        """``A.T @ mu`` (from the rows with ``mu != 0`` alone when they are few)."""
        out = np.zeros(self.n_features)
        if not self.n_rows:
            return out
        nz = np.flatnonzero(mu)
        if nz.size <= _SPARSE_FRACTION * self.n_rows:
            if nz.size:
                out += self.take(nz).T @ mu[nz]
            return out
        for kind in ROW_KINDS:
            mat = self._mats.get(kind)
            if mat is None or mat.shape[0] == 0:
                continue
            f = self._kind_factor[kind].view
            if kind == "star_rating":
                w = (mu[self._pos["star_under"].view] - mu[self._pos["star_over"].view]) * f
            elif kind == "preference":
                w = -mu[self._pos[kind].view] * f
            else:
                w = mu[self._pos[kind].view] * f
            out += mat.T @ w
        return out

    def take(self, rows: np.ndarray) -> sp.csr_matrix:
        """The scaled rows ``A[rows]`` as a CSR matrix (in the order given). Cost: their non-zeros."""
        rows = np.asarray(rows, dtype=np.int64)
        n = rows.size
        blk = self._block.view[rows]
        loc = self._local.view[rows]
        starts = np.zeros(n, dtype=np.int64)
        lengths = np.zeros(n, dtype=np.int64)
        sources = []
        for kind, codes in (("preference", (0,)), ("oracle", (1,)), ("star_rating", (2, 3))):
            mat = self._mats.get(kind)
            if mat is None:
                continue
            sel = (
                np.flatnonzero(np.isin(blk, codes))
                if len(codes) > 1
                else np.flatnonzero(blk == codes[0])
            )
            if not sel.size:
                continue
            ip = mat.indptr
            starts[sel] = ip[loc[sel]]
            lengths[sel] = ip[loc[sel] + 1] - starts[sel]
            sources.append((mat, sel))
        indptr = np.zeros(n + 1, dtype=np.int64)
        np.cumsum(lengths, out=indptr[1:])
        total = int(indptr[-1])
        index_dtype = np.int32 if total <= np.iinfo(np.int32).max else np.int64
        indices = np.empty(total, dtype=index_dtype)
        data = np.empty(total)
        sign = np.where((blk == _CODE["preference"]) | (blk == _CODE["star_over"]), -1.0, 1.0)
        factor = sign / self._scale.view[rows]
        for mat, sel in sources:
            length = lengths[sel]
            count = int(length.sum())
            if not count:
                continue
            which = np.repeat(np.arange(sel.size), length)
            within = np.arange(count, dtype=np.int64) - np.repeat(
                np.cumsum(length) - length, length
            )
            src = starts[sel][which] + within
            dst = indptr[sel][which] + within
            indices[dst] = mat.indices[src]
            data[dst] = mat.data[src] * factor[sel][which]
        out = sp.csr_matrix(
            (data, indices, indptr.astype(index_dtype)), shape=(n, self.n_features)
        )
        out.has_sorted_indices = True
        return out

    def matrix(self) -> sp.csr_matrix:
        """Every row as a CSR matrix in id order (a copy: for tests and diagnostics)."""
        return self.take(np.arange(self.n_rows))

    def residual(
        self, theta: np.ndarray, eta: np.ndarray, a_theta: np.ndarray | None = None
    ) -> np.ndarray:
        """``h(theta, eta)`` of every row (scaled); inactive rows get ``-inf``.  ``a_theta`` = ``A @ theta``."""
        h = (self.products(theta)[0] if a_theta is None else a_theta) - self.c
        if self.eta_rows.size:
            h[self.eta_rows] += self.eta_coef_terms * eta[self.eta_group]
        h[self.inactive_rows] = -np.inf
        return h

    # ------------------------------------------------------------------ multipliers per block
    def flatten(self, per_block: dict[str, np.ndarray]) -> np.ndarray:
        """A vector over the ids from one array per block (in feedback order; missing tails are 0)."""
        out = np.zeros(self.n_rows)
        for b in BLOCKS:
            values = np.asarray(per_block.get(b, np.zeros(0)), dtype=np.float64)
            pos = self._pos[b].view
            out[pos[: values.size]] = values[: pos.size]
        return out

    def split(self, vector: np.ndarray) -> dict[str, np.ndarray]:
        """Inverse of :meth:`flatten`: one array per block, in feedback order."""
        return {b: vector[self._pos[b].view] for b in BLOCKS}
