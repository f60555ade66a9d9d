"""The likelihood model's curvature: a positive semi-definite Gauss-Newton model, factored once per point.

The optimizer preconditions its quasi-Newton steps with it (:mod:`.optimize`); the
report reuses the last one for the noise intervals (:mod:`.noise`) and the
predictive conflict probabilities (:mod:`.report`).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import scipy.sparse as sp
from scipy.linalg import LinAlgError, cho_factor, cho_solve
from scipy.special import expit, log_expit

from ...maxent import DemonstratedChoices, demonstrated_choices, feature_step_covariance
from .objective import demo_lapse_rates, row_error_rates
from .priors import (
    BAND_PRIOR,
    DEMO_EPS_PRIOR,
    DEMO_LOG_BETA_PRIOR_SD,
    EPS_PRIOR,
    LOG_BETA_PRIOR_SD,
    LOGIT_BOUND,
    log_diff_sigmoid,
)
from .screening import SATURATION, screen_at

if TYPE_CHECKING:
    from .problem import LikelihoodProblem

__all__ = [
    "DEMO_CURVATURE_REUSE",
    "DEMO_WEIGHT_REUSE",
    "MIN_CURVATURE",
    "MODEL_ROWS",
    "Curvature",
    "DemonstrationBlock",
    "curvature",
    "curvature_at_hand",
    "demonstration_weights",
    "gauss_newton",
    "recent_curvature",
]


@dataclass
class Curvature:
    """The curvature model ``M`` at one point, factored (see :func:`curvature`)."""

    x: np.ndarray
    matrix: np.ndarray
    factor: tuple | None
    items: int  # the feedback items it was built over
    l2: float = float("nan")  # the prior precision it holds

    def solve(self, v: np.ndarray) -> np.ndarray:
        """``M^-1 v`` (by its diagonal where ``M`` was numerically indefinite)."""
        if self.factor is None:
            return v / np.maximum(np.diag(self.matrix), 1e-12)
        return cho_solve(self.factor, v, check_finite=False)


def curvature(problem: LikelihoodProblem, x: np.ndarray) -> Curvature:
    """The factored curvature model at ``x``, built once per point.

    The optimizer builds it at the start of every chunk of quasi-Newton steps; the
    report (noise intervals, the predictive conflict probabilities) reuses the last
    one, which is at most one chunk of steps old, instead of building its own
    (each build is a pass over all feedback).  A model at the same point that lacks
    at most :data:`STALE_CURVATURE` of the items is the model there: a warm call after
    a few new items starts where the last one ended, whose stopping test built it.
    """
    last = problem.curvature_model
    if (
        last is not None
        and last.x.shape == x.shape
        and np.array_equal(last.x, x)
        and last.l2 == problem.l2
        and (
            last.items == problem.n_items
            or 0 < problem.n_items - last.items <= STALE_CURVATURE * last.items
        )
    ):
        return last
    m = gauss_newton(problem, x)
    if not np.all(np.isfinite(m)):
        raise FloatingPointError("non-finite curvature model")  # a bug, not a property of the data
    try:
        factor: tuple | None = cho_factor(m, lower=True, check_finite=False)
    except (LinAlgError, ValueError):  # numerically indefinite: fall back to its diagonal
        factor = None
    problem.curvature_model = Curvature(x.copy(), m, factor, problem.n_items, problem.l2)
    return problem.curvature_model


#: Every diagonal entry of the curvature model is at least this fraction of the largest (and of 1).
MIN_CURVATURE = 1e-9

#: An answer whose curvature weights are at most this (below which a screen freezes a row) is left out
#: of the model's products: a confident answer's weight is about ``exp(-|z|)`` (docs/decisions/002).
_NEGLIGIBLE = float(np.exp(-SATURATION))

#: At most this many curved answers of a kind enter the model's products; beyond, an even subsample,
#: each row weighted by how many it stands for (far from an optimum most answers curve; 002).
MODEL_ROWS = 40_000


def _thinned(curved: np.ndarray) -> tuple[np.ndarray, float]:
    """The curved rows the model's products take (see :data:`MODEL_ROWS`) and each one's weight."""
    if curved.size <= MODEL_ROWS:
        return curved, 1.0
    kept = curved[:: -(-curved.size // MODEL_ROWS)]
    return kept, curved.size / kept.size


#: The report (noise intervals, conflict probabilities) reuses a curvature model that lacks at most
#: this fraction of the items.  Measured (20x20, 10,000 preferences, +1 item per call): building it
#: anew took 75% of a warm call (0.15 of 0.20 s) that converged without a step.
STALE_CURVATURE = 0.01


def recent_curvature(problem: LikelihoodProblem, x: np.ndarray) -> Curvature:
    """The last curvature model if it fits the layout of ``x`` and misses at most
    :data:`STALE_CURVATURE` of the items, else a new one at ``x``.

    A warm call after a few new items often converges without a step; its report
    then reuses the model of the previous call, which lacks only those items.
    """
    return curvature_at_hand(problem, x) or curvature(problem, x)


def curvature_at_hand(problem: LikelihoodProblem, x: np.ndarray) -> Curvature | None:
    """The last curvature model if it fits the layout of ``x`` and misses at most
    :data:`STALE_CURVATURE` of the items (wherever it was built), else None."""
    last = problem.curvature_model
    if (
        last is not None
        and last.x.shape == x.shape
        and problem.n_items - last.items <= STALE_CURVATURE * last.items
    ):
        return last
    return None


#: The demonstrations' Fisher block is reused while no demonstrated choice's soft value moved by more
#: than this since it was built (their log-probabilities then moved by at most twice it): a build costs
#: 0.25 s at 32x32 with 50 demonstrations (docs/decisions/001-demonstration-curvature.md).
DEMO_CURVATURE_REUSE = 0.5


#: The Fisher block is reweighted (from the successor features it holds, without a new sweep) when a
#: demonstration's weight (its posterior probability of being the operator's times its source's
#: ``beta^2``) moved by more than this fraction of the largest weight since it was weighted: the block is
#: exact in the weights, and a lapse found or rehabilitated changes it at once.
DEMO_WEIGHT_REUSE = 0.02


def demonstration_weights(problem: LikelihoodProblem, x: np.ndarray) -> np.ndarray:
    """Each trajectory demonstration's posterior probability of being the operator's at ``x``
    (:func:`.objective.demonstration_terms`; from the evaluation at ``x`` when it is at hand)."""
    if not problem.n_trajectory_demos or (
        problem.demo_lapse_cap == 0 and len(problem.demo_sources) < 2
    ):
        return np.ones(problem.n_trajectory_demos)  # (no lapse rate: every one is)
    return 1.0 - problem.evaluate(x, terms=True).terms.demo_lapses()


def _demonstration_block(
    problem: LikelihoodProblem, theta: np.ndarray, weights: np.ndarray
) -> np.ndarray:
    """The demonstrations' Fisher information at ``theta`` with each demonstration's visits weighted by
    ``weights`` (the posterior probabilities that they are the operator's), or the one last built near
    it.

    The block is ``sum_t sum_s e_t(s) Cov_{a ~ pi_t}[F_t(s, a)]`` with ``e_t(s)`` the weighted
    (fractional) counts.  Its successor features are those of every demonstrated pair, whatever its
    weight, so that a change of the weights alone reweights the block without a sweep; both the
    theta it was built at and the weights it holds are its cache key.
    """
    cached = problem.demonstration_block
    if (
        cached is not None
        and cached.demonstrations == problem.n_trajectory_demos
        and cached.choices.value_change(theta - cached.theta) <= DEMO_CURVATURE_REUSE
    ):
        if cached.weights.shape == weights.shape and (
            not weights.size
            or float(np.abs(weights - cached.weights).max())
            <= DEMO_WEIGHT_REUSE * max(1.0, float(cached.weights.max()))
        ):
            return cached.block
        choices = cached.choices
    else:
        choices = demonstrated_choices(problem.mdp, theta, problem.visits)
        cached = None
    counts = _weighted_pair_counts(problem, weights)
    reweighted = dataclasses.replace(choices, counts=counts)
    problem.demonstration_block = DemonstrationBlock(
        theta.copy() if cached is None else cached.theta,
        problem.n_trajectory_demos,
        choices,
        reweighted.fisher(),
        weights.copy(),
    )
    return problem.demonstration_block.block


def _weighted_pair_counts(problem: LikelihoodProblem, weights: np.ndarray) -> np.ndarray:
    """``e_t(s)`` of every demonstrated (step, state) pair, in :func:`demonstrated_choices`' order
    (step by step, states increasing), from the visits weighted per demonstration."""
    horizon, n_s = problem.mdp.horizon, problem.mdp.n_states
    n_a = problem.mdp.n_actions
    pair = problem.demo_flat // n_a  # (t, s) of each step, as t * S + s
    support = np.flatnonzero(problem.visits.sum(axis=2).ravel())
    weighted = np.bincount(pair, weights=weights[problem.demo_owner], minlength=horizon * n_s)
    return weighted[support]


@dataclass
class DemonstrationBlock:
    """The demonstrations' curvature block and what it was built for (reused near it): the theta of
    its successor features and the demonstrations' weights it holds."""

    theta: np.ndarray
    demonstrations: int
    choices: DemonstratedChoices
    block: np.ndarray
    weights: np.ndarray


def _error_rate_curvature(eps: np.ndarray, squares: np.ndarray, firsts: np.ndarray) -> np.ndarray:
    """The answers' curvature in each source's ``logit eps``, where it is positive.

    Per answer, with ``de`` the derivative of its negative log-likelihood in ``u = logit eps``,
    the second derivative is exactly ``de^2 + (1 - 2 eps) de`` (``p`` is linear in ``eps``).
    The Gauss-Newton part ``de^2`` alone misses the larger part for consistent answers: each
    rational answer has ``de ~ eps / 2`` and so ``de^2 ~ eps^2 / 4``, where its curvature is
    ``~ eps / 2``.  Measured (16x16, 2,500 + 2,500 items, tuning seed 100, after +1%): 0.015
    against an exact 1.01, so that warm steps overshot in the error rate and backtracked; a
    warm re-solve took 177 evaluations with the squares alone, 74 with this.  Where answers
    called random make the exact sum smaller than the squares (the lapse mixture is not convex
    there), the squares are kept: the model stays positive definite.
    """
    return squares + np.maximum((1.0 - 2.0 * eps) * firsts, 0.0)


def _demonstration_noise_curvature(problem: LikelihoodProblem, x: np.ndarray) -> np.ndarray:
    """The curvature of each demonstrating source's ``(log beta, logit eps)``, interleaved.

    The lapse rates as the answers' (:func:`_error_rate_curvature`, from each demonstration's score
    in ``logit eps``); the rationalities by the Gauss-Newton sum of the demonstrations' squared
    scores in ``log beta``, each weighted by its posterior probability of being the operator's; plus
    the priors.
    """
    terms = problem.evaluate(x, terms=True).terms
    q = x[problem.sl_demo].reshape(-1, 2)
    beta = np.exp(q[:, 0])
    eps, eps_slope = demo_lapse_rates(problem, x)
    g = problem.demo_group
    log_l = terms.demo_log_likelihood
    with np.errstate(divide="ignore"):
        log_p = np.logaddexp(np.log(eps)[g] + problem.demo_uniform, np.log1p(-eps)[g] + log_l)
    with np.errstate(over="ignore", invalid="ignore"):  # (no lapse rate: no slope)
        de = np.where(
            eps[g] > 0,
            (np.exp(log_l - log_p) - np.exp(problem.demo_uniform - log_p)) * eps_slope[g],
            0.0,
        )
    squares = np.bincount(g, weights=de * de, minlength=eps.size)
    firsts = np.bincount(g, weights=de, minlength=eps.size)
    a_d, b_d = DEMO_EPS_PRIOR
    out = np.zeros_like(q)
    db = beta[g] * terms.demo_beta_slope
    out[:, 0] = (
        np.bincount(g, weights=(1.0 - terms.demo_lapses()) * db * db, minlength=eps.size)
        + 1.0 / DEMO_LOG_BETA_PRIOR_SD**2
    )
    e = expit(np.clip(q[:, 1], -LOGIT_BOUND, LOGIT_BOUND))  # (the prior is on it)
    out[:, 1] = _error_rate_curvature(eps, squares, firsts) + (a_d + b_d - 2) * e * (1 - e) + 1e-6
    return out.ravel()


def gauss_newton(problem: LikelihoodProblem, x: np.ndarray) -> np.ndarray:
    """A positive semi-definite curvature model of the feedback and prior terms at ``x``.

    ``sum_i J_i^T C_i J_i`` over the items, where ``J_i`` is the Jacobian of an
    item's linear predictors (``z`` of a preference; ``a, b`` of a star rating;
    ``r`` of an oracle value) in *all* variables, including the rationality, and
    ``C_i`` the curvature of its negative log-likelihood in them: exact for the
    ordered logit and the Gaussian, ``w sigma(z) sigma(-z)`` for a preference
    (``w`` the posterior probability of a rational answer: the EM surrogate, which
    stays positive where the lapse mixture is not convex).  Error rates get their
    exact curvature where it is positive (:func:`_error_rate_curvature`), oracle noise
    scales their Gauss-Newton one.  Because it holds
    the ``theta``-``beta`` cross terms, the direction in which ``theta`` grows while
    ``beta`` shrinks (the products unchanged) is left to the priors and the
    demonstrations, which is where it belongs.  The demonstrations' curvature
    enters as its per-step covariance :func:`~feedback_irl_ros.core.maxent.feature_step_covariance`; the
    L-BFGS pairs learn the covariances between steps.  Inside a screen's ball only its working rows carry
    curvature in ``theta`` (a frozen row's is below ``exp(-35)``); the frozen rows
    keep theirs in the error rates.

    Returns
    -------
    (n, n) ndarray
    """
    k, n = problem.n_features, problem.size
    theta = x[problem.sl_theta]
    mats: list = []
    star_blocks: list = []
    diag = np.zeros(n)
    diag[:k] = problem.l2
    demo_block = None
    weights = demonstration_weights(problem, x)
    if problem.n_trajectory_demos and not problem.rough_demonstrations:
        # the demonstrated choices' Fisher, each demonstration's visits weighted by its posterior and
        # its source's beta^2 (exact for beta = 1; a tempered source's policy covariance is the
        # max-ent policy's to first order)
        beta = np.exp(x[problem.sl_demo][0::2])[problem.demo_group]
        demo_block = _demonstration_block(problem, theta, weights * beta * beta)
    rough = problem.n_count_demos + (float(weights.sum()) if problem.rough_demonstrations else 0.0)
    if rough:  # the dual's curvature, without its cross-step terms
        rough_block = rough * feature_step_covariance(problem.mdp, theta)
        demo_block = rough_block if demo_block is None else demo_block + rough_block
    if demo_block is not None:
        diag[:k] += 1e-6
    a_log, a_eps = EPS_PRIOR
    screen = screen_at(problem, x)
    pref = problem.pref if screen is None else screen.pref
    rows_pref = pref.shape[0]
    if problem.pref.shape[0]:
        q = x[problem.sl_pref].reshape(-1, 2)
        beta, eps = np.exp(q[:, 0]), expit(np.clip(q[:, 1], -LOGIT_BOUND, LOGIT_BOUND))
        # per source: the sum of de^2 and the sum of de (de: an answer's score in logit eps)
        pref_rates = np.zeros((2, q.shape[0]))
        if screen is not None:  # the frozen rows, by their counts: de of the saturated limits
            e = eps
            de_r, de_l = 0.5 / (1 - e / 2) * e * (1 - e), -(1 - e)
            n_r, n_l = screen.pref_frozen[:, 0], screen.pref_frozen[:, 1]
            pref_rates += [n_r * de_r**2 + n_l * de_l**2, n_r * de_r + n_l * de_l]
    if rows_pref:
        g = problem.pref_group if screen is None else problem.pref_group[screen.pref_rows]
        z = beta[g] * (pref @ theta)
        eps_r = row_error_rates(
            problem, "preference", None if screen is None else screen.pref_rows, eps, g
        )
        log_rational = np.log1p(-eps_r) + log_expit(z)
        with np.errstate(divide="ignore"):  # trusted: no lapse term
            log_p = np.logaddexp(np.log(eps_r / 2.0), log_rational)
        w = np.exp(log_rational - log_p)
        c = w * expit(z) * expit(-z)
        curved, weight = _thinned(np.flatnonzero(c > _NEGLIGIBLE))  # (see _NEGLIGIBLE)
        jac = sp.hstack(
            [
                sp.diags(beta[g[curved]]) @ pref[curved],
                sp.csr_matrix(
                    (
                        z[curved],
                        (np.arange(curved.size), problem.sl_pref.start - k + 2 * g[curved]),
                    ),
                    shape=(curved.size, n - k),
                ),
            ],
            format="csr",
        )
        mats.append(jac.T @ sp.diags(weight * c[curved]) @ jac)
        lapsing = eps_r > 0  # only these rows have a lapse term (a trusted row's p may underflow)
        de = np.zeros_like(z)
        de[lapsing] = (
            (expit(z[lapsing]) - 0.5)
            / np.exp(log_p[lapsing])
            * eps_r[lapsing]
            * (1 - eps_r[lapsing])
        )
        pref_rates += [
            np.bincount(g, weights=de * de, minlength=q.shape[0]),
            np.bincount(g, weights=de, minlength=q.shape[0]),
        ]
    if problem.pref.shape[0]:
        diag[problem.sl_pref.start + 1 : problem.sl_pref.stop : 2] += _error_rate_curvature(
            eps, *pref_rates
        )
    star = problem.star if screen is None else screen.star
    rows_star = star.shape[0]
    star_rates = np.zeros((2, (problem.sl_star.stop - problem.sl_star.start) // 2))
    if problem.star.shape[0] and problem.n_eta and screen is not None:
        q = x[problem.sl_star].reshape(-1, 2)
        e = expit(np.clip(q[:, 1], -LOGIT_BOUND, LOGIT_BOUND))
        inside = e / problem.n_levels + 1 - e
        de_i, de_o = -(1.0 / problem.n_levels - 1.0) / inside * e * (1 - e), -(1 - e)
        n_i, n_o = screen.star_frozen[:, 0], screen.star_frozen[:, 1]
        star_rates += [n_i * de_i**2 + n_o * de_o**2, n_i * de_i + n_o * de_o]
    if rows_star and problem.n_eta:
        eta = problem.eta_of(x)
        q = x[problem.sl_star].reshape(-1, 2)
        beta, eps = np.exp(q[:, 0]), expit(np.clip(q[:, 1], -LOGIT_BOUND, LOGIT_BOUND))
        g = problem.star_group if screen is None else problem.star_group[screen.star_rows]
        level = problem.star_level if screen is None else problem.star_level[screen.star_rows]
        bg = beta[g]
        r = star @ theta
        cuts = np.concatenate([[-np.inf], eta, [np.inf]])
        a = bg * (cuts[level + 1] - r)
        b = bg * (cuts[level] - r)
        fa, fb = np.isfinite(a), np.isfinite(b)
        a0, b0 = np.where(fa, a, 0.0), np.where(fb, b, 0.0)
        sa, sb = expit(a0), expit(b0)
        log_q = log_diff_sigmoid(a, b)
        eps_r = row_error_rates(
            problem, "star_rating", None if screen is None else screen.star_rows, eps, g
        )
        with np.errstate(divide="ignore"):  # trusted: no lapse term
            log_p = np.logaddexp(np.log(eps_r / problem.n_levels), np.log1p(-eps_r) + log_q)
        # the Hessian of -log(sigmoid(a) - sigmoid(b)) in (a, b) (convex: a log-concave interval
        # probability) times w = (1 - eps) q / p; every ratio in logs, as q underflows far from the level
        log_w = np.log1p(-eps_r) + log_q - log_p
        with np.errstate(over="ignore", invalid="ignore", under="ignore"):
            ra = np.where(
                fa, np.exp(log_expit(a0) + log_expit(-a0) - log_q), 0.0
            )  # sigmoid'(a) / q
            rb = np.where(fb, np.exp(log_expit(b0) + log_expit(-b0) - log_q), 0.0)
            w = np.exp(log_w)
            wa = np.where(fa, np.exp(log_w + log_expit(a0) + log_expit(-a0) - log_q), 0.0)  # w ra
            wb = np.where(fb, np.exp(log_w + log_expit(b0) + log_expit(-b0) - log_q), 0.0)
            haa = np.nan_to_num(-wa * (1 - 2 * sa) + wa * ra)
            hbb = np.nan_to_num(wb * (1 - 2 * sb) + wb * rb)
            hab = np.nan_to_num(-wa * rb)
        curved, weight = _thinned(
            np.flatnonzero(
                np.maximum(np.maximum(np.abs(haa), np.abs(hbb)), np.abs(hab)) > _NEGLIGIBLE
            )
        )
        fa, fb, a, b, bg, level = (
            fa[curved],
            fb[curved],
            a[curved],
            b[curved],
            bg[curved],
            level[curved],
        )
        haa, hbb, hab = weight * haa[curved], weight * hbb[curved], weight * hab[curved]
        idx = np.arange(curved.size)
        eta_cols = problem.sl_eta.start - k
        beta_cols = problem.sl_star.start - k + 2 * g[curved]
        extra_a = sp.csr_matrix(
            (
                np.concatenate([np.where(fa, bg, 0.0), np.where(fa, a, 0.0)]),
                (
                    np.concatenate([idx, idx]),
                    np.concatenate([eta_cols + np.minimum(level, problem.n_eta - 1), beta_cols]),
                ),
            ),
            shape=(curved.size, n - k),
        )
        extra_b = sp.csr_matrix(
            (
                np.concatenate([np.where(fb, bg, 0.0), np.where(fb, b, 0.0)]),
                (
                    np.concatenate([idx, idx]),
                    np.concatenate([eta_cols + np.maximum(level - 1, 0), beta_cols]),
                ),
            ),
            shape=(curved.size, n - k),
        )
        # J^T H J over the rows' (a, b) with H = [[haa, hab], [hab, hbb]] (zero where an edge is
        # infinite), by blocks: both edges move with theta as -beta phi, so the theta-theta block is a
        # single product with the rated segments (one where the stacked Jacobians took four: 126 ->
        # 104 ms per model, 32x32, 10,000 + 10,000 items, tuning seed 100)
        star_blocks.append(
            (star[curved], bg * bg * (haa + hbb + 2.0 * hab), bg, extra_a, extra_b, haa, hab, hbb)
        )
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            de = np.where(
                eps_r > 0,
                -(1.0 / problem.n_levels - np.exp(log_q)) / np.exp(log_p) * eps_r * (1 - eps_r),
                0.0,
            )
        star_rates += [
            np.bincount(g, weights=de * de, minlength=q.shape[0]),
            np.bincount(g, weights=de, minlength=q.shape[0]),
        ]
    if problem.star.shape[0] and problem.n_eta:
        e = expit(np.clip(x[problem.sl_star][1::2], -LOGIT_BOUND, LOGIT_BOUND))
        diag[problem.sl_star.start + 1 : problem.sl_star.stop : 2] += _error_rate_curvature(
            e, *star_rates
        )
    if problem.oracle.shape[0]:
        inv_var = np.exp(-2.0 * x[problem.sl_oracle])
        g = problem.oracle_group
        jo = sp.hstack(
            [problem.oracle, sp.csr_matrix((problem.oracle.shape[0], n - k))], format="csr"
        )
        mats.append(jo.T @ sp.diags(inv_var[g]) @ jo)
        res = problem.oracle @ theta - problem.oracle_values
        sq = np.bincount(g, weights=res * res, minlength=inv_var.size)
        diag[problem.sl_oracle] += 2.0 * (sq + problem.oracle_floor**2) * inv_var
    for sl in (problem.sl_pref, problem.sl_star):
        if sl.stop > sl.start:
            eps = expit(np.clip(x[sl][1::2], -LOGIT_BOUND, LOGIT_BOUND))
            diag[sl.start : sl.stop : 2] += 1.0 / LOG_BETA_PRIOR_SD**2
            diag[sl.start + 1 : sl.stop : 2] += (a_log + a_eps - 2) * eps * (1 - eps) + 1e-6
    if problem.sl_demo.stop > problem.sl_demo.start and not problem.fixed[problem.sl_demo].all():
        diag[problem.sl_demo] += _demonstration_noise_curvature(problem, x)
    out = np.zeros((n, n))
    for m in mats:
        out += m.toarray()
    for rows, w_tt, bg, ea, eb, haa, hab, hbb in star_blocks:
        out[:k, :k] += (rows.T @ sp.diags(w_tt) @ rows).toarray()
        # each row's (H J) in the extra columns, summed over its two edges
        mixed = sp.diags(haa + hab) @ ea + sp.diags(hab + hbb) @ eb
        tx = (rows.T @ (sp.diags(-bg) @ mixed)).toarray()
        out[:k, k:] += tx
        out[k:, :k] += tx.T
        xx = ea.T @ sp.diags(haa) @ ea + eb.T @ sp.diags(hbb) @ eb
        ab = ea.T @ sp.diags(hab) @ eb
        out[k:, k:] += (xx + ab + ab.T).toarray()
    if demo_block is not None:
        out[:k, :k] += demo_block
    if problem.n_eta:  # built in eta; the variables are (eta_0, log gaps): J^T M J (Gauss-Newton)
        jac = problem.eta_jacobian(x)
        sl = problem.sl_eta
        out[:, sl] = out[:, sl] @ jac
        out[sl, :] = jac.T @ out[sl, :]
        diag[sl.start + 1 : sl.stop] += (
            1.0 / BAND_PRIOR[1] ** 2
        )  # the band-width prior (its log-gap part)
    out[np.diag_indices(n)] += diag
    if problem.fixed.any():
        out[problem.fixed, :] = 0.0
        out[:, problem.fixed] = 0.0
        out[problem.fixed, problem.fixed] = 1.0
    # a variable that no term curves (a cut point whose few ratings are all called random) gets a sliver
    # of curvature, so that the model stays positive definite and its Cholesky factor is used: at an
    # exact zero the factorization failed or kept a pivot of 1e-16, and the steps crawled (4x4 grid, two
    # items of each kind: 2,000 steps without converging, against 164 with the floor)
    diagonal = np.diag(out)
    out[np.diag_indices(n)] = np.maximum(diagonal, MIN_CURVATURE * max(1.0, float(diagonal.max())))
    return out
