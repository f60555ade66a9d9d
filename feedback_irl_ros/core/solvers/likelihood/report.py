"""The likelihood model's report: the surprising items (conflicts) and the hard constraints' violations.

Conflicts are the items whose observed answer the model finds surprising, with
predictive probabilities that integrate over the uncertainty of ``theta``
(:func:`surprises`); violations are measured as the constraints model reports
them, so that both models' results read alike.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import scipy.sparse as sp
from scipy.special import expit, ndtr

from ...maxent import demonstrated_choices
from .objective import demo_lapse_rates, shared_posteriors
from .predictive import PredictorCovariance, expected_sigmoid, quadratic_forms
from .priors import LOGIT_BOUND

if TYPE_CHECKING:
    from .objective import Terms
    from .problem import LikelihoodProblem

__all__ = [
    "CONFLICT_POSTERIOR",
    "ORACLE_CONFLICT_P",
    "reward_covariance",
    "surprises",
    "violations",
]

#: An item is a conflict when the posterior probability of a random answer exceeds this.
CONFLICT_POSTERIOR = 0.5
#: An oracle value is a conflict when its two-sided tail probability is below this.
ORACLE_CONFLICT_P = 0.01


def surprises(
    problem: LikelihoodProblem,
    x: np.ndarray,
    terms: Terms | None = None,
    *,
    predictive: bool = True,
) -> list[tuple[str, int, float, float]]:
    """Conflicts at ``x``: ``(kind, index, probability of the observed answer, error posterior)``.

    Sorted by the probability, lowest first.  The probabilities are *predictive*:
    they integrate over the uncertainty of ``theta``, of the cut points and of the
    rationalities, under the Laplace approximation ``N(x, M^-1)`` with the curvature
    model of :meth:`gauss_newton` (:mod:`.predictive`).  With little feedback the
    reward is uncertain and a surprising answer is not yet evidence of an error
    (measured on a 5x5 grid with 4 items of each kind: the plug-in posterior flagged a
    clean preference with error probability 1.0).  For oracle values the
    "probability" is the two-sided tail probability of the residual under the
    predictive variance ``sigma^2 + v``, and the error posterior is ``1 - tail``.  Only
    the items the plug-in model already finds surprising are candidates (integrating
    over the posterior only ever lowers the error posterior of such an item).

    ``predictive=False`` gives the plug-in probabilities at ``x`` instead, which need no
    curvature model: for an iterate that is not a solution, where a model may not have
    been built and the conflicts are provisional (a cold start over 1,000,000 items
    called half of them surprising, and moderating them took 52 s).  ``terms``: those
    of ``evaluate(x, terms=True)``, when the caller has them.
    """
    if terms is None:
        terms = problem.evaluate(x, terms=True).terms

    def rows_of(
        lapse: np.ndarray, rows: np.ndarray | None, lapsed: np.ndarray | None
    ) -> np.ndarray:
        flagged = np.flatnonzero(lapse > CONFLICT_POSTERIOR)
        if rows is None:  # every row was evaluated
            return flagged
        return np.union1d(rows[flagged], lapsed if lapsed is not None else np.zeros(0, np.int64))

    candidates = {
        "preference": rows_of(terms.lapse_pref, terms.pref_rows, terms.pref_lapsed),
        "star_rating": rows_of(terms.lapse_star, terms.star_rows, terms.star_lapsed),
    }
    oracle_sigma = (
        np.exp(x[problem.sl_oracle])[problem.oracle_group]
        if terms.res_oracle.size
        else np.zeros(0)
    )
    oracle_tail = (
        2.0 * ndtr(-np.abs(terms.res_oracle) / oracle_sigma)
        if terms.res_oracle.size
        else np.zeros(0)
    )
    candidates["oracle"] = np.flatnonzero(oracle_tail < ORACLE_CONFLICT_P)
    candidates["demonstration"] = (
        np.flatnonzero(terms.lapse_demo > CONFLICT_POSTERIOR)
        if terms.lapse_demo is not None
        else np.zeros(0, np.int64)
    )
    if not any(c.size for c in candidates.values()):
        return []
    post = PredictorCovariance(problem, x) if predictive else None
    theta = x[problem.sl_theta]
    found: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = []

    def noise_of(
        block: slice, group: np.ndarray, idx: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Rationality ``beta`` and error rate ``eps`` of the noise group of each answer ``idx``."""
        q = x[block].reshape(-1, 2)
        g = group[idx]
        return np.exp(q[g, 0]), expit(np.clip(q[g, 1], -LOGIT_BOUND, LOGIT_BOUND))

    def spread(variance: np.ndarray) -> np.ndarray:
        return np.sqrt(variance)

    def flag(kind_code: int, idx: np.ndarray, p: np.ndarray, error: np.ndarray) -> None:
        keep = error > CONFLICT_POSTERIOR
        found.append((np.full(int(keep.sum()), kind_code), idx[keep], p[keep], error[keep]))

    if candidates["preference"].size:
        idx = candidates["preference"]
        beta, eps = noise_of(problem.sl_pref, problem.pref_group, idx)
        rows = problem.pref[idx]
        z = beta * (rows @ theta)
        sd = (
            np.zeros_like(z)
            if post is None
            else spread(
                post.predictor_variance(
                    rows, beta, z, None, problem.sl_pref.start + 2 * problem.pref_group[idx]
                )
            )
        )
        rational = (1 - eps) * expected_sigmoid(z, sd)
        p = eps / 2 + rational
        flag(0, idx, p, 1.0 - rational / p)
    if candidates["star_rating"].size:
        idx = candidates["star_rating"]
        beta, eps = noise_of(problem.sl_star, problem.star_group, idx)
        rows = problem.star[idx]
        cuts = np.concatenate([[-np.inf], problem.eta_of(x), [np.inf]])
        r = rows @ theta
        level = problem.star_level[idx]
        beta_cols = problem.sl_star.start + 2 * problem.star_group[idx]
        # the cut above is eta[level], the one below eta[level - 1] (-inf and +inf at the ends)
        with np.errstate(invalid="ignore"):
            a = beta * (cuts[level + 1] - r)
            b = beta * (cuts[level] - r)
        if post is None:
            sd_a = sd_b = np.zeros_like(a)
        else:
            sd_a = spread(post.predictor_variance(-rows, beta, a, level, beta_cols))
            sd_b = spread(post.predictor_variance(-rows, beta, b, level - 1, beta_cols))
        upper, lower = expected_sigmoid(a, sd_a), expected_sigmoid(b, sd_b)
        rational = (1 - eps) * np.maximum(upper - lower, 0.0)
        p = eps / problem.n_levels + rational
        flag(1, idx, p, 1.0 - rational / p)
    if candidates["oracle"].size:
        idx = candidates["oracle"]
        variance = 0.0 if post is None else post.reward_variance(problem.oracle[idx])
        total = np.sqrt(oracle_sigma[idx] ** 2 + variance)
        tail = 2.0 * ndtr(-np.abs(terms.res_oracle[idx]) / total)
        keep = tail < ORACLE_CONFLICT_P
        found.append((np.full(int(keep.sum()), 2), idx[keep], tail[keep], 1.0 - tail[keep]))
    if candidates["demonstration"].size:
        idx = candidates["demonstration"]
        assert terms.demo_log_likelihood is not None  # (candidates come from its lapse posteriors)
        log_l = terms.demo_log_likelihood[idx]
        variance = (
            np.zeros(idx.size)
            if post is None
            else quadratic_forms(
                sp.csr_matrix(demonstration_gradients(problem, x, idx)),
                post.cov[: problem.n_features, : problem.n_features],
            )
        )
        g = problem.demo_group[idx]
        eps = demo_lapse_rates(problem, x)[0][g]
        log_random = np.log(eps) + problem.demo_uniform[idx]
        log_p = np.logaddexp(log_random, np.log1p(-eps) + log_l)
        steps = np.bincount(problem.demo_owner, minlength=problem.n_trajectory_demos)
        # the probability per step (the geometric mean): comparable across lengths and kinds
        per_step = np.exp(log_p / np.maximum(steps[idx], 1))
        # the posterior probability of a lapse, averaged over the Laplace posterior of theta (l_i
        # linear in it): a demonstration that a reward within the posterior explains is not flagged
        error = expected_sigmoid(
            log_random - np.log1p(-eps) - log_l, np.sqrt(np.maximum(variance, 0.0))
        )
        branches = problem.source_branches()
        if (
            branches is not None
        ):  # not the operator's: a lapse, or a source with a reward of its own
            eps_all = demo_lapse_rates(problem, x)[0][problem.demo_group]
            log_p_all = np.logaddexp(
                np.log(eps_all) + problem.demo_uniform,
                np.log1p(-eps_all) + terms.demo_log_likelihood,
            )
            shared = shared_posteriors(
                branches, problem.demo_group, log_p_all, len(problem.demo_sources)
            )[problem.demo_group[idx]]
            error = 1.0 - shared * (1.0 - error)
        keep = error > CONFLICT_POSTERIOR
        found.append(
            (
                np.full(int(keep.sum()), 3),
                problem.demo_rows[idx[keep]],
                per_step[keep],
                error[keep],
            )
        )
    kinds = np.concatenate([f[0] for f in found])
    index = np.concatenate([f[1] for f in found])
    prob = np.concatenate([f[2] for f in found])
    error = np.concatenate([f[3] for f in found])
    order = np.argsort(prob, kind="stable")
    names = ("preference", "star_rating", "oracle", "demonstration")
    return [
        (names[int(c)], int(i), float(q), float(e))
        for c, i, q, e in zip(kinds[order], index[order], prob[order], error[order])
    ]


