"""The probabilistic feedback model (``core/solvers/likelihood/``): derivatives, optimum, noise recovery, warm starts.

The objective is checked against finite differences in every block of variables;
the solver's optimum against scipy's L-BFGS-B on the whole problem (an
independent solver); the noise estimates against planted noise; warm starts and
bounded slices against cold solves.
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from scipy.optimize import minimize

from feedback_irl_ros.core import (
    FeedbackItem,
    FeedbackSet,
    SolverSettings,
    SolveStatus,
    gridworld,
    solve,
)
from feedback_irl_ros.core.feedback import segment_feature_counts
from feedback_irl_ros.core.lbfgs import LBFGSMemory
from feedback_irl_ros.core.maxent import demonstration_nll, maxent_dual, policy_for_reward
from feedback_irl_ros.core.sampling import sample_trajectories, trajectory_steps, uniform_policy
from feedback_irl_ros.core.solvers import SolverState
from feedback_irl_ros.core.solvers.likelihood.objective import lapse_posteriors
from feedback_irl_ros.core.solvers.likelihood.optimize import minimize_posterior
from feedback_irl_ros.core.solvers.likelihood.problem import LikelihoodProblem, _SourceGroups
from feedback_irl_ros.core.solvers.likelihood.solve import solve_likelihood
from feedback_irl_ros.sim.feedback_items import SyntheticOperator

LIKELIHOOD = SolverSettings(model="likelihood")


@pytest.fixture(scope="module")
def world():
    mdp = gridworld(5)
    rng = np.random.default_rng(11)
    theta = rng.uniform(0, 10, mdp.n_features)
    return mdp, theta


def _edges(world) -> np.ndarray:
    """One star scale per world (quantiles of many returns), so that batches rate alike."""
    mdp, theta = world
    _, edges = SyntheticOperator(mdp, theta, np.random.default_rng(99)).star_ratings(
        2000, max_stars=5
    )
    return edges


def _items(
    world,
    *,
    n_demos=3,
    n_pref=60,
    n_star=30,
    n_oracle=8,
    flip=0.0,
    seed=0,
    sources=("a", "b"),
    oracle_source="m",
    count_demo=False,
):
    """Feedback items from the hidden reward (a fraction ``flip`` of the preferences reversed)."""
    mdp, theta = world
    rng = np.random.default_rng(seed)
    op = SyntheticOperator(mdp, theta, rng)
    items = list(op.demonstrations(n_demos, policy_for_reward(mdp, theta)))
    if count_demo:  # one demonstration known only by its feature count
        items.append(
            FeedbackItem(
                "demonstration", op.demonstrations(1, policy_for_reward(mdp, theta))[0].counts
            )
        )
    injected = []
    for i, p in enumerate(op.preferences(n_pref)):
        a, b = p.counts
        if rng.random() < flip:
            a, b = b, a
            injected.append(i)
        items.append(
            FeedbackItem(
                "preference", (a, b), item_id=f"p{seed}-{i}", source=sources[i % len(sources)]
            )
        )
    stars, _ = op.star_ratings(n_star, max_stars=5, bin_edges=_edges(world))
    items += [
        FeedbackItem("star_rating", s.counts, s.value, item_id=f"s{seed}-{i}", source="r")
        for i, s in enumerate(stars)
    ]
    items += [
        FeedbackItem("oracle", o.counts, o.value, item_id=f"o{seed}-{i}", source=oracle_source)
        for i, o in enumerate(op.oracle(n_oracle))
    ]
    return items, injected


def _feedback(world, **kwargs):
    items, injected = _items(world, **kwargs)
    fb = FeedbackSet(world[0].n_features)
    fb.extend(items)
    return fb, injected


def _random_point(problem: LikelihoodProblem, rng) -> np.ndarray:
    x = problem.initial()
    k = problem.n_features
    x[:k] = rng.normal(0, 2, k)
    if problem.n_eta:
        x[problem.sl_eta] = np.sort(rng.normal(0, 15, problem.n_eta))
    noise = slice(problem.sl_eta.stop, problem.size)
    x[noise] += rng.normal(0, 0.4, problem.size - problem.sl_eta.stop)
    x[problem.fixed] = 0.0
    return x


# ----------------------------------------------------------------------------- derivatives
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

    fb, _ = _feedback(world, seed=2)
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

    fb, _ = _feedback(world, flip=0.2, seed=6, n_demos=0)
    problem = LikelihoodProblem(world[0], fb, l2=0.01)
    problem.trusted = {
        "preference": np.ones(problem.pref.shape[0], bool),
        "star_rating": np.ones(problem.star.shape[0], bool),
    }
    x = _random_point(problem, np.random.default_rng(7))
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

    fb, _ = _feedback(world, seed=8)
    problem = LikelihoodProblem(world[0], fb, l2=0.01)
    rng = np.random.default_rng(9)
    x = _random_point(problem, rng)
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
    fb, _ = _feedback(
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
        x = _random_point(problem, rng)
        value, grad = problem.evaluate(x)
        assert np.isfinite(value)
        free = ~problem.fixed
        for k in range(4):
            d = np.random.default_rng(10 * trial + k).normal(size=x.size) * free
            h = 1e-6
            fd = (problem.evaluate(x + h * d)[0] - problem.evaluate(x - h * d)[0]) / (2 * h)
            assert fd == pytest.approx(grad @ d, rel=2e-5, abs=1e-5)


def test_cut_points_are_increasing_by_construction(world):
    fb, _ = _feedback(world)
    problem = LikelihoodProblem(world[0], fb, l2=0.01)
    x = problem.initial()
    x[problem.sl_eta] = np.random.default_rng(0).normal(0, 3, problem.n_eta)  # any values at all
    eta = problem.eta_of(x)
    assert np.all(np.diff(eta) > 0) and np.isfinite(problem.evaluate(x)[0])
    back = problem.with_eta(x.copy(), eta)
    np.testing.assert_allclose(back[problem.sl_eta], x[problem.sl_eta], rtol=1e-12, atol=1e-12)


# ----------------------------------------------------------------------------- optimum
def _independent_optimum(problem: LikelihoodProblem, x0: np.ndarray) -> tuple[float, np.ndarray]:
    """scipy's BFGS on the whole (unconstrained) problem from ``x0``: its value and point."""
    ref = minimize(
        lambda x: problem.evaluate(x),
        x0,
        jac=True,
        method="BFGS",
        options={"maxiter": 20000, "gtol": 1e-8},
    )
    return float(ref.fun), np.asarray(ref.x)


