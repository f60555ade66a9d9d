"""Robust demonstrations in the likelihood model: each demonstrating source's rationality and lapse rate.

The model (:func:`feedback_irl_ros.core.solvers.likelihood.objective.demonstration_terms`): a
demonstration is its source's (Boltzmann-rational in the soft values of ``theta`` with the source's
``beta``) or, with the source's lapse rate, a uniform-policy walk; with at most ``DEMO_TRUSTED``
demonstrations every one is trusted.  A source after the first shares the operator's reward or has one
of its own (:mod:`feedback_irl_ros.core.solvers.likelihood.sources`).
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import minimize
from scipy.special import expit, logsumexp

from feedback_irl_ros.core import FeedbackItem, FeedbackSet, SolverSettings, gridworld, solve
from feedback_irl_ros.core.maxent import (
    demonstration_log_likelihoods,
    demonstration_nll,
    policy_for_reward,
)
from feedback_irl_ros.core.metrics import misprediction_error
from feedback_irl_ros.core.sampling import uniform_policy
from feedback_irl_ros.core.solvers.likelihood.objective import demonstration_terms
from feedback_irl_ros.core.solvers.likelihood.priors import (
    DEMO_EPS_PRIOR,
    DEMO_LOG_BETA_PRIOR_SD,
    DEMO_TRUSTED,
)
from feedback_irl_ros.core.solvers.likelihood.problem import LikelihoodProblem
from feedback_irl_ros.sim.feedback_items import SyntheticOperator

LIKELIHOOD = SolverSettings(model="likelihood")
TIGHT = SolverSettings(model="likelihood", eps_abs=1e-9, eps_rel=1e-9)


def _demos(op: SyntheticOperator, n: int, policy: np.ndarray, source: str, tag: str) -> list:
    return [
        FeedbackItem("demonstration", d.counts, steps=d.steps, item_id=f"{tag}{i}", source=source)
        for i, d in enumerate(op.demonstrations(n, policy))
    ]


def _walks_case(n: int = 8, seed: int = 11, clean: int = 6, walks: int = 2, prefs: int = 100):
    """Clean demonstrations and uniform walks (ids ``w*``) from one station, and clean preferences."""
    mdp = gridworld(n)
    rng = np.random.default_rng(seed)
    theta = rng.uniform(0.0, 100.0, mdp.n_states)
    op = SyntheticOperator(mdp, theta, rng)
    items = _demos(op, clean, policy_for_reward(mdp, theta), "station", "d")
    items += _demos(op, walks, uniform_policy(mdp), "station", "w")
    items += op.preferences(prefs)
    return mdp, theta, _set(mdp, items), items


def _set(mdp, items: list) -> FeedbackSet:
    fb = FeedbackSet(mdp.n_features)
    fb.extend(items)
    return fb


def _central_differences(f, x: np.ndarray, h: float = 1e-6) -> np.ndarray:
    out = np.zeros_like(x)
    for j in range(x.size):
        e = np.zeros_like(x)
        e[j] = h
        out[j] = (f(x + e) - f(x - e)) / (2 * h)
    return out


def _resumed_until_converged(mdp, fb, state, calls: int = 20):
    """Warm calls from ``state`` until one converges (a chain fed new items is checked in the next)."""
    warm = None
    for _ in range(calls):
        warm = solve(mdp, fb, LIKELIHOOD, state=state)
        state = warm.state
        if warm.success:
            break
    assert warm is not None
    return warm


def test_per_demonstration_terms_come_from_one_sweep_and_match_finite_differences():
    mdp = gridworld(4)
    rng = np.random.default_rng(1)
    theta = rng.normal(size=mdp.n_features)
    size = mdp.horizon * mdp.n_states * mdp.n_actions
    flat, owner = rng.integers(0, size, 40), rng.integers(0, 3, 40)
    visits = np.bincount(flat, minlength=size).reshape(mdp.horizon, mdp.n_states, mdp.n_actions)
    # rationality 1 and unit weights: the causal likelihood of all the visits
    ll, _, grad, _ = demonstration_log_likelihoods(mdp, theta, flat, owner, 3, np.ones_like)
    value, expected = demonstration_nll(mdp, theta, visits.astype(float))
    assert -ll.sum() == pytest.approx(value, rel=1e-12)
    np.testing.assert_allclose(grad, expected, rtol=1e-10, atol=1e-10)
    # weighted, tempered: the gradient in theta and each demonstration's slope in beta
    beta, w = np.array([0.3, 1.0, 2.5]), np.array([0.2, 0.7, 1.0])

    def at(t: np.ndarray, b: np.ndarray = beta) -> tuple:
        return demonstration_log_likelihoods(mdp, t, flat, owner, 3, lambda _: w, b)

    _, _, grad, slopes = at(theta)
    numeric = -_central_differences(lambda t: float(w @ at(t)[0]), theta)
    np.testing.assert_allclose(grad, numeric, rtol=1e-6, atol=1e-6)
    for i in range(3):
        e = np.zeros(3)
        e[i] = 1e-6
        assert slopes[i] == pytest.approx(
            (at(theta, beta + e)[0][i] - at(theta, beta - e)[0][i]) / 2e-6, rel=1e-5, abs=1e-7
        )


def test_the_objective_in_every_demonstration_variable_matches_finite_differences():
    mdp, _, fb, _ = _walks_case(n=4, clean=4, walks=2, prefs=10)
    op = SyntheticOperator(mdp, np.arange(16.0), np.random.default_rng(5))
    fb.extend(_demos(op, 2, policy_for_reward(mdp, np.arange(16.0)), "second", "s"))
    problem = LikelihoodProblem(mdp, fb, 0.001)
    assert problem.demo_sources == ["station", "second"] and problem.demo_lapse_cap > 0
    x = problem.initial() + 0.3 * np.random.default_rng(2).normal(size=problem.size)
    x[problem.fixed] = 0.0
    _, grad = problem.evaluate(x)
    numeric = _central_differences(lambda z: problem.evaluate(z)[0], x)
    numeric[problem.fixed] = 0.0
    np.testing.assert_allclose(grad, numeric, rtol=1e-6, atol=1e-6)
    assert np.all(grad[problem.sl_demo][[1, 2, 3]] != 0.0)  # lapse rates and the second's beta


def test_walks_are_flagged_and_cost_nothing():
    mdp, theta, fb, items = _walks_case()
    result = solve(mdp, fb, LIKELIHOOD)
    assert result.success
    flagged = [c for c in result.conflicts if c.kind == "demonstration"]
    assert {c.item_id for c in flagged} == {"w0", "w1"}
    assert all(c.error_probability > 0.5 and 0.0 < c.probability < 1.0 for c in flagged)
    (noise,) = [n for n in result.noise if n.kind == "demonstration"]
    assert noise.source == "station" and noise.n_items == 8 and noise.fixed
    assert noise.error_rate_interval is not None
    clean = solve(
        mdp, _set(mdp, [it for it in items if not str(it.item_id).startswith("w")]), LIKELIHOOD
    )
    assert misprediction_error(mdp, result.theta, theta) <= (
        misprediction_error(mdp, clean.theta, theta) + 0.03
    )


def test_a_planted_lapse_rate_is_recovered():
    """40 demonstrations from one station, 10 of them uniform walks: the learned lapse rate's interval
    holds the planted 25% and the walks are the flagged demonstrations."""
    mdp = gridworld(6)
    rng = np.random.default_rng(21)
    theta = rng.uniform(0.0, 100.0, mdp.n_states)
    op = SyntheticOperator(mdp, theta, rng)
    fb = FeedbackSet(mdp.n_features)
    fb.extend(_demos(op, 30, policy_for_reward(mdp, theta), "station", "d"))
    fb.extend(_demos(op, 10, uniform_policy(mdp), "station", "w"))
    result = solve(mdp, fb, LIKELIHOOD)
    assert result.success
    (noise,) = [n for n in result.noise if n.kind == "demonstration"]
    lo, hi = noise.error_rate_interval
    assert lo < 0.25 < hi and abs(noise.error_rate - 0.25) < 0.1
    flagged = {c.item_id for c in result.conflicts if c.kind == "demonstration"}
    assert flagged == {f"w{i}" for i in range(10)}


def test_a_few_demonstrations_are_trusted():
    """With at most DEMO_TRUSTED demonstrations the model is the plain causal likelihood: the lapse rates
    are held, nothing is flagged, and the objective is that of the demonstrations' own NLL."""
    mdp = gridworld(5)
    rng = np.random.default_rng(4)
    theta = rng.uniform(0.0, 100.0, mdp.n_states)
    op = SyntheticOperator(mdp, theta, rng)
    fb = FeedbackSet(mdp.n_features)
    fb.extend(_demos(op, DEMO_TRUSTED - 1, policy_for_reward(mdp, theta), "station", "d"))
    fb.extend(_demos(op, 1, uniform_policy(mdp), "station", "w"))
    fb.extend(op.oracle(20))
    problem = LikelihoodProblem(mdp, fb, 0.001)
    assert problem.demo_lapse_cap == 0.0 and problem.fixed[problem.sl_demo].all()
    result = solve(mdp, fb, LIKELIHOOD)
    assert result.success and not [c for c in result.conflicts if c.kind == "demonstration"]
    # the demonstrations' term is exactly their causal NLL (no mixture)
    nll, _ = demonstration_nll(mdp, result.theta, problem.visits)
    value, _, _, lapse, _ = demonstration_terms(problem, result.state.point)
    assert value == pytest.approx(nll, rel=1e-12) and not lapse.any()


