"""How much an answer would teach: expected information gain and volume removal under the posterior.

Under the Laplace posterior of the likelihood model
(:class:`~feedback_irl_ros.core.solvers.likelihood.posterior.LaplacePosterior`) an answer's
linear predictors are normal: ``z = beta (r_a - r_b)`` for a preference, ``a_j = beta (eta_j - r)``
at each cut point for a rating.  Their variances are taken along the whole gradient (reward, cut
points and the asking station's rationality), as the conflict probabilities are
(:mod:`~feedback_irl_ros.core.solvers.likelihood.predictive`).  With the station's error rate
``eps`` the answer's probability given the predictors is
``eps/2 + (1 - eps) sigmoid(z)`` (a preference) or ``eps/L + (1 - eps) [sigmoid(a_k) - sigmoid(a_{k-1})]``
(a rating), and

* the **expected information gain** about the reward (BALD; mutual information between the answer
  and the variables) is ``H[E p] - E[H[p]]``, in bits.  A query whose answer is already certain,
  because the posterior knows it (a small predictor variance) or because it is noise whatever the
  reward, scores about 0;
* the **volume removal** of Sadigh et al. (2017), as APReL computes it, is ``1 - sum_y E[p_y]^2``.
  It looks at the predictive probabilities alone, so a pair the operator answers by a coin toss
  (two segments of equal reward) scores as high as the most informative one.

The expectation over a preference's scalar predictor is one-dimensional quadrature (exact for the
normal predictor); over a rating's ``L - 1`` correlated predictors it is a fixed scrambled Sobol
sample of :data:`RATING_DRAWS` points.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy.special import expit, ndtri

from ..solvers.likelihood.posterior import LaplacePosterior, SourceNoise
from ..solvers.likelihood.predictive import expected_sigmoid

__all__ = [
    "PRIOR_NOISE",
    "RATING_DRAWS",
    "PairMoments",
    "QueryScores",
    "entropy_bits",
    "pair_moments",
    "score_pairs",
    "score_ratings",
]

#: Noise assumed for a kind no station has answered yet: the priors' modes (``beta = 1``; the error
#: rate's Beta(2, 18) mode), with no uncertainty in the rationality.
PRIOR_NOISE = SourceNoise(beta=1.0, eps=1.0 / 18.0, index=-1, n_items=0)
#: Points of the Sobol sample over a rating's predictors (a power of two).
RATING_DRAWS = 1024

_HERMITE = np.polynomial.hermite.hermgauss(32)
_LEGENDRE = np.polynomial.legendre.leggauss(64)
#: Beyond this many logits from 0 the logistic differs from a step by less than 2.4e-16.
_STEP_REACH = 36.0


@dataclass(frozen=True)
class QueryScores:
    """Scores of a batch of queries of one kind.

    Attributes
    ----------
    information_gain : (m,) ndarray
        Expected information gain about the reward, in bits (>= 0).
    volume_removal : (m,) ndarray
        ``1 - sum_y P(y)^2`` (>= 0).
    probabilities : (m, n_answers) ndarray
        Predictive probability of each answer (a preference: ``P(first preferred)``, then the other;
        a rating: each star level of :attr:`LaplacePosterior.levels`).
    """

    information_gain: np.ndarray
    volume_removal: np.ndarray
    probabilities: np.ndarray

    def by(self, scorer: str) -> np.ndarray:
        """The scores of ``scorer`` (``"information_gain"`` or ``"volume_removal"``)."""
        if scorer not in ("information_gain", "volume_removal"):
            raise ValueError(f"scorer: must be information_gain or volume_removal, got {scorer!r}")
        return getattr(self, scorer)


def entropy_bits(p: np.ndarray, axis: int = -1) -> np.ndarray:
    """Entropy in bits of the distributions along ``axis`` (``0 log 0 = 0``)."""
    p = np.clip(np.asarray(p, dtype=np.float64), 0.0, 1.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        terms = np.where(p > 0, -p * np.log2(np.where(p > 0, p, 1.0)), 0.0)
    return terms.sum(axis=axis)


def _binary_entropy(p: np.ndarray) -> np.ndarray:
    return entropy_bits(np.stack([p, 1.0 - p], axis=-1))


def _normal_expectation(
    f: Callable[[np.ndarray], np.ndarray], mean: np.ndarray, sd: np.ndarray, tail: float
) -> np.ndarray:
    """``E[f(z)]`` for ``z ~ Normal(mean, sd^2)`` elementwise, for a function of a logit that tends to
    ``tail`` on both sides (within :data:`_STEP_REACH` of 0); ``f`` maps arrays elementwise.

    ``sd <= 1``: Gauss-Hermite quadrature; wider: ``tail`` plus the integral of ``f - tail`` over
    ``[-reach, 0]`` and ``[0, reach]``, by Gauss-Legendre quadrature on each (the normal's nodes
    would step over the bump of a wide posterior).
    """
    out = np.empty(mean.size)
    narrow = sd <= 1.0
    if narrow.any():
        nodes, weights = _HERMITE
        z = mean[narrow, None] + np.sqrt(2.0) * sd[narrow, None] * nodes
        out[narrow] = (weights * f(z)).sum(axis=1) / np.sqrt(np.pi)
    wide = ~narrow
    if wide.any():
        m, s = mean[wide, None], sd[wide, None]
        nodes, weights = _LEGENDRE
        half = 0.5 * _STEP_REACH * (nodes + 1.0)  # [0, reach]
        z = np.concatenate([-half, half])[None, :]
        w = np.concatenate([weights, weights])[None, :] * 0.5 * _STEP_REACH
        density = np.exp(-0.5 * ((z - m) / s) ** 2) / (s * np.sqrt(2.0 * np.pi))
        out[wide] = tail + (w * (f(z) - tail) * density).sum(axis=1)
    return out


def _noise(post: LaplacePosterior, kind: str, source: str | None) -> SourceNoise:
    return post.source_noise(kind, source) or PRIOR_NOISE


@dataclass(frozen=True)
class PairMoments:
    """What every pair of a pool shares: each segment's reward and the posterior covariance of the
    segments' predictor gradients (``z`` of a pair is linear in them: ``g_a - g_b``)."""

    rewards: np.ndarray  # (N,)
    covariance: np.ndarray  # (N, N)
    noise: SourceNoise