def test_optimum_matches_an_independent_solver():
    # deterministic dynamics make the demonstration likelihood convex; with the noise held fixed and no
    # lapses (plain Bradley-Terry, ordered logit, Gaussian) the problem is strictly convex in
    # (theta, eta) and has one stationary point in any parametrization: both solvers must find it
    mdp = gridworld(4, success_probability=1.0)
    theta = np.random.default_rng(5).uniform(0, 10, mdp.n_features)
    fb, _ = _feedback((mdp, theta), seed=4)
    problem = LikelihoodProblem(mdp, fb, l2=LIKELIHOOD.l2)
    problem.fixed[problem.sl_eta.stop :] = True  # the noise parameters
    start = problem.cold(LBFGSMemory(20), lambda: False)
    for sl in (problem.sl_pref, problem.sl_star):
        start[sl.start + 1 : sl.stop : 2] = -30.0  # error rates of 1e-13: no lapses
    ours, _, reason, _, _ = minimize_posterior(
        problem,
        start,
        LBFGSMemory(20),
        eps_abs=1e-9,
        eps_rel=1e-9,
        max_steps=5000,
        chunk=20,
        should_stop=lambda: False,
    )
    assert reason == "converged"

    def restricted(z):
        x = start.copy()
        x[: problem.sl_eta.stop] = z
        value, grad = problem.evaluate(x)
        return value, grad[: problem.sl_eta.stop]

    ref = minimize(
        restricted,
        start[: problem.sl_eta.stop],
        jac=True,
        method="BFGS",
        options={"maxiter": 20000, "gtol": 1e-9},
    )
    # the objective is second order in a point off the optimum: both stop at gradients of 1e-9, far inside
    assert problem.evaluate(ours)[0] == pytest.approx(ref.fun, rel=1e-9)
    np.testing.assert_allclose(
        ours[: problem.n_features], ref.x[: problem.n_features], rtol=1e-4, atol=1e-4
    )
    np.testing.assert_allclose(
        problem.eta_of(ours),
        problem.eta_of(np.concatenate([ref.x, start[ref.x.size :]])),
        rtol=1e-4,
    )


