"""Predictive probabilities under the likelihood model's Laplace posterior (``likelihood/predictive.py``)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.integrate import quad
from scipy.special import expit
from scipy.stats import norm

from feedback_irl_ros.core import FeedbackItem, FeedbackSet, gridworld
from feedback_irl_ros.core.maxent import policy_for_reward
from feedback_irl_ros.core.solvers import SolverSettings, solve
from feedback_irl_ros.core.solvers.likelihood.predictive import (
    PredictorCovariance,
    expected_sigmoid,
)
from feedback_irl_ros.core.solvers.likelihood.problem import LikelihoodProblem
from feedback_irl_ros.sim.feedback_items import SyntheticOperator


def _by_quadrature(mean: float, sd: float) -> float:
    if sd == 0:
        return float(expit(mean))

    def integrand(z: float) -> float:
        return float(expit(z) * norm.pdf(z, mean, sd))

    cuts = sorted({0.0, mean})
    pieces = [(-np.inf, cuts[0]), (cuts[0], cuts[-1]), (cuts[-1], np.inf)]
    return sum(
        quad(integrand, a, b, epsabs=0, epsrel=1e-12, limit=400)[0] for a, b in pieces if b > a
    )


@pytest.mark.parametrize("mean", [-300.0, -122.0, -20.0, -8.0, -3.0, 0.0, 2.0, 9.0, 150.0])
@pytest.mark.parametrize("sd", [0.0, 0.1, 1.0, 1.5, 3.0, 10.0, 45.0, 100.0])
def test_the_expected_sigmoid_of_a_normal_predictor_matches_quadrature(mean: float, sd: float):
    reference = _by_quadrature(mean, sd)
    got = float(expected_sigmoid(mean, sd)[0])
    if reference > 1e-12:
        assert got == pytest.approx(reference, rel=1e-8)
    else:  # far in a tail: both negligible against any error rate
        assert got <= 1e-12


def test_the_expected_sigmoid_keeps_infinite_edges():
    np.testing.assert_array_equal(expected_sigmoid([np.inf, -np.inf], [3.0, 3.0]), [1.0, 0.0])


def test_the_predictor_variance_is_the_linearised_variance_under_the_laplace_posterior():
    """The variance of each rating edge's predictor ``beta (eta_k - r)``, against ``J M^-1 J^T`` with
    ``J`` its gradient in every variable by finite differences: the reward and the cut points are far
    less certain than the predictor, which the rationality's covariance with them keeps nearly fixed
    (the scale curve)."""
    mdp = gridworld(4)
    theta = np.random.default_rng(4).uniform(0, 10, mdp.n_features)
    op = SyntheticOperator(mdp, theta, np.random.default_rng(5))
    items = list(op.demonstrations(2, policy_for_reward(mdp, theta)))
    stars, _ = op.star_ratings(60, max_stars=4)
    items += [FeedbackItem("star_rating", s.counts, s.value, source="r") for s in stars]
    fb = FeedbackSet(mdp.n_features)
    fb.extend(items)
    result = solve(mdp, fb, SolverSettings(model="likelihood"))
    problem = LikelihoodProblem(mdp, fb, 0.001)
    x = problem.warm(result.theta, result.eta, result.levels, result.state.noise)
    n_rows = 20
    rows = problem.star[:n_rows]
    level = np.minimum(problem.star_level[:n_rows], problem.n_eta - 1)

    def predictor(z: np.ndarray) -> np.ndarray:
        beta = np.exp(z[problem.sl_star][0])
        return beta * (problem.eta_of(z)[level] - rows @ z[problem.sl_theta])

    jac = np.zeros((n_rows, x.size))
    for i in range(x.size):
        e = np.zeros(x.size)
        e[i] = 1e-6
        jac[:, i] = (predictor(x + e) - predictor(x - e)) / 2e-6
    expected = np.einsum("ij,jk,ik->i", jac, np.linalg.inv(problem.gauss_newton(x)), jac)
    post = PredictorCovariance(problem, x)
    beta = np.full(n_rows, np.exp(x[problem.sl_star][0]))
    got = post.predictor_variance(
        -rows, beta, predictor(x), level, np.full(n_rows, problem.sl_star.start)
    )
    np.testing.assert_allclose(got, expected, rtol=1e-5)
    assert np.median(beta**2 * post.reward_variance(rows) / got) > 4
