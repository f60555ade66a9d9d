"""The probabilistic feedback model: a MAP reward under explicit, learned operator noise.

The paper's method (:mod:`.admm`) treats every preference, star rating and
oracle value as a hard linear constraint.  One contradiction then pulls the
reward to indifference, and zero-margin constraints carry no scale.  This module
is the second learning model (``SolverSettings(model="likelihood")``): every item
is an observation with a likelihood, and the learner finds the MAP estimate of
``theta``, the star-rating cut points ``eta`` and the operators' noise.

Noise model, one term per item (``r = theta . phi`` is a segment's reward)::

    demonstration  -log prod_t pi_t(a_t | s_t)       causal MaxEnt trajectory likelihood
                                                     (:func:`.maxent.demonstration_nll`);
                                                     count-only demonstrations: N G(theta)
    preference     P(a > b) = eps/2 + (1 - eps) sigmoid(beta (r_a - r_b))
    star rating    P(y = k) = eps/L + (1 - eps) [sigmoid(beta (eta_k - r)) - sigmoid(beta (eta_{k-1} - r))]
                   (ordered logit over the L non-empty levels, cut points eta increasing)
    oracle value   v ~ Normal(r, sigma^2)
    prior          theta ~ Normal(0, I / l2)

``beta`` is a kind's *rationality* relative to the demonstrator (whose
temperature is 1: demonstrations fix the scale of ``theta``), ``eps`` its
*error rate* (the probability of a random answer, as imitation's
``noise_prob``) and ``sigma`` an oracle's noise.  Each ``(kind, source)`` pair has
its own.  They are estimated jointly with ``theta`` under weak priors::

    log beta ~ Normal(0, 0.5^2)    the operator is about as rational as the demonstrator
    eps      ~ Beta(2, 18)         errors are the exception (mode 5.6%)
    sigma    one pseudo-residual of 1% of the oracle values' RMS
    bands    log(beta * gap between cut points) ~ Normal(log 4, 3^2)

Why these, measured on tuning seeds (8x8, 2 demonstrations, 2,000 preferences
with 20% flipped): a flat prior on ``log beta`` with the dual ``N G`` for the
demonstrations found, on 2 of 3 seeds, a mode that overfits the two
demonstrations (``|theta| = 819``) and declares 60-87% of the preferences random
(error 0.61-0.63, against 0.16 on the third seed).  The causal likelihood is
bounded, which removes that mode (errors 0.21-0.37, the error rate estimated at
0.36-0.37 against a true 0.40); with ``log beta ~ N(0, 0.5^2)`` preference data
also inform the scale of ``theta``, which the misprediction metric rewards
(clean preferences 0.19-0.26 -> 0.17).

Identifiability.  With demonstrations (or oracle values, which are in reward
units) every ``beta`` is identified.  Without either, only the products
``beta theta`` are: the first preference (else star-rating) source is then the
reference, its ``beta`` is fixed at 1, and the others are relative to it.  The
error rates are always identified.

The objective is smooth.  For fixed noise it is convex in ``(theta, eta)``
except for the lapse mixture (``eps > 0``) and the causal likelihood on
stochastic dynamics (measured: 1 violation of midpoint convexity in 200 random
segments at 8x8); it is minimised jointly with the noise by L-BFGS with a
persistent memory (:mod:`.lbfgs`), warm-started from the previous solution and
bounded like :func:`.admm.solve`.

Conflicts are the items whose observed answer the model finds surprising: the
posterior probability that the answer is a random error exceeds one half (for
oracle values: a two-sided tail probability below 1%).  They are ranked by the
probability of the observed answer, lowest first.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.sparse as sp
from scipy.linalg import LinAlgError, cho_factor, cho_solve
from scipy.special import expit, log_expit, logit, ndtr
from threadpoolctl import threadpool_limits

from .admm import Conflict, SolveResult, SolverSettings, SolverState, SolveStatus
from .constraints import BLOCKS
from .feedback import FeedbackSet
from .lbfgs import LBFGSMemory, _MemoryModel, minimize_lbfgs, minimize_quasi_newton
from .maxent import demonstration_nll, feature_variance, maxent_dual
from .mdp import MDP

__all__ = [
    "CONFLICT_POSTERIOR",
    "EPS_PRIOR",
    "LOG_BETA_PRIOR_SD",
    "ORACLE_CONFLICT_P",
    "ORACLE_FLOOR",
    "LikelihoodProblem",
    "LikelihoodSolver",
    "NoiseEstimate",
    "minimize_posterior",
    "solve_likelihood",
]

#: Prior of every rating band's width in logits, ``log(beta * gap) ~ Normal(log 4, 3^2)`` (``beta`` the
#: star sources' mean log-rationality, ``gap`` between consecutive cut points): dimensionless and weak
#: (a band 20x narrower or wider than 4 logits costs half a nat).  Without it the likelihood is flat
#: where a level's ratings are all called random, and its band shrinks to nothing or grows without
#: bound: on an 8x8 grid with 5 ratings a log-gap ran to 710 (overflow).
BAND_PRIOR = (float(np.log(4.0)), 3.0)
#: Prior standard deviation of ``log beta`` (rationality relative to the demonstrator).
LOG_BETA_PRIOR_SD = 0.5
#: ``Beta(a, b)`` prior of every error rate.
EPS_PRIOR = (2.0, 18.0)
#: One pseudo-residual of this fraction of the oracle values' RMS regularises ``sigma``.
ORACLE_FLOOR = 0.01
#: An item is a conflict when the posterior probability of a random answer exceeds this.
CONFLICT_POSTERIOR = 0.5
#: An oracle value is a conflict when its two-sided tail probability is below this.
ORACLE_CONFLICT_P = 0.01
#: Kinds with a (rationality, error rate) pair per source, then oracle (noise scale per source).
NOISY_KINDS = ("preference", "star_rating", "oracle")
_LOGIT_BOUND = 20.0  # error rates stay in [2e-9, 1 - 2e-9]
#: A preference or rating whose linear predictor stays beyond this many logits is frozen by the screen
#: (:class:`_Screen`): its log-likelihood is then exact to ``exp(-35)`` = 6e-16 per row.
SATURATION = 35.0
#: Screening pays only past this many preferences and ratings (a full evaluation is cheap below).
SCREEN_MIN_ROWS = 20_000
#: The report (noise intervals, conflict probabilities) reuses a curvature model that lacks at most
#: this fraction of the items.  Measured (20x20, 10,000 preferences, +1 item per call): building it
#: anew took 75% of a warm call (0.15 of 0.20 s) that converged without a step.
STALE_CURVATURE = 0.01
#: Largest first trial step of a noise parameter (log beta, logit eps, log sigma) in one iteration.
MAX_NOISE_STEP = 1.0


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
        ``beta`` (preferences, star ratings): 1 = as rational as the demonstrator.
    rationality_interval : (float, float) or None
        Approximate 95% interval (Laplace, conditional on ``theta``).
    error_rate : float or None
        ``eps``: probability of a random answer.
    error_rate_interval : (float, float) or None
    noise_scale : float or None
        ``sigma`` of oracle values, in reward units.
    noise_scale_interval : (float, float) or None
    fixed : bool
        True when ``beta`` is the reference (fixed at 1; see the module docstring).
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

    def as_dict(self) -> dict:
        """JSON-ready form (for ``learner_status`` and results)."""
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in self.__dict__.items()}


def _log_diff_sigmoid(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``log(sigmoid(a) - sigmoid(b))`` for ``a > b`` (``a`` may be ``+inf``, ``b`` ``-inf``)."""
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        gap = np.log(-np.expm1(b - a))
    return log_expit(a) + log_expit(-b) + np.where(np.isfinite(b - a), gap, 0.0)


class _SourceGroups:
    """The source group of every item of one kind, kept up to date by appending.

    Groups are numbered in order of first appearance; messages without a source
    share the group ``""``.
    """

    def __init__(self) -> None:
        self._codes: dict[str, int] = {}
        self._index = np.zeros(64, dtype=np.int64)
        self.n = 0

    def sync(self, sources: list) -> int:
        """Append the groups of ``sources[self.n:]``; returns how many were appended."""
        new = sources[self.n :]
        if not new:
            return 0
        end = self.n + len(new)
        if end > self._index.size:
            grown = np.zeros(max(2 * self._index.size, end), dtype=np.int64)
            grown[: self.n] = self._index[: self.n]
            self._index = grown
        codes = self._codes
        self._index[self.n : end] = np.fromiter(
            (codes.setdefault(src or "", len(codes)) for src in new),
            dtype=np.int64,
            count=len(new),
        )
        self.n = end
        return len(new)

    @property
    def index(self) -> np.ndarray:
        """Group of every item, shape ``(n,)``."""
        return self._index[: self.n]

    @property
    def names(self) -> list[str]:
        """Group names, by group number."""
        return list(self._codes)


@dataclass
class _Curvature:
    """The curvature model ``M`` at one point, factored (see :meth:`LikelihoodProblem.curvature`)."""

    x: np.ndarray
    matrix: np.ndarray
    factor: tuple | None
    items: int  # the feedback items it was built over

    def solve(self, v: np.ndarray) -> np.ndarray:
        """``M^-1 v`` (by its diagonal where ``M`` was numerically indefinite)."""
        if self.factor is None:
            return v / np.maximum(np.diag(self.matrix), 1e-12)
        return cho_solve(self.factor, v, check_finite=False)


@dataclass
class _Terms:
    """Per-item quantities of one evaluation (for conflicts).

    ``p_*`` and ``lapse_*`` refer to the rows ``*_rows`` (every row, or a screen's
    working rows); ``*_lapsed`` are the screened rows whose answer the model calls
    random (saturated on the wrong side: probability ``eps/2`` or ``eps/L``).
    """

    p_pref: np.ndarray
    lapse_pref: np.ndarray
    p_star: np.ndarray
    lapse_star: np.ndarray
    res_oracle: np.ndarray
    pref_rows: np.ndarray | None = None
    star_rows: np.ndarray | None = None
    pref_lapsed: np.ndarray | None = None
    star_lapsed: np.ndarray | None = None


