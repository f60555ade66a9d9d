"""The types both learning models share: settings, the resumable state, the result and its parts.

Both models (:mod:`.constraints`, the paper's ADMM; :mod:`.likelihood`, the
probabilistic model) take one :class:`SolverSettings`, return one
:class:`SolveResult` and resume from one :class:`SolverState`, so that a caller
(the node, ``learn``, the benchmarks) switches models by a setting alone.  The
multipliers of a state are kept per constraint block (:data:`BLOCKS`), in the
order of the constraints model's rows.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field, fields
from enum import IntEnum
from typing import Any

import numpy as np

from ..lbfgs import LBFGSMemory

__all__ = [
    "BLOCKS",
    "CONSTRAINTS_OPTIONS",
    "DEFAULT_MODEL",
    "LIKELIHOOD_OPTIONS",
    "MODELS",
    "MODEL_L2",
    "MODEL_OPTIONS",
    "Conflict",
    "ConstraintsInfo",
    "LikelihoodInfo",
    "NoiseEstimate",
    "SolveResult",
    "SolveStatus",
    "SolverSettings",
    "SolverState",
    "UnusedOptionWarning",
]


class UnusedOptionWarning(UserWarning):
    """An option was set that the chosen learning model does not use (it is ignored)."""


#: Constraint row blocks, in row order; a state's multipliers are kept per block in this order.
BLOCKS: tuple[str, ...] = ("preference", "oracle", "star_under", "star_over")


class SolveStatus(IntEnum):
    """Why a solve call returned (both models; :attr:`SolveResult.resumable` says which go on)."""

    #: Within tolerance: at the optimum (likelihood) or a KKT point (constraints).
    CONVERGED = 0
    #: ``max_iterations`` used up; resume with the returned state.
    ITERATION_LIMIT = 1
    #: ``max_seconds`` used up; resume with the returned state.
    TIME_LIMIT = 2
    #: Constraints model, hard constraints: the primal residual stalled at the largest penalty.
    INFEASIBLE = 3
    #: Non-finite values; the last good point was kept.
    NUMERICAL_ERROR = 4
    #: Likelihood model: the line search made no progress before the tolerance was met.
    STALLED = 5
    #: The callback asked to stop (a node that is stopping); resume with the returned state.
    STOPPED = 6


#: The learning models: the paper's constraints (ADMM) and the probabilistic feedback model.
MODELS: tuple[str, ...] = ("constraints", "likelihood")
#: Default ``l2`` of each model; the likelihood model's is its prior precision (0.001: a prior standard
#: deviation of about 32 reward units per feature; 0.01 shrank theta, docs/decisions/002).
MODEL_L2 = {"constraints": 0.01, "likelihood": 0.001}
#: The learning model wherever none is named: ``SolverSettings``, the node, ``learn`` and the demo.
DEFAULT_MODEL = "likelihood"
#: Options only the constraints model (ADMM) reads; setting one for the likelihood model warns.
CONSTRAINTS_OPTIONS = frozenset(
    {
        "rho",
        "multiplier_cap",
        "adaptive_rho",
        "rho_min",
        "rho_max",
        "balance_ratio",
        "stall_iterations",
        "rho_growth",
        "precondition",
        "screening",
    }
)
#: Options only the likelihood model reads (``posterior``: keep the Laplace posterior on a result).
LIKELIHOOD_OPTIONS = frozenset({"posterior"})
#: Each model's own options; setting one of the other model's warns (:class:`UnusedOptionWarning`).
MODEL_OPTIONS = {"constraints": CONSTRAINTS_OPTIONS, "likelihood": LIKELIHOOD_OPTIONS}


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
        quasi-Newton, see :mod:`.constraints`); False: plain L-BFGS.
    lbfgs_memory : int
        Curvature pairs kept by the theta-step's L-BFGS (across calls, too; with
        ``precondition`` they are pairs of the MaxEnt part alone).
    screening : bool
        Evaluate only the rows that can carry a penalty near the iterate
        (:mod:`.constraints.screening`; exact).  False: every row in every evaluation.
    model : {"constraints", "likelihood"}
        The learning model: the paper's hard constraints solved by ADMM
        (:mod:`.constraints`), or the probabilistic model with learned operator noise
        (:mod:`.likelihood`; there ``l2`` is the prior precision of ``theta`` and
        ``max_iterations`` / ``inner_iterations`` count quasi-Newton steps; the
        ADMM-only fields are ignored).
    posterior : bool
        Likelihood model: a converged result carries its Laplace posterior
        (:class:`~.likelihood.posterior.LaplacePosterior`, for query suggestions); ignored by the
        constraints model.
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
    model: str = DEFAULT_MODEL
    posterior: bool = False

    def __post_init__(self) -> None:
        if self.model not in MODELS:
            raise ValueError(f"model: must be one of {', '.join(MODELS)}, got {self.model!r}")
        other = "likelihood" if self.model == "constraints" else "constraints"
        unused = sorted(
            f.name
            for f in fields(self)
            if f.name in MODEL_OPTIONS[other] and getattr(self, f.name) != f.default
        )
        if unused:
            it = "it" if len(unused) == 1 else "them"
            warnings.warn(
                f"SolverSettings: {', '.join(unused)} set, but only the {other} model uses {it}; "
                f"the {self.model} model ignores {it}",
                UnusedOptionWarning,
                stacklevel=3,
            )
        l2 = MODEL_L2[self.model] if self.l2 is None else self.l2
        object.__setattr__(self, "l2", l2)

        def positive(name: str, value: float, allow_zero: bool = False) -> None:
            ok = np.isfinite(value) and (value >= 0 if allow_zero else value > 0)
            if not ok:
                raise ValueError(
                    f"{name}: must be a finite number {'>= 0' if allow_zero else '> 0'}, got {value!r}"
                )

        positive("l2", l2, allow_zero=True)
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
    def l2_weight(self) -> float:
        """``l2`` as a float: the field is None only until ``__post_init__`` puts the model's default there."""
        return MODEL_L2[self.model] if self.l2 is None else self.l2

    @property
    def cap(self) -> float:
        """The cap as a float (``inf`` for hard constraints)."""
        return np.inf if self.multiplier_cap is None else float(self.multiplier_cap)


