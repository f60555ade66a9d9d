"""The negative log posterior of the likelihood model and its gradient, in one pass over the feedback.

One term per item (see :mod:`feedback_irl_ros.core.solvers.likelihood`); inside a
screen's ball (:mod:`.screening`) the working rows are evaluated and the frozen
rows enter by their counts per source.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal, NamedTuple, overload

import numpy as np
from scipy.special import expit, log_expit

from ...maxent import demonstration_log_likelihoods, demonstration_nll, maxent_dual
from .priors import (
    BAND_PRIOR,
    DEMO_EPS_PRIOR,
    DEMO_LOG_BETA_PRIOR_SD,
    EPS_PRIOR,
    LOG_BETA_PRIOR_SD,
    LOGIT_BOUND,
    log_diff_sigmoid,
)
from .screening import screen_at

if TYPE_CHECKING:
    from .problem import LikelihoodProblem

__all__ = [
    "Evaluation",
    "Terms",
    "TermsEvaluation",
    "demo_lapse_rates",
    "demonstration_terms",
    "evaluate",
    "lapse_posteriors",
    "row_error_rates",
    "shared_posteriors",
    "source_log_marginals",
    "source_shared_at",
]


@dataclass
class Terms:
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
    #: Per trajectory demonstration: its log-likelihood under the max-ent policy and the posterior
    #: probability that it is a lapse (a uniform-policy walk), empty without a demonstration mixture.
    demo_log_likelihood: np.ndarray | None = None
    lapse_demo: np.ndarray | None = None
    #: ``d l_i / d beta`` of every trajectory demonstration (its source's rationality).
    demo_beta_slope: np.ndarray | None = None

    def demo_lapses(self) -> np.ndarray:
        """:attr:`lapse_demo`, of a problem whose demonstrations may lapse.

        Raises
        ------
        ValueError
            The problem has no demonstration mixture (no trajectories, or no lapse rate).
        """
        if self.lapse_demo is None:
            raise ValueError("lapse_demo: this evaluation has no demonstration mixture")
        return self.lapse_demo


class Evaluation(NamedTuple):
    """The negative log posterior at a point and its gradient (what a line search needs)."""

    value: float
    gradient: np.ndarray


class TermsEvaluation(NamedTuple):
    """An :class:`Evaluation` with what the stopping test and the report also need.

    Attributes
    ----------
    value : float
    gradient : ndarray
    scale : float
        The magnitude of the terms whose gradients balance at the optimum (for relative
        tolerances, as OSQP scales them).
    terms : Terms
        The per-item quantities.
    """

    value: float
    gradient: np.ndarray
    scale: float
    terms: Terms


def row_error_rates(
    problem: LikelihoodProblem, kind: str, rows: np.ndarray | None, eps: np.ndarray, g: np.ndarray
) -> np.ndarray:
    """Each evaluated row's error rate: its source's, or zero for a trusted answer.

    ``rows``: the evaluated rows of ``kind`` (None: every row).  (See
    :attr:`~.problem.LikelihoodProblem.trusted`.)
    """
    if problem.trusted is None:
        return eps[g]
    mask = problem.trusted[kind]
    return np.where(mask if rows is None else mask[rows], 0.0, eps[g])


#: Rows per block of :func:`abs_rmatvec`.
ABS_BLOCK_ROWS = 65_536


def abs_rmatvec(rows, weights: np.ndarray) -> np.ndarray:
    """``|rows|^T weights``, a block of rows at a time.

    ``abs(rows)`` of all rows at once copies the matrix (at 1,000,000 preferences of 20
    steps, 0.3 GB beside the rows, in every evaluation that reports its terms).
    """
    n = rows.shape[0]
    if n <= ABS_BLOCK_ROWS:
        return abs(rows).T @ weights
    out = np.zeros(rows.shape[1])
    for lo in range(0, n, ABS_BLOCK_ROWS):
        hi = min(n, lo + ABS_BLOCK_ROWS)
        out += abs(rows[lo:hi]).T @ weights[lo:hi]
    return out


@overload
def evaluate(
    problem: LikelihoodProblem, x: np.ndarray, *, terms: Literal[False] = ...
) -> Evaluation: ...


@overload
def evaluate(
    problem: LikelihoodProblem, x: np.ndarray, *, terms: Literal[True]
) -> TermsEvaluation: ...


@overload
def evaluate(
    problem: LikelihoodProblem, x: np.ndarray, *, terms: bool
) -> Evaluation | TermsEvaluation: ...


def evaluate(
    problem: LikelihoodProblem, x: np.ndarray, *, terms: bool = False
) -> Evaluation | TermsEvaluation:
    """Value and gradient of the negative log posterior at ``x``.

    Returns an :class:`Evaluation`, or with ``terms=True`` a :class:`TermsEvaluation`,
    whose ``scale`` is the magnitude of the terms whose gradients balance at the optimum:
    the demonstrations' observed feature counts, and per feature the summed absolute
    gradient contributions of the items of each kind.  Cut points that are not
    increasing cannot occur (:meth:`.LikelihoodProblem.eta_of`).
    """
    problem.n_eval += 1
    k = problem.n_features
    theta = x[problem.sl_theta]
    grad = np.zeros(problem.size)
    value = 0.0
    scale = 0.0
    lapse_demo = log_likelihood = slopes = None
    if problem.n_trajectory_demos:
        v, g, log_likelihood, lapse_demo, slopes = demonstration_terms(problem, x)
        value += v
        grad[:k] += g[:k]
        grad[problem.sl_demo] = g[problem.sl_demo]
    if problem.n_count_demos:
        v, g = maxent_dual(problem.mdp, theta, problem.count_phi_hat)
        value += problem.n_count_demos * v
        grad[:k] += problem.n_count_demos * g
    value += 0.5 * problem.l2 * float(theta @ theta)
    grad[:k] += problem.l2 * theta
    if terms:  # the magnitudes of the terms that balance at the optimum (relative tolerances)
        scale = max(problem.demo_scale, problem.l2 * float(np.abs(theta).max(initial=0.0)))
    empty = np.zeros(0)
    out = Terms(empty, empty, empty, empty, empty)
    out.demo_log_likelihood, out.lapse_demo = log_likelihood, lapse_demo
    out.demo_beta_slope = slopes
    a_log, a_eps = EPS_PRIOR
    screen = screen_at(problem, x)
    # ---- preferences (a screen's working rows, and its frozen rows by their counts)
    if problem.pref.shape[0]:
        q = x[problem.sl_pref].reshape(-1, 2)
        log_beta, eps_logit = q[:, 0], np.clip(q[:, 1], -LOGIT_BOUND, LOGIT_BOUND)
        beta, eps = np.exp(log_beta), expit(eps_logit)
        rows_p = problem.pref if screen is None else screen.pref
        g_all = problem.pref_group if screen is None else problem.pref_group[screen.pref_rows]
        n_p = rows_p.shape[0]
        gq = np.zeros_like(q)
        scale_p = np.zeros(k)
        p = np.empty(n_p) if terms else empty
        w_all = np.empty(n_p) if terms else empty
        # in blocks of rows: a pass over 1,000,000 rows at once held a score of temporaries of
        # their size at the same time (0.2 GB)
        for lo in range(0, max(n_p, 1), ABS_BLOCK_ROWS):
            hi = min(n_p, lo + ABS_BLOCK_ROWS)
            if hi <= lo:
                break
            block = rows_p if (lo, hi) == (0, n_p) else rows_p[lo:hi]
            g = g_all[lo:hi]
            margin = block @ theta
            z = beta[g] * margin
            index = None if screen is None else screen.pref_rows[lo:hi]
            if screen is None and problem.trusted is not None:
                index = np.arange(lo, hi)
            eps_r = row_error_rates(problem, "preference", index, eps, g)
            log_rational = np.log1p(-eps_r) + log_expit(z)
            with np.errstate(divide="ignore"):  # trusted: log(0), no lapse term
                log_p = np.logaddexp(np.log(eps_r / 2.0), log_rational)
            w = np.exp(log_rational - log_p)  # posterior probability of a rational answer
            value -= float(log_p.sum())
            dz = -w * expit(-z)  # d(-log p)/dz
            grad[:k] += block.T @ (dz * beta[g])
            if terms:
                scale_p += abs(block).T @ np.abs(dz * beta[g])
            gq[:, 0] += np.bincount(g, weights=dz * z, minlength=q.shape[0])
            p_blk = np.exp(log_p)
            # d(-log p)/d eps, only where there is a lapse term (a trusted row's p may underflow)
            de = np.divide(expit(z) - 0.5, p_blk, out=np.zeros_like(p_blk), where=eps_r > 0)
            gq[:, 1] += np.bincount(g, weights=de, minlength=q.shape[0])
            if terms:
                p[lo:hi], w_all[lo:hi] = p_blk, w
        if terms:
            scale = max(scale, float(scale_p.max(initial=0.0)))
        w = w_all
        if screen is not None:  # frozen: log(1 - eps/2) rational, log(eps/2) lapsed
            n_r, n_l = screen.pref_frozen[:, 0], screen.pref_frozen[:, 1]
            value -= float(np.sum(n_r * np.log1p(-eps / 2.0) + n_l * np.log(eps / 2.0)))
            gq[:, 1] += n_r * 0.5 / (1.0 - eps / 2.0) - n_l / eps
        gq[:, 1] *= eps * (1 - eps)
        grad[problem.sl_pref] = gq.ravel()
        if terms:
            out.p_pref, out.lapse_pref = p, 1.0 - w
            if screen is not None:
                out.pref_rows, out.pref_lapsed = screen.pref_rows, screen.pref_lapsed
    # ---- star ratings
    if problem.star.shape[0] and problem.n_eta:
        eta = problem.eta_of(x)
        q = x[problem.sl_star].reshape(-1, 2)
        log_beta, eps_logit = q[:, 0], np.clip(q[:, 1], -LOGIT_BOUND, LOGIT_BOUND)
        beta, eps = np.exp(log_beta), expit(eps_logit)
        rows_s = problem.star if screen is None else screen.star
        g = problem.star_group if screen is None else problem.star_group[screen.star_rows]
        level = problem.star_level if screen is None else problem.star_level[screen.star_rows]
        n_lv = float(problem.n_levels)
        r = rows_s @ theta
        cuts = np.concatenate([[-np.inf], eta, [np.inf]])
        bg = beta[g]
        a = bg * (cuts[level + 1] - r)
        b = bg * (cuts[level] - r)
        log_q = log_diff_sigmoid(a, b)
        eps_r = row_error_rates(
            problem, "star_rating", None if screen is None else screen.star_rows, eps, g
        )
        log_rational = np.log1p(-eps_r) + log_q
        with np.errstate(divide="ignore"):  # trusted: log(0), no lapse term
            log_p = np.logaddexp(np.log(eps_r / n_lv), log_rational)
        w = np.exp(log_rational - log_p)
        value -= float(log_p.sum())
        # d(-log p)/da = -(1 - eps) sigmoid'(a) / p, in logs (q underflows for answers far from their level)
        lead = np.log1p(-eps_r) - log_p
        with np.errstate(over="ignore", invalid="ignore"):
            ga = np.where(np.isfinite(a), -np.exp(lead + log_expit(a) + log_expit(-a)), 0.0)
            gb = np.where(np.isfinite(b), np.exp(lead + log_expit(b) + log_expit(-b)), 0.0)
        weight = -(ga + gb) * bg
        grad[:k] += rows_s.T @ weight
        if terms:
            scale = max(scale, float(abs_rmatvec(rows_s, np.abs(weight)).max(initial=0.0)))
        ge = np.bincount(level + 1, weights=ga * bg, minlength=problem.n_levels + 1) + np.bincount(
            level, weights=gb * bg, minlength=problem.n_levels + 1
        )
        grad[problem.sl_eta] = problem.eta_jacobian(x).T @ ge[1:-1]  # to (eta_0, log gaps)
        if problem.n_eta > 1:  # the band-width prior (see BAND_PRIOR)
            dev = (
                x[problem.sl_eta.start + 1 : problem.sl_eta.stop]
                + float(log_beta.mean())
                - BAND_PRIOR[0]
            )
            value += float(0.5 * np.sum((dev / BAND_PRIOR[1]) ** 2))
            grad[problem.sl_eta.start + 1 : problem.sl_eta.stop] += dev / BAND_PRIOR[1] ** 2
            band_grad = float(dev.sum()) / BAND_PRIOR[1] ** 2 / q.shape[0]
        gq = np.zeros_like(q)
        with np.errstate(invalid="ignore"):
            dlb = np.where(np.isfinite(a), ga * a, 0.0) + np.where(np.isfinite(b), gb * b, 0.0)
        gq[:, 0] = np.bincount(g, weights=dlb, minlength=q.shape[0])
        p = np.exp(log_p)
        with np.errstate(divide="ignore", invalid="ignore"):
            de = np.where(eps_r > 0, -(1.0 / n_lv - np.exp(log_q)) / p, 0.0)
        gq[:, 1] = np.bincount(g, weights=de, minlength=q.shape[0])
        if screen is not None:  # frozen: log(eps/L + 1 - eps) inside the band, log(eps/L) outside
            n_i, n_o = screen.star_frozen[:, 0], screen.star_frozen[:, 1]
            inside = eps / n_lv + 1.0 - eps
            value -= float(np.sum(n_i * np.log(inside) + n_o * np.log(eps / n_lv)))
            gq[:, 1] += -n_i * (1.0 / n_lv - 1.0) / inside - n_o / eps
        gq[:, 1] *= eps * (1 - eps)
        if problem.n_eta > 1:
            gq[:, 0] += band_grad
        grad[problem.sl_star] = gq.ravel()
        if terms:
            out.p_star, out.lapse_star = p, 1.0 - w
            if screen is not None:
                out.star_rows, out.star_lapsed = screen.star_rows, screen.star_lapsed
    # ---- oracle values
    if problem.oracle.shape[0]:
        log_sigma = x[problem.sl_oracle]
        g = problem.oracle_group
        inv_var = np.exp(-2.0 * log_sigma)
        res = problem.oracle @ theta - problem.oracle_values
        value += float(0.5 * (res * res * inv_var[g]).sum() + log_sigma[g].sum())
        grad[:k] += problem.oracle.T @ (res * inv_var[g])
        if terms:
            scale = max(
                scale, float((abs(problem.oracle).T @ np.abs(res * inv_var[g])).max(initial=0.0))
            )
        sq = np.bincount(g, weights=res * res, minlength=log_sigma.size)
        n = np.bincount(g, minlength=log_sigma.size)
        # the floor: one pseudo-residual of size ORACLE_FLOOR * rms per source
        floor2 = problem.oracle_floor**2
        value += float(0.5 * floor2 * inv_var.sum() + log_sigma.sum())
        grad[problem.sl_oracle] = -(sq + floor2) * inv_var + n + 1.0
        if terms:
            out.res_oracle = res
    # ---- noise priors
    for sl in (problem.sl_pref, problem.sl_star):
        if sl.stop > sl.start:
            q = x[sl].reshape(-1, 2)
            value += float(0.5 * np.sum((q[:, 0] / LOG_BETA_PRIOR_SD) ** 2))
            eps = expit(np.clip(q[:, 1], -LOGIT_BOUND, LOGIT_BOUND))
            value -= float(np.sum((a_log - 1) * np.log(eps) + (a_eps - 1) * np.log1p(-eps)))
            gq = grad[sl].reshape(-1, 2)
            gq[:, 0] += q[:, 0] / LOG_BETA_PRIOR_SD**2
            gq[:, 1] -= (a_log - 1) * (1 - eps) - (a_eps - 1) * eps
            grad[sl] = gq.ravel()
    if problem.sl_demo.stop > problem.sl_demo.start:
        q = x[problem.sl_demo].reshape(-1, 2)
        gq = grad[problem.sl_demo].reshape(-1, 2)
        value += float(0.5 * np.sum((q[:, 0] / DEMO_LOG_BETA_PRIOR_SD) ** 2))
        gq[:, 0] += q[:, 0] / DEMO_LOG_BETA_PRIOR_SD**2
        if problem.demo_lapse_cap > 0:  # (else the lapse rates are held: no prior to add)
            a_d, b_d = DEMO_EPS_PRIOR
            eps = expit(np.clip(q[:, 1], -LOGIT_BOUND, LOGIT_BOUND))
            value -= float(np.sum((a_d - 1) * np.log(eps) + (b_d - 1) * np.log1p(-eps)))
            gq[:, 1] -= (a_d - 1) * (1 - eps) - (b_d - 1) * eps
        grad[problem.sl_demo] = gq.ravel()
    grad[problem.fixed] = 0.0
    if not np.isfinite(value):
        value = np.inf
    if terms:
        return TermsEvaluation(value, grad, scale, out)
    return Evaluation(value, grad)


def demo_lapse_rates(problem: LikelihoodProblem, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each demonstrating source's lapse rate ``eps_g = cap(N) expit(u_g)`` and ``d eps_g / d u_g``.

    ``u_g`` is the source's ``logit`` entry of ``x`` and ``cap(N) = max(0, 1 - DEMO_TRUSTED / N)``
    (:data:`~.priors.DEMO_TRUSTED`, ``N`` the trajectory demonstrations): the prior's support grows
    with the number of demonstrations (:meth:`.LikelihoodProblem.demo_lapse_cap`).
    """
    cap = problem.demo_lapse_cap
    e = expit(np.clip(x[problem.sl_demo][1::2], -LOGIT_BOUND, LOGIT_BOUND))
    return cap * e, cap * e * (1.0 - e)