@dataclass
class _Screen:
    """The rows that can matter in a ball around one point, and the frozen statistics of the others.

    A preference or rating whose linear predictor is beyond ``SATURATION`` logits for
    every point of the ball contributes ``log(1 - eps/2)`` or ``log(eps/2)`` (ratings:
    ``log(eps/L + 1 - eps)`` or ``log(eps/L)``) to the log-likelihood, to within
    ``exp(-SATURATION)`` per row, and nothing to the gradient in ``theta``, the cut
    points or the rationality: only its count per source and side is kept.

    Attributes
    ----------
    theta, eta, log_beta_pref, log_beta_star : ndarray
        The centre of the ball.
    radius_theta : float
        In the Euclidean norm of ``theta``.
    radius_eta : float
        In the largest change of a cut point (reward units).
    radius_log_beta : float
        In the largest change of a log-rationality.
    pref_rows, star_rows : ndarray
        The working rows (every other row is frozen).
    pref_frozen, star_frozen : (G, 2) ndarray
        Frozen rows per source: ``[:, 0]`` rational (saturated on the side of the
        answer), ``[:, 1]`` lapsed (the other side).
    pref_lapsed, star_lapsed : ndarray
        The frozen lapsed rows (for the conflict list).
    """

    theta: np.ndarray
    eta: np.ndarray
    log_beta_pref: np.ndarray
    log_beta_star: np.ndarray
    radius_theta: float
    radius_eta: float
    radius_log_beta: float
    pref_rows: np.ndarray
    star_rows: np.ndarray
    pref_frozen: np.ndarray
    star_frozen: np.ndarray
    pref_lapsed: np.ndarray
    star_lapsed: np.ndarray
    pref: Any = None
    star: Any = None

    def holds(
        self,
        theta: np.ndarray,
        eta: np.ndarray,
        log_beta_pref: np.ndarray,
        log_beta_star: np.ndarray,
    ) -> bool:
        """Whether the point is inside the ball."""
        if (
            theta.shape != self.theta.shape
            or eta.shape != self.eta.shape
            or log_beta_pref.shape != self.log_beta_pref.shape
            or log_beta_star.shape != self.log_beta_star.shape
        ):
            return False
        return bool(
            np.linalg.norm(theta - self.theta) <= self.radius_theta
            and np.abs(eta - self.eta).max(initial=0.0) <= self.radius_eta
            and np.abs(log_beta_pref - self.log_beta_pref).max(initial=0.0) <= self.radius_log_beta
            and np.abs(log_beta_star - self.log_beta_star).max(initial=0.0) <= self.radius_log_beta
        )


