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

:class:`ConstraintSolver` keeps its workspace (the constraint rows in append
order with every per-row quantity, :mod:`.constraint_rows`) and its run between
calls: a call appends the new feedback, costs the new rows, and continues an
outer iteration that the previous call's deadline cut short.  :func:`solve` is
one call of a fresh solver.
"""

from __future__ import annotations

import dataclasses
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import IntEnum

import numpy as np
from scipy.optimize import minimize
from threadpoolctl import threadpool_limits

from .buffers import GrowableArray
from .constraint_rows import ConstraintRows, SyncReport
from .constraints import BLOCKS
from .feedback import FeedbackSet
from .lbfgs import LBFGSMemory, minimize_lbfgs, minimize_quasi_newton
from .maxent import maxent_dual
from .mdp import MDP
from .penalty_model import PenaltyCurvature, PenaltyRows, StructuredLBFGS
from .reward_levels import AppendableGroupIndex, minimize_reward_levels
from .screening import Radii, RowScreen, screen_rows

__all__ = [
    "DEFAULT_MODEL",
    "MODELS",
    "MODEL_L2",
    "Conflict",
    "ConstraintSolver",
    "SolveResult",
    "SolveStatus",
    "SolverSettings",
    "SolverState",
    "regularized_objective",
    "solve",
    "solve_isolated",
]

_BLOCK_KIND = {
    "preference": "preference",
    "oracle": "oracle",
    "star_under": "star_rating",
    "star_over": "star_rating",
}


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

    l2: float | None = None
    rho: float = 30.0
    multiplier_cap: float | None = None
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
                raise ValueError(
                    f"{name}: must be a finite number {'>= 0' if allow_zero else '> 0'}, got {value!r}"
                )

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
    memory: LBFGSMemory | None = field(default=None, repr=False, compare=False)
    model: str = "constraints"
    noise: dict = field(default_factory=dict)
    warmup_items: int = 0
    #: Which solver call returned this state (None for a state built elsewhere, e.g. a checkpoint):
    #: passed back to that solver, it continues its run instead of starting one from the state.
    token: str | None = field(default=None, repr=False, compare=False)

    def to_arrays(self) -> dict[str, np.ndarray]:
        """Flat dict of arrays (for ``np.savez`` checkpoints; no pickled objects).

        Each block's multipliers are stored sparsely, as its size and the indices and
        values of its non-zeros (``lam_<block>_size``, ``_index``, ``_value``): at the
        optimum only the rows near activity carry one (1,000,000 preferences: 8 MB
        dense, a few kB sparse; a dense save took 0.3-0.5 s).
        """
        out = {
            "theta": self.theta,
            "eta": self.eta,
            "levels": self.levels,
            "rho": np.asarray(self.rho),
            "total_iterations": np.asarray(self.total_iterations),
            "model": np.asarray(self.model),
            "warmup_items": np.asarray(self.warmup_items),
        }
        for b in BLOCKS:
            lam = np.asarray(self.multipliers[b], float)
            nz = np.flatnonzero(lam)
            out.update(
                {
                    f"lam_{b}_size": np.asarray(lam.size),
                    f"lam_{b}_index": nz.astype(np.int64),
                    f"lam_{b}_value": lam[nz],
                }
            )
        for kind, (names, values) in self.noise.items():
            out[f"noise_{kind}"] = np.asarray(values, float)
            out[f"noise_sources_{kind}"] = np.asarray(list(names), dtype=str)
        return out

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray]) -> SolverState:
        """Inverse of :meth:`to_arrays`.

        Also reads dense ``lam_<block>`` arrays, as older checkpoints hold; a checkpoint
        without a model is the constraints model's.
        """
        multipliers = {}
        for b in BLOCKS:
            if f"lam_{b}" in arrays:
                multipliers[b] = np.asarray(arrays[f"lam_{b}"], float)
                continue
            lam = np.zeros(int(arrays[f"lam_{b}_size"]))
            index = np.asarray(arrays[f"lam_{b}_index"], np.int64)
            if index.size and (index.min() < 0 or index.max() >= lam.size):
                raise ValueError(f"lam_{b}_index: outside the block's {lam.size} rows")
            lam[index] = np.asarray(arrays[f"lam_{b}_value"], float)
            multipliers[b] = lam
        noise = {
            key[len("noise_") :]: (
                [str(n) for n in np.asarray(arrays[f"noise_sources_{key[len('noise_') :]}"])],
                np.asarray(arrays[key], float),
            )
            for key in arrays
            if key.startswith("noise_") and not key.startswith("noise_sources_")
        }
        model = str(arrays["model"]) if "model" in arrays else "constraints"
        if model not in MODELS:
            raise ValueError(f"model: unknown model {model!r} in the state")
        return cls(
            theta=np.asarray(arrays["theta"], float),
            eta=np.asarray(arrays["eta"], float),
            levels=np.asarray(arrays["levels"], float),
            multipliers=multipliers,
            rho=float(arrays["rho"]),
            total_iterations=int(arrays["total_iterations"]),
            model=model,
            noise=noise,
            warmup_items=int(arrays.get("warmup_items", 0)),
        )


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
    item_id: str | None
    multiplier: float
    probability: float | None = None
    error_probability: float | None = None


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
    setup_seconds : float
        Of ``seconds``, the set-up: appending the new feedback to the workspace (or
        building it), applying settings, preparing the run.
    iteration_seconds : float
        Of ``seconds``, the outer iterations (the rest is the report: objective,
        violations, conflicts).
    appended_rows : int
        Constraint rows this call appended to the workspace.
    rebuilt : bool
        The workspace was rebuilt (the feedback was not an extension of the one held).
    continued : bool
        The call continued an outer iteration that an earlier call's deadline cut short.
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
    setup_seconds: float = 0.0
    iteration_seconds: float = 0.0
    appended_rows: int = 0
    rebuilt: bool = False
    continued: bool = False

    @property
    def success(self) -> bool:
        """True when converged."""
        return self.status == SolveStatus.CONVERGED

    @property
    def resumable(self) -> bool:
        """True when more iterations would continue the progress."""
        return self.status in (SolveStatus.ITERATION_LIMIT, SolveStatus.TIME_LIMIT)


def _psi(
    h: np.ndarray, lam: np.ndarray, rho: float, lo: np.ndarray, hi: float
) -> tuple[np.ndarray, np.ndarray]:
    """Penalty values and their derivatives ``mu`` (the would-be multipliers)."""
    mu = np.clip(lam + rho * h, lo, hi)
    return mu * h - (mu - lam) ** 2 / (2.0 * rho), mu


class _Workspace:
    """The solver's constants, kept across calls: the constraint rows held and the multipliers' bounds.

    Built empty (or from ``feedback``) and grown by :meth:`sync`, which appends the
    rows that are new since the previous call (:mod:`.constraint_rows`).  Rows have
    stable ids in append order; every per-row vector here (``lo``, ``mu``, ``h``,
    the screen's and the penalty model's row sets) is indexed by them.
    """

    def __init__(
        self, mdp: MDP, feedback: FeedbackSet | None = None, settings: SolverSettings | None = None
    ) -> None:
        settings = settings or SolverSettings()
        self.mdp = mdp
        self.rows = ConstraintRows(mdp.n_features)
        self.l2 = settings.l2
        self.cap = settings.cap
        self._lo = GrowableArray(np.float64)
        self.n_eval = 0
        self._eta_last: np.ndarray | None = None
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
            self._eta_last = None
        return report

    def configure(self, settings: SolverSettings) -> None:
        """Use ``settings``: a new multiplier cap rewrites the bounds and drops the screen (O(rows))."""
        self.l2 = settings.l2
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
    def _full_products(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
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
        return self._full_products(theta)[0]

    def at_times(self, mu: np.ndarray) -> np.ndarray:
        """``A.T @ mu`` (from the rows with a non-zero ``mu`` when they are few)."""
        return self.rows.rmatvec(mu)

    def h(self, theta: np.ndarray, eta: np.ndarray) -> np.ndarray:
        return self.rows.residual(theta, eta, a_theta=self.a_times(theta))

    def lagrangian_value_grad(
        self, theta: np.ndarray, lam: np.ndarray, rho: float
    ) -> tuple[float, np.ndarray, np.ndarray, np.ndarray]:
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

    def step_length_model(
        self, lam: np.ndarray, rho: float
    ) -> Callable[[np.ndarray, np.ndarray, np.ndarray, tuple], float]:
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
        n_levels = self.rows.n_thresholds

        def first_step(d: np.ndarray, g: np.ndarray, g_smooth: np.ndarray, extra: tuple) -> float:
            quad, _, _, h, screen = extra
            if screen is None:  # every row
                delta = self.rows.products(d)[0]
                delta[self.inactive_rows] = 0.0
                lam_r, lo_r, eta_at, eta_group, eta_coef = (
                    lam,
                    self.lo,
                    active_eta,
                    self.eta_group,
                    coef,
                )
            else:  # the working rows of the evaluation's ball; the others stay inactive along the step
                delta = screen.a @ d
                lam_r, lo_r, quad = lam[screen.rows], screen.lo, quad[screen.rows]
                eta_at, eta_group, eta_coef = screen.eta_pos, screen.eta_group, screen.eta_coef
            if eta_at.size and n_levels:
                in_q = quad[eta_at]
                num = np.bincount(
                    eta_group,
                    weights=np.where(in_q, eta_coef * delta[eta_at], 0.0),
                    minlength=n_levels,
                )
                den = np.bincount(
                    eta_group, weights=np.where(in_q, eta_coef * eta_coef, 0.0), minlength=n_levels
                )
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
                return (
                    g_s + t * c_smooth + float(delta @ mu),
                    c_smooth + rho * float(np.sum(np.where(inside, delta * delta, 0.0))),
                )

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
        m = self.rows.n_rows
        if not m:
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
                mu = np.zeros(m)
                mu[screen.rows] = mu_w
                return val + float(pen.sum()), grad + screen.a_t @ mu_w, mu, eta, smooth, h, screen
        self.n_full += 1
        a_theta = self.a_times(theta)
        eta = self.eta_step(theta, lam, rho)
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
        a_theta, x_star = self._full_products(theta)
        if h is None:
            h = self._residual(a_theta, eta)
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

    def _eta_step_rows(
        self, screen: RowScreen, a_w: np.ndarray, lam: np.ndarray, rho: float
    ) -> np.ndarray:
        """The exact eta-step from the working rows of ``screen`` (``a_w`` = their ``A @ theta``)."""
        n_levels = self.rows.n_thresholds
        if not n_levels:
            return np.zeros(0)
        # star reward of the row's item: the under rows hold phi / s (coefficient -1/s), the over rows -phi / s
        x = -a_w[screen.eta_pos] / screen.eta_coef
        eta = minimize_reward_levels(
            x,
            lam[screen.rows[screen.eta_pos]],
            screen.eta_scale,
            screen.eta_group,
            screen.eta_upper,
            n_levels,
            rho,
            self.cap,
            start=self._eta_last,
            index=screen.eta_index,
        )
        self._eta_last = eta
        return eta

    def eta_step(
        self, theta: np.ndarray, lam: np.ndarray, rho: float, a_theta: np.ndarray | None = None
    ) -> np.ndarray:
        """Exact minimiser over all reward levels (:func:`.reward_levels.minimize_reward_levels`).

        ``a_theta`` is accepted for compatibility; the star rewards come from the cached product.
        """
        n_levels = self.rows.n_thresholds
        if not n_levels:
            return np.zeros(0)
        x = self._full_products(theta)[1][
            self.rows.eta_item
        ]  # star reward x = phi . theta of every term
        # the previous levels are a good start: consecutive calls differ by one small step of theta
        eta = minimize_reward_levels(
            x,
            lam[self.eta_rows],
            self.eta_scale,
            self.eta_group,
            self.eta_upper,
            n_levels,
            rho,
            self.cap,
            start=self._eta_last,
            index=self.eta_index,
        )
        self._eta_last = eta
        return eta


def _initial_state(
    ws: _Workspace, settings: SolverSettings, state: SolverState | None
) -> SolverState:
    """The state a call starts from: cold, or ``state`` with its multipliers padded to the grown blocks."""
    k = ws.mdp.n_features
    sizes = ws.rows.block_sizes()
    if state is None:
        return SolverState(
            theta=np.zeros(k),
            eta=np.zeros(ws.rows.n_thresholds),
            levels=ws.rows.levels.copy(),
            multipliers={b: np.zeros(sizes[b]) for b in BLOCKS},
            rho=settings.rho,
        )
    if state.theta.shape != (k,):
        raise ValueError(f"state.theta: expected shape ({k},), got {state.theta.shape}")
    lam = {}
    grown = False
    for b in BLOCKS:
        old = np.asarray(state.multipliers.get(b, np.zeros(0)), float)
        if old.size > sizes[b]:
            raise ValueError(
                f"state.multipliers[{b!r}]: has {old.size} rows but the feedback has {sizes[b]}; "
                "a state can only be resumed on the same or a grown feedback set"
            )
        grown |= old.size < sizes[b]
        lam[b] = np.concatenate([old, np.zeros(sizes[b] - old.size)])
    # resuming a cut-short solve continues with its penalty; after new constraints arrived, restart from
    # the initial one: the new rows start at lam = 0 and are violated, and a large penalty on violated
    # rows makes the first theta-steps crawl (measured: 265 vs 99 evaluations after +1% at 32x32)
    rho = float(np.clip(settings.rho if grown else state.rho, settings.rho_min, settings.rho_max))
    return SolverState(
        theta=state.theta.astype(float).copy(),
        eta=state.eta.copy(),
        levels=state.levels.copy(),
        multipliers=lam,
        rho=rho,
        total_iterations=state.total_iterations,
        memory=state.memory,
    )


# first screening radius of a warm start, relative to |theta|_inf (the ball widens whenever an iterate leaves it)
_WARM_RADIUS = 1e-3
# the iterations of a call get at least this share of its time budget, however long the set-up took
_ITERATION_SHARE = 0.5
# settings whose change alters the theta-step's objective or model: an outer iteration in flight restarts
_THETA_STEP_SETTINGS = (
    "l2",
    "multiplier_cap",
    "screening",
    "precondition",
    "inner_iterations",
    "lbfgs_memory",
)


@dataclass
class _Iteration:
    """An outer iteration whose theta-step a deadline cut short; the next call continues it.

    ``model`` (the structured quasi-Newton model with its factorization) stays
    valid while the rows, the multipliers and ``rho`` are unchanged; ``current``
    is the theta-step objective's last evaluation, at the run's ``theta``.
    """

    gtol: float
    inner_done: int = 0
    model: StructuredLBFGS | None = None
    current: tuple | None = None


@dataclass
class _Run:
    """The iterate and the loop's bookkeeping, which a :class:`ConstraintSolver` keeps between calls."""

    theta: np.ndarray
    eta: np.ndarray
    lam: np.ndarray  # one multiplier per row id (append order)
    rho: float
    total_iterations: int
    memory: LBFGSMemory
    warm: bool
    r_prim_norm: float
    dual_tol: float
    r_prim: float = np.inf
    r_dual: float = np.inf
    history: list = field(default_factory=list)
    rho_max_since: int | None = None
    unsolved_at: int = 0  # the last iteration whose theta-step stopped short of its tolerance
    theta_before: np.ndarray | None = (
        None  # theta and eta at the start of the previous outer iteration
    )
    eta_before: np.ndarray | None = None
    last_good: tuple = ()
    inflight: _Iteration | None = None
    restart_pending: bool = False  # start the next iteration as a fresh warm call would
    grown: bool = False  # ... with the initial penalty (the feedback grew)

    @classmethod
    def start(cls, ws: _Workspace, settings: SolverSettings, state: SolverState | None) -> _Run:
        """A run from ``state`` (None: cold), as every call of the functional :func:`solve` starts."""
        st = _initial_state(ws, settings, state)
        lam = np.clip(ws.rows.flatten(st.multipliers), ws.lo, ws.cap)
        lam[~ws.active] = 0.0
        eta = ws.eta_step(st.theta, lam, st.rho)
        run = cls(
            theta=st.theta,
            eta=eta,
            lam=lam,
            rho=st.rho,
            total_iterations=st.total_iterations,
            memory=st.memory if st.memory is not None else LBFGSMemory(settings.lbfgs_memory),
            warm=state is not None,
            # cold: loose first theta-steps (the multipliers are far off anyway); warm: accurate from the start
            r_prim_norm=np.inf if state is None else 1.0,
            dual_tol=_initial_dual_tol(ws, settings),
        )
        run.eta_before = eta
        run.last_good = (run.theta.copy(), eta.copy(), lam.copy())
        return run

    def restart(self, ws: _Workspace, settings: SolverSettings) -> None:
        """Start the next outer iteration as a warm call from the current iterate would (after growth or
        a settings change): the initial penalty if the feedback grew, fresh residual history and screen ball."""
        rho = settings.rho if self.grown else self.rho
        self.rho = float(np.clip(rho, settings.rho_min, settings.rho_max))
        self.lam = np.clip(self.lam, ws.lo, ws.cap)
        self.lam[~ws.active] = 0.0
        self.eta = ws.eta_step(self.theta, self.lam, self.rho)
        self.warm, self.r_prim_norm, self.dual_tol = True, 1.0, _initial_dual_tol(ws, settings)
        self.r_prim = self.r_dual = np.inf
        self.history, self.rho_max_since, self.unsolved_at = [], None, 0
        self.theta_before, self.eta_before = None, self.eta
        self.last_good = (self.theta.copy(), self.eta.copy(), self.lam.copy())
        self.restart_pending = self.grown = False


