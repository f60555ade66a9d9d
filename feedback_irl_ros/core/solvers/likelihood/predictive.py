"""Predictive probabilities of answers under the Laplace posterior of the likelihood model.

The posterior of the variables is approximated by ``N(x, M^-1)`` with ``M`` the curvature model
(:func:`.curvature.gauss_newton`, whose demonstrations' block is their Fisher information, so that
it is close to the Hessian at a solution).  An answer's probability then depends on its linear
predictors (``z = beta (r_a - r_b)``; ``beta (eta_k - r)`` at a rating's edge), which are normal
under it: :class:`PredictorCovariance` gives their variances and :func:`expected_sigmoid` the
expected logistic of a normal predictor.  The report's conflicts (:mod:`.report`) are built on both.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import scipy.sparse as sp
from scipy.linalg import cho_solve
from scipy.special import expit, ndtr

from .curvature import recent_curvature

if TYPE_CHECKING:
    from .problem import LikelihoodProblem

__all__ = ["PredictorCovariance", "expected_sigmoid", "quadratic_forms"]

_HERMITE = np.polynomial.hermite.hermgauss(24)
_LEGENDRE = np.polynomial.legendre.leggauss(64)
#: Beyond this many logits from 0 the logistic differs from a step by less than 2.4e-16.
_STEP_REACH = 36.0


def expected_sigmoid(mean: np.ndarray, sd: np.ndarray) -> np.ndarray:
    """``E[sigmoid(z)]`` for ``z ~ Normal(mean, sd^2)``, elementwise (an infinite ``mean`` gives 0 or 1).

    MacKay's moderated output ``sigmoid(mean / sqrt(1 + pi sd^2 / 8))`` is off by a factor of 2-4
    where it matters for conflicts, far from the decision with a wide posterior (``mean = -8,
    sd = 3``: 0.023 against 0.012; ``-122, 45``: 0.013 against 0.0034), because the logistic's
    tails are heavier than the probit's it stands in for.  Here: for ``sd <= 1`` Gauss-Hermite
    quadrature (24 nodes; the logistic varies on a scale of 1, not finer than the normal), else the
    normal's probability of ``z > 0`` plus the integral of ``sigmoid(z) - step(z)``, which lives
    within :data:`_STEP_REACH` of 0, by Gauss-Legendre quadrature on each side (64 nodes).  Relative
    error below 1e-9 wherever the value exceeds 1e-12 (tested against adaptive quadrature).
    """
    mean, sd = np.broadcast_arrays(np.asarray(mean, dtype=np.float64), np.asarray(sd, np.float64))
    mean, sd = mean.ravel(), sd.ravel()
    out = expit(mean)
    narrow = np.isfinite(mean) & (sd > 0) & (sd <= 1)
    if narrow.any():
        nodes, weights = _HERMITE
        z = mean[narrow, None] + np.sqrt(2.0) * sd[narrow, None] * nodes
        out[narrow] = (weights * expit(z)).sum(axis=1) / np.sqrt(np.pi)
    wide = np.isfinite(mean) & (sd > 1)
    if wide.any():
        m, s = mean[wide, None], sd[wide, None]
        nodes, weights = _LEGENDRE
        below = 0.5 * _STEP_REACH * (nodes - 1.0)  # [-reach, 0]
        w = 0.5 * _STEP_REACH * weights

        def density(z: np.ndarray) -> np.ndarray:
            return np.exp(-0.5 * ((z - m) / s) ** 2) / (s * np.sqrt(2.0 * np.pi))

        # sigmoid(z) - step(z) is sigmoid(z) below 0 and -sigmoid(-z) above it
        step_error = (w * expit(below) * (density(below) - density(-below))).sum(axis=1)
        out[wide] = ndtr(m[:, 0] / s[:, 0]) + step_error
    return np.clip(out, 0.0, 1.0)


class PredictorCovariance:
    """The Laplace covariance ``M^-1`` (:func:`.curvature.gauss_newton`) of the variables the answers'
    linear predictors depend on: ``theta``, the cut points' variables and every rationality.

    An answer's predictor (``z = beta (r_a - r_b)``; ``beta (eta_k - r)`` at a rating's edge) varies
    with all three.  Its variance is taken along its whole gradient: the reward and the cut points
    are uncertain along the scale curve (:mod:`.scale`), where the rationality moves against them
    and the predictor does not move at all; the variance of the reward alone, times ``beta^2``,
    calls every answer uncertain where demonstrations are few.
    """

    def __init__(self, problem: LikelihoodProblem, x: np.ndarray) -> None:
        model = recent_curvature(problem, x)
        k, sl = problem.n_features, problem.sl_eta
        beta_cols = np.r_[
            problem.sl_pref.start : problem.sl_pref.stop : 2,
            problem.sl_star.start : problem.sl_star.stop : 2,
        ]
        cols = np.r_[0:k, sl.start : sl.stop, beta_cols].astype(np.int64)
        if model.factor is None:
            inverse = np.linalg.pinv(model.matrix)[np.ix_(cols, cols)]
        else:
            rhs = np.zeros((model.matrix.shape[0], cols.size))
            rhs[cols, np.arange(cols.size)] = 1.0
            inverse = cho_solve(model.factor, rhs, check_finite=False)[cols]
        held = problem.fixed[cols]  # a reference rationality is not uncertain
        inverse[held, :] = 0.0
        inverse[:, held] = 0.0
        # from (eta_0, log gaps) to the cut points themselves
        n_eta = problem.n_eta
        to_eta = np.eye(cols.size)
        to_eta[k : k + n_eta, k : k + n_eta] = problem.eta_jacobian(x)
        self.cov = to_eta @ inverse @ to_eta.T
        self.k, self.n_eta = k, n_eta
        self.position = {int(c): i for i, c in enumerate(cols)}  # of a rationality's entry of x

    def reward_variance(self, rows: sp.csr_matrix) -> np.ndarray:
        """Variance of each row's reward ``rows . theta``."""
        return quadratic_forms(sp.csr_matrix(rows), self.cov[: self.k, : self.k])

    def predictor_variance(
        self,
        rows: sp.csr_matrix,
        beta: np.ndarray,
        z: np.ndarray,
        cut: np.ndarray | None,
        beta_entry: np.ndarray,
    ) -> np.ndarray:
        """Variance of ``z = beta (rows . theta + eta_cut)`` per row (``cut`` None: no cut point;
        outside ``[0, n_eta)``: an infinite edge, variance 0), ``beta`` the rationality at entry
        ``beta_entry`` of ``x``."""
        m, k = rows.shape[0], self.k
        rows = sp.csr_matrix(rows)
        finite = np.ones(m, dtype=bool)
        extra_rows, extra_cols, extra_vals = [], [], []
        if cut is not None:
            finite = (cut >= 0) & (cut < self.n_eta)
            at_cut = np.flatnonzero(finite)
            extra_rows.append(at_cut)
            extra_cols.append(k + cut[finite])
            extra_vals.append(beta[finite])
        at = np.array([self.position[int(e)] for e in beta_entry], dtype=np.int64)
        extra_rows.append(np.arange(m))
        extra_cols.append(at)
        with np.errstate(invalid="ignore"):
            extra_vals.append(np.where(np.isfinite(z), z, 0.0))
        grad = sp.hstack(
            [sp.diags(beta) @ rows, sp.csr_matrix((m, self.cov.shape[0] - k))], format="csr"
        ) + sp.csr_matrix(
            (np.concatenate(extra_vals), (np.concatenate(extra_rows), np.concatenate(extra_cols))),
            shape=(m, self.cov.shape[0]),
        )
        out = quadratic_forms(grad.tocsr(), self.cov)
        return np.where(finite, np.maximum(out, 0.0), 0.0)


#: Rows per block of :func:`quadratic_forms` (a block's ``rows @ cov`` is dense).
_QUADRATIC_BLOCK = 4096


def quadratic_forms(rows: sp.csr_matrix, cov: np.ndarray) -> np.ndarray:
    """``diag(rows @ cov @ rows.T)`` for sparse ``rows``, a block of rows at a time.

    Costs the rows' non-zeros times the size of ``cov`` (a dense product per row would cost its
    square): 200,000 candidate answers of 41 non-zeros against a 420 x 420 covariance take about
    3.4e9 multiply-adds instead of 3.5e10.
    """
    out = np.empty(rows.shape[0])
    for start in range(0, rows.shape[0], _QUADRATIC_BLOCK):
        block = rows[start : start + _QUADRATIC_BLOCK]
        out[start : start + block.shape[0]] = np.asarray(
            block.multiply(block @ cov).sum(axis=1)
        ).ravel()
    return out
