"""The likelihood model's objective and curvature model (``likelihood/objective.py``, ``curvature.py``).

Every block of variables against finite differences; the curvature model against the exact
Hessian where it claims to be exact; the first trial step's predictor cap.
"""

from __future__ import annotations

import numpy as np
import pytest
from likelihood_cases import LIKELIHOOD, case_feedback, random_point

from feedback_irl_ros.core import (
    solve,
)
from feedback_irl_ros.core.feedback import segment_feature_counts
from feedback_irl_ros.core.maxent import demonstration_nll, maxent_dual, policy_for_reward
from feedback_irl_ros.core.sampling import sample_trajectories, trajectory_steps
from feedback_irl_ros.core.solvers.likelihood.objective import Evaluation, TermsEvaluation
from feedback_irl_ros.core.solvers.likelihood.problem import LikelihoodProblem
from feedback_irl_ros.core.solvers.likelihood.solve import solve_likelihood


# ----------------------------------------------------------------------------- derivatives
def test_an_evaluation_is_a_named_result_and_the_kept_one_is_handed_out_as_a_copy(world):
    fb, _ = case_feedback(world, seed=3)
    problem = LikelihoodProblem(world[0], fb, l2=0.01)
    x = random_point(problem, np.random.default_rng(3))
    full = problem.evaluate(x, terms=True)
    assert isinstance(full, TermsEvaluation) and full.scale > 0
    assert full.terms.p_pref.shape == (problem.pref.shape[0],)
    passes = problem.n_eval
    plain = problem.evaluate(x)  # the kept evaluation, without a pass over the feedback
    assert isinstance(plain, Evaluation) and problem.n_eval == passes
    assert plain.value == full.value and np.array_equal(plain.gradient, full.gradient)
    plain.gradient[:] = 0.0
    assert np.array_equal(problem.evaluate(x).gradient, full.gradient)


def test_demonstration_nll_gradient_and_weight(world):
    mdp, theta = world
    rng = np.random.default_rng(0)
    trajs = sample_trajectories(mdp, policy_for_reward(mdp, theta), 4, rng)
    visits = np.zeros((mdp.horizon, mdp.n_states, mdp.n_actions))
    for tr in trajs:
        steps = trajectory_steps(tr)
        np.add.at(visits, (steps[:, 0], steps[:, 1], steps[:, 2]), 1.0)
    x = rng.normal(0, 2, mdp.n_features)
    value, grad = demonstration_nll(mdp, x, visits)
    for k in range(3):
        d = np.random.default_rng(k).normal(size=x.size)
        h = 1e-6
        fd = (
            demonstration_nll(mdp, x + h * d, visits)[0]
            - demonstration_nll(mdp, x - h * d, visits)[0]
        ) / (2 * h)
        assert fd == pytest.approx(grad @ d, rel=1e-6, abs=1e-6)
    # N demonstrations weigh N times one: the likelihood is a sum over the demonstrated steps
    assert demonstration_nll(mdp, x, 2 * visits)[0] == pytest.approx(2 * value, rel=1e-12)
    assert value > 0  # a negative log-likelihood of actions: bounded below by 0
    # the dual is the same in expectation: their gradients agree at the true reward on average over demos
    many = sample_trajectories(mdp, policy_for_reward(mdp, theta), 2000, np.random.default_rng(1))
    v2 = np.zeros_like(visits)
    counts = np.zeros(mdp.n_features)
    for tr in many:
        st = trajectory_steps(tr)
        np.add.at(v2, (st[:, 0], st[:, 1], st[:, 2]), 1.0)
        counts += segment_feature_counts(mdp, tr.states, tr.actions).to_dense(mdp.n_features)
    g_causal = demonstration_nll(mdp, theta, v2)[1] / len(many)
    g_dual = maxent_dual(mdp, theta, counts / len(many))[1]
    assert np.abs(g_causal - g_dual).max() < 0.25 and np.abs(g_causal).max() < 0.25


def test_the_error_rate_curvature_is_exact_for_consistent_answers(world):
    """At the MAP of consistent answers every error rate's curvature equals the objective's own.

    (The squared scores alone are about ``eps`` times too small there: each rational answer's score
    in ``logit eps`` is about ``eps / 2``, its curvature also about ``eps / 2``.)
    """
    from feedback_irl_ros.core.solvers.likelihood.curvature import gauss_newton

    fb, _ = case_feedback(world, seed=2)
    result = solve(world[0], fb, LIKELIHOOD)
    problem = LikelihoodProblem(world[0], fb, l2=LIKELIHOOD.l2)
    x = problem.warm(result.theta, result.eta, result.levels, result.state.noise)
    model = gauss_newton(problem, x)
    rates = [*range(problem.sl_pref.start + 1, problem.sl_pref.stop, 2)]
    rates += [*range(problem.sl_star.start + 1, problem.sl_star.stop, 2)]
    assert len(rates) == 3  # sources a, b and r
    h = 1e-4
    for j in rates:
        e = np.zeros(x.size)
        e[j] = h
        exact = (problem.evaluate(x + e)[1][j] - problem.evaluate(x - e)[1][j]) / (2 * h)
        assert model[j, j] == pytest.approx(exact, rel=1e-4), j