def _initial_dual_tol(ws: _Workspace, settings: SolverSettings) -> float:
    return settings.eps_abs + settings.eps_rel * max(
        1.0, float(np.abs(ws.phi_hat).max(initial=0.0))
    )


class ConstraintSolver:
    """The paper's model (MaxEnt IRL with feedback as constraints, ADMM) with a workspace kept across calls.

    Each :meth:`solve` call appends the feedback rows that are new since the
    previous call to the workspace (:mod:`.constraint_rows`; cost: the new rows),
    applies a settings change, and runs one bounded call of the iteration.  A call
    cut short inside an outer iteration leaves that iteration *in flight*: the next
    call that passes this solver's own last state continues it (its theta-step,
    model and factorization), also after feedback was appended meanwhile.

    Parameters
    ----------
    mdp : MDP
    settings : SolverSettings, optional
        Default settings of :meth:`solve`.

    Notes
    -----
    What a change invalidates:

    * appended feedback: nothing held; the new rows start at ``lam = 0``, the screen
      is redone, an iteration in flight rebuilds its model and re-evaluates;
    * a feedback set that is not an extension of the one held: everything (rebuilt);
    * a new star level: the star rows' level coupling (rewritten for every rating);
    * ``multiplier_cap``: the multipliers' bounds (rewritten) and the screen;
    * ``l2``, ``screening``, ``precondition``, ``inner_iterations``, ``lbfgs_memory``:
      only an iteration in flight (theta keeps its progress);
    * ``rho``, ``eps_*``, the other settings: nothing.
    """

    #: The learning model this solver implements (``SolverSettings.model`` picks it in :func:`.solvers.make_solver`).
    model = "constraints"

    def __init__(self, mdp: MDP, settings: SolverSettings | None = None) -> None:
        self.mdp = mdp
        self.settings = settings or SolverSettings()
        self._ws = _Workspace(mdp, settings=self.settings)
        self._run: _Run | None = None
        self._uid = uuid.uuid4().hex[:12]
        self._calls = 0
        self._token: str | None = None  # the token of the state returned last

    @property
    def workspace(self) -> _Workspace:
        """The persistent workspace (rows held, bounds, screen, counters)."""
        return self._ws

    def reset(self) -> None:
        """Forget the workspace and the run (the next call rebuilds everything)."""
        self._ws = _Workspace(self.mdp, settings=self.settings)
        self._run, self._token = None, None

    def solve(
        self,
        feedback: FeedbackSet,
        *,
        settings: SolverSettings | None = None,
        state: SolverState | None = None,
        max_iterations: int | None = None,
        max_seconds: float | None = None,
        callback: Callable[[int, float, float], bool] | None = None,
    ) -> SolveResult:
        """One bounded call on ``feedback`` (which only ever grows between calls).

        Parameters
        ----------
        feedback : FeedbackSet
            Rows beyond those held are appended; a set that is not an extension of
            the one held (e.g. fewer rows) is rebuilt from scratch.
        settings : SolverSettings, optional
            Default: the settings of the previous call (or of the constructor).
        state : SolverState, optional
            None: a cold start.  This solver's own last ``result.state``: continue its
            run (an iteration in flight included).  Any other state (a checkpoint,
            another solver's): start from it, as :func:`solve` does.
        max_iterations, max_seconds, callback
            As in :func:`solve`.  The iterations get at least half of ``max_seconds``
            after the set-up, and a call that starts iterating takes at least one
            theta-step, so consecutive calls always advance (``max_seconds=0`` does
            nothing).

        Returns
        -------
        SolveResult
            With ``setup_seconds`` (workspace and run set-up) and ``iteration_seconds``.
        """
        with threadpool_limits(limits=1, user_api="blas"):
            return self._solve(
                feedback, settings or self.settings, state, max_iterations, max_seconds, callback
            )

    def _solve(
        self,
        feedback: FeedbackSet,
        settings: SolverSettings,
        state: SolverState | None,
        max_iterations: int | None,
        max_seconds: float | None,
        callback: Callable[[int, float, float], bool] | None,
    ) -> SolveResult:
        t_start = time.perf_counter()
        if state is not None and state.model != self.model:
            state = None  # another model's state: a clean (cold) solve
        ws = self._ws
        ws.n_eval = ws.n_full = 0
        previous = self.settings
        ws.configure(settings)
        radius = ws.screen.radius if ws.screen is not None else None
        report = ws.sync(feedback)
        own = (
            state is not None
            and self._run is not None
            and state.token is not None
            and state.token == self._token
            and not report.rebuilt
        )
        continued = False
        if not own:
            run = self._run = _Run.start(ws, settings, state)
        else:
            run = self._run
            if report.appended_rows:
                run.lam = np.concatenate([run.lam, np.zeros(report.appended_rows)])
                run.last_good = (
                    *run.last_good[:2],
                    np.concatenate([run.last_good[2], np.zeros(report.appended_rows)]),
                )
            if report.appended_rows or report.levels_changed:
                run.grown = run.restart_pending = True
            if settings != previous:
                run.restart_pending = True
            it = run.inflight
            if it is not None and (
                report.levels_changed
                or any(
                    getattr(settings, name) != getattr(previous, name)
                    for name in _THETA_STEP_SETTINGS
                )
            ):
                run.inflight = it = None
            if it is not None and report.appended_rows:
                # the theta-step goes on with the new rows in its objective: new model, fresh evaluation,
                # and a screen of the same size around the current point (the new rows were never screened)
                it.model = it.current = None
                if settings.screening:
                    ws.rescreen(run.theta, run.eta, run.lam, radius)
            continued = it is not None
            if it is None and run.restart_pending:
                run.restart(ws, settings)
        self.settings = settings
        t_iterate = time.perf_counter()
        deadline = None
        if max_seconds is not None:
            budget = max(0.0, float(max_seconds))
            deadline = max(t_start + budget, t_iterate + _ITERATION_SHARE * budget)
        limit = settings.max_iterations if max_iterations is None else int(max_iterations)
        status, iterations = self._advance(
            run,
            ws,
            settings,
            limit,
            deadline,
            callback,
            must_step=max_seconds is None or max_seconds > 0,
        )
        run.total_iterations += iterations
        t_report = time.perf_counter()
        self._calls += 1
        self._token = f"{self._uid}-{self._calls}"
        result = _result(ws, settings, run, status, iterations, feedback, self._token)
        seconds = time.perf_counter() - t_start
        return dataclasses.replace(
            result,
            warm_start=state is not None,
            seconds=seconds,
            setup_seconds=t_iterate - t_start,
            iteration_seconds=t_report - t_iterate,
            appended_rows=report.appended_rows,
            rebuilt=report.rebuilt,
            continued=continued,
        )

    def _advance(
        self,
        run: _Run,
        ws: _Workspace,
        settings: SolverSettings,
        limit: int,
        deadline: float | None,
        callback: Callable[[int, float, float], bool] | None,
        must_step: bool,
    ) -> tuple[SolveStatus, int]:
        """Outer iterations until convergence, a limit, the deadline or the callback; returns (status, count).

        With ``must_step`` the first pass ignores the deadline, so the call takes at
        least one theta-step (the theta-step polls the deadline only after a step).
        """
        status = SolveStatus.ITERATION_LIMIT
        iterations = 0
        n_rows = ws.n_rows
        memory = run.memory

        def deadline_passed() -> bool:
            return deadline is not None and time.perf_counter() >= deadline

        first = must_step
        while iterations < limit:
            if deadline_passed() and not first:
                status = SolveStatus.TIME_LIMIT
                break
            first = False
            if run.inflight is None:
                if run.restart_pending:
                    run.restart(ws, settings)
                if settings.screening and n_rows:
                    # a ball twice as wide as the last outer iteration moved (a cold start moves too far to screen)
                    size = max(1.0, float(np.abs(run.theta).max(initial=0.0)))
                    if run.theta_before is not None:
                        radius = Radii.of_motion(
                            run.theta - run.theta_before,
                            run.eta - run.eta_before,
                            floor=1e-9 * size,
                        )
                    elif run.warm:
                        radius = Radii(
                            _WARM_RADIUS * size, _WARM_RADIUS * size, _WARM_RADIUS * size
                        )
                    else:
                        radius = None
                    ws.rescreen(run.theta, run.eta, run.lam, radius)
                run.theta_before, run.eta_before = run.theta.copy(), run.eta.copy()
                # theta-step (eta minimised exactly inside every evaluation), inexact early, exact late
                run.inflight = _Iteration(
                    gtol=run.dual_tol * float(np.clip(0.3 * run.r_prim_norm, 0.5, 1e3))
                )
            it = run.inflight
            theta, lam, rho = run.theta, run.lam, run.rho
            remaining = max(settings.inner_iterations - it.inner_done, 0)
            if settings.precondition and n_rows:
                # exact penalty curvature, kept current as rows change region; L-BFGS only for G
                fun = ws.theta_objective(lam, rho)
                start = fun(theta) if it.current is None else it.current
                if it.model is None:
                    sigma = 1.0 / memory.gamma() if memory.pairs else max(ws.l2, 1e-3)
                    it.model = StructuredLBFGS(
                        memory,
                        PenaltyCurvature(ws.penalty_rows, start[3][0], rho, sigma),
                        quad_of=lambda extra: extra[0],
                    )
                out = minimize_quasi_newton(
                    fun,
                    theta,
                    it.model,
                    gtol=it.gtol,
                    max_iterations=remaining,
                    f0=start,
                    should_stop=deadline_passed,
                    first_step=ws.step_length_model(lam, rho),
                )
            else:
                out = minimize_lbfgs(
                    lambda x: ws.lagrangian_value_grad(x, lam, rho)[:2],  # noqa: B023 (called now)
                    theta,
                    memory,
                    gtol=it.gtol,
                    max_iterations=remaining,
                    f0=None if it.current is None else it.current[:2],
                    should_stop=deadline_passed,
                )
            if not (np.all(np.isfinite(out.x)) and np.isfinite(out.fun)):
                run.theta, run.eta, run.lam = (a.copy() for a in run.last_good)
                run.inflight = None
                status = SolveStatus.NUMERICAL_ERROR
                break
            theta = run.theta = out.x
            it.inner_done += out.iterations
            if out.extra is not None:  # the theta-step's last evaluation is at theta: reuse it
                grad_al, (_, mu, eta, _, _) = out.grad, out.extra
            else:
                _, grad_al, mu, eta = ws.lagrangian_value_grad(theta, lam, rho)
            run.eta = eta
            if out.interrupted and not out.converged:
                # cut short by the deadline: keep theta, leave the multipliers; the next call continues here
                it.current = (
                    (out.fun, out.grad, out.smooth_grad, out.extra)
                    if out.extra is not None
                    else (out.fun, out.grad)
                )
                status = SolveStatus.TIME_LIMIT
                break
            run.inflight = None
            # multiplier update: lam + rho g+  ==  clip(lam + rho h, lo, C)  ==  mu at the new point
            lam_new = mu
            r_prim = float(np.abs(lam_new - lam).max(initial=0.0)) / rho if n_rows else 0.0
            r_dual = float(np.abs(grad_al).max(initial=0.0))
            # relative tolerances scale with the magnitudes of the terms that must balance
            # (as OSQP does), not with the residuals themselves, which vanish at the optimum
            atl = ws.at_times(lam_new) if n_rows else np.zeros_like(theta)
            phi_tilde = grad_al - atl - ws.l2 * theta + ws.phi_hat
            dual_scale = max(
                float(np.abs(phi_tilde).max(initial=0.0)),
                float(np.abs(ws.phi_hat).max(initial=0.0)),
                float(np.abs(ws.l2 * theta).max(initial=0.0)),
                float(np.abs(atl).max(initial=0.0)),
            )
            if n_rows:
                ah = ws.a_times(theta)
                prim_scale = max(
                    float(np.abs(ah[ws.active]).max(initial=0.0)),
                    float(np.abs(ws.rows.c).max(initial=0.0)),
                    1.0,
                )
            else:
                prim_scale = 1.0
            if not (
                np.isfinite(r_prim)
                and np.isfinite(r_dual)
                and np.all(np.isfinite(lam_new))
                and np.all(np.isfinite(eta))
            ):
                run.theta, run.eta, run.lam = (a.copy() for a in run.last_good)
                status = SolveStatus.NUMERICAL_ERROR
                break
            run.lam = lam = lam_new
            run.r_prim, run.r_dual = r_prim, r_dual
            iterations += 1
            run.last_good = (theta.copy(), eta.copy(), lam.copy())
            prim_tol = settings.eps_abs + settings.eps_rel * prim_scale
            run.dual_tol = settings.eps_abs + settings.eps_rel * dual_scale
            run.r_prim_norm = r_prim / prim_tol
            if r_prim <= prim_tol and r_dual <= run.dual_tol:
                status = SolveStatus.CONVERGED
                break
            if callback is not None and callback(
                run.total_iterations + iterations, r_prim, r_dual
            ):
                status = SolveStatus.ITERATION_LIMIT
                break
            # infeasibility: hard constraints whose residual stalls although rho is at its maximum and every
            # theta-step of the window was solved (a residual that stalls because the theta-steps were cut
            # short says nothing about the constraints)
            history = run.history
            history.append(r_prim)
            if not out.converged:
                run.unsolved_at = iterations
            if settings.multiplier_cap is None and n_rows:
                if rho >= settings.rho_max * (1 - 1e-12):
                    run.rho_max_since = (
                        iterations if run.rho_max_since is None else run.rho_max_since
                    )
                    w = settings.stall_iterations
                    if (
                        iterations - max(run.rho_max_since, run.unsolved_at) >= w
                        and len(history) > w
                        and history[-1] >= 0.99 * history[-1 - w]
                    ):
                        status = SolveStatus.INFEASIBLE
                        break
                if float(np.abs(lam).max(initial=0.0)) > 1e12:
                    status = SolveStatus.INFEASIBLE
                    break
            if settings.adaptive_rho and n_rows:
                # residual balancing on normalized residuals, plus the classic augmented-Lagrangian rule:
                # grow rho while the primal residual fails to halve (the preconditioned theta-step keeps
                # the larger rho cheap); shrink it when the dual residual lags far behind
                d_norm = r_dual / run.dual_tol
                stalled = len(history) > 1 and r_prim > 0.5 * history[-2] and run.r_prim_norm > 1.0
                if run.r_prim_norm > settings.balance_ratio * max(d_norm, 1.0) or stalled:
                    run.rho = float(min(rho * settings.rho_growth, settings.rho_max))
                elif d_norm > settings.balance_ratio * max(run.r_prim_norm, 1.0):
                    run.rho = float(max(rho / settings.rho_growth, settings.rho_min))
        return status, iterations


