"""The likelihood model's screening (``likelihood/screening.py``): exact inside its ball."""

from __future__ import annotations

import numpy as np
import pytest
from likelihood_cases import LIKELIHOOD, case_feedback

from feedback_irl_ros.core import (
    solve,
)
from feedback_irl_ros.core.solvers.likelihood.problem import LikelihoodProblem


def _screened_setup(world, monkeypatch):
    import feedback_irl_ros.core.solvers.likelihood.screening as lik

    monkeypatch.setattr(lik, "SCREEN_MIN_ROWS", 0)
    fb, _ = case_feedback(world, flip=0.1, seed=15, n_pref=200, n_star=80, n_oracle=5)
    result = solve(world[0], fb, LIKELIHOOD)
    problem = LikelihoodProblem(world[0], fb, l2=LIKELIHOOD.l2)
    x = problem.warm(result.theta, result.eta, result.levels, result.state.noise)
    x[problem.sl_theta] *= 20.0  # a large scale: most rows are far from their decisions
    return problem, x


def test_a_screened_evaluation_equals_the_full_one_inside_its_ball(world, monkeypatch):
    problem, x = _screened_setup(world, monkeypatch)
    full_value, full_grad, _, full_terms = problem.evaluate(x, terms=True)
    radii = (0.05 * np.linalg.norm(x[problem.sl_theta]), 1.0, 0.05)
    problem.rescreen(x, radii)
    screen = problem.screen
    frozen = (
        problem.pref.shape[0]
        - screen.pref_rows.size
        + problem.star.shape[0]
        - screen.star_rows.size
    )
    assert frozen > 0.5 * (
        problem.pref.shape[0] + problem.star.shape[0]
    )  # the case screening is for
    rng = np.random.default_rng(2)
    for _ in range(5):  # anywhere in the ball, also at its edge
        y = x.copy()
        d = rng.normal(size=problem.n_features)
        y[problem.sl_theta] += radii[0] * d / np.linalg.norm(d) * rng.uniform(0.5, 1.0)
        y[problem.sl_pref.start + 1 : problem.sl_pref.stop : 2] += rng.normal(
            0, 0.3
        )  # error rates are free
        assert problem._screen_at(y) is screen
        value, grad = problem.evaluate(y)
        problem.screen = None
        ref_value, ref_grad = problem.evaluate(y)
        problem.screen = screen
        # one evaluation over fewer rows: the sums differ by rounding only
        assert value == pytest.approx(ref_value, rel=1e-12, abs=1e-9)
        np.testing.assert_allclose(grad, ref_grad, rtol=1e-9, atol=1e-9)
    # outside the ball: a full evaluation
    y = x.copy()
    y[problem.sl_theta] += 2 * radii[0] / np.sqrt(problem.n_features)
    assert problem._screen_at(y) is None
    # the conflicts from the screen's lapsed rows are those of the full evaluation
    problem.screen = None
    plain = problem.surprises(x, full_terms)
    problem.rescreen(x, radii)
    assert problem.surprises(x) == plain
    screened_violations = problem.violations(x[problem.sl_theta], problem.eta_of(x))
    problem.screen = None
    assert problem.violations(x[problem.sl_theta], problem.eta_of(x)) == screened_violations


def test_screened_and_unscreened_solves_reach_the_same_optimum(world, monkeypatch):
    import feedback_irl_ros.core.solvers.likelihood.screening as lik

    fb, _ = case_feedback(world, flip=0.1, seed=16, n_pref=300, n_star=100, n_oracle=5)
    plain = solve(world[0], fb, LIKELIHOOD)
    monkeypatch.setattr(lik, "SCREEN_MIN_ROWS", 0)
    screened = solve(world[0], fb, LIKELIHOOD)
    assert plain.success and screened.success
    assert screened.objective == pytest.approx(plain.objective, rel=1e-6)
    np.testing.assert_allclose(screened.theta, plain.theta, atol=1e-3 * np.abs(plain.theta).max())
    assert {(c.kind, c.index) for c in screened.conflicts} == {
        (c.kind, c.index) for c in plain.conflicts
    }