def test_the_full_model_finds_an_optimum_as_good_as_an_independent_solver(world):
    # with the noise free the posterior has local optima (the lapse mixture, stochastic dynamics); the
    # warm-up must not land in a clearly worse one (it can with few, very noisy answers: 60 preferences
    # with 30% reversed gave 154 against 127 on seed 12)
    for seed, flip in ((4, 0.0), (4, 0.05), (4, 0.15), (12, 0.1)):
        fb, _ = _feedback(world, flip=flip, seed=seed)
        result = solve(world[0], fb, LIKELIHOOD)
        problem = LikelihoodProblem(world[0], fb, l2=LIKELIHOOD.l2)
        ref_value, _ = _independent_optimum(problem, problem.cold(LBFGSMemory(20), lambda: False))
        assert result.objective <= ref_value + 1e-3 * abs(ref_value), (seed, flip)


@pytest.mark.parametrize("flip", [0.0, 0.1])
def test_warm_and_cold_reach_the_same_optimum(world, flip):
    fb, _ = _feedback(world, flip=flip, seed=5)
    first = solve(world[0], fb, LIKELIHOOD)
    more, _ = _items(
        world, flip=flip, seed=6, n_demos=0, n_pref=10, n_star=5, n_oracle=2, oracle_source="new"
    )
    fb.extend(more)  # +20%, and a new oracle source
    warm = solve(world[0], fb, LIKELIHOOD, state=first.state)
    cold = solve(world[0], fb, LIKELIHOOD)
    assert warm.success and cold.success and warm.warm_start and not cold.warm_start
    if flip == 0:  # one optimum
        assert warm.objective == pytest.approx(cold.objective, rel=1e-7)
        np.testing.assert_allclose(warm.theta, cold.theta, atol=1e-3 * np.abs(cold.theta).max())
    else:  # wrong answers give the lapse mixture local optima: warm may find a better one, never a worse
        assert warm.objective <= cold.objective * (1 + 1e-7)
    assert {(n.kind, n.source) for n in warm.noise} >= {("oracle", "new"), ("oracle", "m")}
    # a new source of a known kind starts no cold restart beside the chain (RIVAL_SHARE): warm is cheaper
    assert warm.n_evaluations < cold.n_evaluations


def _confidently_wrong_preferences(world, solved, seed, count=2):
    """True answers (from the hidden reward) that ``solved``'s reward gets wrong by more than 8 logits."""
    mdp, theta = world
    beta = next(n.rationality for n in solved.noise if n.kind == "preference")
    picked = []
    for p in SyntheticOperator(mdp, theta, np.random.default_rng(seed)).preferences(3000):
        a, b = p.counts
        d = a.to_dense(mdp.n_features) - b.to_dense(mdp.n_features)
        if beta * float(d @ solved.theta) < -8:
            picked.append(FeedbackItem("preference", (a, b), source="a"))
        if len(picked) == count:
            return picked
    raise AssertionError("no such answers")


def test_a_warm_call_trusts_new_answers_its_start_calls_random_beyond_the_error_rate(
    world, monkeypatch
):
    """Two true answers the previous reward got confidently wrong: trusted first, the warm call finds the
    cold optimum; left to the lapse mixture (never trusted) it keeps calling them random, 6.5 nats worse."""
    from feedback_irl_ros.core.solvers.likelihood import optimize

    fb, _ = _feedback(world, seed=3, n_pref=30, n_star=10, n_oracle=0)
    first = solve(world[0], fb, LIKELIHOOD)
    assert first.state.held_rows == (30, 10)
    problem = LikelihoodProblem(world[0], fb, l2=LIKELIHOOD.l2)
    fb.extend(_confidently_wrong_preferences(world, first, seed=103))
    problem.sync(fb)
    x = problem.warm(first.theta, first.eta, first.levels, first.state.noise)
    assert optimize.surprising_new_rows(problem, x, (30, 10))
    assert not optimize.surprising_new_rows(problem, x, (32, 10))  # no new rows: nothing to trust
    cold = solve(world[0], fb, LIKELIHOOD)
    warm = solve(world[0], fb, LIKELIHOOD, state=first.state)
    assert warm.objective <= cold.objective * (1 + 1e-7)
    assert warm.state.held_rows == (32, 10)
    monkeypatch.setattr(optimize, "SURPRISE_TAIL", 0.0)
    untrusted = solve(world[0], fb, LIKELIHOOD, state=first.state)
    assert untrusted.objective > cold.objective + 1.0