def _independent_objective(mdp, fb: FeedbackSet, l2: float, cap: float, branches: tuple):
    """The negative log posterior of demonstrations of two sources, written from the model's definition
    alone (dense soft value iteration, no shared code): variables ``theta | log beta_1 | u_0, u_1``; the
    second source's two constants (``branches``: a reward of its own, or ours) are the problem's."""
    p = mdp.transitions.toarray().reshape(mdp.n_states, mdp.n_actions, mdp.n_states)
    demos = [np.asarray(s) for s in fb.demo_steps]
    group = np.array([0 if s == "a" else 1 for s in fb.sources["demonstration"]])
    a_prior, b_prior = DEMO_EPS_PRIOR
    k = mdp.n_features
    other, shared = branches

    def value(z: np.ndarray) -> float:
        theta, log_beta1, u = z[:k], z[k], z[k + 1 : k + 3]
        r = mdp.reward(theta)
        q = np.zeros((mdp.horizon, mdp.n_states, mdp.n_actions))
        v_next = np.zeros(mdp.n_states)
        for t in range(mdp.horizon - 1, -1, -1):
            q[t] = r + (p @ v_next if t < mdp.horizon - 1 else 0.0)
            v_next = logsumexp(q[t], axis=1)
        beta = np.array([1.0, np.exp(log_beta1)])
        e = expit(u)
        eps = cap * e
        total = 0.5 * l2 * theta @ theta + 0.5 * (log_beta1 / DEMO_LOG_BETA_PRIOR_SD) ** 2
        total -= np.sum((a_prior - 1) * np.log(e) + (b_prior - 1) * np.log1p(-e))
        by_source = np.zeros(2)
        for steps, g in zip(demos, group):
            steps = steps[steps[:, 2] >= 0]
            logits = beta[g] * q[steps[:, 0], steps[:, 1]]
            ll = np.sum(logits[np.arange(len(steps)), steps[:, 2]] - logsumexp(logits, axis=1))
            uniform = -len(steps) * np.log(mdp.n_actions)
            by_source[g] += np.logaddexp(np.log1p(-eps[g]) + ll, np.log(eps[g]) + uniform)
        # the second source: the operator's (its branch's constant), or of a reward of its own
        total -= by_source[0] + np.logaddexp(shared[1] + by_source[1], other[1])
        return float(total)

    return value