def solve(
    mdp: MDP,
    feedback: FeedbackSet,
    settings: SolverSettings | None = None,
    *,
    state: SolverState | None = None,
    max_iterations: int | None = None,
    max_seconds: float | None = None,
    callback: Callable[[int, float, float], bool] | None = None,
) -> SolveResult:
    """Learn reward weights consistent with all feedback (one call of a fresh :class:`ConstraintSolver`).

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
        Wall-clock budget; checked inside the theta-step too.  The iterations get
        at least half of it, however long building the constraint rows took.
    callback : callable, optional
        ``callback(iteration, primal_residual, dual_residual) -> stop``; return True to stop.

    Returns
    -------
    SolveResult
        Never contains NaN: on a numerical failure the last good iterate is returned.

    Notes
    -----
    This builds the workspace over all feedback on every call; a caller that solves
    the same growing feedback again and again (the node) keeps a :class:`ConstraintSolver`.
    BLAS runs single-threaded inside the call: the factorizations are small, and
    numpy's and scipy's separate OpenBLAS thread pools otherwise spin against each
    other (measured: a 144x144 Cholesky took 212 ms instead of 0.3 ms on 2 cores).
    """
    settings = settings or SolverSettings()
    if settings.model == "likelihood":
        from .likelihood import solve_likelihood  # imports this module's types

        with threadpool_limits(limits=1, user_api="blas"):
            return solve_likelihood(
                mdp,
                feedback,
                settings,
                state=state,
                max_iterations=max_iterations,
                max_seconds=max_seconds,
                callback=callback,
            )
    return ConstraintSolver(mdp, settings).solve(
        feedback,
        state=state,
        max_iterations=max_iterations,
        max_seconds=max_seconds,
        callback=callback,
    )