class LikelihoodProblem:
    """The negative log posterior of one feedback snapshot, as a function of one flat vector.

    Layout of ``x``: ``theta (K) | eta_0, log(eta_k - eta_{k-1}) (L-1) | (log beta, logit eps)
    per preference source | (log beta, logit eps) per star-rating source | log sigma per oracle
    source``; :meth:`eta_of` gives the cut points.

    Parameters
    ----------
    mdp : MDP
    feedback : FeedbackSet
    l2 : float
        Prior precision of ``theta``.
    """

    def __init__(self, mdp: MDP, feedback: FeedbackSet, l2: float) -> None:
        self.mdp = mdp
        self.l2 = float(l2)
        self.n_features = mdp.n_features
        self.n_eval = 0
        self._curvature: _Curvature | None = None
        self._screen: _Screen | None = None
        self._reset()
        self.sync(feedback)

    def _reset(self) -> None:
        k = self.n_features
        self.visits = np.zeros((self.mdp.horizon, self.mdp.n_states, self.mdp.n_actions))
        self._demo_lists = 0  # demonstrations with steps counted into ``visits``
        self._groups = {kind: _SourceGroups() for kind in NOISY_KINDS}
        self.levels = np.zeros(0)
        self._star_level = np.zeros(0, dtype=np.int64)
        self._oracle_square_sum = 0.0
        self._held = {kind: 0 for kind in ("demonstration", "preference", "star_rating", "oracle")}
        self.count_phi_hat = np.zeros(k)

    def sync(self, feedback: FeedbackSet) -> tuple[int, bool]:
        """Take in the items of ``feedback`` beyond those held, in time proportional to them.

        ``feedback`` only grows between calls (the node's snapshots, a benchmark's
        set); a set with fewer items of some kind than held is not an extension of
        it and rebuilds everything.  The rows themselves are never copied: the
        problem works on the feedback set's own rows (zero-copy CSR views).

        Returns
        -------
        appended : int
            Items taken in.
        rebuilt : bool
            Whether everything was rebuilt.
        """
        counts = feedback.counts_by_kind()
        rebuilt = (
            any(counts[kind] < held for kind, held in self._held.items())
            or len(feedback.demo_steps) < self._demo_lists
        )
        if rebuilt:
            self._reset()
        appended = sum(counts.values()) - sum(self._held.values())
        mdp, k = self.mdp, self.n_features
        # demonstrations: (t, s, a) counts of those given as trajectories, the dual for count-only ones
        if len(feedback.demo_steps) > self._demo_lists:
            steps = np.concatenate(feedback.demo_steps[self._demo_lists :])
            keep = (
                (steps[:, 0] < mdp.horizon)
                & (steps[:, 1] < mdp.n_states)
                & (steps[:, 2] >= 0)
                & (steps[:, 2] < mdp.n_actions)
            )  # a = -1: an omitted final action, nothing to explain
            steps = steps[keep]
            flat = np.ravel_multi_index((steps[:, 0], steps[:, 1], steps[:, 2]), self.visits.shape)
            self.visits += np.bincount(flat, minlength=self.visits.size).reshape(self.visits.shape)
            self._demo_lists = len(feedback.demo_steps)
        self.n_trajectory_demos = self._demo_lists
        self.n_count_demos = feedback.n_count_demonstrations
        self.count_phi_hat = (
            feedback.count_demo_sum / self.n_count_demos if self.n_count_demos else np.zeros(k)
        )
        self.n_demonstrations = feedback.n_demonstrations
        observed = mdp.feature_matrix.T @ (
            self.visits.sum(axis=(0, 2))
            if mdp.state_only_features
            else self.visits.sum(axis=0).ravel()
        )
        self.demo_scale = max(
            float(np.abs(observed).max(initial=0.0)),
            self.n_count_demos * float(np.abs(self.count_phi_hat).max(initial=0.0)),
        )
        # preferences: rows phi(preferred) - phi(rejected)
        self.pref = feedback.preferences.matrix()
        self.pref_norms = feedback.preferences.norms
        # star ratings: rows phi, the level of each among the non-empty levels (all of them again only
        # when a new level appears, at most once per distinct star value)
        self.star = feedback.star_ratings.matrix()
        self.star_norms = feedback.star_ratings.norms
        stars = feedback.star_ratings.values
        new_stars = stars[self._held["star_rating"] :]
        if new_stars.size and not np.isin(new_stars, self.levels).all():
            self.levels = np.unique(stars)
            self._star_level = np.searchsorted(self.levels, stars).astype(np.int64)
        elif new_stars.size:
            self._star_level = np.concatenate(
                [self._star_level, np.searchsorted(self.levels, new_stars)]
            )
        self.star_level = self._star_level
        self.n_levels = int(self.levels.size)
        # oracle values
        self.oracle = feedback.oracle.matrix()
        self.oracle_values = feedback.oracle.values
        new_values = self.oracle_values[self._held["oracle"] :]
        self._oracle_square_sum += float(new_values @ new_values)
        rms = (
            np.sqrt(self._oracle_square_sum / self.oracle_values.size)
            if self.oracle_values.size
            else 0.0
        )
        self.oracle_floor = max(ORACLE_FLOOR * rms if self.oracle_values.size else 1.0, 1e-6)
        for kind in NOISY_KINDS:
            self._groups[kind].sync(feedback.sources[kind])
        self.pref_group, self.pref_sources = (
            self._groups["preference"].index,
            self._groups["preference"].names,
        )
        self.star_group, self.star_sources = (
            self._groups["star_rating"].index,
            self._groups["star_rating"].names,
        )
        self.oracle_group, self.oracle_sources = (
            self._groups["oracle"].index,
            self._groups["oracle"].names,
        )
        self._held = dict(counts)
        self._layout()
        if rebuilt:
            self._curvature = None
        if appended or rebuilt:
            self._screen = None  # it has not classified the new rows
        return appended, rebuilt

    def _layout(self) -> None:
        """The slices of ``x`` and the fixed reference rationality, for the items held now."""
        k = self.n_features
        self.n_eta = max(self.n_levels - 1, 0) if self.star.shape[0] else 0
        gp, gs, go = len(self.pref_sources), len(self.star_sources), len(self.oracle_sources)
        self.sl_theta = slice(0, k)
        self.sl_eta = slice(k, k + self.n_eta)
        start = k + self.n_eta
        self.sl_pref = slice(start, start + 2 * gp)
        self.sl_star = slice(self.sl_pref.stop, self.sl_pref.stop + 2 * gs)
        self.sl_oracle = slice(self.sl_star.stop, self.sl_star.stop + go)
        self.size = self.sl_oracle.stop
        # the reference rationality: without demonstrations and oracle values the scale of theta is
        # not identified separately from the rationalities, so one is fixed at 1
        self.fixed = np.zeros(self.size, dtype=bool)
        if self.n_demonstrations == 0 and self.oracle.shape[0] == 0:
            if gp:
                self.fixed[self.sl_pref.start] = True
            elif gs and self.n_eta:
                self.fixed[self.sl_star.start] = True

    # ------------------------------------------------------------------ layout
    @property
    def n_items(self) -> int:
        """Items that enter the likelihood."""
        return (
            self.n_demonstrations + self.pref.shape[0] + self.star.shape[0] + self.oracle.shape[0]
        )

    def initial(self) -> np.ndarray:
        """A cold start: ``theta = 0``, cut points at the logits of the cumulative level frequencies."""
        x = np.zeros(self.size)
        if self.n_eta:
            counts = np.bincount(self.star_level, minlength=self.n_levels).astype(float)
            cum = np.cumsum(counts)[:-1] / counts.sum()
            self.with_eta(x, logit(np.clip(cum, 1e-6, 1 - 1e-6)))
        eps0 = logit(0.05)
        x[self.sl_pref][1::2] = eps0
        x[self.sl_star][1::2] = eps0
        if self.oracle.shape[0]:
            rms = np.sqrt(
                np.bincount(self.oracle_group, weights=self.oracle_values**2)
                / np.bincount(self.oracle_group)
            )
            x[self.sl_oracle] = np.log(np.maximum(rms, self.oracle_floor))
        return x

    def cold(
        self, memory: LBFGSMemory, should_stop: Callable[[], bool], tolerance: float = 1e-3
    ) -> np.ndarray:
        """A cold start at the demonstrations' own scale.

        ``theta`` minimises the demonstrations' negative log-likelihood and the prior
        alone (to a loose relative ``tolerance``); the cut points sit at the quantiles
        of the rated segments' rewards under it that match the level frequencies.
        Starting from ``theta = 0`` instead, every quasi-Newton method tried took most
        of its steps growing ``theta`` to its scale, along which the likelihood is far
        from quadratic (16x16, 2,500 + 2,500 items: 500+ steps).
        """
        x = self.initial()
        k = self.n_features
        if self.n_demonstrations:

            def demos(theta: np.ndarray) -> tuple[float, np.ndarray]:
                value, grad = 0.5 * self.l2 * float(theta @ theta), self.l2 * theta
                if self.n_trajectory_demos:
                    v, g = demonstration_nll(self.mdp, theta, self.visits)
                    value, grad = value + v, grad + g
                if self.n_count_demos:
                    v, g = maxent_dual(self.mdp, theta, self.count_phi_hat)
                    value, grad = value + self.n_count_demos * v, grad + self.n_count_demos * g
                self.n_eval += 1
                return value, grad

            gtol = tolerance * max(self.demo_scale, 1.0)
            out = minimize_lbfgs(
                demos, np.zeros(k), memory, gtol=gtol, max_iterations=500, should_stop=should_stop
            )
            memory.clear()  # pairs of the demonstrations alone, in a different space
            if np.all(np.isfinite(out.x)):
                x[self.sl_theta] = out.x
        if self.n_eta:
            r = self.star @ x[self.sl_theta]
            if np.ptp(r) > 0:
                counts = np.bincount(self.star_level, minlength=self.n_levels).astype(float)
                cuts = np.quantile(r, np.cumsum(counts)[:-1] / counts.sum())
                if np.all(np.diff(cuts) > 0):
                    self.with_eta(x, cuts)
        return x

    def warm(
        self,
        theta: np.ndarray,
        eta: np.ndarray,
        levels: np.ndarray,
        noise: dict[str, tuple[list[str], np.ndarray]],
    ) -> np.ndarray:
        """A start from a previous solution, lined up with this snapshot's levels and sources.

        Cut points between levels that were both present before keep their value;
        new ones are interpolated (by star value) between their neighbours.  Noise
        parameters are matched by source name; a new source starts at the prior.
        """
        x = self.initial()
        x[self.sl_theta] = theta
        if self.n_eta:
            old_mid = 0.5 * (levels[:-1] + levels[1:]) if levels.size > 1 else np.zeros(0)
            new_mid = 0.5 * (self.levels[:-1] + self.levels[1:])
            if old_mid.size and eta.size == old_mid.size and np.all(np.diff(eta) > 0):
                guess = np.interp(new_mid, old_mid, eta)
                # beyond the old range: keep the old spacing
                step = float(np.mean(np.diff(eta))) if eta.size > 1 else 1.0
                spacing = step / max(
                    float(np.mean(np.diff(old_mid))) if old_mid.size > 1 else 1.0, 1e-12
                )
                guess = np.where(
                    new_mid < old_mid[0], eta[0] - spacing * (old_mid[0] - new_mid), guess
                )
                guess = np.where(
                    new_mid > old_mid[-1], eta[-1] + spacing * (new_mid - old_mid[-1]), guess
                )
                if np.all(np.diff(guess) > 0):
                    self.with_eta(x, guess)
        for kind, sl, names, width in (
            ("preference", self.sl_pref, self.pref_sources, 2),
            ("star_rating", self.sl_star, self.star_sources, 2),
            ("oracle", self.sl_oracle, self.oracle_sources, 1),
        ):
            old_names, values = noise.get(kind, ([], np.zeros((0, width))))
            where = {n: i for i, n in enumerate(old_names)}
            block = x[sl].reshape(-1, width)
            for g, name in enumerate(names):
                if name in where and values.shape[1:] == (width,):
                    block[g] = values[where[name]]
            x[sl] = block.ravel()
        x[self.fixed] = 0.0
        return x

    def eta_of(self, x: np.ndarray) -> np.ndarray:
        """The cut points of ``x``: ``eta_0`` and the logs of the gaps between consecutive cut points.

        The cut points are increasing by construction, so the ordered logit is defined
        everywhere and a level whose ratings the model calls random can let its band
        shrink towards zero width (a log-gap towards ``-inf``, where the gradient fades)
        instead of pressing against a boundary the solver cannot reach: with the cut
        points themselves as variables, 10 ratings over 10 levels on a 5x5 grid stalled
        the solver with two cut points 1e-4 apart.
        """
        u = x[self.sl_eta]
        if u.size == 0:
            return np.zeros(0)
        return u[0] + np.concatenate([[0.0], np.cumsum(np.exp(u[1:]))])

    def with_eta(self, x: np.ndarray, eta: np.ndarray) -> np.ndarray:
        """``x`` with its cut-point variables set from increasing cut points ``eta`` (in place; returned)."""
        eta = np.asarray(eta, dtype=np.float64)
        if eta.size:
            x[self.sl_eta] = np.concatenate([eta[:1], np.log(np.diff(eta))])
        return x

    def _eta_jacobian(self, x: np.ndarray) -> np.ndarray:
        """``d eta / d (eta_0, log gaps)``: ones in the first column, ``exp(u_k)`` below the diagonal."""
        u = x[self.sl_eta]
        n = u.size
        jac = np.zeros((n, n))
        if n:
            jac[:, 0] = 1.0
            gaps = np.exp(u[1:])
            for col in range(1, n):
                jac[col:, col] = gaps[col - 1]
        return jac

    def noise_arrays(self, x: np.ndarray) -> dict[str, tuple[list[str], np.ndarray]]:
        """The noise parameters of ``x`` per kind: ``(source names, (G, 2) or (G, 1) array)``."""
        return {
            "preference": (list(self.pref_sources), x[self.sl_pref].reshape(-1, 2).copy()),
            "star_rating": (list(self.star_sources), x[self.sl_star].reshape(-1, 2).copy()),
            "oracle": (list(self.oracle_sources), x[self.sl_oracle].reshape(-1, 1).copy()),
        }

    # ------------------------------------------------------------------ evaluation
    def curvature(self, x: np.ndarray) -> _Curvature:
        """The factored curvature model at ``x``, built once per point.

        The optimizer builds it at the start of every chunk of quasi-Newton steps; the
        report (noise intervals, the predictive conflict probabilities) reuses the last
        one, which is at most one chunk of steps old, instead of building its own
        (each build is a pass over all feedback).
        """
        last = self._curvature
        if (
            last is not None
            and last.items == self.n_items
            and last.x.shape == x.shape
            and np.array_equal(last.x, x)
        ):
            return last
        m = self.gauss_newton(x)
        if not np.all(np.isfinite(m)):
            raise FloatingPointError(
                "non-finite curvature model"
            )  # a bug, not a property of the data
        try:
            factor: tuple | None = cho_factor(m, lower=True, check_finite=False)
        except (LinAlgError, ValueError):  # numerically indefinite: fall back to its diagonal
            factor = None
        self._curvature = _Curvature(x.copy(), m, factor, self.n_items)
        return self._curvature

    def _recent_curvature(self, x: np.ndarray) -> _Curvature:
        """The last curvature model if it fits the layout of ``x`` and misses at most
        :data:`STALE_CURVATURE` of the items, else a new one at ``x``.

        A warm call after a few new items often converges without a step; its report
        then reuses the model of the previous call, which lacks only those items.
        """
        last = self._curvature
        fits = last is not None and last.x.shape == x.shape
        if fits and self.n_items - last.items <= STALE_CURVATURE * last.items:
            return last
        return self.curvature(x)

    def gauss_newton(self, x: np.ndarray) -> np.ndarray:
        """A positive semi-definite curvature model of the feedback and prior terms at ``x``.

        ``sum_i J_i^T C_i J_i`` over the items, where ``J_i`` is the Jacobian of an
        item's linear predictors (``z`` of a preference; ``a, b`` of a star rating;
        ``r`` of an oracle value) in *all* variables, including the rationality, and
        ``C_i`` the curvature of its negative log-likelihood in them: exact for the
        ordered logit and the Gaussian, ``w sigma(z) sigma(-z)`` for a preference
        (``w`` the posterior probability of a rational answer: the EM surrogate, which
        stays positive where the lapse mixture is not convex).  Error rates and
        oracle noise scales get their own (Gauss-Newton) curvature.  Because it holds
        the ``theta``-``beta`` cross terms, the direction in which ``theta`` grows while
        ``beta`` shrinks (the products unchanged) is left to the priors and the
        demonstrations, which is where it belongs.  The demonstrations' curvature
        enters as its diagonal estimate :func:`.maxent.feature_variance`; the L-BFGS
        pairs learn the rest.  Inside a screen's ball only its working rows carry
        curvature in ``theta`` (a frozen row's is below ``exp(-35)``); the frozen rows
        keep theirs in the error rates.

        Returns
        -------
        (n, n) ndarray
        """
        k, n = self.n_features, self.size
        theta = x[self.sl_theta]
        mats: list = []
        diag = np.zeros(n)
        diag[:k] = self.l2
        if self.n_demonstrations:  # the demonstrations' curvature, estimated per feature
            diag[:k] += self.n_demonstrations * feature_variance(self.mdp, theta) + 1e-6
        a_log, a_eps = EPS_PRIOR
        screen = self._screen_at(x)
        pref = self.pref if screen is None else screen.pref
        rows_pref = pref.shape[0]
        if self.pref.shape[0]:
            q = x[self.sl_pref].reshape(-1, 2)
            beta, eps = np.exp(q[:, 0]), expit(np.clip(q[:, 1], -_LOGIT_BOUND, _LOGIT_BOUND))
            if (
                screen is not None
            ):  # the frozen rows' curvature in the error rates (de of the limits)
                e = eps
                frozen = (
                    screen.pref_frozen[:, 0] * (0.5 / (1 - e / 2)) ** 2
                    + screen.pref_frozen[:, 1] / e**2
                ) * (e * (1 - e)) ** 2
                diag[self.sl_pref.start + 1 : self.sl_pref.stop : 2] += frozen
        if rows_pref:
            g = self.pref_group if screen is None else self.pref_group[screen.pref_rows]
            z = beta[g] * (pref @ theta)
            log_rational = np.log1p(-eps[g]) + log_expit(z)
            log_p = np.logaddexp(np.log(eps[g] / 2.0), log_rational)
            w = np.exp(log_rational - log_p)
            c = w * expit(z) * expit(-z)
            jac = sp.hstack(
                [
                    sp.diags(beta[g]) @ pref,
                    sp.csr_matrix(
                        (z, (np.arange(rows_pref), self.sl_pref.start - k + 2 * g)),
                        shape=(rows_pref, n - k),
                    ),
                ],
                format="csr",
            )
            mats.append(jac.T @ sp.diags(c) @ jac)
            de = -(0.5 - expit(z)) / np.exp(log_p) * eps[g] * (1 - eps[g])
            diag[self.sl_pref.start + 1 : self.sl_pref.stop : 2] += np.bincount(
                g, weights=de * de, minlength=q.shape[0]
            )
        star = self.star if screen is None else screen.star
        rows_star = star.shape[0]
        if self.star.shape[0] and self.n_eta and screen is not None:
            q = x[self.sl_star].reshape(-1, 2)
            e = expit(np.clip(q[:, 1], -_LOGIT_BOUND, _LOGIT_BOUND))
            inside = e / self.n_levels + 1 - e
            frozen = (
                screen.star_frozen[:, 0] * ((1.0 / self.n_levels - 1.0) / inside) ** 2
                + screen.star_frozen[:, 1] / e**2
            ) * (e * (1 - e)) ** 2
            diag[self.sl_star.start + 1 : self.sl_star.stop : 2] += frozen
        if rows_star and self.n_eta:
            eta = self.eta_of(x)
            q = x[self.sl_star].reshape(-1, 2)
            beta, eps = np.exp(q[:, 0]), expit(np.clip(q[:, 1], -_LOGIT_BOUND, _LOGIT_BOUND))
            g = self.star_group if screen is None else self.star_group[screen.star_rows]
            level = self.star_level if screen is None else self.star_level[screen.star_rows]
            bg = beta[g]
            r = star @ theta
            cuts = np.concatenate([[-np.inf], eta, [np.inf]])
            a = bg * (cuts[level + 1] - r)
            b = bg * (cuts[level] - r)
            fa, fb = np.isfinite(a), np.isfinite(b)
            a0, b0 = np.where(fa, a, 0.0), np.where(fb, b, 0.0)
            sa, sb = expit(a0), expit(b0)
            log_q = _log_diff_sigmoid(a, b)
            log_p = np.logaddexp(np.log(eps[g] / self.n_levels), np.log1p(-eps[g]) + log_q)
            # the Hessian of -log(sigmoid(a) - sigmoid(b)) in (a, b) (convex: a log-concave interval
            # probability) times w = (1 - eps) q / p; every ratio in logs, as q underflows far from the level
            log_w = np.log1p(-eps[g]) + log_q - log_p
            with np.errstate(over="ignore", invalid="ignore", under="ignore"):
                ra = np.where(
                    fa, np.exp(log_expit(a0) + log_expit(-a0) - log_q), 0.0
                )  # sigmoid'(a) / q
                rb = np.where(fb, np.exp(log_expit(b0) + log_expit(-b0) - log_q), 0.0)
                w = np.exp(log_w)
                wa = np.where(
                    fa, np.exp(log_w + log_expit(a0) + log_expit(-a0) - log_q), 0.0
                )  # w ra
                wb = np.where(fb, np.exp(log_w + log_expit(b0) + log_expit(-b0) - log_q), 0.0)
                haa = np.nan_to_num(-wa * (1 - 2 * sa) + wa * ra)
                hbb = np.nan_to_num(wb * (1 - 2 * sb) + wb * rb)
                hab = np.nan_to_num(-wa * rb)
            idx = np.arange(rows_star)
            eta_cols = self.sl_eta.start - k
            beta_cols = self.sl_star.start - k + 2 * g
            extra_a = sp.csr_matrix(
                (
                    np.concatenate([np.where(fa, bg, 0.0), np.where(fa, a, 0.0)]),
                    (
                        np.concatenate([idx, idx]),
                        np.concatenate([eta_cols + np.minimum(level, self.n_eta - 1), beta_cols]),
                    ),
                ),
                shape=(rows_star, n - k),
            )
            extra_b = sp.csr_matrix(
                (
                    np.concatenate([np.where(fb, bg, 0.0), np.where(fb, b, 0.0)]),
                    (
                        np.concatenate([idx, idx]),
                        np.concatenate([eta_cols + np.maximum(level - 1, 0), beta_cols]),
                    ),
                ),
                shape=(rows_star, n - k),
            )
            phi = sp.diags(-bg) @ star
            ja = sp.hstack([sp.diags(fa.astype(float)) @ phi, extra_a], format="csr")
            jb = sp.hstack([sp.diags(fb.astype(float)) @ phi, extra_b], format="csr")
            cross = ja.T @ sp.diags(hab) @ jb
            mats += [ja.T @ sp.diags(haa) @ ja, jb.T @ sp.diags(hbb) @ jb, cross, cross.T]
            de = -(1.0 / self.n_levels - np.exp(log_q)) / np.exp(log_p) * eps[g] * (1 - eps[g])
            diag[self.sl_star.start + 1 : self.sl_star.stop : 2] += np.bincount(
                g, weights=de * de, minlength=q.shape[0]
            )
        if self.oracle.shape[0]:
            inv_var = np.exp(-2.0 * x[self.sl_oracle])
            g = self.oracle_group
            jo = sp.hstack(
                [self.oracle, sp.csr_matrix((self.oracle.shape[0], n - k))], format="csr"
            )
            mats.append(jo.T @ sp.diags(inv_var[g]) @ jo)
            res = self.oracle @ theta - self.oracle_values
            sq = np.bincount(g, weights=res * res, minlength=inv_var.size)
            diag[self.sl_oracle] += 2.0 * (sq + self.oracle_floor**2) * inv_var
        for sl in (self.sl_pref, self.sl_star):
            if sl.stop > sl.start:
                eps = expit(np.clip(x[sl][1::2], -_LOGIT_BOUND, _LOGIT_BOUND))
                diag[sl.start : sl.stop : 2] += 1.0 / LOG_BETA_PRIOR_SD**2
                diag[sl.start + 1 : sl.stop : 2] += (a_log + a_eps - 2) * eps * (1 - eps) + 1e-6
        out = np.zeros((n, n))
        for m in mats:
            out += m.toarray()
        if self.n_eta:  # built in eta; the variables are (eta_0, log gaps): J^T M J (Gauss-Newton)
            jac = self._eta_jacobian(x)
            sl = self.sl_eta
            out[:, sl] = out[:, sl] @ jac
            out[sl, :] = jac.T @ out[sl, :]
            diag[sl.start + 1 : sl.stop] += (
                1.0 / BAND_PRIOR[1] ** 2
            )  # the band-width prior (its log-gap part)
        out[np.diag_indices(n)] += diag
        if self.fixed.any():
            out[self.fixed, :] = 0.0
            out[:, self.fixed] = 0.0
            out[self.fixed, self.fixed] = 1.0
        return out

    def rescreen(self, x: np.ndarray, radii: tuple[float, float, float] | None) -> None:
        """Screen the preferences and ratings for the ball of ``radii`` around ``x`` (None: no screen).

        ``radii`` = (``theta`` in the Euclidean norm, cut points in reward units,
        log-rationalities).  A preference ``z = beta theta.dphi`` moves by at most
        ``|dphi| r_theta`` in its margin and by the factor ``exp(r_beta)`` in its
        rationality inside the ball; a rating's distances to its cut points by at most
        ``|phi| r_theta + r_eta``.  Rows that stay saturated (:data:`SATURATION`) are
        frozen (:class:`_Screen`).  Below :data:`SCREEN_MIN_ROWS` rows nothing is
        screened.  On consistent feedback few rows are near their decision (100,000
        preferences at 20x20: 1.4% within 35 logits), so an evaluation in the ball
        costs those.
        """
        n_rows = self.pref.shape[0] + self.star.shape[0]
        if radii is None or n_rows < SCREEN_MIN_ROWS:
            self._screen = None
            return
        r_theta, r_eta, r_beta = (float(r) for r in radii)
        theta = x[self.sl_theta]
        eta = self.eta_of(x)
        qp = x[self.sl_pref].reshape(-1, 2)
        qs = x[self.sl_star].reshape(-1, 2)
        empty = np.zeros(0, dtype=np.int64)
        pref_rows, star_rows, pref_lapsed, star_lapsed = empty, empty, empty, empty
        pref_frozen, star_frozen = np.zeros((qp.shape[0], 2)), np.zeros((qs.shape[0], 2))
        if self.pref.shape[0]:
            g = self.pref_group
            margin = self.pref @ theta
            reach = np.exp(qp[:, 0] - r_beta)[g] * (np.abs(margin) - self.pref_norms * r_theta)
            saturated = reach >= SATURATION
            rational, lapsed = saturated & (margin > 0), saturated & (margin < 0)
            pref_rows = np.flatnonzero(~saturated)
            pref_lapsed = np.flatnonzero(lapsed)
            pref_frozen[:, 0] = np.bincount(g[rational], minlength=qp.shape[0])
            pref_frozen[:, 1] = np.bincount(g[lapsed], minlength=qp.shape[0])
        if self.star.shape[0] and self.n_eta:
            g = self.star_group
            r = self.star @ theta
            cuts = np.concatenate([[-np.inf], eta, [np.inf]])
            below = cuts[self.star_level + 1] - r  # room to the cut above (inf at the top level)
            above = r - cuts[self.star_level]  # room to the cut below (inf at the bottom level)
            slack = self.star_norms * r_theta + r_eta
            bmin = np.exp(qs[:, 0] - r_beta)[g]
            with np.errstate(invalid="ignore"):
                inside = (bmin * (below - slack) >= SATURATION) & (
                    bmin * (above - slack) >= SATURATION
                )
                outside = (bmin * (-below - slack) >= SATURATION) | (
                    bmin * (-above - slack) >= SATURATION
                )
            saturated = inside | outside
            star_rows = np.flatnonzero(~saturated)
            star_lapsed = np.flatnonzero(outside)
            star_frozen[:, 0] = np.bincount(g[inside], minlength=qs.shape[0])
            star_frozen[:, 1] = np.bincount(g[outside], minlength=qs.shape[0])
        self._screen = _Screen(
            theta.copy(),
            eta.copy(),
            qp[:, 0].copy(),
            qs[:, 0].copy(),
            r_theta,
            r_eta,
            r_beta,
            pref_rows,
            star_rows,
            pref_frozen,
            star_frozen,
            pref_lapsed,
            star_lapsed,
            self.pref[pref_rows],
            self.star[star_rows],
        )

    def _screen_at(self, x: np.ndarray) -> _Screen | None:
        """The screen if ``x`` is in its ball (then evaluations use its working rows), else None."""
        screen = self._screen
        if screen is None:
            return None
        if screen.holds(
            x[self.sl_theta], self.eta_of(x), x[self.sl_pref][0::2], x[self.sl_star][0::2]
        ):
            return screen
        return None

    def evaluate(self, x: np.ndarray, *, terms: bool = False) -> tuple:
        """Value and gradient of the negative log posterior at ``x``.

        Returns ``(value, gradient)``, or ``(value, gradient, scale, _Terms)`` with
        ``terms=True``, where ``scale`` is the magnitude of the terms whose gradients
        balance at the optimum (for relative tolerances, as OSQP scales them): the
        demonstrations' observed feature counts, and per feature the summed absolute
        gradient contributions of the items of each kind.  Cut points that are not
        increasing cannot occur (:meth:`eta_of`).
        """
        self.n_eval += 1
        k = self.n_features
        theta = x[self.sl_theta]
        grad = np.zeros(self.size)
        value = 0.0
        scale = 0.0
        if self.n_trajectory_demos:
            v, g = demonstration_nll(self.mdp, theta, self.visits)
            value += v
            grad[:k] += g
        if self.n_count_demos:
            v, g = maxent_dual(self.mdp, theta, self.count_phi_hat)
            value += self.n_count_demos * v
            grad[:k] += self.n_count_demos * g
        value += 0.5 * self.l2 * float(theta @ theta)
        grad[:k] += self.l2 * theta
        if terms:  # the magnitudes of the terms that balance at the optimum (relative tolerances)
            scale = max(self.demo_scale, self.l2 * float(np.abs(theta).max(initial=0.0)))
        empty = np.zeros(0)
        out = _Terms(empty, empty, empty, empty, empty)
        a_log, a_eps = EPS_PRIOR
        screen = self._screen_at(x)
        # ---- preferences (a screen's working rows, and its frozen rows by their counts)
        if self.pref.shape[0]:
            q = x[self.sl_pref].reshape(-1, 2)
            log_beta, eps_logit = q[:, 0], np.clip(q[:, 1], -_LOGIT_BOUND, _LOGIT_BOUND)
            beta, eps = np.exp(log_beta), expit(eps_logit)
            rows_p = self.pref if screen is None else screen.pref
            g = self.pref_group if screen is None else self.pref_group[screen.pref_rows]
            margin = rows_p @ theta
            z = beta[g] * margin
            log_rational = np.log1p(-eps[g]) + log_expit(z)
            log_p = np.logaddexp(np.log(eps[g] / 2.0), log_rational)
            w = np.exp(log_rational - log_p)  # posterior probability of a rational answer
            value -= float(log_p.sum())
            dz = -w * expit(-z)  # d(-log p)/dz
            grad[:k] += rows_p.T @ (dz * beta[g])
            if terms:
                scale = max(scale, float((abs(rows_p).T @ np.abs(dz * beta[g])).max(initial=0.0)))
            gq = np.zeros_like(q)
            gq[:, 0] = np.bincount(g, weights=dz * z, minlength=q.shape[0])
            p = np.exp(log_p)
            de = -(0.5 - expit(z)) / p  # d(-log p)/d eps
            gq[:, 1] = np.bincount(g, weights=de, minlength=q.shape[0])
            if screen is not None:  # frozen: log(1 - eps/2) rational, log(eps/2) lapsed
                n_r, n_l = screen.pref_frozen[:, 0], screen.pref_frozen[:, 1]
                value -= float(np.sum(n_r * np.log1p(-eps / 2.0) + n_l * np.log(eps / 2.0)))
                gq[:, 1] += n_r * 0.5 / (1.0 - eps / 2.0) - n_l / eps
            gq[:, 1] *= eps * (1 - eps)
            grad[self.sl_pref] = gq.ravel()
            if terms:
                out.p_pref, out.lapse_pref = p, 1.0 - w
                if screen is not None:
                    out.pref_rows, out.pref_lapsed = screen.pref_rows, screen.pref_lapsed
        # ---- star ratings
        if self.star.shape[0] and self.n_eta:
            eta = self.eta_of(x)
            q = x[self.sl_star].reshape(-1, 2)
            log_beta, eps_logit = q[:, 0], np.clip(q[:, 1], -_LOGIT_BOUND, _LOGIT_BOUND)
            beta, eps = np.exp(log_beta), expit(eps_logit)
            rows_s = self.star if screen is None else screen.star
            g = self.star_group if screen is None else self.star_group[screen.star_rows]
            level = self.star_level if screen is None else self.star_level[screen.star_rows]
            n_lv = float(self.n_levels)
            r = rows_s @ theta
            cuts = np.concatenate([[-np.inf], eta, [np.inf]])
            bg = beta[g]
            a = bg * (cuts[level + 1] - r)
            b = bg * (cuts[level] - r)
            log_q = _log_diff_sigmoid(a, b)
            log_rational = np.log1p(-eps[g]) + log_q
            log_p = np.logaddexp(np.log(eps[g] / n_lv), log_rational)
            w = np.exp(log_rational - log_p)
            value -= float(log_p.sum())
            # d(-log p)/da = -(1 - eps) sigmoid'(a) / p, in logs (q underflows for answers far from their level)
            lead = np.log1p(-eps[g]) - log_p
            with np.errstate(over="ignore", invalid="ignore"):
                ga = np.where(np.isfinite(a), -np.exp(lead + log_expit(a) + log_expit(-a)), 0.0)
                gb = np.where(np.isfinite(b), np.exp(lead + log_expit(b) + log_expit(-b)), 0.0)
            weight = -(ga + gb) * bg
            grad[:k] += rows_s.T @ weight
            if terms:
                scale = max(scale, float((abs(rows_s).T @ np.abs(weight)).max(initial=0.0)))
            ge = np.bincount(
                level + 1, weights=ga * bg, minlength=self.n_levels + 1
            ) + np.bincount(level, weights=gb * bg, minlength=self.n_levels + 1)
            grad[self.sl_eta] = self._eta_jacobian(x).T @ ge[1:-1]  # to (eta_0, log gaps)
            if self.n_eta > 1:  # the band-width prior (see BAND_PRIOR)
                dev = (
                    x[self.sl_eta.start + 1 : self.sl_eta.stop]
                    + float(log_beta.mean())
                    - BAND_PRIOR[0]
                )
                value += float(0.5 * np.sum((dev / BAND_PRIOR[1]) ** 2))
                grad[self.sl_eta.start + 1 : self.sl_eta.stop] += dev / BAND_PRIOR[1] ** 2
                band_grad = float(dev.sum()) / BAND_PRIOR[1] ** 2 / q.shape[0]
            gq = np.zeros_like(q)
            with np.errstate(invalid="ignore"):
                dlb = np.where(np.isfinite(a), ga * a, 0.0) + np.where(np.isfinite(b), gb * b, 0.0)
            gq[:, 0] = np.bincount(g, weights=dlb, minlength=q.shape[0])
            p = np.exp(log_p)
            de = -(1.0 / n_lv - np.exp(log_q)) / p
            gq[:, 1] = np.bincount(g, weights=de, minlength=q.shape[0])
            if (
                screen is not None
            ):  # frozen: log(eps/L + 1 - eps) inside the band, log(eps/L) outside
                n_i, n_o = screen.star_frozen[:, 0], screen.star_frozen[:, 1]
                inside = eps / n_lv + 1.0 - eps
                value -= float(np.sum(n_i * np.log(inside) + n_o * np.log(eps / n_lv)))
                gq[:, 1] += -n_i * (1.0 / n_lv - 1.0) / inside - n_o / eps
            gq[:, 1] *= eps * (1 - eps)
            if self.n_eta > 1:
                gq[:, 0] += band_grad
            grad[self.sl_star] = gq.ravel()
            if terms:
                out.p_star, out.lapse_star = p, 1.0 - w
                if screen is not None:
                    out.star_rows, out.star_lapsed = screen.star_rows, screen.star_lapsed
        # ---- oracle values
        if self.oracle.shape[0]:
            log_sigma = x[self.sl_oracle]
            g = self.oracle_group
            inv_var = np.exp(-2.0 * log_sigma)
            res = self.oracle @ theta - self.oracle_values
            value += float(0.5 * (res * res * inv_var[g]).sum() + log_sigma[g].sum())
            grad[:k] += self.oracle.T @ (res * inv_var[g])
            if terms:
                scale = max(
                    scale, float((abs(self.oracle).T @ np.abs(res * inv_var[g])).max(initial=0.0))
                )
            sq = np.bincount(g, weights=res * res, minlength=log_sigma.size)
            n = np.bincount(g, minlength=log_sigma.size)
            # the floor: one pseudo-residual of size ORACLE_FLOOR * rms per source
            floor2 = self.oracle_floor**2
            value += float(0.5 * floor2 * inv_var.sum() + log_sigma.sum())
            grad[self.sl_oracle] = -(sq + floor2) * inv_var + n + 1.0
            if terms:
                out.res_oracle = res
        # ---- noise priors
        for sl in (self.sl_pref, self.sl_star):
            if sl.stop > sl.start:
                q = x[sl].reshape(-1, 2)
                value += float(0.5 * np.sum((q[:, 0] / LOG_BETA_PRIOR_SD) ** 2))
                eps = expit(np.clip(q[:, 1], -_LOGIT_BOUND, _LOGIT_BOUND))
                value -= float(np.sum((a_log - 1) * np.log(eps) + (a_eps - 1) * np.log1p(-eps)))
                gq = grad[sl].reshape(-1, 2)
                gq[:, 0] += q[:, 0] / LOG_BETA_PRIOR_SD**2
                gq[:, 1] -= (a_log - 1) * (1 - eps) - (a_eps - 1) * eps
                grad[sl] = gq.ravel()
        grad[self.fixed] = 0.0
        if not np.isfinite(value):
            value = np.inf
        if terms:
            return value, grad, scale, out
        return value, grad

    # ------------------------------------------------------------------ reporting
    def noise_estimates(self, x: np.ndarray) -> list[NoiseEstimate]:
        """Every source's noise at ``x``, with approximate 95% intervals.

        The intervals come from the curvature of the negative log posterior in that
        source's own parameters with everything else held fixed (a Laplace
        approximation conditional on ``theta``; it ignores their correlation with it).
        """
        out: list[NoiseEstimate] = []
        for kind, sl, names, group in (
            ("preference", self.sl_pref, self.pref_sources, self.pref_group),
            ("star_rating", self.sl_star, self.star_sources, self.star_group),
        ):
            if not names or (kind == "star_rating" and not self.n_eta):
                continue
            q = x[sl].reshape(-1, 2)
            sds = self._curvature_sd(x, sl, width=2)
            counts = np.bincount(group, minlength=len(names))
            for gi, name in enumerate(names):
                lb, le = q[gi]
                sd_b, sd_e = sds[gi]
                fixed = bool(self.fixed[sl.start + 2 * gi])
                out.append(
                    NoiseEstimate(
                        kind,
                        name,
                        int(counts[gi]),
                        rationality=float(math.exp(lb)),
                        rationality_interval=None
                        if fixed
                        else (
                            float(math.exp(lb - 1.96 * sd_b)),
                            float(math.exp(lb + 1.96 * sd_b)),
                        ),
                        error_rate=float(expit(le)),
                        error_rate_interval=(
                            float(expit(le - 1.96 * sd_e)),
                            float(expit(le + 1.96 * sd_e)),
                        ),
                        fixed=fixed,
                    )
                )
        if self.oracle_sources:
            ls = x[self.sl_oracle]
            sds = self._curvature_sd(x, self.sl_oracle, width=1)
            counts = np.bincount(self.oracle_group, minlength=len(self.oracle_sources))
            for gi, name in enumerate(self.oracle_sources):
                sd = sds[gi][0]
                out.append(
                    NoiseEstimate(
                        "oracle",
                        name,
                        int(counts[gi]),
                        noise_scale=float(math.exp(ls[gi])),
                        noise_scale_interval=(
                            float(math.exp(ls[gi] - 1.96 * sd)),
                            float(math.exp(ls[gi] + 1.96 * sd)),
                        ),
                    )
                )
        return out

    def _curvature_sd(self, x: np.ndarray, sl: slice, width: int) -> np.ndarray:
        """Standard deviations of each group's parameters from the diagonal blocks of the curvature model."""
        n = (sl.stop - sl.start) // width
        model = self._recent_curvature(x).matrix
        out = np.full((n, width), np.inf)
        for gi in range(n):
            lo = sl.start + width * gi
            m = model[lo : lo + width, lo : lo + width]
            try:
                cov = np.linalg.inv(m)
                diag = np.diag(cov)
                out[gi] = np.sqrt(np.where(diag > 0, diag, np.inf))
            except np.linalg.LinAlgError:
                pass
        return out

    def surprises(
        self, x: np.ndarray, terms: _Terms | None = None
    ) -> list[tuple[str, int, float, float]]:
        """Conflicts at ``x``: ``(kind, index, probability of the observed answer, error posterior)``.

        Sorted by the probability, lowest first.  The probabilities are *predictive*:
        they integrate over the uncertainty of ``theta`` (a Laplace approximation with
        the covariance ``M^-1`` of :meth:`gauss_newton`), by MacKay's moderated output
        ``sigmoid(z / sqrt(1 + pi v / 8))`` for a predictor ``z`` of variance ``v``.  With
        little feedback the reward is uncertain and a surprising answer is not yet
        evidence of an error (measured on a 5x5 grid with 4 items of each kind: the
        plug-in posterior flagged a clean preference with error probability 1.0).  For
        oracle values the "probability" is the two-sided tail probability of the
        residual under the predictive variance ``sigma^2 + v``, and the error posterior is
        ``1 - tail``.  Only the items the plug-in model already finds surprising are
        moderated (the moderation only ever lowers the error posterior).  ``terms``: those of
        ``evaluate(x, terms=True)``, when the caller has them.
        """
        if terms is None:
            terms = self.evaluate(x, terms=True)[3]

        def rows_of(
            lapse: np.ndarray, rows: np.ndarray | None, lapsed: np.ndarray | None
        ) -> np.ndarray:
            flagged = np.flatnonzero(lapse > CONFLICT_POSTERIOR)
            if rows is None:  # every row was evaluated
                return flagged
            return np.union1d(
                rows[flagged], lapsed if lapsed is not None else np.zeros(0, np.int64)
            )

        candidates = {
            "preference": rows_of(terms.lapse_pref, terms.pref_rows, terms.pref_lapsed),
            "star_rating": rows_of(terms.lapse_star, terms.star_rows, terms.star_lapsed),
        }
        oracle_sigma = (
            np.exp(x[self.sl_oracle])[self.oracle_group] if terms.res_oracle.size else np.zeros(0)
        )
        oracle_tail = (
            2.0 * ndtr(-np.abs(terms.res_oracle) / oracle_sigma)
            if terms.res_oracle.size
            else np.zeros(0)
        )
        candidates["oracle"] = np.flatnonzero(oracle_tail < ORACLE_CONFLICT_P)
        if not any(c.size for c in candidates.values()):
            return []
        cov = self._theta_covariance(x)
        theta = x[self.sl_theta]
        found: list[tuple[str, int, float, float]] = []

        def variance(rows: np.ndarray) -> np.ndarray:
            dense = rows.toarray()
            return np.einsum("ij,jk,ik->i", dense, cov, dense)

        if candidates["preference"].size:
            idx = candidates["preference"]
            q = x[self.sl_pref].reshape(-1, 2)
            g = self.pref_group[idx]
            beta, eps = np.exp(q[g, 0]), expit(np.clip(q[g, 1], -_LOGIT_BOUND, _LOGIT_BOUND))
            rows = self.pref[idx]
            z = beta * (rows @ theta) / np.sqrt(1.0 + np.pi * beta**2 * variance(rows) / 8.0)
            rational = (1 - eps) * expit(z)
            p = eps / 2 + rational
            for i, pi, li in zip(idx, p, 1.0 - rational / p):
                if li > CONFLICT_POSTERIOR:
                    found.append(("preference", int(i), float(pi), float(li)))
        if candidates["star_rating"].size:
            idx = candidates["star_rating"]
            q = x[self.sl_star].reshape(-1, 2)
            g = self.star_group[idx]
            beta, eps = np.exp(q[g, 0]), expit(np.clip(q[g, 1], -_LOGIT_BOUND, _LOGIT_BOUND))
            rows = self.star[idx]
            shrink = 1.0 / np.sqrt(1.0 + np.pi * beta**2 * variance(rows) / 8.0)
            cuts = np.concatenate([[-np.inf], self.eta_of(x), [np.inf]])
            r = rows @ theta
            level = self.star_level[idx]
            with np.errstate(invalid="ignore"):
                a = np.where(
                    np.isfinite(cuts[level + 1]), beta * (cuts[level + 1] - r) * shrink, np.inf
                )
                b = np.where(np.isfinite(cuts[level]), beta * (cuts[level] - r) * shrink, -np.inf)
            rational = (1 - eps) * np.exp(_log_diff_sigmoid(a, b))
            p = eps / self.n_levels + rational
            for i, pi, li in zip(idx, p, 1.0 - rational / p):
                if li > CONFLICT_POSTERIOR:
                    found.append(("star_rating", int(i), float(pi), float(li)))
        if candidates["oracle"].size:
            idx = candidates["oracle"]
            total = np.sqrt(oracle_sigma[idx] ** 2 + variance(self.oracle[idx]))
            tail = 2.0 * ndtr(-np.abs(terms.res_oracle[idx]) / total)
            for i, t in zip(idx, tail):
                if t < ORACLE_CONFLICT_P:
                    found.append(("oracle", int(i), float(t), float(1.0 - t)))
        found.sort(key=lambda c: c[2])
        return found

    def _theta_covariance(self, x: np.ndarray) -> np.ndarray:
        """The Laplace covariance of ``theta``: the ``theta`` block of ``M^-1`` (:meth:`gauss_newton`)."""
        model = self._recent_curvature(x)
        k = self.n_features
        if model.factor is None:
            return np.linalg.pinv(model.matrix)[:k, :k]
        rhs = np.zeros((model.matrix.shape[0], k))
        rhs[:k, :k] = np.eye(k)
        return cho_solve(model.factor, rhs, check_finite=False)[:k]

    def violations(self, theta: np.ndarray, eta: np.ndarray) -> dict[str, float]:
        """Largest violation of each kind's hard constraint, in reward units (as :mod:`.admm` reports).

        Inside a screen's ball the frozen rational rows cannot violate theirs, so only
        the working and the lapsed rows are looked at.
        """
        out = {"preference": 0.0, "star_rating": 0.0, "oracle": 0.0}
        screen = self._screen
        if screen is not None and not screen.holds(
            theta, eta, screen.log_beta_pref, screen.log_beta_star
        ):
            screen = None
        if self.pref.shape[0]:
            rows = None if screen is None else np.union1d(screen.pref_rows, screen.pref_lapsed)
            pref = self.pref if rows is None else self.pref[rows]
            out["preference"] = float(np.maximum(-(pref @ theta), 0.0).max(initial=0.0))
        if self.star.shape[0] and self.n_eta:
            rows = None if screen is None else np.union1d(screen.star_rows, screen.star_lapsed)
            star = self.star if rows is None else self.star[rows]
            level = self.star_level if rows is None else self.star_level[rows]
            r = star @ theta
            cuts = np.concatenate([[-np.inf], eta, [np.inf]])
            over = np.maximum(r - cuts[level + 1], 0.0)
            under = np.maximum(cuts[level] - r, 0.0)
            out["star_rating"] = float(np.maximum(over, under).max(initial=0.0))
        if self.oracle.shape[0]:
            out["oracle"] = float(np.abs(self.oracle @ theta - self.oracle_values).max())
        return out


