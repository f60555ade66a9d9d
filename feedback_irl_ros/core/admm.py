"""ADMM for MaxEnt IRL with preference, star-rating and oracle constraints (paper section III-B).

Problem (with the scaled rows of :mod:`.constraints`)::

    minimize_{theta, eta}  G(theta) + l2/2 |theta|^2
    subject to             h_i(theta, eta) <= 0   (preferences, star ratings)
                           h_i(theta)      == 0   (oracle values)

Each iteration

1. **theta-step**: a quasi-Newton minimisation of the augmented Lagrangian
   ``A(theta) = G + l2/2 |theta|^2 + sum_i psi(h_i; lam_i)``, warm-started from the
   previous theta.  The penalty part is piecewise quadratic and its curvature is
   known exactly at every point, so the model is that exact curvature (kept
   current as rows enter and leave their quadratic region,
   :mod:`.penalty_model`) plus L-BFGS pairs of the MaxEnt part only, which stay
   valid across multiplier, penalty and feedback changes; each line search starts
   from the minimiser of a 1-D model with the exact penalty kinks along the
   direction (:meth:`_Workspace.step_length_model`).  With ``precondition=False``
   it is plain L-BFGS on ``A``;
2. **eta-step**: exact 1-D minimisation per reward level
   (:func:`.reward_levels.minimize_reward_level`);

   both steps evaluate only the rows that can carry a penalty near the iterate
   (exact safe screening, :mod:`.screening`), so late iterations touch the
   rows near activity rather than all stored feedback;
3. **multiplier update** ``lam <- clip(lam + rho h, lo, C)``: the paper's
   ``lam + rho g+`` with the clipped violations ``g+ = max(h, -lam/rho)``.

``psi(h; lam) = max_{mu in [lo, C]} mu h - (mu - lam)^2 / (2 rho)`` is the
Powell-Hestenes-Rockafellar term for ``C = inf``.  A finite multiplier cap ``C``
makes it grow linearly beyond the cap: the iteration then solves the *exact L1
penalty* problem ``G + l2/2|theta|^2 + C sum_i max(h_i, 0)`` (``C |h_i|`` for oracle
rows), whose multipliers are bounded by ``C``.  Items whose multipliers sit at the
cap are the conflicts an operator should look at.

Stopping uses KKT residuals with absolute and relative tolerances (infinity norms):

* primal ``r = |(lam_new - lam)/rho|`` (zero iff feasible and complementary);
* dual   ``d = |grad G + l2 theta + A^T lam_new|`` (stationarity of the Lagrangian);

and ``rho`` adapts by residual balancing.  A call can be bounded by iterations or
wall-clock seconds; the returned :class:`SolverState` resumes it, also after
more feedback was appended (new constraints start at ``lam = 0``).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from enum import IntEnum
from typing import Callable, Optional

import numpy as np
from threadpoolctl import threadpool_limits
from scipy.optimize import minimize

from .constraints import BLOCKS, ConstraintSystem, build_constraints
from .feedback import FeedbackSet
from .maxent import maxent_dual
from .mdp import MDP
from .lbfgs import LBFGSMemory, minimize_lbfgs, minimize_quasi_newton
from .penalty_model import PenaltyCurvature, PenaltyRows, StructuredLBFGS
from .reward_levels import GroupIndex, minimize_reward_levels
from .screening import Radii, RowScreen, screen_rows

__all__ = ["MODELS", "MODEL_L2", "DEFAULT_MODEL", "SolveStatus", "SolverSettings", "SolverState", "SolveResult", "Conflict",
           "solve", "solve_isolated", "regularized_objective"]

_BLOCK_KIND = {"preference": "preference", "oracle": "oracle", "star_under": "star_rating",
               "star_over": "star_rating"}


class SolveStatus(IntEnum):
    """Why a solve call returned."""

    CONVERGED = 0
    ITERATION_LIMIT = 1
    TIME_LIMIT = 2
    INFEASIBLE = 3
    NUMERICAL_ERROR = 4


_MESSAGES = {
    SolveStatus.CONVERGED: "converged: primal and dual residuals within tolerance",
    SolveStatus.ITERATION_LIMIT: "iteration limit reached; resume with the returned state",
    SolveStatus.TIME_LIMIT: "time budget used up; resume with the returned state",
    SolveStatus.INFEASIBLE: "constraints appear infeasible: primal residual stalled at the maximum penalty "
                            "(contradictory hard constraints; set a multiplier cap to get an L1 fit)",
    SolveStatus.NUMERICAL_ERROR: "non-finite values in the solver; the last good state was kept",
}


#: The learning models: the paper's constraints (ADMM) and the probabilistic feedback model.
MODELS: tuple[str, ...] = ("constraints", "likelihood")
#: Default ``l2`` of each model.  The likelihood model's is its prior precision: 0.001 is a
#: prior standard deviation of about 32 reward units per feature.  Measured on tuning seeds
#: (8x8, 2 demonstrations, default noise priors), 0.01 shrank theta to a third of the scale
#: that 0.001 found: clean preferences 0.17 -> 0.10, 500 noisy ratings 0.15 -> 0.11, mixed
#: with noisy oracle values 0.13 -> 0.06 (0.0001 was no better on the noisy sets).
MODEL_L2 = {"constraints": 0.01, "likelihood": 0.001}
#: The model the node, ``learn`` and the demo use unless told otherwise (``SolverSettings`` itself
#: defaults to the paper's constraints, so that the core API means what it always meant).
DEFAULT_MODEL = "likelihood"


@dataclass(frozen=True)
class SolverSettings:
    """Solver options.

    Attributes
    ----------
    l2 : float, optional
        Weight of ``l2/2 |theta|^2``.  Needed: with a few sampled demonstrations
        the plain dual has no minimiser (unvisited states drive theta to -inf).
        Default (None): the model's, :data:`MODEL_L2` (0.01 for the constraints,
        0.001 for the likelihood model, whose prior this is).
    rho : float
        Initial penalty.
    multiplier_cap : float or None
        ``C``; None means hard constraints.
    eps_abs, eps_rel : float
        Absolute and relative tolerances on the KKT residuals.
    max_iterations : int
        Default ADMM iteration bound of one call.
    inner_iterations : int
        L-BFGS iteration bound of one theta-step.
    adaptive_rho : bool
        Residual balancing.
    rho_min, rho_max : float
        Bounds for the adaptive penalty.
    balance_ratio : float
        Rescale rho when normalized residuals differ by more than this factor.
    stall_iterations : int
        Window for infeasibility detection: INFEASIBLE when the primal residual
        has not fallen for this many iterations at ``rho_max``, each with a
        theta-step solved to its tolerance.
    rho_growth : float
        Factor by which rho grows (or shrinks) when it adapts.  Keep it small:
        with many nearly active rows a large penalty makes the theta-steps crawl
        (32x32, 20,000 items: 1,200 evaluations at 10 against 109 at 2).
    precondition : bool
        Model the penalty's exact curvature in the theta-step (structured
        quasi-Newton, see the module docstring); False: plain L-BFGS.
    lbfgs_memory : int
        Curvature pairs kept by the theta-step's L-BFGS (across calls, too; with
        ``precondition`` they are pairs of the MaxEnt part alone).
    screening : bool
        Evaluate only the rows that can carry a penalty near the iterate
        (:mod:`.screening`; exact).  False: every row in every evaluation.
    model : {"constraints", "likelihood"}
        The learning model: the paper's hard constraints solved by ADMM (this
        module), or the probabilistic model with learned operator noise
        (:mod:`.likelihood`; there ``l2`` is the prior precision of ``theta`` and
        ``max_iterations`` / ``inner_iterations`` count quasi-Newton steps; the
        ADMM-only fields are ignored).
    """

    l2: Optional[float] = None
    rho: float = 30.0
    multiplier_cap: Optional[float] = None
    eps_abs: float = 1e-5
    eps_rel: float = 1e-5
    max_iterations: int = 2000
    inner_iterations: int = 20
    adaptive_rho: bool = True
    rho_min: float = 1e-6
    rho_max: float = 1e6
    balance_ratio: float = 5.0
    stall_iterations: int = 30
    rho_growth: float = 2.0
    precondition: bool = True
    lbfgs_memory: int = 20
    screening: bool = True
    model: str = "constraints"

    def __post_init__(self) -> None:
        if self.model not in MODELS:
            raise ValueError(f"model: must be one of {', '.join(MODELS)}, got {self.model!r}")
        if self.l2 is None:
            object.__setattr__(self, "l2", MODEL_L2[self.model])
        def positive(name: str, value: float, allow_zero: bool = False) -> None:
            ok = np.isfinite(value) and (value >= 0 if allow_zero else value > 0)
            if not ok:
                raise ValueError(f"{name}: must be a finite number {'>= 0' if allow_zero else '> 0'}, got {value!r}")
        positive("l2", self.l2, allow_zero=True)
        positive("rho", self.rho)
        positive("eps_abs", self.eps_abs, allow_zero=True)
        positive("eps_rel", self.eps_rel, allow_zero=True)
        positive("rho_min", self.rho_min)
        positive("rho_max", self.rho_max)
        if self.multiplier_cap is not None:
            positive("multiplier_cap", self.multiplier_cap)
        if self.eps_abs == 0 and self.eps_rel == 0:
            raise ValueError("eps_abs, eps_rel: at least one tolerance must be > 0")
        if self.max_iterations < 1 or self.inner_iterations < 1:
            raise ValueError("max_iterations, inner_iterations: must be >= 1")
        if self.rho_min > self.rho_max:
            raise ValueError("rho_min: must not exceed rho_max")
        for name in ("rho_growth", "balance_ratio"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 1):
                raise ValueError(f"{name}: must be a finite number > 1, got {value!r}")
        for name in ("stall_iterations", "lbfgs_memory"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name}: must be >= 1, got {getattr(self, name)!r}")

    @property
    def cap(self) -> float:
        """The cap as a float (``inf`` for hard constraints)."""
        return np.inf if self.multiplier_cap is None else float(self.multiplier_cap)


@dataclass
class SolverState:
    """Everything needed to resume: ``theta``, ``eta``, multipliers per block, ``rho``.

    Multipliers are kept per block (see :data:`.constraints.BLOCKS`) so that rows
    appended later line up: a longer feedback set pads each block with zeros.  The
    likelihood model keeps its noise parameters in ``noise`` (per kind: source names
    and values) and in ``warmup_items`` the number of items at its last trusting
    warm-up (:mod:`.likelihood`).
    """

    theta: np.ndarray
    eta: np.ndarray
    levels: np.ndarray
    multipliers: dict[str, np.ndarray]
    rho: float
    total_iterations: int = 0
    memory: Optional[LBFGSMemory] = field(default=None, repr=False, compare=False)
    model: str = "constraints"
    noise: dict = field(default_factory=dict)
    warmup_items: int = 0

    def to_arrays(self) -> dict[str, np.ndarray]:
        """Flat dict of arrays (for ``np.savez`` checkpoints; no pickled objects)."""
        out = {"theta": self.theta, "eta": self.eta, "levels": self.levels,
               "rho": np.asarray(self.rho), "total_iterations": np.asarray(self.total_iterations),
               "model": np.asarray(self.model), "warmup_items": np.asarray(self.warmup_items)}
        out.update({f"lam_{b}": self.multipliers[b] for b in BLOCKS})
        for kind, (names, values) in self.noise.items():
            out[f"noise_{kind}"] = np.asarray(values, float)
            out[f"noise_sources_{kind}"] = np.asarray(list(names), dtype=str)
        return out

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray]) -> "SolverState":
        """Inverse of :meth:`to_arrays` (checkpoints without a model are the constraints model's)."""
        noise = {key[len("noise_"):]: ([str(n) for n in np.asarray(arrays[f"noise_sources_{key[len('noise_'):]}"])],
                                       np.asarray(arrays[key], float))
                 for key in arrays if key.startswith("noise_") and not key.startswith("noise_sources_")}
        model = str(arrays["model"]) if "model" in arrays else "constraints"
        if model not in MODELS:
            raise ValueError(f"model: unknown model {model!r} in the state")
        return cls(theta=np.asarray(arrays["theta"], float), eta=np.asarray(arrays["eta"], float),
                   levels=np.asarray(arrays["levels"], float),
                   multipliers={b: np.asarray(arrays[f"lam_{b}"], float) for b in BLOCKS},
                   rho=float(arrays["rho"]), total_iterations=int(arrays["total_iterations"]), model=model,
                   noise=noise, warmup_items=int(arrays.get("warmup_items", 0)))


@dataclass(frozen=True)
class Conflict:
    """A feedback item that fights the rest.

    Under the constraints model its multiplier sits at the cap; under the
    likelihood model its observed answer is surprising (see :mod:`.likelihood`).

    Attributes
    ----------
    kind : str
    index : int
        Row of the item within its kind.
    item_id : str or None
    multiplier : float
        The multiplier (constraints model; NaN under the likelihood model).
    probability : float or None
        Likelihood model: the probability of the observed answer under the model.
    error_probability : float or None
        Likelihood model: the posterior probability that the answer is an error.
    """

    kind: str
    index: int
    item_id: Optional[str]
    multiplier: float
    probability: Optional[float] = None
    error_probability: Optional[float] = None


@dataclass(frozen=True)
class SolveResult:
    """Outcome of one :func:`solve` call, in the style of ``scipy.optimize.OptimizeResult``.

    Attributes
    ----------
    theta : (K,) ndarray
        Reward weights.
    eta : (L-1,) ndarray
        Reward levels between consecutive non-empty star levels ``levels``.
    levels : (L,) ndarray
    multipliers : dict of str to ndarray
        Per constraint block.
    rho : float
        Penalty at exit.
    status : SolveStatus
    message : str
    iterations : int
        ADMM iterations of this call.
    primal_residual, dual_residual : float
        KKT residuals at exit (infinity norms, scaled units).
    objective : float
        ``G + l2/2 |theta|^2``.
    penalty : float
        L1 penalty of remaining violations (0 for hard constraints).
    max_violation : dict of str to float
        Largest violation per kind in reward units.
    conflicts : tuple of Conflict
        Items at the multiplier cap.
    seconds : float
    warm_start : bool
    state : SolverState
        Pass back as ``state=`` to resume.
    n_evaluations : int
        Evaluations of the augmented Lagrangian (each one MaxEnt dual).
    n_screened : int
        Of these, the ones over the working rows alone (:mod:`.screening`).
    model : str
        The model that produced it (:data:`MODELS`).
    noise : tuple of NoiseEstimate
        The learned operator noise (likelihood model; empty otherwise).
    """

    theta: np.ndarray
    eta: np.ndarray
    levels: np.ndarray
    multipliers: dict
    rho: float
    status: SolveStatus
    message: str
    iterations: int
    primal_residual: float
    dual_residual: float
    objective: float
    penalty: float
    max_violation: dict
    conflicts: tuple
    seconds: float
    warm_start: bool
    state: SolverState
    n_evaluations: int = 0
    n_screened: int = 0
    model: str = "constraints"
    noise: tuple = ()

    @property
    def success(self) -> bool:
        """True when converged."""
        return self.status == SolveStatus.CONVERGED

    @property
    def resumable(self) -> bool:
        """True when more iterations would continue the progress."""
        return self.status in (SolveStatus.ITERATION_LIMIT, SolveStatus.TIME_LIMIT)


def _psi(h: np.ndarray, lam: np.ndarray, rho: float, lo: np.ndarray, hi: float) -> tuple[np.ndarray, np.ndarray]:
    """Penalty values and their derivatives ``mu`` (the would-be multipliers)."""
    mu = np.clip(lam + rho * h, lo, hi)
    return mu * h - (mu - lam) ** 2 / (2.0 * rho), mu


class _Workspace:
    """Per-call constants: the constraint system and bounds of the multipliers."""

    def __init__(self, mdp: MDP, feedback: FeedbackSet, settings: SolverSettings) -> None:
        self.mdp = mdp
        self.sys: ConstraintSystem = build_constraints(feedback)
        self.phi_hat = feedback.phi_hat
        self.l2 = settings.l2
        self.cap = settings.cap
        self.lo = np.where(self.sys.equality, -self.cap, 0.0)
        self.active = self.sys.active
        self.n_eval = 0
        self._eta_last: Optional[np.ndarray] = None
        # eta-step terms: every active star row couples to one threshold
        s = self.sys
        self.eta_rows = np.flatnonzero(s.eta_index >= 0)
        self.eta_group = s.eta_index[self.eta_rows]
        self.eta_upper = s.eta_coef[self.eta_rows] > 0
        under0 = s.block_slice("star_under").start if s.n_thresholds else 0
        n_star = s.block_sizes["star_under"]
        self.eta_item = np.where(self.eta_upper, self.eta_rows - under0 - n_star, self.eta_rows - under0)
        self.eta_scale = s.scale[self.eta_rows]
        self.eta_index = GroupIndex.of(self.eta_group, s.n_thresholds)
        self.star_rows = s.block_slice("star_under")
        self.star_matrix = s.a[self.star_rows]
        # the star_over block is minus the star_under block: multiply by the distinct rows only
        self.n_distinct = s.n_rows - s.block_sizes["star_over"]
        self.distinct = s.a[:self.n_distinct]
        self.distinct_t = self.distinct.T.tocsr()
        self.over_rows = s.block_slice("star_over")
        self.inactive_rows = np.flatnonzero(~self.active)
        self.eta_coef_rows = s.eta_coef[self.eta_rows]
        self.penalty_rows = PenaltyRows(s.a, s.eta_index, s.eta_coef, s.n_thresholds)
        # safe screening (:mod:`.screening`): how fast each residual can move per unit of radius
        self.row_norm_2 = np.sqrt(np.asarray(s.a.multiply(s.a).sum(axis=1)).ravel()) if s.n_rows else np.zeros(0)
        self.row_norm_1 = np.asarray(abs(s.a).sum(axis=1)).ravel() if s.n_rows else np.zeros(0)
        self.eta_abs = np.where(s.eta_index >= 0, np.abs(s.eta_coef), 0.0)
        self.screenable = self.active & ~s.equality
        self.screen: Optional[RowScreen] = None
        self.n_full = 0  # evaluations that went over every row

    def a_times(self, theta: np.ndarray) -> np.ndarray:
        """``A @ theta`` from the distinct rows (the star_over block is minus star_under)."""
        part = self.distinct @ theta
        return np.concatenate([part, -part[self.star_rows]])

    def at_times(self, mu: np.ndarray) -> np.ndarray:
        """``A.T @ mu``, folding the star_over multipliers onto their star_under rows."""
        folded = mu[:self.n_distinct].copy()
        folded[self.star_rows] -= mu[self.over_rows]
        return self.distinct_t @ folded

    def h(self, theta: np.ndarray, eta: np.ndarray) -> np.ndarray:
        return self.sys.residual(theta, eta)

    def lagrangian_value_grad(self, theta: np.ndarray, lam: np.ndarray,
                              rho: float) -> tuple[float, np.ndarray, np.ndarray, np.ndarray]:
        """Augmented Lagrangian minimised over eta, its theta-gradient, ``mu`` and the optimal eta.

        By the envelope theorem the gradient of ``min_eta A(theta, eta)`` is the
        partial gradient of ``A`` at the exact eta-step, so L-BFGS sees a smooth
        convex function of theta alone.
        """
        val, grad, mu, eta = self.evaluate(theta, lam, rho)[:4]
        return val, grad, mu, eta

    def quad_rows(self, mu: np.ndarray) -> np.ndarray:
        """Rows in the quadratic region of their penalty (``lo < lam + rho h < C``), from ``mu``."""
        return self.active & (mu > self.lo) & (mu < self.cap)

    def theta_objective(self, lam: np.ndarray, rho: float) -> Callable[[np.ndarray], tuple]:
        """``x -> (value, gradient, smooth-part gradient, (quadratic-region rows, mu, eta, h, screen))``."""
        def fun(x: np.ndarray) -> tuple:
            val, grad, mu, eta, smooth, h, screen = self.evaluate(x, lam, rho)
            return val, grad, smooth, (self.quad_rows(mu), mu, eta, h, screen)
        return fun

    def step_length_model(self, lam: np.ndarray, rho: float) -> Callable[[np.ndarray, np.ndarray, np.ndarray, tuple],
                                                                          float]:
        """First trial step of the theta-step's line search, from a 1-D model along the direction.

        Along ``theta + t d`` the model is the smooth part's quadratic model plus the
        *exact* piecewise-quadratic penalty, each row's residual moving by
        ``t (a_i . d + c_i eps_j)`` where ``eps_j`` is the reward level's optimal
        linear response (what the nested eta-step does within the current rows).
        Without kinks in ``(0, 1]`` the model's minimiser is the unit Newton step;
        rows that enter their quadratic region (curvature ``rho`` each) or leave it
        move it, which the true line search would otherwise find by backtracking
        one full evaluation at a time.
        """
        active_eta = self.eta_rows
        coef = self.eta_coef_rows
        n_levels = self.sys.n_thresholds

        def first_step(d: np.ndarray, g: np.ndarray, g_smooth: np.ndarray, extra: tuple) -> float:
            quad, _, _, h, screen = extra
            if screen is None:  # every row
                delta = self.a_times(d)
                delta[self.inactive_rows] = 0.0
                lam_r, lo_r, eta_at, eta_group, eta_coef = lam, self.lo, active_eta, self.eta_group, coef
            else:  # the working rows of the evaluation's ball; the others stay inactive along the step
                delta = screen.a @ d
                lam_r, lo_r, quad = lam[screen.rows], screen.lo, quad[screen.rows]
                eta_at, eta_group, eta_coef = screen.eta_pos, screen.eta_group, screen.eta_coef
            if eta_at.size and n_levels:
                in_q = quad[eta_at]
                num = np.bincount(eta_group, weights=np.where(in_q, eta_coef * delta[eta_at], 0.0),
                                  minlength=n_levels)
                den = np.bincount(eta_group, weights=np.where(in_q, eta_coef * eta_coef, 0.0), minlength=n_levels)
                eps = np.where(den > 0, -num / np.where(den > 0, den, 1.0), 0.0)
                delta[eta_at] += eta_coef * eps[eta_group]
            slope = float(g @ d)
            if not slope < 0:
                return 1.0
            # the model's total curvature along d is -g.d (Newton); the smooth part's is that minus the penalty's
            curv_pen = rho * float(np.sum(np.where(quad, delta * delta, 0.0)))
            c_smooth = max(-slope - curv_pen, 0.0)
            g_s = float(g_smooth @ d)
            base = lam_r + rho * h
            step_d = rho * delta

            def dphi(t: float) -> tuple[float, float]:
                inner = base + t * step_d
                mu = np.clip(inner, lo_r, self.cap)
                inside = (inner > lo_r) & (inner < self.cap)
                return (g_s + t * c_smooth + float(delta @ mu),
                        c_smooth + rho * float(np.sum(np.where(inside, delta * delta, 0.0))))
            lo_t, hi_t = 0.0, 1.0
            value, curvature = dphi(1.0)
            if value <= 0:
                return 1.0
            t = 1.0
            for _ in range(12):  # safeguarded Newton on the monotone piecewise-linear phi'
                hi_t = t if value > 0 else hi_t
                lo_t = t if value < 0 else lo_t
                t_new = t - value / curvature if curvature > 0 else 0.5 * (lo_t + hi_t)
                t = t_new if lo_t < t_new < hi_t else 0.5 * (lo_t + hi_t)
                value, curvature = dphi(t)
                if abs(value) <= 1e-9 * abs(slope):
                    break
            return float(min(max(t, 1e-3), 1.0))
        return first_step

    def evaluate(self, theta: np.ndarray, lam: np.ndarray, rho: float) -> tuple:
        """:meth:`lagrangian_value_grad` plus the smooth part's gradient, ``h`` and the screen used.

        Returns ``(value, gradient, mu, eta, smooth_gradient, h, screen)``: ``mu`` has
        every row; ``h`` has the rows of ``screen`` (every row when it is None).  Inside
        the ball of :attr:`screen` only its working rows are evaluated, which is exact
        (:mod:`.screening`); a point outside it is evaluated over every row and
        screened again.
        """
        self.n_eval += 1
        g, grad = maxent_dual(self.mdp, theta, self.phi_hat)
        val = g + 0.5 * self.l2 * float(theta @ theta)
        grad = grad + self.l2 * theta
        smooth = grad
        if not self.sys.n_rows:
            return val, grad, np.zeros(0), np.zeros(0), smooth, np.zeros(0), None
        screen = self.screen
        if screen is not None and screen.holds_theta(theta):
            a_w = screen.a @ theta
            eta = self._eta_step_rows(screen, a_w, lam, rho)
            if screen.holds_eta(eta):
                h = a_w - screen.c
                if screen.eta_pos.size:
                    h[screen.eta_pos] += screen.eta_coef * eta[screen.eta_group]
                pen, mu_w = _psi(h, lam[screen.rows], rho, screen.lo, self.cap)
                mu = np.zeros(self.sys.n_rows)
                mu[screen.rows] = mu_w
                return val + float(pen.sum()), grad + screen.a_t @ mu_w, mu, eta, smooth, h, screen
        self.n_full += 1
        a_theta = self.a_times(theta)
        eta = self.eta_step(theta, lam, rho, a_theta)
        h = self._residual(a_theta, eta)
        pen, mu = _psi(h, lam, rho, self.lo, self.cap)
        mu[self.inactive_rows] = 0.0
        pen[self.inactive_rows] = 0.0
        if screen is not None:  # left the ball: a wider one around this point
            moved = Radii.of_motion(theta - screen.theta_ref, eta - screen.eta_ref, factor=1.0)
            self.rescreen(theta, eta, lam, moved.widened(screen.radius).scaled(2.0), h=h)
        return val + float(pen.sum()), grad + self.at_times(mu), mu, eta, smooth, h, None

    def _residual(self, a_theta: np.ndarray, eta: np.ndarray) -> np.ndarray:
        """``h`` of every row from ``A @ theta`` (0 for inactive rows, whose ``psi`` and ``mu`` are 0)."""
        h = a_theta - self.sys.c
        if self.eta_rows.size:
            h[self.eta_rows] += self.eta_coef_rows * eta[self.eta_group]
        h[self.inactive_rows] = 0.0
        return h

    def rescreen(self, theta: np.ndarray, eta: np.ndarray, lam: np.ndarray, radius: Optional[Radii],
                 h: Optional[np.ndarray] = None) -> None:
        """Screen the rows for the ball of ``radius`` around ``(theta, eta)`` (multipliers ``lam``).

        The top-rated item below and the lowest-rated item above every reward level
        always work: they bound the level's interval when all its items are slack.
        """
        s = self.sys
        if not s.n_rows or radius is None:
            self.screen = None
            return
        if h is None:
            h = self._residual(self.a_times(theta), eta)
        keep = np.zeros(s.n_rows, dtype=bool)
        if self.eta_rows.size and s.n_thresholds:
            x = self.star_matrix @ theta  # the under rows hold phi / scale
            x = x[self.eta_item] * self.eta_scale
            top_lower = self.eta_index.reduce(np.where(self.eta_upper, -np.inf, x), s.n_thresholds, np.maximum,
                                              -np.inf)
            low_upper = self.eta_index.reduce(np.where(self.eta_upper, x, np.inf), s.n_thresholds, np.minimum,
                                              np.inf)
            extreme = np.where(self.eta_upper, x <= low_upper[self.eta_group], x >= top_lower[self.eta_group])
            keep[self.eta_rows[extreme]] = True
        slack = radius.slack(self.row_norm_2, self.row_norm_1, self.eta_abs)
        self.screen = screen_rows(s.a, s.c, self.lo, s.eta_index, s.eta_coef, s.scale, slack, h, lam,
                                  self.screenable, keep, theta, eta, radius, s.n_thresholds)

    def _eta_step_rows(self, screen: RowScreen, a_w: np.ndarray, lam: np.ndarray, rho: float) -> np.ndarray:
        """The exact eta-step from the working rows of ``screen`` (``a_w`` = their ``A @ theta``)."""
        n_levels = self.sys.n_thresholds
        if not n_levels:
            return np.zeros(0)
        # star reward of the row's item: the under rows hold phi / s (coefficient -1/s), the over rows -phi / s
        x = -a_w[screen.eta_pos] / screen.eta_coef
        eta = minimize_reward_levels(x, lam[screen.rows[screen.eta_pos]], screen.eta_scale, screen.eta_group,
                                     screen.eta_upper, n_levels, rho, self.cap, start=self._eta_last,
                                     index=screen.eta_index)
        self._eta_last = eta
        return eta

    def eta_step(self, theta: np.ndarray, lam: np.ndarray, rho: float,
                 a_theta: Optional[np.ndarray] = None) -> np.ndarray:
        """Exact minimiser over all reward levels (:func:`.reward_levels.minimize_reward_levels`).

        ``a_theta`` (``A @ theta``), when the caller has it, saves a mat-vec.
        """
        s = self.sys
        if not s.n_thresholds:
            return np.zeros(0)
        # star reward x = phi . theta; the under rows hold phi / s
        scaled = a_theta[self.star_rows] if a_theta is not None else self.star_matrix @ theta
        x = scaled[self.eta_item] * self.eta_scale
        # the previous levels are a good start: consecutive calls differ by one small step of theta
        eta = minimize_reward_levels(x, lam[self.eta_rows], self.eta_scale, self.eta_group, self.eta_upper,
                                     s.n_thresholds, rho, self.cap, start=self._eta_last, index=self.eta_index)
        self._eta_last = eta
        return eta


def _initial_state(ws: _Workspace, settings: SolverSettings, state: Optional[SolverState]) -> SolverState:
    k = ws.mdp.n_features
    sizes = ws.sys.block_sizes
    if state is None:
        return SolverState(theta=np.zeros(k), eta=np.zeros(ws.sys.n_thresholds), levels=ws.sys.levels.copy(),
                           multipliers={b: np.zeros(sizes[b]) for b in BLOCKS}, rho=settings.rho)
    if state.theta.shape != (k,):
        raise ValueError(f"state.theta: expected shape ({k},), got {state.theta.shape}")
    lam = {}
    grown = False
    for b in BLOCKS:
        old = np.asarray(state.multipliers.get(b, np.zeros(0)), float)
        if old.size > sizes[b]:
            raise ValueError(f"state.multipliers[{b!r}]: has {old.size} rows but the feedback has {sizes[b]}; "
                             "a state can only be resumed on the same or a grown feedback set")
        grown |= old.size < sizes[b]
        lam[b] = np.concatenate([old, np.zeros(sizes[b] - old.size)])
    # resuming a cut-short solve continues with its penalty; after new constraints arrived, restart from
    # the initial one: the new rows start at lam = 0 and are violated, and a large penalty on violated
    # rows makes the first theta-steps crawl (measured: 265 vs 99 evaluations after +1% at 32x32)
    rho = float(np.clip(settings.rho if grown else state.rho, settings.rho_min, settings.rho_max))
    return SolverState(theta=state.theta.astype(float).copy(), eta=state.eta.copy(), levels=state.levels.copy(),
                       multipliers=lam, rho=rho, total_iterations=state.total_iterations, memory=state.memory)


def _flatten(lam: dict[str, np.ndarray]) -> np.ndarray:
    return np.concatenate([lam[b] for b in BLOCKS]) if lam else np.zeros(0)


def _split(vec: np.ndarray, sizes: dict) -> dict[str, np.ndarray]:
    out, start = {}, 0
    for b in BLOCKS:
        out[b] = vec[start:start + sizes[b]].copy()
        start += sizes[b]
    return out


# first screening radius of a warm start, relative to |theta|_inf (the ball widens whenever an iterate leaves it)
_WARM_RADIUS = 1e-3


class _Deadline(Exception):
    pass


def solve(mdp: MDP, feedback: FeedbackSet, settings: Optional[SolverSettings] = None, *,
          state: Optional[SolverState] = None, max_iterations: Optional[int] = None,
          max_seconds: Optional[float] = None,
          callback: Optional[Callable[[int, float, float], bool]] = None) -> SolveResult:
    """Learn reward weights consistent with all feedback.

    ``settings.model`` picks the learning model: ``"constraints"`` (the paper's
    method, this module) or ``"likelihood"`` (:func:`.likelihood.solve_likelihood`,
    same arguments and result).  A ``state`` of the other model starts cold.

    Parameters
    ----------
    mdp : MDP
    feedback : FeedbackSet
    settings : SolverSettings, optional
    state : SolverState, optional
        Warm start (e.g. ``previous_result.state``), also after appending feedback.
    max_iterations : int, optional
        ADMM iterations for this call (default ``settings.max_iterations``).
    max_seconds : float, optional
        Wall-clock budget; checked inside the theta-step too.
    callback : callable, optional
        ``callback(iteration, primal_residual, dual_residual) -> stop``; return True to stop.

    Returns
    -------
    SolveResult
        Never contains NaN: on a numerical failure the last good iterate is returned.

    Notes
    -----
    BLAS runs single-threaded inside the call: the factorizations are small, and
    numpy's and scipy's separate OpenBLAS thread pools otherwise spin against each
    other (measured: a 144x144 Cholesky took 212 ms instead of 0.3 ms on 2 cores).
    """
    settings = settings or SolverSettings()
    with threadpool_limits(limits=1, user_api="blas"):
        if settings.model == "likelihood":
            from .likelihood import solve_likelihood  # imports this module's types

            return solve_likelihood(mdp, feedback, settings, state=state, max_iterations=max_iterations,
                                    max_seconds=max_seconds, callback=callback)
        if state is not None and state.model != "constraints":
            state = None  # another model's state: a clean (cold) solve
        return _solve(mdp, feedback, settings, state=state, max_iterations=max_iterations, max_seconds=max_seconds,
                      callback=callback)


def _solve(mdp: MDP, feedback: FeedbackSet, settings: Optional[SolverSettings] = None, *,
           state: Optional[SolverState] = None, max_iterations: Optional[int] = None,
           max_seconds: Optional[float] = None,
           callback: Optional[Callable[[int, float, float], bool]] = None) -> SolveResult:
    """Body of :func:`solve` (BLAS limits already applied)."""
    settings = settings or SolverSettings()
    t_start = time.perf_counter()
    deadline = None if max_seconds is None else t_start + max(0.0, float(max_seconds))
    limit = settings.max_iterations if max_iterations is None else int(max_iterations)
    ws = _Workspace(mdp, feedback, settings)
    st = _initial_state(ws, settings, state)
    sizes = ws.sys.block_sizes
    cap = ws.cap
    theta, rho = st.theta, st.rho
    lam = np.clip(_flatten(st.multipliers), ws.lo, cap)
    lam[~ws.active] = 0.0
    eta = ws.eta_step(theta, lam, rho)

    status = SolveStatus.ITERATION_LIMIT
    # cold: loose first theta-steps (the multipliers are far off anyway); warm: accurate from the start
    r_prim_norm = np.inf if state is None else 1.0
    r_prim = r_dual = np.inf
    dual_tol = settings.eps_abs + settings.eps_rel * max(1.0, float(np.abs(ws.phi_hat).max(initial=0.0)))
    history: list[float] = []
    rho_max_since: Optional[int] = None
    unsolved_at = 0  # the last iteration whose theta-step stopped short of its tolerance
    iterations = 0
    last_good = (theta.copy(), eta.copy(), lam.copy())

    memory = st.memory if st.memory is not None else LBFGSMemory(settings.lbfgs_memory)
    n_rows = ws.sys.n_rows
    current: Optional[tuple] = None  # the theta-step objective at theta for the current lam, rho

    def deadline_passed() -> bool:
        return deadline is not None and time.perf_counter() >= deadline

    theta_before: Optional[np.ndarray] = None  # theta and eta at the start of the previous outer iteration
    eta_before = eta
    while iterations < limit:
        if deadline_passed():
            status = SolveStatus.TIME_LIMIT
            break
        if settings.screening and n_rows:
            # a ball twice as wide as the last outer iteration moved (a cold start moves too far to screen)
            size = max(1.0, float(np.abs(theta).max(initial=0.0)))
            if theta_before is not None:
                radius = Radii.of_motion(theta - theta_before, eta - eta_before, floor=1e-9 * size)
            elif state is not None:
                radius = Radii(_WARM_RADIUS * size, _WARM_RADIUS * size, _WARM_RADIUS * size)
            else:
                radius = None
            ws.rescreen(theta, eta, lam, radius)
        theta_before, eta_before = theta.copy(), eta.copy()
        # theta-step (eta minimised exactly inside every evaluation), inexact early, exact late
        gtol = dual_tol * float(np.clip(0.3 * r_prim_norm, 0.5, 1e3))
        if settings.precondition and n_rows:
            # exact penalty curvature, kept current as rows change region; L-BFGS only for G
            sigma = 1.0 / memory.gamma() if memory.pairs else max(ws.l2, 1e-3)
            fun = ws.theta_objective(lam, rho)
            start = fun(theta) if current is None else current
            model = StructuredLBFGS(memory, PenaltyCurvature(ws.penalty_rows, start[3][0], rho, sigma),
                                    quad_of=lambda extra: extra[0])
            out = minimize_quasi_newton(fun, theta, model, gtol=gtol, max_iterations=settings.inner_iterations,
                                        f0=start, should_stop=deadline_passed,
                                        first_step=ws.step_length_model(lam, rho))
        else:
            out = minimize_lbfgs(lambda x: ws.lagrangian_value_grad(x, lam, rho)[:2], theta, memory, gtol=gtol,
                                 max_iterations=settings.inner_iterations,
                                 f0=None if current is None else current[:2], should_stop=deadline_passed)
        if not (np.all(np.isfinite(out.x)) and np.isfinite(out.fun)):
            theta, eta, lam = last_good
            status = SolveStatus.NUMERICAL_ERROR
            break
        theta = out.x
        if out.extra is not None:  # the theta-step's last evaluation is at theta: reuse it
            grad_al, (_, mu, eta, _, _) = out.grad, out.extra
        else:
            _, grad_al, mu, eta = ws.lagrangian_value_grad(theta, lam, rho)
        if out.interrupted and not out.converged:
            # cut short by the deadline: keep theta, leave the multipliers; the next call resumes here
            status = SolveStatus.TIME_LIMIT
            break
        # multiplier update: lam + rho g+  ==  clip(lam + rho h, lo, C)  ==  mu at the new point
        lam_new = mu
        r_prim = float(np.abs(lam_new - lam).max(initial=0.0)) / rho if n_rows else 0.0
        r_dual = float(np.abs(grad_al).max(initial=0.0))
        # relative tolerances scale with the magnitudes of the terms that must balance
        # (as OSQP does), not with the residuals themselves, which vanish at the optimum
        atl = ws.at_times(lam_new) if n_rows else np.zeros_like(theta)
        phi_tilde = grad_al - atl - ws.l2 * theta + ws.phi_hat
        dual_scale = max(float(np.abs(phi_tilde).max(initial=0.0)), float(np.abs(ws.phi_hat).max(initial=0.0)),
                         float(np.abs(ws.l2 * theta).max(initial=0.0)), float(np.abs(atl).max(initial=0.0)))
        if n_rows:
            ah = ws.a_times(theta)
            prim_scale = max(float(np.abs(ah[ws.active]).max(initial=0.0)),
                             float(np.abs(ws.sys.c).max(initial=0.0)), 1.0)
        else:
            prim_scale = 1.0
        if not (np.isfinite(r_prim) and np.isfinite(r_dual) and np.all(np.isfinite(lam_new))
                and np.all(np.isfinite(eta))):
            theta, eta, lam = last_good
            status = SolveStatus.NUMERICAL_ERROR
            break
        lam = lam_new
        iterations += 1
        last_good = (theta.copy(), eta.copy(), lam.copy())
        prim_tol = settings.eps_abs + settings.eps_rel * prim_scale
        dual_tol = settings.eps_abs + settings.eps_rel * dual_scale
        r_prim_norm = r_prim / prim_tol
        if r_prim <= prim_tol and r_dual <= dual_tol:
            status = SolveStatus.CONVERGED
            break
        if callback is not None and callback(st.total_iterations + iterations, r_prim, r_dual):
            status = SolveStatus.ITERATION_LIMIT
            break
        # infeasibility: hard constraints whose residual stalls although rho is at its maximum and every
        # theta-step of the window was solved (a residual that stalls because the theta-steps were cut
        # short says nothing about the constraints)
        history.append(r_prim)
        if not out.converged:
            unsolved_at = iterations
        if settings.multiplier_cap is None and n_rows:
            if rho >= settings.rho_max * (1 - 1e-12):
                rho_max_since = iterations if rho_max_since is None else rho_max_since
                w = settings.stall_iterations
                if (iterations - max(rho_max_since, unsolved_at) >= w and len(history) > w
                        and history[-1] >= 0.99 * history[-1 - w]):
                    status = SolveStatus.INFEASIBLE
                    break
            if float(np.abs(lam).max(initial=0.0)) > 1e12:
                status = SolveStatus.INFEASIBLE
                break
        if settings.adaptive_rho and n_rows:
            # residual balancing on normalized residuals, plus the classic augmented-Lagrangian rule:
            # grow rho while the primal residual fails to halve (the preconditioned theta-step keeps
            # the larger rho cheap); shrink it when the dual residual lags far behind
            d_norm = r_dual / dual_tol
            stalled = len(history) > 1 and r_prim > 0.5 * history[-2] and r_prim_norm > 1.0
            if r_prim_norm > settings.balance_ratio * max(d_norm, 1.0) or stalled:
                rho = float(min(rho * settings.rho_growth, settings.rho_max))
            elif d_norm > settings.balance_ratio * max(r_prim_norm, 1.0):
                rho = float(max(rho / settings.rho_growth, settings.rho_min))
        current = None

    # ------------------------------------------------------------- report
    seconds = time.perf_counter() - t_start
    return _result(ws, settings, theta, eta, lam, rho, status, iterations, r_prim, r_dual, seconds,
                   state is not None, st.total_iterations + iterations, sizes, feedback, memory)


def _result(ws: _Workspace, settings: SolverSettings, theta, eta, lam, rho, status, iterations, r_prim, r_dual,
            seconds, warm, total_iterations, sizes, feedback: FeedbackSet, memory=None) -> SolveResult:
    g, _ = maxent_dual(ws.mdp, theta, ws.phi_hat)
    objective = g + 0.5 * settings.l2 * float(theta @ theta)
    max_violation = {"preference": 0.0, "star_rating": 0.0, "oracle": 0.0}
    penalty = 0.0
    conflicts: list[Conflict] = []
    if ws.sys.n_rows:
        h = ws.h(theta, eta)
        viol = np.where(ws.sys.equality, np.abs(h), np.maximum(h, 0.0))
        viol[~ws.active] = 0.0
        if settings.multiplier_cap is not None:
            penalty = float(settings.multiplier_cap * viol.sum())
        natural = viol * ws.sys.scale
        start = 0
        for b in BLOCKS:
            n = sizes[b]
            if n:
                kind = _BLOCK_KIND[b]
                max_violation[kind] = max(max_violation[kind], float(natural[start:start + n].max()))
                if settings.multiplier_cap is not None:
                    at_cap = np.flatnonzero(np.abs(lam[start:start + n]) >= ws.cap * (1 - 1e-9))
                    ids = feedback.ids[kind]
                    conflicts += [Conflict(kind, int(i), ids[i] if i < len(ids) else None,
                                           float(lam[start + i])) for i in at_cap]
            start += n
    # one conflict per item (a star item may hit the cap on both sides)
    seen: set = set()
    unique = []
    for c in conflicts:
        if (c.kind, c.index) not in seen:
            seen.add((c.kind, c.index))
            unique.append(c)
    message = _MESSAGES[status]
    multipliers = _split(lam, sizes)
    new_state = SolverState(theta=theta.copy(), eta=eta.copy(), levels=ws.sys.levels.copy(),
                            multipliers=multipliers, rho=rho, total_iterations=total_iterations, memory=memory)
    return SolveResult(theta=theta.copy(), eta=eta.copy(), levels=ws.sys.levels.copy(),
                       multipliers=multipliers, rho=rho, status=status, message=message, iterations=iterations,
                       primal_residual=float(r_prim), dual_residual=float(r_dual), objective=float(objective),
                       penalty=penalty, max_violation=max_violation, conflicts=tuple(unique), seconds=seconds,
                       warm_start=warm, state=new_state, n_evaluations=ws.n_eval,
                       n_screened=ws.n_eval - ws.n_full)


def solve_isolated(mdp: MDP, phi_hat: np.ndarray, *, l2: float = 0.01, theta0: Optional[np.ndarray] = None,
                   gtol: float = 1e-6, max_iterations: int = 5000) -> tuple[np.ndarray, int, float]:
    """Plain regularised MaxEnt IRL: ``argmin G(theta) + l2/2 |theta|^2`` by L-BFGS.

    Returns
    -------
    theta : (K,) ndarray
    n_iterations : int
    seconds : float
    """
    t0 = time.perf_counter()
    x0 = np.zeros(mdp.n_features) if theta0 is None else np.asarray(theta0, float)

    def fun(x: np.ndarray) -> tuple[float, np.ndarray]:
        v, g = maxent_dual(mdp, x, phi_hat)
        return v + 0.5 * l2 * float(x @ x), g + l2 * x

    with threadpool_limits(limits=1, user_api="blas"):  # as in solve(): comparable timings
        res = minimize(fun, x0, jac=True, method="L-BFGS-B",
                       options={"maxiter": max_iterations, "gtol": gtol, "ftol": 1e-15, "maxcor": 20})
    return np.asarray(res.x), int(res.nit), time.perf_counter() - t0


def regularized_objective(mdp: MDP, feedback: FeedbackSet, theta: np.ndarray, settings: SolverSettings) -> float:
    """``G(theta) + l2/2 |theta|^2``: what :attr:`SolveResult.objective` reports.

    Useful to compare solutions from different solvers of the same problem.
    """
    g, _ = maxent_dual(mdp, theta, feedback.phi_hat)
    return g + 0.5 * settings.l2 * float(theta @ theta)