def _result(
    ws: _Workspace,
    settings: SolverSettings,
    run: _Run,
    status: SolveStatus,
    iterations: int,
    feedback: FeedbackSet,
    token: str | None,
) -> SolveResult:
    theta, eta, lam, rho = run.theta, run.eta, run.lam, run.rho
    g, _ = maxent_dual(ws.mdp, theta, ws.phi_hat)
    objective = g + 0.5 * settings.l2 * float(theta @ theta)
    max_violation = {"preference": 0.0, "star_rating": 0.0, "oracle": 0.0}
    penalty = 0.0
    conflicts: list[Conflict] = []
    rows = ws.rows
    if rows.n_rows:
        h = ws.h(theta, eta)
        viol = np.where(rows.equality, np.abs(h), np.maximum(h, 0.0))
        viol[rows.inactive_rows] = 0.0
        if settings.multiplier_cap is not None:
            penalty = float(settings.multiplier_cap * viol.sum())
        for b in BLOCKS:
            pos = rows.block_rows(b)
            if pos.size:
                kind = _BLOCK_KIND[b]
                max_violation[kind] = max(
                    max_violation[kind], float((viol[pos] * rows.scale[pos]).max())
                )
                if settings.multiplier_cap is not None:
                    lam_b = lam[pos]
                    at_cap = np.flatnonzero(np.abs(lam_b) >= ws.cap * (1 - 1e-9))
                    ids = feedback.ids[kind]
                    conflicts += [
                        Conflict(kind, int(i), ids[i] if i < len(ids) else None, float(lam_b[i]))
                        for i in at_cap
                    ]
    # one conflict per item (a star item may hit the cap on both sides)
    seen: set = set()
    unique = []
    for c in conflicts:
        if (c.kind, c.index) not in seen:
            seen.add((c.kind, c.index))
            unique.append(c)
    message = _MESSAGES[status]
    multipliers = rows.split(lam)
    new_state = SolverState(
        theta=theta.copy(),
        eta=eta.copy(),
        levels=rows.levels.copy(),
        multipliers=multipliers,
        rho=rho,
        total_iterations=run.total_iterations,
        memory=run.memory,
        token=token,
    )
    return SolveResult(
        theta=theta.copy(),
        eta=eta.copy(),
        levels=rows.levels.copy(),
        multipliers=multipliers,
        rho=rho,
        status=status,
        message=message,
        iterations=iterations,
        primal_residual=float(run.r_prim if iterations else np.inf),
        dual_residual=float(run.r_dual if iterations else np.inf),
        objective=float(objective),
        penalty=penalty,
        max_violation=max_violation,
        conflicts=tuple(unique),
        seconds=0.0,
        warm_start=run.warm,
        state=new_state,
        n_evaluations=ws.n_eval,
        n_screened=ws.n_eval - ws.n_full,
    )


def solve_isolated(
    mdp: MDP,
    phi_hat: np.ndarray,
    *,
    l2: float = 0.01,
    theta0: np.ndarray | None = None,
    gtol: float = 1e-6,
    max_iterations: int = 5000,
) -> tuple[np.ndarray, int, float]:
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
        res = minimize(
            fun,
            x0,
            jac=True,
            method="L-BFGS-B",
            options={"maxiter": max_iterations, "gtol": gtol, "ftol": 1e-15, "maxcor": 20},
        )
    return np.asarray(res.x), int(res.nit), time.perf_counter() - t0


def regularized_objective(
    mdp: MDP, feedback: FeedbackSet, theta: np.ndarray, settings: SolverSettings
) -> float:
    """``G(theta) + l2/2 |theta|^2``: what :attr:`SolveResult.objective` reports.

    Useful to compare solutions from different solvers of the same problem.
    """
    g, _ = maxent_dual(mdp, theta, feedback.phi_hat)
    return g + 0.5 * settings.l2 * float(theta @ theta)
