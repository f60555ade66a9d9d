"""The constraints model's workspace: the rows held, the multipliers' bounds, the screen and caches.

Kept across calls by :class:`~.solve.ConstraintSolver` and grown in place: a call
appends the rows that are new since the previous one (:mod:`.rows`) and keeps
everything else that still holds (the screen's ball, the cached product
``A theta``, the last reward levels as the next eta-step's start).  The
evaluation of the augmented Lagrangian over these rows is :mod:`.lagrangian`.
"""

from __future__ import annotations

import numpy as np

from ...buffers import GrowableArray
from ...feedback import FeedbackSet
from ...mdp import MDP
from ..types import SolverSettings
from . import lagrangian
from .penalty_model import PenaltyRows
from .reward_levels import AppendableGroupIndex
from .rows import ConstraintRows, SyncReport
from .screening import Radii, RowScreen, screen_rows

__all__ = ["Workspace"]


class Workspace:
    """The solver's constants, kept across calls: the constraint rows held and the multipliers' bounds.

    Built empty (or from ``feedback``) and grown by :meth:`sync`, which appends the
    rows that are new since the previous call (:mod:`.rows`).  Rows have
    stable ids in append order; every per-row vector here (``lo``, ``mu``, ``h``,
    the screen's and the penalty model's row sets) is indexed by them.
    """

    def __init__(
        self, mdp: MDP, feedback: FeedbackSet | None = None, settings: SolverSettings | None = None
    ) -> None:
        settings = settings or SolverSettings(model="constraints")
        self.mdp = mdp
        self.rows = ConstraintRows(mdp.n_features)
        self.l2 = settings.l2_weight
        self.cap = settings.cap
        self._lo = GrowableArray(np.float64)
        self.n_eval = 0
        #: The last eta-step's reward levels: the next one starts there (None: no start).
        self.eta_last: np.ndarray | None = None
        self.screen: RowScreen | None = None
        self.n_full = 0  # evaluations that went over every row
        self._products: tuple[np.ndarray, np.ndarray, np.ndarray] | None = (
            None  # theta, A theta, star rewards
        )
        self._penalty_rows: PenaltyRows | None = None
        if feedback is not None:
            self.sync(feedback)

    # ------------------------------------------------------------------ growth and settings
    def sync(self, feedback: FeedbackSet) -> SyncReport:
        """Hold the rows of ``feedback``: append the new ones (or rebuild, see :meth:`ConstraintRows.sync`).

        Appended rows invalidate the screen (they were not screened); the cached
        product ``A theta`` is extended by the new rows.  A rebuild or new star levels
        drop the product and the eta-step's warm start too.
        """
        held, m_before = self.rows.held(), self.rows.n_rows
        report = self.rows.sync(feedback)
        if report.rebuilt:
            self._lo.clear()
        m = self.rows.n_rows
        new = m - len(self._lo)
        if new:
            self._lo.extend(np.where(self.rows.equality[m - new :], -self.cap, 0.0))
        if report.changed:
            cached = self._products
            self._products = None
            if cached is not None and not (report.rebuilt or report.levels_changed):
                # the old rows' products still hold: add the new rows' (the next screen is at the same theta)
                a_new, x_new = self.rows.products_since(cached[0], held, m_before)
                self._products = (
                    cached[0],
                    np.concatenate([cached[1], a_new]),
                    np.concatenate([cached[2], x_new]) if x_new.size else cached[2],
                )
            self.screen = None
            self._penalty_rows = None
        if report.rebuilt or report.levels_changed:
            self.eta_last = None
        return report

    def configure(self, settings: SolverSettings) -> None:
        """Use ``settings``: a new multiplier cap rewrites the bounds and drops the screen (O(rows))."""
        self.l2 = settings.l2_weight
        if settings.cap != self.cap:
            self.cap = settings.cap
            self._lo.clear()
            self._lo.extend(np.where(self.rows.equality, -self.cap, 0.0))
            self.screen = None
        if not settings.screening:
            self.screen = None

    # ------------------------------------------------------------------ per-row views (ids in append order)
    @property
    def n_rows(self) -> int:
        """Constraint rows held."""
        return self.rows.n_rows

    @property
    def phi_hat(self) -> np.ndarray:
        """Mean demonstration feature count of the feedback held."""
        return self.rows.phi_hat

    @property
    def lo(self) -> np.ndarray:
        """Lower bound of every multiplier (``-C`` for oracle rows, else 0)."""
        return self._lo.view

    @property
    def active(self) -> np.ndarray:
        """False for star rows without a threshold on that side."""
        return self.rows.active

    @property
    def screenable(self) -> np.ndarray:
        """Rows that screening may leave out: active inequality rows."""
        return self.rows.active & ~self.rows.equality

    @property
    def inactive_rows(self) -> np.ndarray:
        return self.rows.inactive_rows

    @property
    def eta_rows(self) -> np.ndarray:
        """Ids of the rows coupled to a reward level (the eta-step's terms)."""
        return self.rows.eta_rows

    @property
    def eta_group(self) -> np.ndarray:
        return self.rows.eta_group

    @property
    def eta_coef_rows(self) -> np.ndarray:
        return self.rows.eta_coef_terms

    @property
    def eta_scale(self) -> np.ndarray:
        return self.rows.eta_scale_terms

    @property
    def eta_upper(self) -> np.ndarray:
        """True for a term of a rating above its level."""
        return self.rows.eta_coef_terms > 0

    @property
    def eta_index(self) -> AppendableGroupIndex:
        return self.rows.eta_index_of_terms

    @property
    def penalty_rows(self) -> PenaltyRows:
        """The rows as the penalty model sees them (rebuilt after the rows changed)."""
        if self._penalty_rows is None:
            r = self.rows
            self._penalty_rows = PenaltyRows(r, r.eta_index, r.eta_coef, r.n_thresholds)
        return self._penalty_rows

    # ------------------------------------------------------------------ products
    def full_products(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(A @ theta, star rewards)``, cached for the last ``theta`` (an iteration's end and the next
        iteration's screen, or the report, ask for the same point)."""
        cached = self._products
        if cached is not None and np.array_equal(cached[0], theta):
            return cached[1], cached[2]
        a_theta, x_star = self.rows.products(theta)
        self._products = (np.array(theta, copy=True), a_theta, x_star)
        return a_theta, x_star

    def a_times(self, theta: np.ndarray) -> np.ndarray:
        """``A @ theta`` over every row."""
        return self.full_products(theta)[0]

    def at_times(self, mu: np.ndarray) -> np.ndarray:
        """``A.T @ mu`` (from the rows with a non-zero ``mu`` when they are few)."""
        return self.rows.rmatvec(mu)

    def h(self, theta: np.ndarray, eta: np.ndarray) -> np.ndarray:
        return self.rows.residual(theta, eta, a_theta=self.a_times(theta))

    def evaluate(self, theta: np.ndarray, lam: np.ndarray, rho: float) -> lagrangian.Evaluation:
        """The augmented Lagrangian at ``theta`` (eta minimised): :func:`.lagrangian.evaluate`."""
        return lagrangian.evaluate(self, theta, lam, rho)

    def eta_step(self, theta: np.ndarray, lam: np.ndarray, rho: float) -> np.ndarray:
        """The exact reward levels at ``theta`` over every row: :func:`.lagrangian.eta_step`."""
        return lagrangian.eta_step(self, theta, lam, rho)

    def quad_rows(self, mu: np.ndarray) -> np.ndarray:
        """Rows in the quadratic region of their penalty (``lo < lam + rho h < C``), from ``mu``."""
        return self.active & (mu > self.lo) & (mu < self.cap)

    def residual(self, a_theta: np.ndarray, eta: np.ndarray) -> np.ndarray:
        """``h`` of every row from ``A @ theta`` (0 for inactive rows, whose ``psi`` and ``mu`` are 0)."""
        h = a_theta - self.rows.c
        if self.eta_rows.size:
            h[self.eta_rows] += self.eta_coef_rows * eta[self.eta_group]
        h[self.inactive_rows] = 0.0
        return h

    def rescreen(
        self,
        theta: np.ndarray,
        eta: np.ndarray,
        lam: np.ndarray,
        radius: Radii | None,
        h: np.ndarray | None = None,
    ) -> None:
        """Screen the rows for the ball of ``radius`` around ``(theta, eta)`` (multipliers ``lam``).

        The top-rated item below and the lowest-rated item above every reward level
        always work: they bound the level's interval when all its items are slack.
        """
        r = self.rows
        if not r.n_rows or radius is None:
            self.screen = None
            return
        a_theta, x_star = self.full_products(theta)
        if h is None:
            h = self.residual(a_theta, eta)
        keep = np.zeros(r.n_rows, dtype=bool)
        n_levels = r.n_thresholds
        if self.eta_rows.size and n_levels:
            x = x_star[r.eta_item]  # the rated item's reward phi . theta
            upper = self.eta_upper
            group = self.eta_group
            top_lower = self.eta_index.reduce(
                np.where(upper, -np.inf, x), n_levels, np.maximum, -np.inf
            )
            low_upper = self.eta_index.reduce(
                np.where(upper, x, np.inf), n_levels, np.minimum, np.inf
            )
            extreme = np.where(upper, x <= low_upper[group], x >= top_lower[group])
            keep[self.eta_rows[extreme]] = True
        slack = radius.slack(r.norm_2, r.norm_1, np.abs(r.eta_coef))
        self.screen = screen_rows(
            r,
            r.c,
            self.lo,
            r.eta_index,
            r.eta_coef,
            r.scale,
            slack,
            h,
            lam,
            self.screenable,
            keep,
            theta,
            eta,
            radius,
            n_levels,
        )