def test_wrong_answers_at_the_learned_error_rate_are_not_surprising(world):
    """An operator who errs as often as learned: the new reversed answers are expected, nothing is trusted."""
    from feedback_irl_ros.core.solvers.likelihood.optimize import surprising_new_rows

    fb, _ = _feedback(world, flip=0.2, seed=3, n_pref=200, n_star=10, n_oracle=0)
    first = solve(world[0], fb, LIKELIHOOD)
    more, injected = _items(world, flip=0.2, seed=8, n_demos=0, n_pref=40, n_star=0, n_oracle=0)
    fb.extend(more)
    problem = LikelihoodProblem(world[0], fb, l2=LIKELIHOOD.l2)
    x = problem.warm(first.theta, first.eta, first.levels, first.state.noise)
    posterior, _, _ = lapse_posteriors(problem, x, "preference", np.arange(200, 240))
    assert len(injected) >= 5 and np.count_nonzero(posterior > 0.5) >= 5
    assert not surprising_new_rows(problem, x, first.state.held_rows)


def test_trusted_answers_are_plain_bradley_terry_and_ordered_logit(world):
    """Trusted answers lose their lapse terms; the gradient still matches finite differences, and the error
    rates see none of them (with every answer trusted, only their priors)."""
    fb, _ = _feedback(world, flip=0.3, seed=4)
    problem = LikelihoodProblem(world[0], fb, l2=0.01)
    x = _random_point(problem, np.random.default_rng(5))
    full = problem.evaluate(x)[0]
    n_pref, n_star = problem.pref.shape[0], problem.star.shape[0]
    some = {"preference": np.arange(n_pref) % 3 == 0, "star_rating": np.arange(n_star) % 2 == 0}
    for trusted in (
        some,
        {"preference": np.ones(n_pref, bool), "star_rating": np.ones(n_star, bool)},
    ):
        problem.trusted = trusted
        value, grad = problem.evaluate(x)
        assert value > full  # a reversed answer costs more without its lapse term
        free = ~problem.fixed
        for k in range(4):
            d = np.random.default_rng(k).normal(size=x.size) * free
            h = 1e-6
            fd = (problem.evaluate(x + h * d)[0] - problem.evaluate(x - h * d)[0]) / (2 * h)
            assert fd == pytest.approx(grad @ d, rel=2e-5, abs=1e-5)
    rates = np.r_[problem.sl_pref.start + 1 : problem.sl_pref.stop : 2]
    problem.pref, problem.pref_group = problem.pref[:0], problem.pref_group[:0]
    problem.trusted = {
        "preference": np.ones(0, bool),
        "star_rating": problem.trusted["star_rating"],
    }
    np.testing.assert_allclose(grad[rates], problem.evaluate(x)[1][rates], atol=1e-12)


def test_bounded_slices_resume_to_the_same_optimum(world):
    fb, _ = _feedback(world, seed=7)  # no wrong answers: one optimum (see the warm/cold test)
    full = solve(world[0], fb, LIKELIHOOD)
    state, calls = None, 0
    while True:
        part = solve(world[0], fb, LIKELIHOOD, state=state, max_iterations=7)
        calls += 1
        assert np.all(np.isfinite(part.theta))
        if part.success:
            break
        assert (
            part.status == SolveStatus.ITERATION_LIMIT and part.resumable and part.iterations == 7
        )
        state = part.state
        assert calls < 100
    assert calls > 1
    assert part.objective == pytest.approx(full.objective, rel=1e-6)
    timed = solve(world[0], fb, LIKELIHOOD, max_seconds=0.0)
    assert timed.status == SolveStatus.TIME_LIMIT and np.all(np.isfinite(timed.theta))


def test_state_round_trips_through_arrays_and_other_model_states_start_cold(world):
    fb, _ = _feedback(world, seed=8)
    result = solve(world[0], fb, LIKELIHOOD)
    back = SolverState.from_arrays(result.state.to_arrays())
    assert back.model == "likelihood"
    assert back.noise.keys() == result.state.noise.keys()
    for kind, (names, values) in result.state.noise.items():
        assert back.noise[kind][0] == names
        np.testing.assert_array_equal(back.noise[kind][1], values)
    again = solve(world[0], fb, LIKELIHOOD, state=back)
    assert again.success and again.iterations <= 2
    constraints = solve(world[0], fb, SolverSettings(model="constraints"))
    assert not solve(world[0], fb, LIKELIHOOD, state=constraints.state).warm_start
    assert not solve(
        world[0], fb, SolverSettings(model="constraints"), state=result.state
    ).warm_start


