"""Safe screening: the constraint rows that cannot carry a penalty near the current point.

A row ``i`` whose multiplier is 0 contributes ``psi = 0`` and ``mu = 0`` to the
augmented Lagrangian while ``h_i <= 0``.  Since

    |h_i(theta, eta) - h_i(theta_0, eta_0)| <= min(|a_i|_2 |dtheta|_2, |a_i|_1 |dtheta|_inf) + |c_i| |deta_j|,

a row with ``h_i(theta_0, eta_0) <= -(min(|a_i|_2 r_2, |a_i|_1 r_inf) + |c_i| r_eta)`` stays
inactive for every ``(theta, eta)`` in the ball ``|dtheta|_2 <= r_2``, ``|dtheta|_inf <= r_inf``,
``|deta|_inf <= r_eta``.
Inside that ball the augmented Lagrangian, its gradient, the exact eta-step and the
multiplier update equal those computed from the other rows alone: exactly, not
approximately.  (Where a reward level's minimiser is not unique, the eta-step's
midpoint convention can pick another point of the same minimising interval.)  The
solver evaluates with the working rows while its iterates stay inside the ball and
screens again, with one pass over all rows, when they leave it.

Only the rows near activity are touched per evaluation, so the cost of an iteration
follows the active rows, not the whole lifetime of stored feedback.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from .reward_levels import GroupIndex

__all__ = ["Radii", "RowScreen", "screen_rows"]


@dataclass(frozen=True)
class RowScreen:
    """The working rows of a ball around ``(theta_ref, eta_ref)``, with their slices of the system.

    Attributes
    ----------
    rows : (w,) int ndarray
        Working rows (sorted indices into the full system).
    a, a_t : csr_matrix
        Their constraint rows and its transpose.
    c, lo : (w,) ndarray
        Their constants and multiplier lower bounds.
    eta_pos : (e,) int ndarray
        Positions (in ``rows``) of the working rows that couple to a reward level.
    eta_group, eta_coef, eta_scale : (e,) ndarray
        Their level, coefficient and row scale.
    eta_upper : (e,) bool ndarray
        True for a rating above its level.
    eta_index : GroupIndex
        Of ``eta_group``.
    theta_ref, eta_ref : ndarray
        Centre of the ball.
    radius : float
        ``r``.
    """

    rows: np.ndarray
    a: sp.csr_matrix
    a_t: sp.csr_matrix
    c: np.ndarray
    lo: np.ndarray
    eta_pos: np.ndarray
    eta_group: np.ndarray
    eta_coef: np.ndarray
    eta_scale: np.ndarray
    eta_upper: np.ndarray
    eta_index: GroupIndex
    theta_ref: np.ndarray
    eta_ref: np.ndarray
    radius: Radii

    def holds_theta(self, theta: np.ndarray) -> bool:
        """True while ``theta`` is inside the ball."""
        d = theta - self.theta_ref
        return (
            float(np.linalg.norm(d)) <= self.radius.theta_2
            and float(np.abs(d).max(initial=0.0)) <= self.radius.theta_inf
        )

    def holds_eta(self, eta: np.ndarray) -> bool:
        """True while ``eta`` is inside the ball."""
        return float(np.abs(eta - self.eta_ref).max(initial=0.0)) <= self.radius.eta


@dataclass(frozen=True)
class Radii:
    """The ball ``|dtheta|_2 <= theta_2``, ``|dtheta|_inf <= theta_inf``, ``|deta|_inf <= eta``."""

    theta_2: float
    theta_inf: float
    eta: float

    @classmethod
    def of_motion(
        cls, d_theta: np.ndarray, d_eta: np.ndarray, factor: float = 2.0, floor: float = 0.0
    ) -> Radii:
        """``factor`` times a motion, in each norm (at least ``floor``)."""
        return cls(
            max(factor * float(np.linalg.norm(d_theta)), floor),
            max(factor * float(np.abs(d_theta).max(initial=0.0)), floor),
            max(factor * float(np.abs(d_eta).max(initial=0.0)), floor),
        )

    def widened(self, other: Radii) -> Radii:
        """The larger of two balls in every norm."""
        return Radii(
            max(self.theta_2, other.theta_2),
            max(self.theta_inf, other.theta_inf),
            max(self.eta, other.eta),
        )

    def scaled(self, factor: float) -> Radii:
        """The ball ``factor`` times as wide."""
        return Radii(factor * self.theta_2, factor * self.theta_inf, factor * self.eta)

    def slack(self, norm_2: np.ndarray, norm_1: np.ndarray, eta_abs: np.ndarray) -> np.ndarray:
        """How far each row's residual can move inside the ball."""
        return np.minimum(norm_2 * self.theta_2, norm_1 * self.theta_inf) + eta_abs * self.eta


def screen_rows(
    a,
    c: np.ndarray,
    lo: np.ndarray,
    eta_index: np.ndarray,
    eta_coef: np.ndarray,
    scale: np.ndarray,
    slack: np.ndarray,
    h: np.ndarray,
    lam: np.ndarray,
    candidates: np.ndarray,
    keep: np.ndarray,
    theta: np.ndarray,
    eta: np.ndarray,
    radius: Radii,
    n_levels: int,
    max_fraction: float = 0.5,
) -> RowScreen | None:
    """The rows that may carry a penalty within ``radius`` of ``(theta, eta)``.

    Parameters
    ----------
    a, c, lo, eta_index, eta_coef, scale : system arrays
        Scaled rows (a csr_matrix, or an object with ``take(rows) -> csr_matrix``
        such as :class:`~.rows.ConstraintRows`), constants, multiplier lower bounds, reward level and its
        coefficient per row (``eta_index = -1`` for none), row scales.
    slack : (m,) ndarray
        How far each ``h_i`` can move inside the ball (:meth:`Radii.slack`).
    h : (m,) ndarray
        Residuals at ``(theta, eta)``.
    lam : (m,) ndarray
        Multipliers (rows with ``lam != 0`` always work).
    candidates : (m,) bool ndarray
        Rows that can be screened at all (active inequality rows).
    keep : (m,) bool ndarray
        Rows kept regardless (e.g. the extreme ratings of every level, which fix
        the eta-step's interval when a level is slack).
    theta, eta : ndarray
        Centre of the ball.
    radius : Radii
    n_levels : int
    max_fraction : float
        Screening is not worth its bookkeeping when more rows than this fraction work.

    Returns
    -------
    RowScreen or None
        None when screening would keep too many rows.
    """
    safe = candidates & (lam == 0) & (h <= -slack) & ~keep
    working = np.flatnonzero(~safe & (candidates | keep | (lam != 0) | (lo < 0)))
    if working.size > max_fraction * c.size:
        return None
    sub = a[working] if sp.issparse(a) else a.take(working)
    lvl = eta_index[working]
    pos = np.flatnonzero(lvl >= 0)
    coef = eta_coef[working][pos]
    group = lvl[pos]
    return RowScreen(
        rows=working,
        a=sub,
        a_t=sub.T.tocsr(),
        c=c[working],
        lo=lo[working],
        eta_pos=pos,
        eta_group=group,
        eta_coef=coef,
        eta_scale=scale[working][pos],
        eta_upper=coef > 0,
        eta_index=GroupIndex.of(group, n_levels),
        theta_ref=theta.copy(),
        eta_ref=eta.copy(),
        radius=radius,
    )
