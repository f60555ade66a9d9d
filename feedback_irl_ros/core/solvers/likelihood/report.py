"""The likelihood model's report: the surprising items (conflicts) and the hard constraints' violations.

Conflicts are the items whose observed answer the model finds surprising, with
predictive probabilities that integrate over the uncertainty of ``theta``
(:func:`surprises`); violations are measured as the constraints model reports
them, so that both models' results read alike.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from scipy.special import expit, ndtr

from .predictive import PredictorCovariance, expected_sigmoid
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
    problem: LikelihoodProblem, x: np.ndarray, terms: Terms | None = None
) -> list[tuple[str, int, float, float]]:
    """Conflicts at ``x``: ``(kind, index, probability of the observed answer, error posterior)``.

    Sorted by the probability, lowest first.  The probabilities are *predictive*:
    they integrate over the uncertainty of ``theta`` and of the cut points (a Laplace
    approximation with the covariance ``M^-1`` of :meth:`gauss_newton`), by MacKay's
    moderated output ``sigmoid(z / sqrt(1 + pi v / 8))`` for a predictor ``z`` of
    variance ``v``; a rating's predictors are its distances to its two cut points, whose
    variance holds the covariance of the cut points with ``theta``.  With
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
        terms = problem.evaluate(x, terms=True)[3]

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
    if not any(c.size for c in candidates.values()):
        return []
    post = PredictorCovariance(problem, x)
    theta = x[problem.sl_theta]
    found: list[tuple[str, int, float, float]] = []

    def noise_of(
        block: slice, group: np.ndarray, idx: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Rationality ``beta`` and error rate ``eps`` of the noise group of each answer ``idx``."""
        q = x[block].reshape(-1, 2)
        g = group[idx]
        return np.exp(q[g, 0]), expit(np.clip(q[g, 1], -LOGIT_BOUND, LOGIT_BOUND))

    def flag_lapses(kind: str, idx: np.ndarray, p: np.ndarray, rational: np.ndarray) -> None:
        """Add the answers whose posterior lapse probability exceeds :data:`CONFLICT_POSTERIOR`."""
        for i, pi, li in zip(idx, p, 1.0 - rational / p):
            if li > CONFLICT_POSTERIOR:
                found.append((kind, int(i), float(pi), float(li)))

    if candidates["preference"].size:
        idx = candidates["preference"]
        beta, eps = noise_of(problem.sl_pref, problem.pref_group, idx)
        rows = problem.pref[idx]
        z = beta * (rows @ theta)
        v = post.predictor_variance(
            rows, beta, z, None, problem.sl_pref.start + 2 * problem.pref_group[idx]
        )
        rational = (1 - eps) * expected_sigmoid(z, np.sqrt(v))
        p = eps / 2 + rational
        flag_lapses("preference", idx, p, rational)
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
        upper = expected_sigmoid(
            a, np.sqrt(post.predictor_variance(-rows, beta, a, level, beta_cols))
        )
        lower = expected_sigmoid(
            b, np.sqrt(post.predictor_variance(-rows, beta, b, level - 1, beta_cols))
        )
        rational = (1 - eps) * np.maximum(upper - lower, 0.0)
        p = eps / problem.n_levels + rational
        flag_lapses("star_rating", idx, p, rational)
    if candidates["oracle"].size:
        idx = candidates["oracle"]
        total = np.sqrt(oracle_sigma[idx] ** 2 + post.reward_variance(problem.oracle[idx]))
        tail = 2.0 * ndtr(-np.abs(terms.res_oracle[idx]) / total)
        for i, t in zip(idx, tail):
            if t < ORACLE_CONFLICT_P:
                found.append(("oracle", int(i), float(t), float(1.0 - t)))
    found.sort(key=lambda c: c[2])
    return found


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
    screen = problem._screen
    if screen is not None and not screen.holds(
        theta, eta, screen.log_beta_pref, screen.log_beta_star
    ):
        screen = None
    if problem.pref.shape[0]:
        rows = None if screen is None else np.union1d(screen.pref_rows, screen.pref_lapsed)
        pref = problem.pref if rows is None else problem.pref[rows]
        out["preference"] = float(np.maximum(-(pref @ theta), 0.0).max(initial=0.0))
    if problem.star.shape[0] and problem.n_eta:
        rows = None if screen is None else np.union1d(screen.star_rows, screen.star_lapsed)
        star = problem.star if rows is None else problem.star[rows]
        level = problem.star_level if rows is None else problem.star_level[rows]
        r = star @ theta
        cuts = np.concatenate([[-np.inf], eta, [np.inf]])
        over = np.maximum(r - cuts[level + 1], 0.0)
        under = np.maximum(cuts[level] - r, 0.0)
        out["star_rating"] = float(np.maximum(over, under).max(initial=0.0))
    if problem.oracle.shape[0]:
        out["oracle"] = float(np.abs(problem.oracle @ theta - problem.oracle_values).max())
    return out