# ----------------------------------------------------------------------------- noise
def _planted(mdp, theta, eps, beta, n, rng, source="op"):
    """Preferences from the lapse model itself: P(a > b) = eps/2 + (1 - eps) sigmoid(beta (r_a - r_b))."""
    trajs = sample_trajectories(mdp, uniform_policy(mdp), 2 * n, rng)
    items, wrong = [], []
    for i in range(n):
        a = segment_feature_counts(mdp, trajs[2 * i].states, trajs[2 * i].actions)
        b = segment_feature_counts(mdp, trajs[2 * i + 1].states, trajs[2 * i + 1].actions)
        if a.dot(theta) < b.dot(theta):
            a, b = b, a  # a is the better one; reporting b is a wrong answer
        margin = beta * (a.dot(theta) - b.dot(theta))
        p = eps / 2 + (1 - eps) / (1 + np.exp(-margin))
        if rng.random() > p:
            a, b = b, a
            wrong.append(i)
        items.append(FeedbackItem("preference", (a, b), item_id=f"{source}{i}", source=source))
    return items, wrong


def _demonstrated(n: int, seed: int, high: float, n_demos: int):
    """gridworld(n), a hidden reward uniform in [0, high) and a feedback set of ``n_demos``
    demonstrations of it; returns (mdp, theta, rng, operator, feedback set), the operator
    and the tests drawing on the same ``rng``."""
    mdp = gridworld(n)
    rng = np.random.default_rng(seed)
    theta = rng.uniform(0, high, mdp.n_features)
    op = SyntheticOperator(mdp, theta, rng)
    fb = FeedbackSet(mdp.n_features)
    fb.extend(op.demonstrations(n_demos, policy_for_reward(mdp, theta)))
    return mdp, theta, rng, op, fb


def test_recovers_a_planted_error_rate_and_noise_scale():
    mdp, theta, rng, op, fb = _demonstrated(6, seed=21, high=3, n_demos=30)
    noisy, wrong = _planted(mdp, theta, eps=0.3, beta=1.0, n=1500, rng=rng, source="noisy")
    careful, _ = _planted(mdp, theta, eps=0.02, beta=1.0, n=1500, rng=rng, source="careful")
    fb.extend(noisy)
    fb.extend(careful)
    for o in op.oracle(200):
        fb.add(FeedbackItem("oracle", o.counts, o.value + rng.normal(0, 2.0), source="meter"))
    result = solve(mdp, fb, LIKELIHOOD)
    assert result.success
    est = {(n.kind, n.source): n for n in result.noise}
    noisy_est, careful_est = est[("preference", "noisy")], est[("preference", "careful")]
    assert noisy_est.error_rate_interval[0] < 0.3 < noisy_est.error_rate_interval[1]
    assert abs(noisy_est.error_rate - 0.3) < 0.08 and careful_est.error_rate < 0.08
    assert 0.5 < noisy_est.rationality < 2.0 and 0.5 < careful_est.rationality < 2.0
    sigma = est[("oracle", "meter")]
    assert sigma.noise_scale_interval[0] < 2.0 < sigma.noise_scale_interval[1]
    # the wrong answers of the noisy source come first among its conflicts, well above its base rate
    flagged = {c.index for c in result.conflicts if c.kind == "preference" and c.index < 1500}
    assert flagged and len(flagged & set(wrong)) / len(flagged) > 2 * len(wrong) / 1500
    probs = [c.probability for c in result.conflicts]
    assert probs == sorted(probs)
    assert all(c.error_probability > 0.5 for c in result.conflicts)


