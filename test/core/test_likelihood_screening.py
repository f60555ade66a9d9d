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


def test_an_append_keeps_the_screen_with_the_new_rows_working_and_exact(world, monkeypatch):
    """Issue #19: +1 item no longer screens every row again; the new rows are working rows."""
    from likelihood_cases import case_items

    import feedback_irl_ros.core.solvers.likelihood.screening as lik
    from feedback_irl_ros.core.feedback import FeedbackSet

    monkeypatch.setattr(lik, "SCREEN_MIN_ROWS", 0)
    items, _ = case_items(world, flip=0.1, seed=15, n_pref=200, n_star=80, n_oracle=5)
    more, _ = case_items(world, n_demos=0, seed=16, n_pref=3, n_star=2, n_oracle=0)
    fb = FeedbackSet(world[0].n_features)
    fb.extend(items)
    result = solve(world[0], fb, LIKELIHOOD)
    problem = LikelihoodProblem(world[0], fb, l2=LIKELIHOOD.l2)
    x = problem.warm(result.theta, result.eta, result.levels, result.state.noise)
    x[problem.sl_theta] *= 20.0
    problem.rescreen(x, (0.05 * np.linalg.norm(x[problem.sl_theta]), 1.0, 0.05))
    before = problem.screen
    n_pref, n_star = problem.pref.shape[0], problem.star.shape[0]
    fb.extend(more)
    problem.sync(fb)
    screen = problem._screen_at(x)
    assert screen is not None and screen is not before
    np.testing.assert_array_equal(screen.pref_rows[-3:], np.arange(n_pref, n_pref + 3))
    np.testing.assert_array_equal(screen.star_rows[-2:], np.arange(n_star, n_star + 2))
    assert screen.pref.shape[0] == before.pref.shape[0] + 3
    value, grad = problem.evaluate(x)
    problem.screen = None
    ref_value, ref_grad = problem.evaluate(x)
    assert value == pytest.approx(ref_value, rel=1e-12, abs=1e-9)
    np.testing.assert_allclose(grad, ref_grad, rtol=1e-9, atol=1e-9)


def test_a_warm_call_after_one_item_screens_nothing_anew(world, monkeypatch):
    """Counts, not seconds: a +1 call that converges in one chunk of steps makes no new screen, one
    curvature model and one evaluation per step besides the first (before issue #19: two screens, each
    a pass over every row, two models and one more evaluation)."""
    from likelihood_cases import case_items

    import feedback_irl_ros.core.solvers.likelihood.screening as lik
    from feedback_irl_ros.core.feedback import FeedbackSet
    from feedback_irl_ros.core.solvers.likelihood import curvature as curv
    from feedback_irl_ros.core.solvers.likelihood.solve import LikelihoodSolver

    monkeypatch.setattr(lik, "SCREEN_MIN_ROWS", 0)
    monkeypatch.setattr(lik, "SCREEN_MAX_SHARE", 1.0)  # (a small case: most rows work)
    items, _ = case_items(world, seed=17, n_pref=400, n_star=100, n_oracle=5)
    more, _ = case_items(world, n_demos=0, seed=18, n_pref=4, n_star=0, n_oracle=0)
    fb = FeedbackSet(world[0].n_features)
    fb.extend(items)
    solver = LikelihoodSolver(world[0])
    state = None
    for _ in range(20):
        result = solver.solve(fb, settings=LIKELIHOOD, state=state)
        state = result.state
        if result.status.name == "CONVERGED":
            break
    assert result.status.name == "CONVERGED"
    calls = {"rescreen": 0, "gauss_newton": 0}
    real_rescreen, real_gn = lik.rescreen, curv.gauss_newton

    def rescreen(*a, **k):
        calls["rescreen"] += 1
        return real_rescreen(*a, **k)

    def gauss_newton(*a, **k):
        calls["gauss_newton"] += 1
        return real_gn(*a, **k)

    monkeypatch.setattr(lik, "rescreen", rescreen)
    monkeypatch.setattr(curv, "gauss_newton", gauss_newton)
    extra = []
    for item in more:
        fb.extend([item])
        calls.update(rescreen=0, gauss_newton=0)
        result = solver.solve(fb, settings=LIKELIHOOD, state=state)
        state = result.state
        assert result.status.name == "CONVERGED"
        assert result.iterations <= LIKELIHOOD.inner_iterations  # one chunk of steps
        assert calls == {"rescreen": 0, "gauss_newton": 1}, calls
        # one evaluation at the start and one per step (and per backtrack): the one after the chunk is
        # the line search's
        extra.append(result.n_evaluations - result.iterations)
    assert min(extra) == 1 and max(extra) <= 2, extra


def test_no_screen_holds_a_copy_of_rows_that_mostly_work(world, monkeypatch):
    """Issue #19: at a cold start every row works, and a screen was a copy of all of them (at
    1,000,000 items the largest part of the worker's memory); beyond SCREEN_MAX_SHARE there is none."""
    import feedback_irl_ros.core.solvers.likelihood.screening as lik

    monkeypatch.setattr(lik, "SCREEN_MIN_ROWS", 0)
    fb, _ = case_feedback(world, seed=15, n_pref=200, n_star=80, n_oracle=5)
    problem = LikelihoodProblem(world[0], fb, l2=LIKELIHOOD.l2)
    x = problem.initial()  # theta = 0: no row is saturated
    problem.rescreen(x, (1e-3, 1e-3, 1e-2))
    assert problem.screen is None
    monkeypatch.setattr(lik, "SCREEN_MAX_SHARE", 1.0)
    problem.rescreen(x, (1e-3, 1e-3, 1e-2))
    assert problem.screen is not None
    assert problem.screen.pref_rows.size == problem.pref.shape[0]  # the copy it saves
