"""The likelihood model's optimizer (``likelihood/optimize.py``): what "converged" guarantees."""

from __future__ import annotations

import numpy as np
import pytest

from feedback_irl_ros.core import FeedbackSet, SolverSettings, gridworld, solve
from feedback_irl_ros.core.maxent import policy_for_reward
from feedback_irl_ros.core.solvers.likelihood import solve as solve_module
from feedback_irl_ros.core.solvers.likelihood.optimize import model_step, step_length
from feedback_irl_ros.core.solvers.likelihood.problem import LikelihoodProblem
from feedback_irl_ros.sim.feedback_items import SyntheticOperator

#: What a converged solve promises: its weights within this of the optimum, relative to max(1, max |theta|).
PROMISE = 1e-3
NODE = SolverSettings(model="likelihood", eps_abs=1e-4, eps_rel=1e-4)


@pytest.fixture(scope="module")
def demonstrations_only():
    """8 demonstrations on a 5x5 grid: the prior alone curves the states they barely inform."""
    mdp = gridworld(5)
    theta = np.random.default_rng(1).uniform(0, 100, mdp.n_features)
    op = SyntheticOperator(mdp, theta, np.random.default_rng(2))
    fb = FeedbackSet(mdp.n_features)
    fb.extend(op.demonstrations(8, policy_for_reward(mdp, theta)))
    return mdp, fb


def _distance_to_optimum(mdp, fb, result) -> float:
    """How far ``result`` is from the optimum a tight warm continuation of it finds."""
    tight = solve(
        mdp,
        fb,
        SolverSettings(model="likelihood", eps_abs=1e-10, eps_rel=1e-10),
        state=result.state,
    )
    assert tight.success
    return float(np.abs(result.theta - tight.theta).max()) / max(1.0, np.abs(tight.theta).max())


def test_converged_weights_are_within_the_promise_of_the_optimum(demonstrations_only, monkeypatch):
    mdp, fb = demonstrations_only
    result = solve(mdp, fb, NODE)
    assert result.success
    assert _distance_to_optimum(mdp, fb, result) <= 0.1 * PROMISE
    # the gradient test alone stops where the gradient is small but the weights are not yet there
    plain = solve_module.minimize_posterior
    monkeypatch.setattr(
        solve_module,
        "minimize_posterior",
        lambda *args, **kwargs: plain(*args, **{**kwargs, "step_tolerance": None}),
    )
    gradient_only = solve(mdp, fb, NODE)
    assert gradient_only.success and gradient_only.iterations < result.iterations
    assert _distance_to_optimum(mdp, fb, gradient_only) > 3 * PROMISE


def test_the_model_step_predicts_the_distance_to_the_optimum(demonstrations_only, monkeypatch):
    """The curvature model's demonstrations block is their Fisher information: its Newton step from a
    loosely converged point is the distance still to go, within a factor of 2 (with the policy's
    own visitation covariance in its place it was 1,000 times too short on the committed
    ``demonstrations`` bag)."""
    mdp, fb = demonstrations_only
    plain = solve_module.minimize_posterior
    monkeypatch.setattr(
        solve_module,
        "minimize_posterior",
        lambda *args, **kwargs: plain(*args, **{**kwargs, "step_tolerance": None}),
    )
    loose = solve(mdp, fb, NODE)
    monkeypatch.undo()
    optimum = solve(
        mdp,
        fb,
        SolverSettings(model="likelihood", eps_abs=1e-10, eps_rel=1e-10),
        state=loose.state,
    )
    problem = LikelihoodProblem(mdp, fb, NODE.l2_weight)
    x = problem.warm(loose.theta, loose.eta, loose.levels, loose.state.noise)
    step = model_step(problem, x, problem.evaluate(x)[1])
    k = mdp.n_features
    still_to_go = x[:k] - optimum.theta
    predicted = step[:k]
    ratio = np.abs(predicted).max() / np.abs(still_to_go).max()
    assert 0.5 < ratio < 2.0
    assert float(predicted @ still_to_go) > 0.8 * np.linalg.norm(predicted) * np.linalg.norm(
        still_to_go
    )


def test_the_step_length_is_relative_to_the_reward_scale_and_each_noise_parameter():
    mdp = gridworld(3)
    op = SyntheticOperator(mdp, np.arange(9.0), np.random.default_rng(0))
    fb = FeedbackSet(mdp.n_features)
    fb.extend(op.preferences(5))
    problem = LikelihoodProblem(mdp, fb, 0.001)
    x = np.zeros(problem.size)
    x[0] = -50.0
    step = np.zeros(problem.size)
    step[3] = 0.5
    assert step_length(problem, x, step) == pytest.approx(0.01)
    x[0] = 0.2  # below 1: an absolute step
    assert step_length(problem, x, step) == pytest.approx(0.5)
    error_rate = problem.sl_pref.start + 1  # logit eps, relative to its own size
    x[error_rate], step[3], step[error_rate] = -4.0, 0.0, 0.02
    assert step_length(problem, x, step) == pytest.approx(0.005)


def test_the_demonstrations_block_is_reused_near_where_it_was_built(demonstrations_only):
    from feedback_irl_ros.core.solvers.likelihood.curvature import DEMO_CURVATURE_REUSE

    mdp, fb = demonstrations_only
    problem = LikelihoodProblem(mdp, fb, 0.001)
    x = np.full(problem.size, 1.0)
    first = problem.gauss_newton(x)
    built = problem.demonstration_block
    assert built is not None
    near = x.copy()
    near[0] += 0.2 * DEMO_CURVATURE_REUSE / mdp.horizon  # moves no choice's value by 0.2 of it
    problem.gauss_newton(near)
    assert problem.demonstration_block is built
    far = x + 1.0
    far[0] += 5.0
    problem.gauss_newton(far)
    assert problem.demonstration_block is not built
    np.testing.assert_allclose(problem.gauss_newton(x), first, rtol=1e-12, atol=1e-12)