def test_the_curvature_model_is_exact_for_trusted_answers_in_theta_and_the_lowest_cut_point(world):
    """With every answer trusted (plain Bradley-Terry, ordered logit, Gaussian) the feedback's linear
    predictors are linear in ``theta`` and the lowest cut point, so the Gauss-Newton model is their exact
    Hessian there: checked against finite differences of the gradient, including the blocks between
    ``theta`` and the cut point that the ratings' model assembles by parts."""
    from feedback_irl_ros.core.solvers.likelihood.curvature import gauss_newton

    fb, _ = case_feedback(world, flip=0.2, seed=6, n_demos=0)
    problem = LikelihoodProblem(world[0], fb, l2=0.01)
    problem.trusted = {
        "preference": np.ones(problem.pref.shape[0], bool),
        "star_rating": np.ones(problem.star.shape[0], bool),
    }
    x = random_point(problem, np.random.default_rng(7))
    x[problem.sl_theta] *= 0.2  # answers on both sides of their decisions, none saturated
    rated = problem.star @ x[problem.sl_theta]
    problem.with_eta(x, np.quantile(rated, np.linspace(0.1, 0.9, problem.n_eta)))
    model = gauss_newton(problem, x)
    idx = [*range(problem.n_features), problem.sl_eta.start]
    h = 1e-5
    exact = np.empty((len(idx), len(idx)))
    for col, j in enumerate(idx):
        e = np.zeros(x.size)
        e[j] = h
        exact[:, col] = (problem.evaluate(x + e)[1][idx] - problem.evaluate(x - e)[1][idx]) / (
            2 * h
        )
    np.testing.assert_allclose(
        model[np.ix_(idx, idx)], exact, rtol=1e-5, atol=1e-6 * np.abs(exact).max()
    )
    assert (
        np.abs(model[: problem.n_features, problem.sl_eta.start]).max() > 1e-3
    )  # the cross block


def test_the_first_trial_step_moves_no_answer_past_the_predictor_cap(world):
    """:func:`predictor_motion` is the largest change of any answer's linear predictor (checked against
    an explicit loop over the rows), and the optimizer's first trial step of every iteration keeps it
    within :data:`MAX_PREDICTOR_STEP`."""
    from feedback_irl_ros.core import lbfgs
    from feedback_irl_ros.core.solvers.likelihood import optimize

    fb, _ = case_feedback(world, seed=8)
    problem = LikelihoodProblem(world[0], fb, l2=0.01)
    rng = np.random.default_rng(9)
    x = random_point(problem, rng)
    d = rng.normal(size=x.size) * ~problem.fixed
    k = problem.n_features
    pref_beta = np.exp(x[problem.sl_pref][0::2])[problem.pref_group]
    star_beta = np.exp(x[problem.sl_star][0::2])[problem.star_group]
    h = 1e-7
    cut_motion = (problem.eta_of(x + h * d) - problem.eta_of(x - h * d)) / (2 * h)
    largest = 0.0
    for i in range(problem.pref.shape[0]):
        largest = max(largest, abs(pref_beta[i] * (problem.pref[i] @ d[:k]).item()))
    for i in range(problem.star.shape[0]):
        level = problem.star_level[i]
        moved = (problem.star[i] @ d[:k]).item()
        for edge in (level - 1, level):  # eta index of the band's lower and upper edge
            if 0 <= edge < problem.n_eta:
                largest = max(largest, abs(star_beta[i] * (cut_motion[edge] - moved)))
    assert optimize.predictor_motion(problem, x, d) == pytest.approx(largest, rel=1e-6)

    trials = []
    search = lbfgs._line_search

    def recording(fun, x0, fx, gx, direction, slope, step):
        if x0.size == problem.size:  # not the demonstrations-only start (theta alone)
            trials.append(step * optimize.predictor_motion(problem, x0, direction))
        return search(fun, x0, fx, gx, direction, slope, step)

    lbfgs._line_search = recording
    try:
        solve_likelihood(world[0], fb, LIKELIHOOD, problem=problem)
    finally:
        lbfgs._line_search = search
    assert len(trials) > 10
    assert max(trials) <= optimize.MAX_PREDICTOR_STEP * (1 + 1e-9)


