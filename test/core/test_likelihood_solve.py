"""The likelihood model's solve (``likelihood/solve.py``, ``optimize.py``): optimum, warm starts, slices.

The optimum against scipy's L-BFGS-B on the whole problem (an independent solver); warm and
cold starts and bounded slices against each other; the cold restart beside a warm chain.
"""

from __future__ import annotations

import numpy as np
import pytest
from likelihood_cases import LIKELIHOOD, case_feedback, case_items, random_point
from scipy.optimize import minimize

from feedback_irl_ros.core import (
    FeedbackItem,
    FeedbackSet,
    SolverSettings,
    SolveStatus,
    gridworld,
    solve,
)
from feedback_irl_ros.core.lbfgs import LBFGSMemory
from feedback_irl_ros.core.solvers import SolverState
from feedback_irl_ros.core.solvers.likelihood.objective import lapse_posteriors
from feedback_irl_ros.core.solvers.likelihood.optimize import minimize_posterior
from feedback_irl_ros.core.solvers.likelihood.problem import LikelihoodProblem
from feedback_irl_ros.core.solvers.likelihood.solve import solve_likelihood
from feedback_irl_ros.sim.feedback_items import SyntheticOperator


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
    fb, _ = case_feedback((mdp, theta), seed=4)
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
        fb, _ = case_feedback(world, flip=flip, seed=seed)
        result = solve(world[0], fb, LIKELIHOOD)
        problem = LikelihoodProblem(world[0], fb, l2=LIKELIHOOD.l2)
        ref_value, _ = _independent_optimum(problem, problem.cold(LBFGSMemory(20), lambda: False))
        assert result.objective <= ref_value + 1e-3 * abs(ref_value), (seed, flip)


@pytest.mark.parametrize("flip", [0.0, 0.1])
def test_warm_and_cold_reach_the_same_optimum(world, flip):
    fb, _ = case_feedback(world, flip=flip, seed=5)
    first = solve(world[0], fb, LIKELIHOOD)
    more, _ = case_items(
        world, flip=flip, seed=6, n_demos=0, n_pref=10, n_star=5, n_oracle=2, oracle_source="new"
    )
    fb.extend(more)  # +20%, and a new oracle source
    chain = solve(world[0], fb, LIKELIHOOD, state=first.state)
    cold = solve(world[0], fb, LIKELIHOOD)
    # the chain converged on feedback no cold solve has seen: a cold restart beside it checks it next
    assert chain.chain_converged and not chain.success and chain.resumable
    warm = solve(world[0], fb, LIKELIHOOD, state=chain.state)
    assert warm.success and cold.success and warm.warm_start and not cold.warm_start
    if flip == 0:  # one optimum
        assert warm.objective == pytest.approx(cold.objective, rel=1e-7)
        np.testing.assert_allclose(warm.theta, cold.theta, atol=1e-3 * np.abs(cold.theta).max())
    else:  # wrong answers give the lapse mixture local optima: warm may find a better one, never a worse
        assert warm.objective <= cold.objective * (1 + 1e-7)
    assert {(n.kind, n.source) for n in warm.noise} >= {("oracle", "new"), ("oracle", "m")}
    # a new source of a known kind starts no cold restart beside the chain (RIVAL_SHARE): warm is cheaper
    assert chain.n_evaluations < cold.n_evaluations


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

    fb, _ = case_feedback(world, seed=3, n_pref=30, n_star=10, n_oracle=0)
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

    fb, _ = case_feedback(world, flip=0.2, seed=3, n_pref=200, n_star=10, n_oracle=0)
    first = solve(world[0], fb, LIKELIHOOD)
    more, injected = case_items(
        world, flip=0.2, seed=8, n_demos=0, n_pref=40, n_star=0, n_oracle=0
    )
    fb.extend(more)
    problem = LikelihoodProblem(world[0], fb, l2=LIKELIHOOD.l2)
    x = problem.warm(first.theta, first.eta, first.levels, first.state.noise)
    posterior, _, _ = lapse_posteriors(problem, x, "preference", np.arange(200, 240))
    assert len(injected) >= 5 and np.count_nonzero(posterior > 0.5) >= 5
    assert not surprising_new_rows(problem, x, first.state.held_rows)