def demonstration_terms(
    problem: LikelihoodProblem, x: np.ndarray
) -> tuple[float, np.ndarray, np.ndarray | None, np.ndarray, np.ndarray | None]:
    """The trajectory demonstrations' negative log-likelihood under the lapse mixture, and its gradient.

    Each demonstration ``i`` of source ``g`` is the operator's (the causal max-ent likelihood
    ``exp l_i(theta)``) or, with probability ``eps_g``, a lapse: a uniform-policy walk, of likelihood
    ``exp u_i = A^-n_i`` over its ``n_i`` steps, which says nothing about ``theta``::

        p_i = (1 - eps_g) exp l_i(theta, beta_g) + eps_g exp u_i

    where ``l_i`` is Boltzmann-rational in the soft values of ``theta`` with the source's rationality
    ``beta_g`` (1: the max-ent policy; the first source's is fixed at 1 and sets the scale of
    ``theta``): a novice's station is less rational, and explained by a smaller ``beta_g`` rather
    than by a smaller ``theta`` for every source.

    The lapse rate's prior support grows with the number of demonstrations (:func:`demo_lapse_rates`):
    with at most :data:`~.priors.DEMO_TRUSTED` of them every demonstration is the operator's.  With
    few demonstrations the plug-in mixture would weigh a clean demonstration against a reward that
    the other feedback leaves uncertain: with one demonstration and 20 exact oracle values (8x8,
    tuning seeds 100-102) it called the demonstration a lapse on every seed, 70-330 nats below a
    uniform walk under a reward that the oracle values alone made sharp, and the error rose by 0.03.

    The gradient in ``theta`` is the causal likelihood's of the visits weighted by each
    demonstration's posterior probability of being the operator's
    (:func:`~feedback_irl_ros.core.maxent.demonstration_log_likelihoods`: the same sweeps as
    without the mixture).  Returns ``(value, gradient over x, log-likelihoods, lapse posteriors,
    d l_i / d beta)``; with every noise entry held (at most :data:`~.priors.DEMO_TRUSTED`
    demonstrations, one source) the plain :func:`~feedback_irl_ros.core.maxent.demonstration_nll`,
    no log-likelihoods and no slopes.
    """
    k = problem.n_features
    theta = x[problem.sl_theta]
    grad = np.zeros(problem.size)
    n = problem.n_trajectory_demos
    if problem.fixed[problem.sl_demo].all():
        # every demonstration trusted and the demonstrator's own: the plain causal likelihood
        value, grad[:k] = demonstration_nll(problem.mdp, theta, problem.visits)
        return value, grad, None, np.zeros(n), None
    q = x[problem.sl_demo].reshape(-1, 2)
    beta = np.exp(q[:, 0])
    eps, eps_slope = demo_lapse_rates(problem, x)
    g = problem.demo_group
    # a trusted demonstration (a warm call's phase, :func:`.optimize.trusting_answers_first`) has no lapse
    trusted = None if problem.trusted is None else problem.trusted.get("demonstration")
    eps_i = eps[g] if trusted is None else np.where(trusted, 0.0, eps[g])
    with np.errstate(divide="ignore"):  # a lapse rate of 0 (too few demonstrations): log(0)
        log_random = np.log(eps_i) + problem.demo_uniform
    log_operator = np.log1p(-eps_i)
    branches = problem.source_branches()
    kept: dict[str, np.ndarray] = {}

    def weigh(log_likelihood: np.ndarray) -> np.ndarray:
        log_rational = log_operator + log_likelihood
        kept["log_p"] = log_p = np.logaddexp(log_random, log_rational)
        w = np.exp(log_rational - log_p)
        if branches is not None:  # times the posterior that the source shares the reward
            kept["shared"] = shared = shared_posteriors(branches, g, log_p, q.shape[0])
            w = w * shared[g]
        return w

    log_likelihood, w, grad_theta, slopes = demonstration_log_likelihoods(
        problem.mdp, theta, problem.demo_flat, problem.demo_owner, n, weigh, beta[g]
    )
    grad[:k] = grad_theta
    log_p = kept["log_p"]
    shared_g = kept["shared"][g] if branches is not None else 1.0
    gq = np.zeros_like(q)
    gq[:, 0] = -np.bincount(g, weights=w * slopes, minlength=q.shape[0]) * beta
    # d(-log p_i)/d eps = -(exp u_i - exp l_i) / p_i, in logs; times d eps / d logit
    with np.errstate(over="ignore", invalid="ignore"):  # (no lapse rate: no slope)
        de = np.where(
            eps_i > 0,
            np.exp(log_likelihood - log_p) - np.exp(problem.demo_uniform - log_p),
            0.0,
        )
    gq[:, 1] = np.bincount(g, weights=de * shared_g, minlength=q.shape[0]) * eps_slope
    grad[problem.sl_demo] = gq.ravel()
    value = -float(log_p.sum())
    if (
        branches is not None
    ):  # a source's demonstrations are the operator's, or of a reward of its own
        value -= float(np.nansum(source_log_marginals(branches, g, log_p, q.shape[0])))
        value += float(log_p[~np.isnan(branches[0])[g]].sum())
    return value, grad, log_likelihood, 1.0 - w, slopes