def pair_moments(
    post: LaplacePosterior,
    counts: np.ndarray,
    source: str | None = None,
    gram: np.ndarray | None = None,
) -> PairMoments:
    """The :class:`PairMoments` of a pool of segments for the asking station ``source``.

    ``gram``: ``counts @ cov_theta @ counts.T`` when the caller has it (then this costs ``N K``, not
    a product with the covariance): a gradient is ``beta (phi, r)`` over ``theta`` and the station's
    ``log beta``, so its covariance is ``beta^2 (gram + r c' + c r' + var r r')`` with ``c`` the
    segments' covariance with ``log beta``.
    """
    noise = _noise(post, "preference", source)
    cov = post.covariance()
    k = post.n_features
    r = counts @ post.theta
    if gram is None:
        gram = counts @ cov[:k, :k] @ counts.T
    v = noise.beta**2 * gram
    if noise.index >= 0:
        c = counts @ cov[:k, noise.index]
        v = v + noise.beta**2 * (
            np.outer(r, c) + np.outer(c, r) + cov[noise.index, noise.index] * np.outer(r, r)
        )
    return PairMoments(r, v, noise)


def score_pairs(
    post: LaplacePosterior,
    counts: np.ndarray,
    first: np.ndarray,
    second: np.ndarray,
    source: str | None = None,
    *,
    moments: PairMoments | None = None,
) -> QueryScores:
    """Scores of the preference queries ``counts[first[q]]`` against ``counts[second[q]]``.

    Parameters
    ----------
    counts : (N, K) ndarray
        Feature counts of a pool of segments.
    first, second : (m,) int ndarray
        The segments of each pair.
    source : str, optional
        The asking station (its ``beta`` and ``eps``); default the station with most answers.
    moments : PairMoments, optional
        :func:`pair_moments` of ``counts`` and ``source``, when the caller scores the pool in chunks.
    """
    first, second = np.asarray(first, np.int64), np.asarray(second, np.int64)
    if moments is None:
        moments = pair_moments(post, counts, source)
    beta, eps = moments.noise.beta, moments.noise.eps
    v, r = moments.covariance, moments.rewards
    var = np.maximum(v[first, first] + v[second, second] - 2.0 * v[first, second], 0.0)
    mean, sd = beta * (r[first] - r[second]), np.sqrt(var)
    p_first = eps / 2.0 + (1.0 - eps) * expected_sigmoid(mean, sd)
    tail = float(_binary_entropy(np.array(eps / 2.0)))

    def entropy_at(z: np.ndarray) -> np.ndarray:
        return _binary_entropy(eps / 2.0 + (1.0 - eps) * expit(z))

    expected = _normal_expectation(entropy_at, mean, sd, tail)
    gain = np.maximum(_binary_entropy(p_first) - expected, 0.0)
    probabilities = np.column_stack([p_first, 1.0 - p_first])
    return QueryScores(gain, 1.0 - (probabilities**2).sum(axis=1), probabilities)