def test_trusted_answers_are_plain_bradley_terry_and_ordered_logit(world):
    """Trusted answers lose their lapse terms; the gradient still matches finite differences, and the error
    rates see none of them (with every answer trusted, only their priors)."""
    fb, _ = case_feedback(world, flip=0.3, seed=4)
    problem = LikelihoodProblem(world[0], fb, l2=0.01)
    x = random_point(problem, np.random.default_rng(5))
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
    fb, _ = case_feedback(world, seed=7)  # no wrong answers: one optimum (see the warm/cold test)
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
    fb, _ = case_feedback(world, seed=8)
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


@pytest.mark.slow
@pytest.mark.parametrize("check", [True, False])
def test_a_chain_fed_in_bursts_is_checked_by_a_cold_restart(check, monkeypatch):
    """``malformed_contradictory`` (200 preferences, 50 ratings, some of them contradictory) fed in
    bursts of one kind, in bounded calls, then calls without new feedback: the cold restart that checks
    a chain fed since the last cold solve (``CHECK_RIVALS``) ends at least as low as a cold solve; the
    chain alone converged 18 nats above it with these bursts (docs/decisions/010)."""
    from pathlib import Path

    from feedback_irl_ros.core.solvers.likelihood import solve as likelihood_solve
    from feedback_irl_ros.offline import load_feedback

    monkeypatch.setattr(likelihood_solve, "CHECK_RIVALS", check)
    mdp = gridworld(8)
    bag = Path(__file__).resolve().parents[2] / "bags" / "malformed_contradictory"
    items = [m.item for m in load_feedback(bag, mdp).items]
    everything = FeedbackSet(mdp.n_features)
    everything.extend(items)
    offline = solve(mdp, everything, LIKELIHOOD)
    rng = np.random.default_rng(1)
    queues = {
        k: [it for it in items if it.kind == k]
        for k in ("demonstration", "preference", "star_rating")
    }
    fb, state, result, calls = FeedbackSet(mdp.n_features), None, None, 0
    while any(queues.values()):
        for kind, queue in queues.items():
            n = int(rng.integers(1, 60))
            if queue[:n]:
                fb.extend(queue[:n])
                bound = int(rng.choice([5, 30, 1000]))
                result = solve_likelihood(mdp, fb, LIKELIHOOD, state=state, max_iterations=bound)
                state, calls = result.state, calls + 1
            queues[kind] = queue[n:]
    assert result is not None
    for _ in range(10):  # calls without new feedback, each long enough for a whole check
        if result.success:
            break
        result = solve_likelihood(mdp, fb, LIKELIHOOD, state=result.state)
    assert result.success and result.state.rival is None
    if check:
        assert result.objective <= offline.objective * (1 + 1e-7)
        assert result.state.verified_items == len(items)
    else:
        assert result.objective > offline.objective + 10


def test_a_converged_rival_replaces_a_warm_chain_that_has_not_converged(world, monkeypatch):
    """A rival that has converged lower than where the warm chain stands replaces it, even before the chain
    converges (a chain stuck above it can only gain by it)."""
    from feedback_irl_ros.core.solvers.likelihood import solve as likelihood_solve

    fb, _ = case_feedback(world, seed=9, n_pref=30, n_star=15, n_oracle=4)
    first = solve(world[0], fb, LIKELIHOOD)
    more, _ = case_items(world, seed=10, n_demos=0, n_pref=60, n_star=30, n_oracle=8)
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

    fb, _ = case_feedback(world, n_demos=2, n_pref=40, n_star=20, n_oracle=10, seed=3)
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