def _preconditioner(
    problem: LikelihoodProblem, x: np.ndarray
) -> Callable[[np.ndarray], np.ndarray]:
    """``v -> M^-1 v`` for the curvature model :meth:`LikelihoodProblem.gauss_newton` at ``x``."""
    return problem.curvature(x).solve


#: The first screen of a call covers this fraction of the current scale of each block.
SCREEN_FIRST_RADIUS = 1e-3


def _screen_radii(
    problem: LikelihoodProblem,
    x: np.ndarray,
    before: np.ndarray | None,
    previous: tuple[float, float, float] | None,
) -> tuple[float, float, float]:
    """Radii of the next screen around ``x``: twice the last chunk's motion (from ``before``), at least a
    small fraction of the current scale (the first screen of a call: that fraction alone)."""
    theta, eta = x[problem.sl_theta], problem.eta_of(x)
    log_beta = np.concatenate([x[problem.sl_pref][0::2], x[problem.sl_star][0::2]])
    floor = (
        SCREEN_FIRST_RADIUS * (1.0 + float(np.linalg.norm(theta))),
        SCREEN_FIRST_RADIUS * (1.0 + float(np.abs(eta).max(initial=0.0))),
        10.0 * SCREEN_FIRST_RADIUS,
    )
    if before is None or before.shape != x.shape:
        return floor
    moved = (
        float(np.linalg.norm(theta - before[problem.sl_theta])),
        float(np.abs(eta - problem.eta_of(before)).max(initial=0.0)),
        float(
            np.abs(
                log_beta
                - np.concatenate([before[problem.sl_pref][0::2], before[problem.sl_star][0::2]])
            ).max(initial=0.0)
        ),
    )
    return tuple(max(2.0 * m, f) for m, f in zip(moved, floor))  # type: ignore[return-value]