@dataclass
class SolverState:
    """Everything needed to resume: ``theta``, ``eta``, multipliers per block, ``rho``.

    Multipliers are kept per block (see :data:`BLOCKS`) so that rows
    appended later line up: a longer feedback set pads each block with zeros.  The
    likelihood model keeps its noise parameters in ``noise`` (per kind: source names
    and values), in ``warmup_items`` the number of items at its last trusting
    warm-up, in ``held_rows`` its numbers of preference and rating rows and in
    ``held_demonstrations`` its trajectory demonstrations (those beyond are new to the
    next call) and in ``rival`` the state of a cold restart it runs beside
    (:mod:`.likelihood`).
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
    held_rows: tuple[int, int] | None = None
    held_demonstrations: int | None = None
    #: Which solver call returned this state (None for a state built elsewhere, e.g. a checkpoint):
    #: passed back to that solver, it continues its run instead of starting one from the state.
    token: str | None = field(default=None, repr=False, compare=False)
    #: Likelihood model: the state of a cold restart that runs beside this warm chain until it has
    #: converged (:data:`~.likelihood.solve.RIVAL_SHARE`); not saved in checkpoints (a restart goes on
    #: with the warm chain alone).
    rival: SolverState | None = field(default=None, repr=False, compare=False)
    #: Likelihood model: the solution's vector of variables (theta, the cut points' variables, the
    #: noise), to go on from exactly; not saved in checkpoints (they rebuild it from the fields above).
    point: np.ndarray | None = field(default=None, repr=False, compare=False)
    #: Likelihood model, after items were removed (:meth:`without`): 2 = run the next call's warm chain
    #: alone and start a cold restart beside it from the call after; 1 = start it in this call.
    rival_due: int = field(default=0, repr=False, compare=False)
    #: Likelihood model: the items that the last converged cold solve saw (a cold start's, or a cold
    #: restart's beside the chain); 0 in a checkpoint of an older version (its chain is checked once).
    verified_items: int = field(default=0, repr=False, compare=False)
    #: Likelihood model: the cold restart beside the chain (running, or due) checks a converged chain,
    #: and runs only in calls that bring no new feedback.
    rival_checks: bool = field(default=False, repr=False, compare=False)
    #: Likelihood model: the items when the cold restart beside the chain began.
    rival_items: int = field(default=0, repr=False, compare=False)
    #: Likelihood model: the items of the call that returned this state (-1: not known).
    seen_items: int = field(default=-1, repr=False, compare=False)

    def without(self, removed: dict[str, np.ndarray]) -> SolverState:
        """This state for the feedback set without the items at ``removed[kind]`` (positions per kind).

        What lines up with rows is compacted: each block's multipliers lose the removed
        rows' entries (star ratings: both of their blocks) and ``held_rows`` and
        ``warmup_items`` count the rows that are left.  What was derived from the removed
        rows is dropped: the quasi-Newton memory (curvature of the old objective), the
        exact point, the cold restart beside a warm chain and the token (the solver that
        returned this state rebuilds its workspace, screen and caches for the new set
        anyway, and takes this as a warm start).  ``theta``, ``eta``, ``levels``, the
        noise and ``rho`` stay: the start, a few items away from the new optimum.

        The likelihood model's posterior has local optima, and a chain warm from a reward
        fitted to the removed items can stay in the basin they made (measured on a 4x4 test
        world: a negative log posterior of 50.3 warm against 41.5 for the cold solve of the
        rest).  So a removal schedules a cold restart beside the warm chain (``rival_due``,
        as after the feedback grew by :data:`~.likelihood.solve.REWARMUP_GROWTH`; the lower
        of the two is kept), from the call after the next one: that call's warm chain alone
        gives the new weights at once.
        """
        rows_of = {
            "preference": ("preference",),
            "oracle": ("oracle",),
            "star_rating": ("star_under", "star_over"),
        }
        multipliers = dict(self.multipliers)
        for kind, blocks in rows_of.items():
            pos = np.asarray(removed.get(kind, ()), dtype=np.int64)
            for b in blocks:
                lam = np.asarray(multipliers.get(b, np.zeros(0)), float)
                gone = pos[pos < lam.size]
                if gone.size:
                    multipliers[b] = np.delete(lam, gone)
        held = self.held_rows
        if held is not None:
            held = tuple(
                int(n - np.count_nonzero(np.asarray(removed.get(kind, ()), np.int64) < n))
                for kind, n in zip(("preference", "star_rating"), held)
            )  # type: ignore[assignment]
        n_removed = sum(int(np.size(p)) for p in removed.values())
        return SolverState(
            theta=self.theta.copy(),
            eta=self.eta.copy(),
            levels=self.levels.copy(),
            multipliers=multipliers,
            rho=self.rho,
            total_iterations=self.total_iterations,
            model=self.model,
            noise=dict(self.noise),
            # never 0 (a state that never warmed up) once it has: not a reason to warm up again
            warmup_items=self.warmup_items and max(self.warmup_items - n_removed, 1),
            held_rows=held,
            rival_due=2 if n_removed and self.model == "likelihood" else self.rival_due,
        )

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
            "verified_items": np.asarray(self.verified_items),
        }
        if self.held_rows is not None:
            out["held_rows"] = np.asarray(self.held_rows, dtype=np.int64)
        if self.held_demonstrations is not None:
            out["held_demonstrations"] = np.asarray(self.held_demonstrations, dtype=np.int64)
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
            verified_items=int(arrays.get("verified_items", 0)),
            held_rows=(
                (int(arrays["held_rows"][0]), int(arrays["held_rows"][1]))
                if "held_rows" in arrays
                else None
            ),
            held_demonstrations=(
                int(arrays["held_demonstrations"]) if "held_demonstrations" in arrays else None
            ),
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
class ConstraintsInfo:
    """What only the constraints model (the paper's ADMM) reports: :attr:`SolveResult.info`.

    Attributes
    ----------
    multipliers : dict of str to ndarray
        Per constraint block (:data:`BLOCKS`).
    rho : float
        Penalty at exit.
    primal_residual, dual_residual : float
        KKT residuals at exit (infinity norms, scaled units).
    penalty : float
        L1 penalty of remaining violations (0 for hard constraints).
    n_screened : int
        Evaluations over the working rows alone (:mod:`.constraints.screening`).
    """

    multipliers: dict
    rho: float
    primal_residual: float
    dual_residual: float
    penalty: float
    n_screened: int = 0


@dataclass(frozen=True)
class LikelihoodInfo:
    """What only the likelihood model reports: :attr:`SolveResult.info`.

    Attributes
    ----------
    gradient_reward : float
        Largest gradient component in the reward weights and cut points (stationarity).
    gradient_noise : float
        Largest gradient component in the noise parameters.
    noise : tuple of NoiseEstimate
        The learned operator noise, per kind and source.
    chain_converged : bool
        The warm chain has converged while the cold restart beside it still runs
        (``status`` is then ``ITERATION_LIMIT``, so that the caller goes on); its state is a
        sound checkpoint (one without the restart).
    posterior : LaplacePosterior or None
        Converged, with ``SolverSettings.posterior``: the Laplace posterior of the solution
        (:mod:`.likelihood.posterior`; what query suggestions are scored under).
    """

    gradient_reward: float
    gradient_noise: float
    noise: tuple = ()
    chain_converged: bool = False
    posterior: Any = field(default=None, compare=False, repr=False)


@dataclass(frozen=True)
class SolveResult:
    """Outcome of one :func:`solve` call, in the style of ``scipy.optimize.OptimizeResult``.

    The fields are those of both models; what only one model reports is in ``info``
    (:class:`ConstraintsInfo` or :class:`LikelihoodInfo`), as OSQP keeps its solver's
    figures in ``results.info``.  The properties below read ``info``: a model's own
    quantity (``rho``, ``gradient_reward`` ...) raises ``AttributeError`` on the other
    model's result, while ``noise``, ``chain_converged`` and ``posterior`` answer for
    both (no noise is learned, no chain runs, no posterior is formed by ADMM).

    Attributes
    ----------
    theta : (K,) ndarray
        Reward weights.
    eta : (L-1,) ndarray
        Reward levels (constraints) or cut points (likelihood) between consecutive
        non-empty star levels ``levels``.
    levels : (L,) ndarray
    status : SolveStatus
    message : str
    iterations : int
        ADMM iterations or quasi-Newton steps of this call.
    objective : float
        Constraints: ``G + l2/2 |theta|^2``; likelihood: the negative log posterior.
    max_violation : dict of str to float
        Largest violation per kind in reward units.
    conflicts : tuple of Conflict
        Items at the multiplier cap (constraints) or likely answer errors (likelihood).
    seconds : float
    warm_start : bool
    state : SolverState
        Pass back as ``state=`` to resume.
    info : ConstraintsInfo or LikelihoodInfo
        The model's own figures.
    n_evaluations : int
        Evaluations of the objective (each one MaxEnt backward and forward pass).
    model : str
        The model that produced it (:data:`MODELS`).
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
    conflicts_total : int or None
        How many conflicts there are when ``conflicts`` lists only the first of them (the node's
        solver worker sends the most surprising ones); None: ``conflicts`` lists them all.
    """

    theta: np.ndarray
    eta: np.ndarray
    levels: np.ndarray
    status: SolveStatus
    message: str
    iterations: int
    objective: float
    max_violation: dict
    conflicts: tuple
    seconds: float
    warm_start: bool
    state: SolverState
    info: ConstraintsInfo | LikelihoodInfo
    n_evaluations: int = 0
    model: str = "constraints"
    setup_seconds: float = 0.0
    iteration_seconds: float = 0.0
    appended_rows: int = 0
    rebuilt: bool = False
    continued: bool = False
    conflicts_total: int | None = None

    def _info_of(self, kind: type, name: str) -> Any:
        if not isinstance(self.info, kind):
            raise AttributeError(
                f"{name}: a result of the {self.model} model has none (its figures are in .info)"
            )
        return self.info

    @property
    def rho(self) -> float:
        """Constraints model: the penalty at exit (``info.rho``)."""
        return float(self._info_of(ConstraintsInfo, "rho").rho)

    @property
    def multipliers(self) -> dict:
        """Constraints model: the multipliers per block (``info.multipliers``)."""
        return dict(self._info_of(ConstraintsInfo, "multipliers").multipliers)

    @property
    def primal_residual(self) -> float:
        """Constraints model: the primal KKT residual (``info.primal_residual``)."""
        return float(self._info_of(ConstraintsInfo, "primal_residual").primal_residual)

    @property
    def dual_residual(self) -> float:
        """Constraints model: the dual KKT residual (``info.dual_residual``)."""
        return float(self._info_of(ConstraintsInfo, "dual_residual").dual_residual)

    @property
    def penalty(self) -> float:
        """Constraints model: the L1 penalty of remaining violations (``info.penalty``)."""
        return float(self._info_of(ConstraintsInfo, "penalty").penalty)

    @property
    def n_screened(self) -> int:
        """Constraints model: evaluations over the working rows alone (``info.n_screened``)."""
        return int(self._info_of(ConstraintsInfo, "n_screened").n_screened)

    @property
    def gradient_reward(self) -> float:
        """Likelihood model: the largest reward-weight gradient component (``info``)."""
        return float(self._info_of(LikelihoodInfo, "gradient_reward").gradient_reward)

    @property
    def gradient_noise(self) -> float:
        """Likelihood model: the largest noise-parameter gradient component (``info``)."""
        return float(self._info_of(LikelihoodInfo, "gradient_noise").gradient_noise)

    @property
    def noise(self) -> tuple:
        """The learned operator noise (:class:`NoiseEstimate` per kind and source; none by ADMM)."""
        return self.info.noise if isinstance(self.info, LikelihoodInfo) else ()

    @property
    def chain_converged(self) -> bool:
        """Likelihood model: the warm chain converged while a cold restart runs (False by ADMM)."""
        return isinstance(self.info, LikelihoodInfo) and self.info.chain_converged

    @property
    def posterior(self) -> Any:
        """Likelihood model: the Laplace posterior when asked for and converged (None by ADMM)."""
        return self.info.posterior if isinstance(self.info, LikelihoodInfo) else None

    @property
    def n_conflicts(self) -> int:
        """How many conflicts there are (``conflicts`` may list only the first of them)."""
        return len(self.conflicts) if self.conflicts_total is None else self.conflicts_total

    @property
    def success(self) -> bool:
        """True when converged."""
        return self.status == SolveStatus.CONVERGED

    @property
    def resumable(self) -> bool:
        """True when more iterations would continue the progress."""
        return self.status in (
            SolveStatus.ITERATION_LIMIT,
            SolveStatus.TIME_LIMIT,
            SolveStatus.STALLED,
            SolveStatus.STOPPED,
        )


@dataclass(frozen=True)
class NoiseEstimate:
    """The learned noise of one source of one feedback kind.

    Attributes
    ----------
    kind : str
    source : str
        ``""`` for messages without a ``source``.
    n_items : int
    rationality : float or None
        ``beta`` (preferences, star ratings): 1 = as rational as the demonstrator; of a
        demonstrating source: relative to the first one (its own is 1, ``fixed``).
    rationality_interval : (float, float) or None
        Approximate 95% interval (Laplace, conditional on ``theta``).
    error_rate : float or None
        ``eps``: probability of a random answer (of a demonstration: of a lapse, a
        uniform-policy walk).
    error_rate_interval : (float, float) or None
    noise_scale : float or None
        ``sigma`` of oracle values, in reward units.
    noise_scale_interval : (float, float) or None
    fixed : bool
        True when ``beta`` is the reference (fixed at 1; see the module docstring).
    other_reward : float or None
        Of a demonstrating source after the first: the posterior probability that its
        demonstrations come from a reward of their own (another operator's), not the
        operator's (``likelihood/sources.py``); None for the reference or a single source.
    """

    kind: str
    source: str
    n_items: int
    rationality: float | None = None
    rationality_interval: tuple[float, float] | None = None
    error_rate: float | None = None
    error_rate_interval: tuple[float, float] | None = None
    noise_scale: float | None = None
    noise_scale_interval: tuple[float, float] | None = None
    fixed: bool = False
    other_reward: float | None = None

    def as_dict(self) -> dict:
        """JSON-ready form (for ``learner_status`` and results)."""
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in self.__dict__.items()}
