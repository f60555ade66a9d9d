"""The feedback set as one scaled linear constraint system on ``(theta, eta)``: the reference form.

Every constraint is written ``h_i(theta, eta) = a_i . theta + b_i eta_{j(i)} - c_i``
with ``h_i <= 0`` (preferences, star ratings) or ``h_i == 0`` (oracle values).
Rows are divided by the Euclidean norm of their feature part, so a violation of
1 means "one unit of reward per unit of feature-count norm" for every kind and a
single penalty ``rho`` suits them all.

Row blocks, in this order (the multiplier vector follows it):

``preference``   ``-(phi_pref - phi_rej) . theta / s <= 0``
``oracle``       ``(phi . theta - r) / s == 0``
``star_under``   ``(phi . theta - eta_next) / s <= 0`` for items below the top non-empty level
``star_over``    ``(eta_prev - phi . theta) / s <= 0`` for items above the bottom non-empty level

Star rows exist for every rated item in both blocks; rows that do not apply
(no threshold above / below the item's level) are *inactive* and keep a zero
multiplier.  This keeps the multiplier layout stable when new levels appear.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from ...feedback import FeedbackSet
from ..types import BLOCKS

__all__ = ["BLOCKS", "ConstraintSystem", "build_constraints"]


@dataclass(frozen=True, eq=False)
class ConstraintSystem:
    """Scaled constraint rows of one feedback snapshot.

    Attributes
    ----------
    a : (m, K) csr_matrix
        Scaled ``theta`` coefficients.
    c : (m,) ndarray
        Scaled offsets.
    eta_index : (m,) int ndarray
        Threshold each row couples to, ``-1`` for none.
    eta_coef : (m,) ndarray
        Coefficient of that threshold (``+-1/s``), 0 for none.
    scale : (m,) ndarray
        Row scale ``s`` (to report violations in natural units).
    active : (m,) bool ndarray
        False for star rows without a threshold on that side.
    equality : (m,) bool ndarray
        True for oracle rows.
    block_sizes : dict
        Rows per block, in :data:`BLOCKS` order.
    levels : (L,) ndarray
        The distinct non-empty star levels, ascending; threshold ``j`` lies between
        ``levels[j]`` and ``levels[j+1]``.
    star_level_index : (N_S,) int ndarray
        Index into ``levels`` of every rated item.
    """

    a: sp.csr_matrix
    c: np.ndarray
    eta_index: np.ndarray
    eta_coef: np.ndarray
    scale: np.ndarray
    active: np.ndarray
    equality: np.ndarray
    block_sizes: dict
    levels: np.ndarray
    star_level_index: np.ndarray

    @property
    def n_rows(self) -> int:
        """Number of constraint rows ``m``."""
        return int(self.c.size)

    @property
    def n_thresholds(self) -> int:
        """Number of reward levels ``eta``."""
        return max(int(self.levels.size) - 1, 0)

    def block_slice(self, name: str) -> slice:
        """Row range of one block."""
        start = 0
        for b in BLOCKS:
            if b == name:
                return slice(start, start + self.block_sizes[b])
            start += self.block_sizes[b]
        raise KeyError(name)

    def residual(
        self, theta: np.ndarray, eta: np.ndarray, a_theta: np.ndarray | None = None
    ) -> np.ndarray:
        """``h(theta, eta)`` (scaled); inactive rows get ``-inf``.  ``a_theta`` = ``a @ theta`` if known."""
        h = (self.a @ theta if a_theta is None else a_theta) - self.c
        has = self.eta_index >= 0
        if has.any():
            h[has] += self.eta_coef[has] * eta[self.eta_index[has]]
        h[~self.active] = -np.inf
        return h


def build_constraints(feedback: FeedbackSet) -> ConstraintSystem:
    """Assemble the scaled constraint system of the feedback present now, in block order.

    Cost is O(total nnz).  This is the reference form (tests, the SLSQP check); the
    solver keeps the same rows in append order and grows them call by call
    (:class:`~.rows.ConstraintRows`).
    """
    k = feedback.n_features
    pref, orc, star = feedback.preferences, feedback.oracle, feedback.star_ratings
    n_p, n_r, n_s = pref.n_rows, orc.n_rows, star.n_rows

    stars = star.values
    levels = np.unique(stars) if n_s else np.zeros(0)
    level_index = np.searchsorted(levels, stars).astype(np.int64) if n_s else np.zeros(0, np.int64)
    n_levels = levels.size

    blocks = []
    if n_p:
        blocks.append(sp.diags(-1.0 / pref.norms) @ pref.matrix())
    if n_r:
        blocks.append(sp.diags(1.0 / orc.norms) @ orc.matrix())
    if n_s:
        phi_scaled = sp.diags(1.0 / star.norms) @ star.matrix()
        blocks += [phi_scaled, -phi_scaled]
    a = sp.vstack(blocks, format="csr") if blocks else sp.csr_matrix((0, k))

    c = np.concatenate([np.zeros(n_p), orc.values / orc.norms, np.zeros(2 * n_s)])
    eta_index = np.full(n_p + n_r + 2 * n_s, -1, dtype=np.int64)
    eta_coef = np.zeros(n_p + n_r + 2 * n_s)
    active = np.ones(n_p + n_r + 2 * n_s, dtype=bool)
    if n_s:
        under = slice(n_p + n_r, n_p + n_r + n_s)
        over = slice(n_p + n_r + n_s, n_p + n_r + 2 * n_s)
        # under: phi theta - eta_{level} <= 0   (threshold j = level index, exists if level < top)
        has_under = level_index < n_levels - 1
        eta_index[under] = np.where(has_under, level_index, -1)
        eta_coef[under] = np.where(has_under, -1.0 / star.norms, 0.0)
        active[under] = has_under
        # over: eta_{level-1} - phi theta <= 0  (exists if level > bottom)
        has_over = level_index > 0
        eta_index[over] = np.where(has_over, level_index - 1, -1)
        eta_coef[over] = np.where(has_over, 1.0 / star.norms, 0.0)
        active[over] = has_over
    scale = np.concatenate([pref.norms, orc.norms, star.norms, star.norms])
    equality = np.zeros(n_p + n_r + 2 * n_s, dtype=bool)
    equality[n_p : n_p + n_r] = True
    return ConstraintSystem(
        a=a,
        c=c,
        eta_index=eta_index,
        eta_coef=eta_coef,
        scale=scale,
        active=active,
        equality=equality,
        block_sizes={"preference": n_p, "oracle": n_r, "star_under": n_s, "star_over": n_s},
        levels=levels,
        star_level_index=level_index,
    )