#: Evaluations of one :func:`_scale_step` at most.
SCALE_STEP_EVALUATIONS = 6
#: Chunks a scale step is skipped for after one that found the scale already right (``|s| < 0.01``).
SCALE_STEP_PAUSE = 2


def _scaled(problem: LikelihoodProblem, x: np.ndarray, s: float) -> np.ndarray:
    """``x`` moved along the scale curve by ``s``: the reward and cut points times ``e^s``, every
    rationality times ``e^-s`` (their products, and with them every preference and rating, unchanged)."""
    y = x.copy()
    y[problem.sl_theta] *= math.exp(s)
    if problem.n_eta:
        y[problem.sl_eta.start] *= math.exp(s)
        y[problem.sl_eta.start + 1 : problem.sl_eta.stop] += s  # the log gaps
    y[problem.sl_pref.start : problem.sl_pref.stop : 2] -= s
    y[problem.sl_star.start : problem.sl_star.stop : 2] -= s
    return y


def _scale_tangent(problem: LikelihoodProblem, x: np.ndarray) -> np.ndarray:
    """``d x(s) / ds`` of :func:`_scaled` at ``s = 0``."""
    t = np.zeros_like(x)
    t[problem.sl_theta] = x[problem.sl_theta]
    if problem.n_eta:
        t[problem.sl_eta.start] = x[problem.sl_eta.start]
        t[problem.sl_eta.start + 1 : problem.sl_eta.stop] = 1.0
    t[problem.sl_pref.start : problem.sl_pref.stop : 2] = -1.0
    t[problem.sl_star.start : problem.sl_star.stop : 2] = -1.0
    return t