def source_shared_at(problem: LikelihoodProblem, x: np.ndarray, terms: Terms) -> np.ndarray | None:
    """Each demonstrating source's posterior probability of sharing the operator's reward at ``x``
    (:func:`shared_posteriors`; ``terms`` of the evaluation at ``x``), None with one source."""
    branches = problem.source_branches()
    if branches is None or terms.demo_log_likelihood is None:
        return None
    eps = demo_lapse_rates(problem, x)[0][problem.demo_group]
    with np.errstate(divide="ignore"):  # (a lapse rate of 0: log 0)
        log_p = np.logaddexp(
            np.log(eps) + problem.demo_uniform, np.log1p(-eps) + terms.demo_log_likelihood
        )
    return shared_posteriors(branches, problem.demo_group, log_p, len(problem.demo_sources))


def source_log_marginals(
    branches: tuple[np.ndarray, np.ndarray], g: np.ndarray, log_p: np.ndarray, n_sources: int
) -> np.ndarray:
    """Each demonstrating source's log-likelihood as a whole: ``log(e^(s_g + S_g) + e^(o_g))``.

    ``S_g = sum_i log p_i`` over its demonstrations (their lapse mixtures under the shared ``theta``),
    ``(o_g, s_g)`` its two branches' constants (:meth:`.LikelihoodProblem.source_branches`; NaN for the
    reference source, whose entry is NaN too).
    """
    other, shared = branches
    total = np.bincount(g, weights=log_p, minlength=n_sources)
    with np.errstate(invalid="ignore"):  # (NaN for the reference source)
        return np.logaddexp(shared + total, other)