@pytest.mark.slow
def test_a_tiny_instance_matches_an_independent_solve_of_the_same_posterior():
    mdp = gridworld(3)
    rng = np.random.default_rng(8)
    theta = rng.uniform(0.0, 10.0, mdp.n_states)
    op = SyntheticOperator(mdp, theta, rng)
    fb = FeedbackSet(mdp.n_features)
    fb.extend(_demos(op, 5, policy_for_reward(mdp, theta), "a", "d"))
    fb.extend(_demos(op, 2, policy_for_reward(mdp, 0.3 * theta), "b", "n"))
    fb.extend(_demos(op, 1, uniform_policy(mdp), "b", "w"))
    result = solve(mdp, fb, TIGHT)
    assert result.success
    problem = LikelihoodProblem(mdp, fb, TIGHT.l2)
    f = _independent_objective(
        mdp, fb, TIGHT.l2, problem.demo_lapse_cap, problem.source_branches()
    )
    k = mdp.n_features
    start = np.zeros(k + 3)
    start[k + 1 :] = -2.0
    ref = minimize(f, start, method="BFGS", options={"gtol": 1e-8, "maxiter": 5000})
    assert ref.fun == pytest.approx(result.objective, rel=1e-7, abs=1e-7)
    scale = max(1.0, float(np.abs(ref.x[:k]).max()))
    # (one-hot features: a constant added to theta changes no policy, only the weak l2 prior pins it,
    # and BFGS leaves that direction first)
    centred = result.theta - result.theta.mean()
    np.testing.assert_allclose(centred, ref.x[:k] - ref.x[:k].mean(), atol=1e-3 * scale)
    noise = {n.source: n for n in result.noise if n.kind == "demonstration"}
    assert noise["b"].rationality == pytest.approx(np.exp(ref.x[k]), rel=1e-3)
    for g, name in enumerate("ab"):
        eps = problem.demo_lapse_cap * expit(ref.x[k + 1 + g])
        assert noise[name].error_rate == pytest.approx(eps, rel=1e-3, abs=1e-6)