def _scale_step(
    problem: LikelihoodProblem, x: np.ndarray, value: float, grad: np.ndarray
) -> tuple[np.ndarray, float]:
    """Minimise the negative log posterior along the scale curve :func:`_scaled` through ``x``.

    Along that curve the preferences and ratings do not change; only the demonstrations,
    the oracle values and the priors do, and they are weak when demonstrations are few.
    The curvature model of :meth:`LikelihoodProblem.gauss_newton` leaves that direction
    to them, so quasi-Newton steps crawl along it: on a 16x16 grid with 2 demonstrations
    and 2,500 clean preferences and ratings, ``|theta|`` grew from 33 to 130 over 500
    evaluations, 90% of the solve.  A one-dimensional safeguarded secant search on the
    curve's slope takes that walk in a few evaluations.

    Returns ``(x, s)``: the best point found (``x`` itself, ``s = 0``, if none is lower)
    and how far it moved.  Not used when a rationality is the fixed reference (the curve
    would then change the answers' probabilities).
    """
    curve = _scale_tangent(problem, np.ones_like(x)) != 0.0  # the entries the curve moves
    if (problem.fixed & curve).any() or not (problem.pref.shape[0] or problem.n_eta):
        return x, 0.0
    slope0 = float(grad @ _scale_tangent(problem, x))
    if not np.isfinite(slope0) or slope0 == 0.0:
        return x, 0.0
    best_x, best_v, best_s = x, value, 0.0
    a, slope_a = 0.0, slope0
    b = -math.copysign(0.1, slope0)
    bracket: tuple[float, float, float, float] | None = None  # (lo, slope_lo, hi, slope_hi)
    for _ in range(SCALE_STEP_EVALUATIONS):
        y = _scaled(problem, x, b)
        v, g = problem.evaluate(y)
        slope_b = float(g @ _scale_tangent(problem, y))
        if not (np.isfinite(v) and np.isfinite(slope_b)):
            b = 0.5 * (a + b)  # too far: back off
            continue
        if v < best_v:
            best_x, best_v, best_s = y, v, b
        if abs(slope_b) <= 0.05 * abs(slope0):
            break
        if bracket is None and math.copysign(1.0, slope_b) == math.copysign(1.0, slope0):
            # not past the minimum yet: secant extrapolation, between 1x and 4x the last stride
            stride = b - a
            if slope_a != slope_b:
                nxt = b - slope_b * (b - a) / (slope_b - slope_a)
            else:
                nxt = b + 4.0 * stride
            lo, hi = sorted((b + stride, b + 4.0 * stride))
            a, slope_a, b = b, slope_b, float(np.clip(nxt, lo, hi))
            continue
        if bracket is None:
            bracket = (a, slope_a, b, slope_b)
        else:  # keep the end whose slope has the other sign
            lo, s_lo, hi, s_hi = bracket
            if math.copysign(1.0, slope_b) == math.copysign(1.0, s_lo):
                bracket = (b, slope_b, hi, s_hi)
            else:
                bracket = (lo, s_lo, b, slope_b)
        lo, s_lo, hi, s_hi = bracket
        b = lo - s_lo * (hi - lo) / (s_hi - s_lo)  # the secant inside the bracket
        if not min(lo, hi) < b < max(lo, hi):
            b = 0.5 * (lo + hi)
    return best_x, best_s