def shared_posteriors(
    branches: tuple[np.ndarray, np.ndarray], g: np.ndarray, log_p: np.ndarray, n_sources: int
) -> np.ndarray:
    """Each demonstrating source's posterior probability of sharing the operator's reward (1 for the
    reference source); see :func:`source_log_marginals`."""
    other, shared = branches
    total = np.bincount(g, weights=log_p, minlength=n_sources)
    with np.errstate(invalid="ignore"):
        post = np.exp(shared + total - np.logaddexp(shared + total, other))
    return np.where(np.isnan(other), 1.0, post)


def lapse_posteriors(
    problem: LikelihoodProblem, x: np.ndarray, kind: str, rows: np.ndarray
) -> tuple:
    """Posterior probability that each of ``rows`` (of ``kind``) is a random answer, and its source's error rate.

    ``P(random | answer) = (eps c) / p`` with ``p = eps c + (1 - eps) q``, ``c`` the
    chance of the answer at random (1/2; 1/L for a rating) and ``q`` its probability
    from a rational operator; evaluated on ``rows`` alone (for a few new rows).

    Returns
    -------
    (posterior, eps, c) : ndarray, ndarray, float
    """
    theta = x[problem.sl_theta]
    if kind == "preference":
        q = x[problem.sl_pref].reshape(-1, 2)
        g = problem.pref_group[rows]
        log_q = log_expit(np.exp(q[g, 0]) * (problem.pref[rows] @ theta))
        c = 0.5
    else:
        q = x[problem.sl_star].reshape(-1, 2)
        g = problem.star_group[rows]
        level = problem.star_level[rows]
        cuts = np.concatenate([[-np.inf], problem.eta_of(x), [np.inf]])
        beta = np.exp(q[g, 0])
        r = problem.star[rows] @ theta
        log_q = log_diff_sigmoid(beta * (cuts[level + 1] - r), beta * (cuts[level] - r))
        c = 1.0 / problem.n_levels
    eps = expit(np.clip(q[g, 1], -LOGIT_BOUND, LOGIT_BOUND))
    log_random = np.log(eps * c)
    return np.exp(log_random - np.logaddexp(log_random, np.log1p(-eps) + log_q)), eps, c