def test_ratings_moved_far_from_their_level_are_conflicts(world):
    """Ratings moved by 3-4 stars are flagged: their predictive probability integrates over the
    distance to the cut points, which the cut points' covariance with ``theta`` keeps well known
    (with the variance of the reward alone, a reward level shifted by a constant, which the cut points
    follow, blurred every rating: none of 125 moved ratings was flagged on the noisy-operator study's
    seed 0)."""
    mdp, theta = world
    rng = np.random.default_rng(30)
    op = SyntheticOperator(mdp, theta, rng)
    items = list(op.demonstrations(3, policy_for_reward(mdp, theta)))
    stars, _ = op.star_ratings(150, max_stars=5, bin_edges=_edges(world))
    moved = set()
    for i, item in enumerate(stars):
        value = item.value
        if i % 10 == 0 and (value <= 1 or value >= 5):
            value, _ = (5 if value <= 1 else 1), moved.add(i)
        items.append(FeedbackItem("star_rating", item.counts, value, source="r"))
    fb = FeedbackSet(mdp.n_features)
    fb.extend(items)
    result = solve(mdp, fb, LIKELIHOOD)
    flagged = {c.index for c in result.conflicts if c.kind == "star_rating"}
    assert len(moved) >= 5
    assert len(flagged & moved) >= 0.6 * len(moved)
    assert len(flagged & moved) >= 0.8 * len(flagged)


def test_without_demonstrations_the_first_preference_source_is_the_reference(world):
    fb, _ = _feedback(world, n_demos=0, n_oracle=0, flip=0.1, seed=9)
    result = solve(world[0], fb, LIKELIHOOD)
    assert result.success and np.all(np.isfinite(result.theta))
    ref = [n for n in result.noise if n.fixed]
    assert len(ref) == 1 and ref[0].kind == "preference" and ref[0].rationality == 1.0
    assert ref[0].rationality_interval is None
    assert all(not n.fixed for n in result.noise if n is not ref[0])


def test_clean_consistent_feedback_has_no_conflicts_and_no_nan(world):
    fb, _ = _feedback(world, n_pref=200, n_star=80, n_oracle=30, seed=10)
    result = solve(world[0], fb, LIKELIHOOD)
    assert result.success
    assert not result.conflicts
    for est in result.noise:
        if est.error_rate is not None:
            assert est.error_rate < 0.05
    for value in (result.objective, result.primal_residual, result.dual_residual):
        assert np.isfinite(value)


def test_more_consistent_feedback_does_not_raise_the_error():
    # the constraints model's error rose with more consistent feedback (its zero margins carry no scale);
    # the likelihood model's scale comes from the demonstrations and the rationality prior
    from feedback_irl_ros.core.metrics import misprediction_error

    mdp, theta, _, op, fb = _demonstrated(8, seed=31, high=100, n_demos=2)
    errors, state = [], None
    for n in (100, 200, 400, 800):
        fb.extend(op.preferences(n - fb.preferences.n_rows))
        result = solve(mdp, fb, LIKELIHOOD, state=state)
        assert result.success
        state = result.state
        errors.append(misprediction_error(mdp, result.theta, theta))
    assert errors[-1] < errors[0]
    assert all(b <= a + 0.03 for a, b in itertools.pairwise(errors)), errors


def test_an_appended_problem_equals_a_fresh_one(world):
    items, _ = _items(world, flip=0.1, seed=13, n_pref=40, n_star=20, n_oracle=6, count_demo=True)
    fb = FeedbackSet(world[0].n_features)
    held = LikelihoodProblem(world[0], fb, l2=0.001)
    rng = np.random.default_rng(0)
    for start in range(0, len(items), 7):  # batches that bring new sources and new star levels
        fb.extend(items[start : start + 7])
        appended, rebuilt = held.sync(fb)
        assert appended == len(items[start : start + 7]) and not rebuilt
        fresh = LikelihoodProblem(world[0], fb, l2=0.001)
        for name in (
            "pref_sources",
            "star_sources",
            "oracle_sources",
            "n_eta",
            "size",
            "n_levels",
            "n_trajectory_demos",
            "n_count_demos",
            "oracle_floor",
            "demo_scale",
        ):
            assert getattr(held, name) == getattr(fresh, name), name
        for name in (
            "pref_group",
            "star_group",
            "oracle_group",
            "levels",
            "star_level",
            "visits",
            "count_phi_hat",
            "fixed",
        ):
            np.testing.assert_array_equal(getattr(held, name), getattr(fresh, name), err_msg=name)
        x = _random_point(fresh, rng)
        v1, g1 = held.evaluate(x)
        v2, g2 = fresh.evaluate(x)
        # the same arithmetic: both work on fb's own rows, visits are integer counts, and the oracle
        # floor's sum of squares (accumulated per batch) sees its 6 values in one batch in both
        assert v1 == v2 and np.array_equal(g1, g2)
    smaller = FeedbackSet(world[0].n_features)
    smaller.extend(items[:5])
    assert held.sync(smaller) == (5, True)  # not an extension: rebuilt