def minimize_posterior(
    problem: LikelihoodProblem,
    x0: np.ndarray,
    memory: LBFGSMemory,
    *,
    eps_abs: float,
    eps_rel: float,
    max_steps: int,
    chunk: int,
    should_stop: Callable[[], bool],
    callback: Callable[[int, float, float], bool] | None = None,
    iteration_offset: int = 0,
) -> tuple[np.ndarray, int, str, float, float]:
    """Run L-BFGS on ``problem`` from ``x0`` in chunks of ``chunk`` steps.

    Returns ``(x, steps, reason, theta_residual, noise_residual)`` with reason one of
    ``"converged"``, ``"iterations"``, ``"time"``, ``"callback"``, ``"stalled"``,
    ``"numerical"``.  Converged means every gradient component is within
    ``eps_abs + eps_rel * scale`` where ``scale`` is the largest gradient of any
    single part of the objective (the terms that must balance at the optimum).
    """
    x = np.asarray(x0, dtype=np.float64).copy()
    radii = _screen_radii(problem, x, None, None)
    problem.rescreen(x, radii)
    ev = problem.evaluate(x, terms=True)
    if not np.isfinite(ev[0]):
        return x, 0, "numerical", np.inf, np.inf
    noise = slice(problem.sl_eta.stop, problem.size)
    reach = [0.0]  # how far the lowest cut point may move in one step (set per chunk)

    def objective(z: np.ndarray) -> tuple:
        value, grad = problem.evaluate(z)
        return (
            value,
            grad,
            grad,
            z,
        )  # the long form: the line search asks first_step, which sees the point

    def first_step(d: np.ndarray, _g: object, _s: object, point: np.ndarray) -> float:
        # trust regions where the curvature model is poor far from the current point: at most one
        # unit of log-rationality, logit error rate, log noise scale or log gap between cut points
        # per step, and the lowest cut point moving by at most the larger of the mean gap and the
        # spread of the rated rewards (a level with few ratings has little curvature: an unbounded
        # Newton step sent the lowest cut point to -1e4 on a 5x5 test instance, where its ratings
        # could only be explained as random answers; the gap alone froze collapsed cut points in
        # place while the oracle values grew the rewards 100-fold, 8x8 tuning seed 101)
        t = 1.0
        largest = max(
            float(np.abs(d[noise]).max(initial=0.0)),
            float(np.abs(d[problem.sl_eta.start + 1 : problem.sl_eta.stop]).max(initial=0.0)),
        )
        if largest > MAX_NOISE_STEP:
            t = MAX_NOISE_STEP / largest
        if problem.n_eta:
            move = abs(float(d[problem.sl_eta.start]))
            if reach[0] > 0 and move * t > reach[0]:
                t = reach[0] / move
        return t

    steps = 0
    stalls = 0
    pause = 0  # chunks left without a scale step
    k_end = problem.sl_eta.stop

    def residuals(g: np.ndarray) -> tuple[float, float]:
        return float(np.abs(g[:k_end]).max(initial=0.0)), float(np.abs(g[k_end:]).max(initial=0.0))

    while True:
        value, grad, scale = ev[0], ev[1], ev[2]
        tol = eps_abs + eps_rel * max(scale, 1.0)
        r_theta, r_noise = residuals(grad)
        if max(r_theta, r_noise) <= tol:
            return x, steps, "converged", r_theta, r_noise
        if steps >= max_steps:
            return x, steps, "iterations", r_theta, r_noise
        if should_stop():
            return x, steps, "time", r_theta, r_noise
        if pause > 0:
            pause -= 1
        else:
            x_scaled, moved_by = _scale_step(problem, x, value, grad)
            if moved_by != 0.0:
                x = x_scaled
                problem.rescreen(x, _screen_radii(problem, x, None, None))
                ev = problem.evaluate(x, terms=True)
                value, grad, scale = ev[0], ev[1], ev[2]
            if abs(moved_by) < 0.01:
                pause = SCALE_STEP_PAUSE
        model = _MemoryModel(memory, _preconditioner(problem, x))
        if problem.n_eta:
            eta = problem.eta_of(x)
            rated = problem.star @ x[problem.sl_theta]
            reach[0] = max(
                (float(eta[-1]) - float(eta[0])) / max(problem.n_eta - 1, 1), float(np.std(rated))
            )
        out = minimize_quasi_newton(
            objective,
            x,
            model,
            gtol=tol,
            max_iterations=min(chunk, max_steps - steps),
            f0=(value, grad, grad, x),
            should_stop=should_stop,
            first_step=first_step,
        )
        if not (np.all(np.isfinite(out.x)) and np.isfinite(out.fun)):
            return x, steps, "numerical", r_theta, r_noise
        moved = out.iterations > 0
        if moved:  # a new screen around the new point, twice as wide as the chunk moved
            radii = _screen_radii(problem, out.x, x, radii)
            problem.rescreen(out.x, radii)
        x = out.x
        steps += out.iterations
        ev = problem.evaluate(x, terms=True) if moved else ev
        r_theta, r_noise = residuals(ev[1])
        if callback is not None and moved and callback(iteration_offset + steps, r_noise, r_theta):
            return x, steps, "callback", r_theta, r_noise
        if not moved and not out.converged:
            if out.interrupted:
                return x, steps, "time", r_theta, r_noise
            stalls += 1
            if (
                stalls > 1
            ):  # a failed line search clears the memory; a second one in a row is final
                return x, steps, "stalled", r_theta, r_noise
        else:
            stalls = 0
        if out.interrupted and not out.converged:
            return x, steps, "time", r_theta, r_noise


