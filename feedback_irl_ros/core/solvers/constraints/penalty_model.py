"""A quasi-Newton model of the augmented Lagrangian: exact penalty curvature + L-BFGS of the MaxEnt part.

The theta-step minimises ``G(theta) + l2/2 |theta|^2 + sum_i psi_i(theta)`` where,
with the eta-step nested, the penalty part is piecewise quadratic.  Its
curvature is known exactly at every point::

    Pi_q = rho (B_q^T B_q - V_q^T V_q)

``B_q`` are the constraint rows in the quadratic region of their penalty
(``lo < lam + rho h < C``), ``V_q`` one row per reward level
(``sum_i c_i b_i / |c|`` over its rows in ``q``, ``c`` their eta coefficients):
minimising over a shared level removes the curvature along that direction.
Only the MaxEnt dual's curvature is unknown; L-BFGS learns it from gradient
differences of that part alone (:class:`StructuredLBFGS`), which stay valid
when ``rho``, the multipliers or the rows in ``q`` change.

Rows enter and leave ``q`` at almost every step, and a model that ignores that
overshoots (each entering row adds curvature ``rho``).  :class:`PenaltyCurvature`
therefore keeps ``(sigma I + Pi_q)^-1`` exact for the *current* ``q`` without a
new factorization per step: it factors ``N0 = sigma I + rho B_0^T B_0`` for a
reference set once, and applies the difference (rows added, rows removed, the
level rows) by a Woodbury correction of the size of that difference; it
refactors when the difference grows past ``max_changes`` rows.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import scipy.sparse as sp
from scipy.linalg import LinAlgError, cho_factor, cho_solve, lu_factor, lu_solve

from ...lbfgs import LBFGSMemory

__all__ = ["PenaltyCurvature", "PenaltyRows", "StructuredLBFGS"]


class PenaltyRows:
    """The constraint rows that can carry curvature, with their reward-level coupling.

    Parameters
    ----------
    a : (m, K) csr_matrix, or an object with ``take(rows) -> csr_matrix`` and ``shape``
        Scaled constraint rows (e.g. :class:`~.rows.ConstraintRows`, which
        materialises only the rows asked for).
    eta_index : (m,) int ndarray
        Reward level of every row (-1 for none).
    eta_coef : (m,) ndarray
        Its coefficient in the row (0 for rows without a level).
    n_levels : int
    """

    def __init__(self, a, eta_index: np.ndarray, eta_coef: np.ndarray, n_levels: int) -> None:
        self.a = a
        self.eta_index = eta_index
        self.eta_coef = eta_coef
        self.n_levels = n_levels

    @property
    def n_features(self) -> int:
        """K."""
        return int(self.a.shape[1])

    def take(self, rows: np.ndarray) -> sp.csr_matrix:
        """The rows ``a[rows]``."""
        return self.a[rows] if sp.issparse(self.a) else self.a.take(rows)

    def level_weights(self, rows: np.ndarray, signs: np.ndarray | None = None) -> sp.csr_matrix:
        """``(n_levels, len(rows))``: ``sign_i c_i`` at (level of row i, i), for ``W @ a[rows]``."""
        coef = self.eta_coef[rows] * (1.0 if signs is None else signs)
        sel = np.flatnonzero(coef != 0)
        return sp.csr_matrix(
            (coef[sel], (self.eta_index[rows[sel]], sel)), shape=(self.n_levels, rows.size)
        )


class _BaseFactor:
    """``N0 = sigma I + rho B^T B`` and its inverse (Woodbury via a Cholesky in row space, or direct)."""

    def __init__(self, b: sp.csr_matrix, rho: float, sigma: float) -> None:
        k = b.shape[1]
        self.woodbury = b.shape[0] <= k
        gamma = 1.0 / sigma
        self.gamma = gamma
        if self.woodbury:
            capacitance = (b @ b.T).toarray() * gamma
            capacitance[np.diag_indices_from(capacitance)] += 1.0 / rho
            self.factor = cho_factor(capacitance, check_finite=False) if b.shape[0] else None
            self.b = b
            self.bt = b.T.tocsr()
        else:
            full = (b.T @ b).toarray() * rho
            full[np.diag_indices_from(full)] += sigma
            self.factor = cho_factor(full, check_finite=False)

    def solve(self, x: np.ndarray) -> np.ndarray:
        """``N0^-1 x`` (``x`` a vector or a K x n matrix)."""
        if not self.woodbury:
            return cho_solve(self.factor, x, check_finite=False)
        if self.factor is None:
            return self.gamma * x
        inner = cho_solve(self.factor, self.b @ x, check_finite=False)
        return self.gamma * x - self.gamma * self.gamma * (self.bt @ inner)


class PenaltyCurvature:
    """``Pi_q`` and ``(sigma I + Pi_q)^-1`` for a changing set ``q`` of quadratic-region rows.

    Parameters
    ----------
    rows : PenaltyRows
    quad : (m,) bool ndarray
        The current set ``q`` (it becomes the reference set).
    rho : float
        Penalty.
    sigma : float
        Scalar model of the smooth part's curvature (> 0).
    max_changes : int
        Refactor once ``q`` differs from the reference set in more rows than this.
    """

    def __init__(
        self, rows: PenaltyRows, quad: np.ndarray, rho: float, sigma: float, max_changes: int = 120
    ) -> None:
        self.rows = rows
        self.rho = float(rho)
        self.sigma = float(sigma)
        self.max_changes = int(max_changes)
        self.factorizations = 0
        self.degraded = False  # True once a correction had to be dropped (see set_rows)
        self._refactor(np.asarray(quad, dtype=bool))

    def _refactor(self, quad: np.ndarray) -> None:
        self.reference = quad.copy()
        self._b0 = self.rows.take(np.flatnonzero(quad))
        self._base = _BaseFactor(self._b0, self.rho, self.sigma)
        self._columns: dict[int, np.ndarray] = {}
        # per level: u_j = sum c_i b_i over the reference rows, N0^-1 u_j, and sum c_i^2; set_rows
        # updates them with the rows that differ, so the level rows need no solve of their own
        ref_rows = np.flatnonzero(quad)
        if self.rows.n_levels:
            weights = self.rows.level_weights(ref_rows)
            self._u_ref = (weights @ self._b0).tocsr()
            self._w_ref = self._base.solve(self._u_ref.T.toarray())
            self._csq_ref = np.asarray(weights.multiply(weights).sum(axis=1)).ravel()
        self.factorizations += 1
        self.quad = None
        self.set_rows(quad)

    @property
    def n_rows(self) -> int:
        """Rows in the current set ``q``."""
        return 0 if self.quad is None else int(np.count_nonzero(self.quad))

    def set_rows(self, quad: np.ndarray) -> bool:
        """Make ``q = quad`` current; returns True when it changed anything."""
        quad = np.asarray(quad, dtype=bool)
        if self.quad is not None and np.array_equal(quad, self.quad):
            return False
        added = np.flatnonzero(quad & ~self.reference)
        removed = np.flatnonzero(self.reference & ~quad)
        if added.size + removed.size > self.max_changes:
            self._refactor(quad)
            return True
        diff = np.concatenate([added, removed])
        diff_signs = np.concatenate([np.ones(added.size), -np.ones(removed.size)])
        parts, signs, z_parts = [], [], []
        if diff.size:
            # N0^-1 b_i of rows that differ from the reference: kept while the reference is
            new = [r for r in diff.tolist() if r not in self._columns]
            if new:
                solved = self._base.solve(self.rows.take(np.asarray(new)).T.toarray())
                for j, r in enumerate(new):
                    self._columns[r] = solved[:, j]
            b_diff = self.rows.take(diff)
            cols = np.stack([self._columns[r] for r in diff.tolist()], axis=1)
            parts.append(b_diff)
            signs.append(diff_signs)
            z_parts.append(cols)
            if (
                len(self._columns) > 2 * diff.size + 64
            ):  # forget rows that went back to the reference
                keep = set(diff.tolist())
                self._columns = {r: c for r, c in self._columns.items() if r in keep}
        self.quad = quad.copy()
        if self.rows.n_levels:
            # level rows of q: the reference sums updated with the differing rows, then normalised
            u, w, csq = self._u_ref, self._w_ref, self._csq_ref
            if diff.size:
                weights = self.rows.level_weights(diff, diff_signs)
                u = u + weights @ b_diff
                w = w + cols @ weights.T.toarray()
                csq = (
                    csq
                    + np.asarray(
                        weights.multiply(self.rows.level_weights(diff)).sum(axis=1)
                    ).ravel()
                )
            live = np.flatnonzero(csq > 1e-12 * max(float(csq.max(initial=0.0)), 1e-300))
            if live.size:
                scale = 1.0 / np.sqrt(csq[live])
                parts.append(sp.diags(scale) @ u[live])
                signs.append(-np.ones(live.size))
                z_parts.append(w[:, live] * scale)
        if not parts:
            self._e = None
            return True
        e = sp.vstack(parts, format="csr")
        d = np.concatenate(signs)
        z = np.concatenate(z_parts, axis=1)
        schur = np.asarray(e @ z)
        schur[np.diag_indices_from(schur)] += 1.0 / (self.rho * d)
        try:
            factor = lu_factor(schur, check_finite=False)
            if not np.all(np.isfinite(factor[0])) or np.min(
                np.abs(np.diag(factor[0]))
            ) <= 1e-13 * max(float(np.abs(schur).max()), 1e-300):
                raise LinAlgError("singular correction")
        except (LinAlgError, ValueError):
            if added.size + removed.size:  # numerically singular correction: start from q itself
                self._refactor(quad)
                return True
            # only the level rows are left (sigma I + Pi_q >= sigma I cannot be singular, so this is
            # rounding): model without the level downdates, a little stiffer along those directions
            self._e = None
            self.degraded = True
            return True
        self._e, self._d, self._z, self._schur = e, d, z, factor
        return True

    def solve(self, x: np.ndarray) -> np.ndarray:
        """``(sigma I + Pi_q)^-1 x``."""
        out = self._base.solve(x)
        if self._e is not None:
            out = out - self._z @ lu_solve(self._schur, self._z.T @ x, check_finite=False)
        return out

    def times(self, x: np.ndarray) -> np.ndarray:
        """``Pi_q x`` (``x`` a vector or a K x n matrix)."""
        out = self._b0.T @ (self._b0 @ x)
        if self._e is not None:
            ex = self._e @ x
            out = out + self._e.T @ (self._d[:, None] * ex if ex.ndim == 2 else self._d * ex)
        return self.rho * np.asarray(out)


class StructuredLBFGS:
    """Quasi-Newton model ``B_G + Pi_q``: L-BFGS pairs of the smooth part, exact penalty curvature.

    The two-loop recursion runs on the pairs ``(s_i, y_i + Pi_q s_i)`` with the
    initial inverse ``(sigma I + Pi_q)^-1``; ``y_i`` are gradient differences of
    the smooth part only (kept in ``memory``, valid across changes of ``q``,
    ``rho`` and the multipliers).

    Parameters
    ----------
    memory : LBFGSMemory
        Pairs of the smooth part (updated in place).
    curvature : PenaltyCurvature
    quad_of : callable
        Maps the extra output of the objective at a point to its set ``q``.
    """

    def __init__(
        self,
        memory: LBFGSMemory,
        curvature: PenaltyCurvature,
        quad_of: Callable[[Any], np.ndarray],  # the extra output is the objective's own
    ) -> None:
        self.memory = memory
        self.curvature = curvature
        self.quad_of = quad_of
        self._corrected: list | None = None

    def _pairs(self) -> list:
        if self._corrected is None:
            pairs = list(self.memory.pairs)
            corrected = []
            if pairs:
                s_mat = np.stack([s for s, _, _ in pairs], axis=1)
                pi_s = self.curvature.times(s_mat)
                for i, (s, y, _) in enumerate(pairs):
                    yc = y + pi_s[:, i]
                    sy = float(s @ yc)
                    if sy > 0:
                        corrected.append((s, yc, 1.0 / sy))
            self._corrected = corrected
        return self._corrected

    def direction(self, g: np.ndarray) -> np.ndarray:
        """``-H g`` of the model."""
        q = g.copy()
        pairs = self._pairs()
        alphas = []
        for s, y, r in reversed(pairs):
            a = r * float(s @ q)
            alphas.append(a)
            q -= a * y
        q = self.curvature.solve(q)
        for (s, y, r), a in zip(pairs, reversed(alphas)):
            b = r * float(y @ q)
            q += (a - b) * s
        return -q

    def update(self, s: np.ndarray, y_smooth: np.ndarray, extra: object) -> None:
        """Record an accepted step: its smooth-part pair and the new point's set ``q``."""
        n_before = len(self.memory.pairs)
        self.memory.push(s, y_smooth)
        changed = self.curvature.set_rows(self.quad_of(extra))
        if changed or len(self.memory.pairs) != n_before or n_before == self.memory.size:
            self._corrected = None

    def reset(self) -> None:
        """After a failed line search: forget the learned pairs (the penalty part stays exact)."""
        self.memory.clear()
        self._corrected = None
