"""A batch of queries that are each informative and not about the same thing.

The best k queries by score alone are often k near-copies of the best pair: segments that differ
in the same few states ask the same question.  Two queries are redundant when their answers'
predictors are correlated under the posterior: once one is answered, the other's predictor keeps
only ``1 - rho^2`` of its variance.  The greedy selection here picks the best query, then the best
by ``score * (1 - max rho^2)`` against the queries already picked, and so on: the score discounted
by how much of it the batch already asks.  The correlations are those of the reward differences
(``theta``'s block of the covariance), which both kinds of query share.
"""

from __future__ import annotations

import numpy as np

__all__ = ["select_diverse"]


def select_diverse(
    scores: np.ndarray,
    first: np.ndarray,
    second: np.ndarray,
    gram: np.ndarray,
    k: int,
    *,
    min_score: float = 0.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Indices of up to ``k`` queries, best first (greedy, see the module docstring), and the
    discounted score each had when it was picked.

    Parameters
    ----------
    scores : (m,) ndarray
    first, second : (m,) int ndarray
        A query's segments in the pool: a preference ``first - second``, a rating ``first`` alone
        (``second = -1``).
    gram : (N, N) ndarray
        ``counts @ cov_theta @ counts.T`` over the pool: the posterior covariance of the segments'
        rewards.
    min_score : float
        Queries whose discounted score is not above this are not picked.
    """
    scores = np.asarray(scores, dtype=np.float64)
    first, second = np.asarray(first, np.int64), np.asarray(second, np.int64)
    has_second = second >= 0
    j = np.where(has_second, second, 0)
    sign = has_second.astype(np.float64)

    def cov_with(i_s: int, j_s: int, s_sign: float) -> np.ndarray:
        """Covariance of every query's reward difference with that of query ``(i_s, j_s)``."""
        col = gram[:, i_s] - s_sign * gram[:, j_s]
        return col[first] - sign * col[j]

    var = np.maximum(gram[first, first] + sign * (gram[j, j] - 2.0 * gram[first, j]), 0.0)
    redundancy = np.zeros(scores.size)
    picked: list[int] = []
    taken: list[float] = []
    available = np.isfinite(scores)
    for _ in range(int(k)):
        discounted = np.where(available, scores * (1.0 - redundancy), -np.inf)
        best = int(np.argmax(discounted)) if discounted.size else -1
        if best < 0 or not discounted[best] > min_score:
            break
        picked.append(best)
        taken.append(float(discounted[best]))
        available[best] = False
        c = cov_with(int(first[best]), int(j[best]), float(sign[best]))
        with np.errstate(divide="ignore", invalid="ignore"):
            rho2 = np.where(var * var[best] > 0, c * c / (var * var[best]), 0.0)
        redundancy = np.maximum(redundancy, np.clip(rho2, 0.0, 1.0))
    return np.asarray(picked, dtype=np.int64), np.asarray(taken, dtype=np.float64)