def test_an_append_costs_the_new_items_only(world):
    items, _ = _items(world, n_pref=300, n_star=0, n_oracle=0, seed=14)
    fb = FeedbackSet(world[0].n_features)
    fb.extend(items[:-1])
    held = LikelihoodProblem(world[0], fb, l2=0.001)
    seen = []
    original = _SourceGroups.sync

    def counting(self, sources):
        n = original(self, sources)
        seen.append(n)
        return n

    _SourceGroups.sync = counting
    try:
        fb.extend(items[-1:])
        held.sync(fb)
    finally:
        _SourceGroups.sync = original
    assert sum(seen) == 1  # one source looked up, not 300


def _screened_setup(world, monkeypatch):
    import feedback_irl_ros.core.solvers.likelihood.screening as lik

    monkeypatch.setattr(lik, "SCREEN_MIN_ROWS", 0)
    fb, _ = _feedback(world, flip=0.1, seed=15, n_pref=200, n_star=80, n_oracle=5)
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
    screen = problem._screen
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
        problem._screen = None
        ref_value, ref_grad = problem.evaluate(y)
        problem._screen = screen
        # one evaluation over fewer rows: the sums differ by rounding only
        assert value == pytest.approx(ref_value, rel=1e-12, abs=1e-9)
        np.testing.assert_allclose(grad, ref_grad, rtol=1e-9, atol=1e-9)
    # outside the ball: a full evaluation
    y = x.copy()
    y[problem.sl_theta] += 2 * radii[0] / np.sqrt(problem.n_features)
    assert problem._screen_at(y) is None
    # the conflicts from the screen's lapsed rows are those of the full evaluation
    problem._screen = None
    plain = problem.surprises(x, full_terms)
    problem.rescreen(x, radii)
    assert problem.surprises(x) == plain
    screened_violations = problem.violations(x[problem.sl_theta], problem.eta_of(x))
    problem._screen = None
    assert problem.violations(x[problem.sl_theta], problem.eta_of(x)) == screened_violations


def test_screened_and_unscreened_solves_reach_the_same_optimum(world, monkeypatch):
    import feedback_irl_ros.core.solvers.likelihood.screening as lik

    fb, _ = _feedback(world, flip=0.1, seed=16, n_pref=300, n_star=100, n_oracle=5)
    plain = solve(world[0], fb, LIKELIHOOD)
    monkeypatch.setattr(lik, "SCREEN_MIN_ROWS", 0)
    screened = solve(world[0], fb, LIKELIHOOD)
    assert plain.success and screened.success
    assert screened.objective == pytest.approx(plain.objective, rel=1e-6)
    np.testing.assert_allclose(screened.theta, plain.theta, atol=1e-3 * np.abs(plain.theta).max())
    assert {(c.kind, c.index) for c in screened.conflicts} == {
        (c.kind, c.index) for c in plain.conflicts
    }


def test_the_scale_curve_leaves_every_answer_probability_unchanged(world):
    from feedback_irl_ros.core.solvers.likelihood.scale import scaled as _scaled

    fb, _ = _feedback(world, n_oracle=0, seed=21)
    problem = LikelihoodProblem(world[0], fb, l2=0.001)
    x = _random_point(problem, np.random.default_rng(3))
    terms = problem.evaluate(x, terms=True)[3]
    for s in (-0.8, 0.5, 1.7):
        moved = problem.evaluate(_scaled(problem, x, s), terms=True)[3]
        np.testing.assert_allclose(moved.p_pref, terms.p_pref, rtol=1e-9)
        np.testing.assert_allclose(moved.p_star, terms.p_star, rtol=1e-9)


def test_the_scale_step_walks_back_along_the_curve_to_the_optimum(world):
    from feedback_irl_ros.core.solvers.likelihood.scale import scale_step as _scale_step
    from feedback_irl_ros.core.solvers.likelihood.scale import scaled as _scaled

    fb, _ = _feedback(world, n_demos=2, seed=22)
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