def demonstration_gradients(
    problem: LikelihoodProblem, x: np.ndarray, demos: np.ndarray
) -> np.ndarray:
    """``d l_i / d theta`` of the trajectory demonstrations ``demos``, ``(len(demos), K)``.

    ``l_i = sum_t log pi_t(a_t | s_t)`` has the gradient ``sum_t F_t(s_t, a_t) - E_{pi_t}[F_t(s_t,
    .)]`` in the successor features ``F`` of the demonstrated pairs: those of the demonstrations'
    Fisher block when it is at hand (built near ``x``, :mod:`.curvature`), else of one sweep at ``x``;
    for a source of rationality ``beta`` the max-ent policy's gradient times ``beta``.
    """
    block = problem.demonstration_block
    theta = x[problem.sl_theta]
    if block is None or block.demonstrations != problem.n_trajectory_demos:
        choices = demonstrated_choices(problem.mdp, theta, problem.visits)
    else:
        choices = block.choices
    n_a = problem.mdp.n_actions
    support = np.flatnonzero(problem.visits.sum(axis=2).ravel())
    steps = np.flatnonzero(np.isin(problem.demo_owner, demos))
    flat = problem.demo_flat[steps]
    pair = np.searchsorted(support, flat // n_a)
    chosen = choices.successors[pair, flat % n_a]
    expected = np.einsum("ma,mak->mk", choices.policy[pair], choices.successors[pair])
    out = np.zeros((demos.size, problem.n_features))
    np.add.at(out, np.searchsorted(demos, problem.demo_owner[steps]), chosen - expected)
    # (a source of rationality beta: beta times the max-ent policy's, to first order)
    beta = np.exp(x[problem.sl_demo][0::2])[problem.demo_group[demos]]
    return out * beta[:, None]


def reward_covariance(problem: LikelihoodProblem, x: np.ndarray) -> tuple:
    """The Laplace covariance of ``theta`` and the cut points, from ``M^-1`` (:func:`.curvature.gauss_newton`).

    Returns ``(cov_theta, cov_theta_eta, cov_eta)``: the covariance of ``theta``, its
    cross-covariance with the cut points ``eta`` (``(K, L-1)``) and theirs (``(L-1, L-1)``).
    """
    post = PredictorCovariance(problem, x)
    k, n = post.k, post.n_eta
    return post.cov[:k, :k], post.cov[:k, k : k + n], post.cov[k : k + n, k : k + n]


def violations(problem: LikelihoodProblem, theta: np.ndarray, eta: np.ndarray) -> dict[str, float]:
    """Largest violation of each kind's hard constraint, in reward units (as the constraints model reports them).

    Inside a screen's ball the frozen rational rows cannot violate theirs, so only
    the working and the lapsed rows are looked at.
    """
    out = {"preference": 0.0, "star_rating": 0.0, "oracle": 0.0}
    screen = problem.screen
    if screen is not None and not screen.holds(
        theta, eta, screen.log_beta_pref, screen.log_beta_star
    ):
        screen = None
    # inside a screen: its working rows (already a matrix of their own) and the few lapsed ones
    if problem.pref.shape[0]:
        parts = (
            [problem.pref] if screen is None else [screen.pref, problem.pref[screen.pref_lapsed]]
        )
        out["preference"] = max(
            float(np.maximum(-(m @ theta), 0.0).max(initial=0.0)) for m in parts
        )
    if problem.star.shape[0] and problem.n_eta:
        cuts = np.concatenate([[-np.inf], eta, [np.inf]])
        levels = (
            [(problem.star, problem.star_level)]
            if screen is None
            else [
                (screen.star, problem.star_level[screen.star_rows]),
                (problem.star[screen.star_lapsed], problem.star_level[screen.star_lapsed]),
            ]
        )
        worst = 0.0
        for star, level in levels:
            r = star @ theta
            over = np.maximum(r - cuts[level + 1], 0.0)
            under = np.maximum(cuts[level] - r, 0.0)
            worst = max(worst, float(np.maximum(over, under).max(initial=0.0)))
        out["star_rating"] = worst
    if problem.oracle.shape[0]:
        out["oracle"] = float(np.abs(problem.oracle @ theta - problem.oracle_values).max())
    return out