def solve_likelihood(
    mdp: MDP,
    feedback: FeedbackSet,
    settings: SolverSettings,
    *,
    state: SolverState | None = None,
    max_iterations: int | None = None,
    max_seconds: float | None = None,
    callback: Callable[[int, float, float], bool] | None = None,
    problem: LikelihoodProblem | None = None,
) -> SolveResult:
    """MAP reward weights, cut points and operator noise of the probabilistic model.

    The counterpart of :func:`.admm.solve` for ``settings.model == "likelihood"``
    (called through it): same arguments, same result type.  ``iterations`` counts
    quasi-Newton steps; ``dual_residual`` is the stationarity in ``(theta, eta)``,
    ``primal_residual`` in the noise parameters; ``objective`` is the negative log
    posterior; ``conflicts`` are the surprising items (:meth:`LikelihoodProblem.surprises`)
    with their probabilities; ``noise`` the learned :class:`NoiseEstimate` s.  A state
    of the other model (or none) starts cold.  ``problem``: a problem held from an
    earlier call (:class:`LikelihoodSolver`), brought up to date with ``feedback``
    instead of built anew.
    """
    t_start = time.perf_counter()
    deadline = None if max_seconds is None else t_start + max(0.0, float(max_seconds))
    limit = settings.max_iterations if max_iterations is None else int(max_iterations)
    if problem is None:
        problem = LikelihoodProblem(mdp, feedback, settings.l2)
        appended, rebuilt = problem.n_items, False
    else:
        problem.l2 = settings.l2
        appended, rebuilt = problem.sync(feedback)
    problem.n_eval = 0
    setup_seconds = time.perf_counter() - t_start
    warm = state is not None and state.model == "likelihood"
    if warm:
        if state.theta.shape != (mdp.n_features,):
            raise ValueError(
                f"state.theta: expected shape ({mdp.n_features},), got {state.theta.shape}"
            )
        x0 = problem.warm(state.theta, state.eta, state.levels, state.noise)
        memory = state.memory if state.memory is not None else LBFGSMemory(settings.lbfgs_memory)
        if memory.pairs and memory.pairs[0][0].size != problem.size:
            memory = LBFGSMemory(
                settings.lbfgs_memory
            )  # a new source or star level changed the layout
    total_before = state.total_iterations if warm else 0

    def should_stop() -> bool:
        return deadline is not None and time.perf_counter() >= deadline

    def run(start: np.ndarray, mem: LBFGSMemory, budget: int, offset: int) -> tuple:
        return minimize_posterior(
            problem,
            start,
            mem,
            eps_abs=settings.eps_abs,
            eps_rel=settings.eps_rel,
            max_steps=budget,
            chunk=settings.inner_iterations,
            should_stop=should_stop,
            callback=callback,
            iteration_offset=offset,
        )

    warmup_steps = 0
    warmup_items = state.warmup_items if warm else 0
    if not warm:
        memory = LBFGSMemory(settings.lbfgs_memory)
        x0 = problem.cold(memory, should_stop)
    if not warm or problem.n_items >= REWARMUP_GROWTH * max(warmup_items, 1):
        # cold, or the feedback grew by half since the last warm-up: the previous reward can be
        # confidently wrong about many new answers, which the lapse mixture would then call random
        x0, warmup_steps = _without_lapses_first(problem, x0, memory, settings, should_stop, limit)
        warmup_items = problem.n_items
    x, steps, reason, r_theta, r_noise = run(
        x0, memory, limit - warmup_steps, total_before + warmup_steps
    )
    steps += warmup_steps
    iteration_seconds = time.perf_counter() - t_start - setup_seconds
    status = {
        "converged": SolveStatus.CONVERGED,
        "iterations": SolveStatus.ITERATION_LIMIT,
        "callback": SolveStatus.ITERATION_LIMIT,
        "time": SolveStatus.TIME_LIMIT,
        "stalled": SolveStatus.ITERATION_LIMIT,
        "numerical": SolveStatus.NUMERICAL_ERROR,
    }[reason]
    message = _MESSAGES[reason]
    if reason == "numerical":
        x = x0
    value, _, _, terms = problem.evaluate(x, terms=True)
    theta, eta = x[problem.sl_theta].copy(), problem.eta_of(x)
    ids = feedback.ids
    conflicts = tuple(
        Conflict(kind, i, ids[kind][i] if i < len(ids[kind]) else None, float("nan"), p, e)
        for kind, i, p, e in problem.surprises(x, terms)
    )
    noise = tuple(problem.noise_estimates(x))
    new_state = SolverState(
        theta=theta.copy(),
        eta=eta.copy(),
        levels=problem.levels.copy(),
        multipliers={b: np.zeros(0) for b in BLOCKS},
        rho=0.0,
        total_iterations=total_before + steps,
        memory=memory,
        model="likelihood",
        noise=problem.noise_arrays(x),
        warmup_items=warmup_items,
    )
    return SolveResult(
        theta=theta,
        eta=eta,
        levels=problem.levels.copy(),
        multipliers=new_state.multipliers,
        rho=0.0,
        status=status,
        message=message,
        iterations=steps,
        primal_residual=r_noise,
        dual_residual=r_theta,
        objective=float(value),
        penalty=0.0,
        max_violation=problem.violations(theta, eta),
        conflicts=conflicts,
        seconds=time.perf_counter() - t_start,
        warm_start=warm,
        state=new_state,
        n_evaluations=problem.n_eval,
        model="likelihood",
        noise=noise,
        setup_seconds=setup_seconds,
        iteration_seconds=iteration_seconds,
        appended_rows=appended,
        rebuilt=rebuilt,
    )


#: A warm start repeats the trusting warm-up once the feedback has grown by this factor since the last
#: one.  Measured (8x8, 100 preferences then +100): the plain warm start called the new answers that
#: the 100-item reward got wrong random and ended at a negative log posterior of 48 (error rate 0.07),
#: where the cold solve found 20 (0.009).  A factor keeps the warm-ups to one per 50% growth.
REWARMUP_GROWTH = 1.5
#: Error rates during the lapse-free warm-up of a cold solve (logit: about 6e-6).
_LAPSE_FREE_LOGIT = -12.0
#: Oracle noise scale during that warm-up, as a fraction of the oracle values' RMS.
_TRUSTED_ORACLE = 0.05
#: Relative tolerance of that warm-up (it only has to find the basin).
_WARMUP_TOLERANCE = 1e-3


def _without_lapses_first(
    problem: LikelihoodProblem,
    x0: np.ndarray,
    memory: LBFGSMemory,
    settings: SolverSettings,
    should_stop: Callable[[], bool],
    max_steps: int,
) -> tuple[np.ndarray, int]:
    """Solve a cold start first with all feedback trusted, then free the noise.

    The error rates are held at about zero and the oracle noise scales at 5% of the
    values' RMS.  Then every preference and rating pulls on ``theta`` (plain
    Bradley-Terry and ordered logit: convex for fixed rationalities) and the oracle
    values pin its scale, so the reward is found from all the feedback before the
    noise model may explain answers away.  Started with the noise free, the solver can
    settle in a worse local optimum where answers that contradict a poor early reward
    are called random, or the oracle values noisy (8x8 tuning seed 100, 25% flipped
    preferences: error 0.46 against 0.24 on the other seeds; a 5x5 test instance with 8
    exact oracle values: negative log posterior 116 against 88).
    Returns the warm-up's end point (error rates reset to the prior's mode) and its steps
    (at most ``max_steps``: they count against the call's bound, and a bounded call that
    ends inside the warm-up resumes with the full model).
    """
    eps_entries = np.zeros(problem.size, dtype=bool)
    eps_entries[problem.sl_pref.start + 1 : problem.sl_pref.stop : 2] = True
    eps_entries[problem.sl_star.start + 1 : problem.sl_star.stop : 2] = True
    sigma_entries = np.zeros(problem.size, dtype=bool)
    sigma_entries[problem.sl_oracle] = True
    if not (eps_entries.any() or sigma_entries.any()):
        return x0, 0
    saved = problem.fixed.copy()
    x = x0.copy()
    x[eps_entries] = _LAPSE_FREE_LOGIT
    x[sigma_entries] = np.log(_TRUSTED_ORACLE * problem.oracle_floor / ORACLE_FLOOR)
    problem.fixed = saved | eps_entries | sigma_entries
    try:
        x, steps, reason, _, _ = minimize_posterior(
            problem,
            x,
            memory,
            eps_abs=settings.eps_abs,
            eps_rel=max(settings.eps_rel, _WARMUP_TOLERANCE),
            max_steps=max_steps,
            chunk=settings.inner_iterations,
            should_stop=should_stop,
        )
    finally:
        problem.fixed = saved
    if reason == "numerical":
        return x0, 0
    a, b = EPS_PRIOR
    x[eps_entries] = logit((a - 1) / (a + b - 2))
    if (
        sigma_entries.any()
    ):  # from the residuals the warm-up left (the maximum-likelihood noise scale)
        res = problem.oracle @ x[problem.sl_theta] - problem.oracle_values
        g = problem.oracle_group
        mean_sq = np.bincount(g, weights=res * res) / np.maximum(np.bincount(g), 1)
        x[sigma_entries] = 0.5 * np.log(np.maximum(mean_sq, problem.oracle_floor**2))
    memory.clear()  # pairs of another objective
    return x, steps


_MESSAGES = {
    "converged": "converged: the gradient of the negative log posterior is within tolerance",
    "iterations": "iteration limit reached; resume with the returned state",
    "callback": "stopped by the callback; resume with the returned state",
    "time": "time budget used up; resume with the returned state",
    "stalled": "the line search made no progress before the tolerance was met; resume with the returned state",
    "numerical": "non-finite values in the objective; the starting point was kept",
}


class LikelihoodSolver:
    """The probabilistic model as a solver object (:class:`.solvers.Solver`), for callers that solve again and again.

    Parameters
    ----------
    mdp : MDP
    settings : SolverSettings, optional
        Default settings of :meth:`solve`.
    """

    #: The learning model this solver implements (``SolverSettings.model``).
    model = "likelihood"

    def __init__(self, mdp: MDP, settings: SolverSettings | None = None) -> None:
        self.mdp = mdp
        self.settings = settings or SolverSettings(model="likelihood")
        self._problem: LikelihoodProblem | None = None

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
        """One bounded call on ``feedback``; see :func:`solve_likelihood`.

        The problem is kept across calls: a call takes in only the items appended
        since the previous one (:meth:`LikelihoodProblem.sync`), and any state
        continues (the likelihood model's state is complete: ``theta``, the cut
        points, the noise and the quasi-Newton memory).
        """
        settings = settings or self.settings
        self.settings = settings
        with threadpool_limits(limits=1, user_api="blas"):
            if self._problem is None:
                t0 = time.perf_counter()
                self._problem = LikelihoodProblem(self.mdp, feedback, settings.l2)
                built = time.perf_counter() - t0
                result = solve_likelihood(
                    self.mdp,
                    feedback,
                    settings,
                    state=state,
                    max_iterations=max_iterations,
                    max_seconds=max_seconds,
                    callback=callback,
                    problem=self._problem,
                )
                return dataclasses.replace(
                    result,
                    setup_seconds=result.setup_seconds + built,
                    seconds=result.seconds + built,
                    appended_rows=self._problem.n_items,
                    rebuilt=True,
                )
            return solve_likelihood(
                self.mdp,
                feedback,
                settings,
                state=state,
                max_iterations=max_iterations,
                max_seconds=max_seconds,
                callback=callback,
                problem=self._problem,
            )