@pytest.mark.parametrize(
    "flip,count_demo,no_demos", [(0.0, False, False), (0.3, True, False), (0.1, False, True)]
)
def test_objective_gradient_matches_finite_differences(world, flip, count_demo, no_demos):
    fb, _ = case_feedback(
        world,
        flip=flip,
        count_demo=count_demo,
        n_demos=0 if no_demos else 3,
        n_oracle=0 if no_demos else 8,
    )
    problem = LikelihoodProblem(world[0], fb, l2=0.01)
    if no_demos:
        assert problem.fixed.sum() == 1  # the reference rationality
    rng = np.random.default_rng(3)
    for trial in range(3):
        x = random_point(problem, rng)
        value, grad = problem.evaluate(x)
        assert np.isfinite(value)
        free = ~problem.fixed
        for k in range(4):
            d = np.random.default_rng(10 * trial + k).normal(size=x.size) * free
            h = 1e-6
            fd = (problem.evaluate(x + h * d)[0] - problem.evaluate(x - h * d)[0]) / (2 * h)
            assert fd == pytest.approx(grad @ d, rel=2e-5, abs=1e-5)


def test_cut_points_are_increasing_by_construction(world):
    fb, _ = case_feedback(world)
    problem = LikelihoodProblem(world[0], fb, l2=0.01)
    x = problem.initial()
    x[problem.sl_eta] = np.random.default_rng(0).normal(0, 3, problem.n_eta)  # any values at all
    eta = problem.eta_of(x)
    assert np.all(np.diff(eta) > 0) and np.isfinite(problem.evaluate(x)[0])
    back = problem.with_eta(x.copy(), eta)
    np.testing.assert_allclose(back[problem.sl_eta], x[problem.sl_eta], rtol=1e-12, atol=1e-12)


def test_trusted_answers_far_past_their_decision_raise_no_overflow(world):
    """A trusted answer has no lapse term: its probability may underflow to a subnormal far on the
    wrong side of its decision, and the error rate's derivative must not be computed for it (it was,
    and thrown away, with an overflow warning: issue #23's 16x16 benchmark)."""
    import warnings

    from feedback_irl_ros.core.solvers.likelihood.curvature import gauss_newton

    fb, _ = case_feedback(world, flip=0.2, seed=6, n_demos=0)
    problem = LikelihoodProblem(world[0], fb, l2=0.01)
    trusted = np.zeros(problem.pref.shape[0], bool)
    trusted[::2] = True
    problem.trusted = {
        "preference": trusted,
        "star_rating": np.zeros(problem.star.shape[0], bool),
    }
    x = random_point(problem, np.random.default_rng(7))
    beta = np.exp(x[problem.sl_pref].reshape(-1, 2)[:, 0])[problem.pref_group]
    z = beta * (problem.pref @ x[problem.sl_theta])
    assert z[trusted].min() < 0
    x[problem.sl_theta] *= 712.0 / -z[trusted].min()  # its p = exp(-712): subnormal
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        value, grad = problem.evaluate(x)[:2]
        model = gauss_newton(problem, x)
    assert np.isfinite(value) and np.all(np.isfinite(grad)) and np.all(np.isfinite(model))


def test_abs_rmatvec_in_blocks_equals_the_whole(monkeypatch):
    import scipy.sparse as sp

    from feedback_irl_ros.core.solvers.likelihood import objective

    rng = np.random.default_rng(4)
    rows = sp.random(1000, 30, density=0.1, format="csr", random_state=5)
    rows.data -= 0.5  # both signs, as preference rows
    w = rng.uniform(0, 1, 1000)
    whole = abs(rows).T @ w
    monkeypatch.setattr(objective, "ABS_BLOCK_ROWS", 64)
    np.testing.assert_allclose(objective.abs_rmatvec(rows, w), whole, rtol=1e-12)


def test_an_evaluation_in_blocks_of_rows_equals_the_whole(world, monkeypatch):
    """Issue #19: the preferences are evaluated in blocks of rows (memory); same value, gradient, terms."""
    from feedback_irl_ros.core.solvers.likelihood import objective
    from feedback_irl_ros.core.solvers.likelihood.problem import LikelihoodProblem

    fb, _ = case_feedback(world, flip=0.1, seed=19, n_pref=150, n_star=40, n_oracle=5)
    problem = LikelihoodProblem(world[0], fb, l2=LIKELIHOOD.l2)
    x = random_point(problem, np.random.default_rng(6))
    for trusted in (
        None,
        {"preference": np.arange(150) % 3 == 0, "star_rating": np.ones(40, bool)},
    ):
        problem.trusted = trusted
        whole = objective.evaluate(problem, x, terms=True)
        monkeypatch.setattr(objective, "ABS_BLOCK_ROWS", 16)
        blocks = objective.evaluate(problem, x, terms=True)
        monkeypatch.undo()
        assert blocks[0] == pytest.approx(whole[0], rel=1e-12)
        np.testing.assert_allclose(blocks[1], whole[1], rtol=1e-10, atol=1e-12)
        assert blocks[2] == pytest.approx(whole[2], rel=1e-12)
        np.testing.assert_allclose(blocks[3].p_pref, whole[3].p_pref, rtol=1e-12)
        np.testing.assert_allclose(
            blocks[3].lapse_pref, whole[3].lapse_pref, rtol=1e-10, atol=1e-15
        )
