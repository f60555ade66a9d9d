"""The likelihood model's scale step (``likelihood/scale.py``): the curve and the walk back to the optimum."""

from __future__ import annotations

import numpy as np
import pytest
from likelihood_cases import LIKELIHOOD, case_feedback, random_point

from feedback_irl_ros.core import (
    solve,
)
from feedback_irl_ros.core.solvers.likelihood.problem import LikelihoodProblem


def test_the_scale_curve_leaves_every_answer_probability_unchanged(world):
    from feedback_irl_ros.core.solvers.likelihood.scale import scaled as _scaled

    fb, _ = case_feedback(world, n_oracle=0, seed=21)
    problem = LikelihoodProblem(world[0], fb, l2=0.001)
    x = random_point(problem, np.random.default_rng(3))
    terms = problem.evaluate(x, terms=True).terms
    for s in (-0.8, 0.5, 1.7):
        moved = problem.evaluate(_scaled(problem, x, s), terms=True).terms
        np.testing.assert_allclose(moved.p_pref, terms.p_pref, rtol=1e-9)
        np.testing.assert_allclose(moved.p_star, terms.p_star, rtol=1e-9)


def test_the_scale_step_walks_back_along_the_curve_to_the_optimum(world):
    from feedback_irl_ros.core.solvers.likelihood.scale import scale_step as _scale_step
    from feedback_irl_ros.core.solvers.likelihood.scale import scaled as _scaled

    fb, _ = case_feedback(world, n_demos=2, seed=22)
    result = solve(world[0], fb, LIKELIHOOD)
    problem = LikelihoodProblem(world[0], fb, l2=LIKELIHOOD.l2)
    x = problem.warm(result.theta, result.eta, result.levels, result.state.noise)
    value, grad = problem.evaluate(x)
    assert _scale_step(problem, x, value, grad)[1] == pytest.approx(0.0, abs=0.02)
    far = _scaled(problem, x, 1.2)  # 3.3 times the reward, 1/3.3 the rationalities
    far_value, far_grad = problem.evaluate(far)
    assert far_value > value + 1.0
    back, s = _scale_step(problem, far, far_value, far_grad)
    assert s == pytest.approx(-1.2, abs=0.1)
    assert problem.evaluate(back)[0] < value + 0.05 * (far_value - value)


def test_without_demonstrations_the_scale_step_keeps_the_reference_and_walks_back(world):
    """No demonstration and no oracle value: a rationality is the fixed reference, and the l2 prior
    alone sets the scale of consistent answers; the step walks the curve there with the reference
    held (before issue #19 it did not move, and the solver crawled along the scale)."""
    from feedback_irl_ros.core.solvers.likelihood.scale import scale_step as _scale_step
    from feedback_irl_ros.core.solvers.likelihood.scale import scaled as _scaled

    fb, _ = case_feedback(world, n_demos=0, n_oracle=0, n_pref=200, n_star=100, seed=23)
    result = solve(world[0], fb, LIKELIHOOD)
    problem = LikelihoodProblem(world[0], fb, l2=LIKELIHOOD.l2)
    assert problem.fixed[problem.sl_pref.start]  # the first preference source is the reference
    x = problem.warm(result.theta, result.eta, result.levels, result.state.noise)
    value, grad = problem.evaluate(x)
    far = _scaled(problem, x, 1.2)
    np.testing.assert_array_equal(far[problem.fixed], x[problem.fixed])
    np.testing.assert_allclose(far[problem.sl_theta], np.exp(1.2) * x[problem.sl_theta])
    far_value, far_grad = problem.evaluate(far)
    assert far_value > value + 1.0
    back, s = _scale_step(problem, far, far_value, far_grad)
    assert s == pytest.approx(-1.2, abs=0.15)
    assert problem.evaluate(back)[0] < value + 0.05 * (far_value - value)