def test_warm_and_cold_reach_the_same_optimum():
    """A warm call that takes in new demonstrations (a walk among them) ends where a cold solve of the same
    feedback does, and flags the same demonstrations."""
    mdp, _, fb, _ = _walks_case(walks=0)
    first = solve(mdp, fb, LIKELIHOOD)
    assert first.success and not [c for c in first.conflicts if c.kind == "demonstration"]
    rng = np.random.default_rng(13)  # a walk that the model calls a lapse
    op = SyntheticOperator(mdp, np.zeros(mdp.n_features), rng)
    fb.extend(_demos(op, 1, uniform_policy(mdp), "station", "w"))
    warm = _resumed_until_converged(mdp, fb, first.state)
    cold = solve(mdp, fb, LIKELIHOOD)
    assert warm.success and cold.success
    assert warm.objective == pytest.approx(cold.objective, rel=1e-6)
    scale = max(1.0, float(np.abs(cold.theta).max()))
    np.testing.assert_allclose(warm.theta, cold.theta, atol=1e-2 * scale)
    flags = [{c.item_id for c in r.conflicts if c.kind == "demonstration"} for r in (warm, cold)]
    assert flags[0] == flags[1] == {"w0"}


def _sources_case(second: str, n: int = 8, seed: int = 3, prefs: int = 100):
    """4 clean demonstrations from ``ours``, 4 from a second source (``"other"``: an operator with an
    independent reward; ``"station"``: a second clean station of ours; ids ``x*``), clean preferences."""
    mdp = gridworld(n)
    rng = np.random.default_rng(seed)
    theta = rng.uniform(0.0, 100.0, mdp.n_states)
    op = SyntheticOperator(mdp, theta, rng)
    items = _demos(op, 4, policy_for_reward(mdp, theta), "ours", "d")
    reward = rng.uniform(0.0, 100.0, mdp.n_states) if second == "other" else theta
    items += _demos(op, 4, policy_for_reward(mdp, reward), second, "x")
    items += op.preferences(prefs)
    return mdp, theta, items


def test_the_sources_mixture_matches_finite_differences_where_it_is_undecided():
    """The gradient of the objective with a second source whose two branches weigh the same at ``x``."""
    from feedback_irl_ros.core.solvers.likelihood.objective import shared_posteriors
    from feedback_irl_ros.core.solvers.likelihood.sources import OwnReward

    mdp, _, items = _sources_case("other", n=4, prefs=10)
    problem = LikelihoodProblem(mdp, _set(mdp, items), 0.001)
    x = problem.initial() + 0.3 * np.random.default_rng(2).normal(size=problem.size)
    x[problem.fixed] = 0.0
    other, shared = problem.source_branches()
    assert np.isnan(other[0]) and np.isfinite(other[1]) and np.isfinite(shared[1])
    # move the other branch's evidence to where the posterior of sharing the reward is 1/2 at x
    terms = problem.evaluate(x, terms=True)[3]
    eps = problem.demo_lapse_cap * expit(x[problem.sl_demo][1::2])[problem.demo_group]
    log_p = np.logaddexp(
        np.log(eps) + problem.demo_uniform, np.log1p(-eps) + terms.demo_log_likelihood
    )
    total = np.bincount(problem.demo_group, weights=log_p)[1]
    held = problem._own_rewards[1]
    target = shared[1] + total - np.log(0.1)  # other[1] = log(0.1) + log_evidence
    problem._own_rewards[1] = OwnReward(
        target, held.dof, held.theta, held.n_demonstrations, held.l2
    )
    problem._evaluated.clear()
    post = shared_posteriors(problem.source_branches(), problem.demo_group, log_p, 2)
    assert post[1] == pytest.approx(0.5, abs=1e-9)
    _, grad = problem.evaluate(x)
    numeric = _central_differences(lambda z: problem.evaluate(z)[0], x)
    numeric[problem.fixed] = 0.0
    np.testing.assert_allclose(grad, numeric, rtol=1e-6, atol=1e-6)