def test_a_chain_fed_kind_by_kind_ends_at_the_offline_optimum_in_any_order():
    """The committed ``mixed`` bag fed one kind at a time, in bounded calls like a node's slices: the cold
    restarts that run beside the warm chain (``RIVAL_SHARE``) bring it to the offline optimum in an order
    where the warm chain alone settles in a worse local optimum of the lapse mixture."""
    from pathlib import Path

    from feedback_irl_ros.offline import load_feedback

    mdp = gridworld(8)
    bag = Path(__file__).resolve().parents[2] / "bags" / "mixed"
    items = [m.item for m in load_feedback(bag, mdp).items]
    everything = FeedbackSet(mdp.n_features)
    everything.extend(items)
    offline = solve(mdp, everything, LIKELIHOOD)
    assert offline.success

    def chain(rivals: bool) -> float:
        fb, state, result = FeedbackSet(mdp.n_features), None, None
        for kind in ("demonstration", "oracle", "star_rating", "preference"):
            fb.extend([it for it in items if it.kind == kind])
            for _ in range(60):
                result = solve_likelihood(
                    mdp, fb, LIKELIHOOD, state=state, max_iterations=20, rivals=rivals
                )
                state = result.state
                assert result.iterations <= 20
                if result.success:
                    break
        assert result is not None and result.success and result.state.rival is None
        return result.objective

    assert chain(rivals=True) == pytest.approx(offline.objective, rel=1e-6)
    assert chain(rivals=False) > offline.objective + 50  # 423.3 against 176.0


def test_a_converged_rival_replaces_a_warm_chain_that_has_not_converged(world, monkeypatch):
    """A rival that has converged lower than where the warm chain stands replaces it, even before the chain
    converges (a chain stuck above it can only gain by it)."""
    from feedback_irl_ros.core.solvers.likelihood import solve as likelihood_solve

    fb, _ = _feedback(world, seed=9, n_pref=30, n_star=15, n_oracle=4)
    first = solve(world[0], fb, LIKELIHOOD)
    more, _ = _items(world, seed=10, n_demos=0, n_pref=60, n_star=30, n_oracle=8)
    fb.extend(more)  # tripled: the warm call warms up again and starts a rival
    cold = solve(world[0], fb, LIKELIHOOD)
    monkeypatch.setattr(likelihood_solve, "RIVAL_SHARE", 0.97)  # the chain gets 3% of the steps
    bound = 3 * cold.iterations
    chain_alone = likelihood_solve.solve_likelihood(
        world[0], fb, LIKELIHOOD, state=first.state, max_iterations=int(0.03 * bound), rivals=False
    )
    assert not chain_alone.success  # too few steps for the chain
    result = likelihood_solve.solve_likelihood(
        world[0], fb, LIKELIHOOD, state=first.state, max_iterations=bound
    )
    assert result.success and "replaced it" in result.message and result.state.rival is None
    assert result.objective == pytest.approx(cold.objective, rel=1e-6)
    assert result.iterations <= bound


def test_a_phase_leaves_its_held_entries_where_they_are(world):
    """The lapse-free warm-up holds the error rates and the oracle noise; directions from memory pairs
    of the full model (stored while those moved) must not move them.  They did: a warm call that warmed
    up again moved a held noise scale that its slope did not see, and its line searches accepted steps
    that changed nothing (Fig. 1, 8x8, 35 oracle values: 1,000 steps of 19 evaluations)."""
    from feedback_irl_ros.core.solvers.likelihood.optimize import _error_rate_entries, _phase

    fb, _ = _feedback(world, n_demos=2, n_pref=40, n_star=20, n_oracle=10, seed=3)
    problem = LikelihoodProblem(world[0], fb, LIKELIHOOD.l2_weight)
    cold = solve_likelihood(world[0], fb, LIKELIHOOD, problem=problem)
    memory = cold.state.memory
    held = _error_rate_entries(problem)
    held[problem.sl_oracle] = True
    assert memory.pairs and any(np.abs(s[held]).max() > 0 for s, _, _ in memory.pairs)
    x0 = problem.warm(cold.theta, cold.eta, cold.levels, cold.state.noise)
    x0[problem.sl_oracle] += 1.0  # away from their optimum, so that the gradient would move them
    x, steps, _ = _phase(problem, x0, memory, LIKELIHOOD, lambda: False, 200, held)
    assert steps > 0
    np.testing.assert_array_equal(x[held], x0[held])