@functools.cache
def _sobol_normals(dim: int, n: int = RATING_DRAWS) -> np.ndarray:
    """``(n, dim)`` standard normal points: a scrambled Sobol sample (fixed seed) through ``ndtri``."""
    from scipy.stats import (
        qmc,
    )  # local: scipy.stats takes 0.5 s to import, the node's start pays it

    u = qmc.Sobol(d=dim, scramble=True, seed=0x5C0E).random(n)
    return ndtri(np.clip(u, 1e-12, 1.0 - 1e-12))


def score_ratings(
    post: LaplacePosterior, counts: np.ndarray, which: np.ndarray, source: str | None = None
) -> QueryScores:
    """Scores of the rating queries of the segments ``counts[which]`` (see :func:`score_pairs`).

    Raises
    ------
    ValueError
        No star levels yet (fewer than two non-empty levels): a rating cannot be scored.
    """
    if post.n_eta == 0:
        raise ValueError("star_rating: no cut points yet (fewer than two non-empty star levels)")
    which = np.asarray(which, np.int64)
    noise = _noise(post, "star_rating", source)
    beta, eps = noise.beta, noise.eps
    cov = post.covariance()
    k, n_eta = post.n_features, post.n_eta
    n_levels = n_eta + 1
    r = counts[which] @ post.theta
    w = np.zeros((which.size, cov.shape[0]))
    w[:, :k] = -beta * counts[which]
    h = np.zeros((n_eta, cov.shape[0]))
    h[np.arange(n_eta), k + np.arange(n_eta)] = beta
    if noise.index >= 0:
        w[:, noise.index] = -beta * r
        h[:, noise.index] = beta * post.eta
    ws = w @ cov
    wsw = np.einsum("ij,ij->i", ws, w)
    wsh = ws @ h.T
    hsh = h @ cov @ h.T
    c = wsw[:, None, None] + wsh[:, None, :] + wsh[:, :, None] + hsh[None, :, :]
    mean = beta * (post.eta[None, :] - r[:, None])  # (m, L-1)
    values, vectors = np.linalg.eigh(c)
    root = vectors * np.sqrt(np.maximum(values, 0.0))[:, None, :]
    draws = mean[:, None, :] + np.einsum("sd,mjd->msj", _sobol_normals(n_eta), root)
    draws.sort(axis=2)  # a linearised draw can cross two cut points; the levels stay ordered
    cdf = np.concatenate(
        [np.zeros(draws.shape[:2] + (1,)), expit(draws), np.ones(draws.shape[:2] + (1,))], axis=2
    )
    p = eps / n_levels + (1.0 - eps) * np.diff(cdf, axis=2)  # (m, draws, L)
    mean_p = p.mean(axis=1)
    gain = np.maximum(entropy_bits(mean_p) - entropy_bits(p).mean(axis=1), 0.0)
    return QueryScores(gain, 1.0 - (mean_p**2).sum(axis=1), mean_p)