def test_a_sources_own_reward_evidence_is_its_demonstrations_map_and_occam_factor():
    """:func:`.sources.own_reward` against an independent maximisation of the same log posterior."""
    from feedback_irl_ros.core.maxent import demonstration_fisher
    from feedback_irl_ros.core.solvers.likelihood.sources import own_reward

    mdp, _, items = _sources_case("other", n=4, prefs=0)
    problem = LikelihoodProblem(mdp, _set(mdp, items[4:8]), 0.001)
    out = own_reward(mdp, problem.visits, 0.001, 4)

    def f(t: np.ndarray) -> tuple[float, np.ndarray]:
        v, g = demonstration_nll(mdp, t, problem.visits)
        return v + 0.0005 * t @ t, g + 0.001 * t

    ref = minimize(f, np.zeros(mdp.n_features), jac=True, method="BFGS", options={"gtol": 1e-9})
    eig = np.linalg.eigvalsh(demonstration_fisher(mdp, ref.x, problem.visits))
    eig = np.clip(eig, 0.0, None)
    expected = -ref.fun - 0.5 * np.sum(np.log1p(eig / 0.001))
    assert out.log_evidence == pytest.approx(expected, rel=1e-3)  # (at the fit's tolerance)
    assert 0.0 < out.dof < mdp.n_features and out.dof == pytest.approx(
        np.sum(eig / (eig + 0.001)), rel=1e-3
    )


@pytest.mark.slow
@pytest.mark.parametrize("seed", [3, 4])
def test_another_operator_is_found_and_a_second_station_is_not(seed: int):
    """The demonstrations of an operator with an independent reward are flagged (and cost little);
    those of a second clean station are not."""
    mdp, theta, items = _sources_case("other", seed=seed)
    result = solve(mdp, _set(mdp, items), LIKELIHOOD)
    assert result.success
    flagged = {c.item_id for c in result.conflicts if c.kind == "demonstration"}
    assert flagged == {f"x{i}" for i in range(4)}
    assert all(c.error_probability > 0.9 for c in result.conflicts if c.kind == "demonstration")
    noise = {n.source: n for n in result.noise if n.kind == "demonstration"}
    assert noise["ours"].other_reward is None and noise["other"].other_reward > 0.9
    without = solve(
        mdp, _set(mdp, [it for it in items if not str(it.item_id).startswith("x")]), LIKELIHOOD
    )
    assert misprediction_error(mdp, result.theta, theta) <= (
        misprediction_error(mdp, without.theta, theta) + 0.05
    )
    mdp, theta, items = _sources_case("station", seed=seed)
    result = solve(mdp, _set(mdp, items), LIKELIHOOD)
    assert result.success and not [c for c in result.conflicts if c.kind == "demonstration"]
    noise = {n.source: n for n in result.noise if n.kind == "demonstration"}
    assert noise["station"].other_reward < 0.1


@pytest.mark.slow
@pytest.mark.parametrize("second", ["other", "station"])
def test_warm_and_cold_agree_on_a_second_source(second: str):
    """A warm call that meets a second source's demonstrations ends where a cold solve does, with the
    same flags (the warm chain's basin and both of the cold solve's are compared)."""
    mdp, _, items = _sources_case(second)
    answers = [it for it in items if it.kind != "demonstration"]
    ours = [it for it in items if it.kind == "demonstration" and it.source == "ours"]
    theirs = [it for it in items if it.kind == "demonstration" and it.source != "ours"]
    fb = _set(mdp, ours + answers)
    first = solve(mdp, fb, LIKELIHOOD)
    assert first.success
    fb.extend(theirs)
    warm = _resumed_until_converged(mdp, fb, first.state)
    cold = solve(mdp, fb, LIKELIHOOD)
    assert warm.success and cold.success
    # (the lapse mixture has shallow local optima inside a basin: 8x8 seed 3, station, 0.036 nats)
    assert warm.objective == pytest.approx(cold.objective, rel=1e-3)
    flags = [{c.item_id for c in r.conflicts if c.kind == "demonstration"} for r in (warm, cold)]
    assert flags[0] == flags[1] == ({f"x{i}" for i in range(4)} if second == "other" else set())


def test_the_learn_summary_and_the_status_name_another_operators_reward():
    """``other_reward`` in the ``learn`` summary line and in ``as_dict`` (result file, learner_status)."""
    from feedback_irl_ros.core.solvers.types import NoiseEstimate
    from feedback_irl_ros.offline import noise_line

    est = NoiseEstimate(
        "demonstration", "other", 4, rationality=1.0, error_rate=0.05, other_reward=0.99
    )
    assert "another operator's reward 0.99" in noise_line(est)
    assert est.as_dict()["other_reward"] == 0.99
    assert "another operator" not in noise_line(
        NoiseEstimate("demonstration", "ours", 4, error_rate=0.1)
    )
