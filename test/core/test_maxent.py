"""Tests of soft value iteration, visitation, the MaxEnt dual and isolated MaxEnt IRL."""

from __future__ import annotations

import numpy as np
import pytest

from feedback_irl_ros.core.feedback import FeedbackSet, SparseCounts
from feedback_irl_ros.core.gridworld import gridworld
from feedback_irl_ros.core.maxent import (
    demonstration_fisher,
    demonstration_nll,
    expected_feature_counts,
    feature_step_covariance,
    maxent_dual,
    policy_for_reward,
    soft_value_iteration,
    state_action_visitation,
)
from feedback_irl_ros.core.mdp import MDP
from feedback_irl_ros.core.solvers import SolverSettings, SolveStatus, solve, solve_isolated


def random_sa_mdp(seed: int, n_states=7, n_actions=3, n_features=5, horizon=6) -> MDP:
    rng = np.random.default_rng(seed)
    p = rng.random((n_states, n_actions, n_states)) ** 4
    p[rng.random(p.shape) < 0.4] = 0.0
    p[:, :, 0] += 1e-3
    p /= p.sum(axis=2, keepdims=True)
    feats = rng.normal(size=(n_states, n_actions, n_features))
    init = rng.random(n_states)
    return MDP.from_arrays(p, feats, init / init.sum(), horizon)


def brute_force_dual(mdp: MDP, theta: np.ndarray, phi_hat: np.ndarray) -> float:
    """``G = log Z - theta . phi_hat`` by explicit dense loops, independent of maxent.py."""
    p = mdp.transition_matrix()
    r = mdp.reward(theta)
    v = np.zeros(mdp.n_states)
    for _ in range(mdp.horizon):
        q = r + p @ v
        v = np.log(np.exp(q).sum(axis=1))
    return float(mdp.initial @ v - theta @ phi_hat)


def central_difference(f, x: np.ndarray, h: float = 1e-5) -> np.ndarray:
    g = np.empty_like(x)
    for i in range(x.size):
        e = np.zeros_like(x)
        e[i] = h
        g[i] = (f(x + e) - f(x - e)) / (2 * h)
    return g


def rel_err(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.linalg.norm(a - b) / max(np.linalg.norm(b), 1e-12))


# -------------------------------------------------------------- gradient
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_dual_gradient_gridworld_finite_difference(seed):
    mdp = gridworld(3, horizon=5)
    rng = np.random.default_rng(seed)
    theta = rng.normal(size=mdp.n_features)
    phi_hat = rng.random(mdp.n_features)
    phi_hat *= mdp.horizon / phi_hat.sum()
    value, grad = maxent_dual(mdp, theta, phi_hat)
    fd = central_difference(lambda x: maxent_dual(mdp, x, phi_hat)[0], theta)
    assert rel_err(grad, fd) < 1e-6
    assert value == pytest.approx(brute_force_dual(mdp, theta, phi_hat), rel=1e-12, abs=1e-12)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_dual_gradient_state_action_features_finite_difference(seed):
    mdp = random_sa_mdp(seed)
    assert not mdp.state_only_features
    rng = np.random.default_rng(100 + seed)
    theta = rng.normal(size=mdp.n_features)
    phi_hat = rng.normal(size=mdp.n_features)
    value, grad = maxent_dual(mdp, theta, phi_hat)
    fd = central_difference(lambda x: maxent_dual(mdp, x, phi_hat)[0], theta)
    assert rel_err(grad, fd) < 1e-6
    assert value == pytest.approx(brute_force_dual(mdp, theta, phi_hat), rel=1e-12, abs=1e-12)


def test_dual_gradient_random_state_only_features():
    rng = np.random.default_rng(7)
    base = random_sa_mdp(7)
    mdp = MDP.from_arrays(
        base.transition_matrix(), rng.normal(size=(base.n_states, 3)), base.initial, 4
    )
    theta = rng.normal(size=3)
    phi_hat = rng.normal(size=3)
    _, grad = maxent_dual(mdp, theta, phi_hat)
    fd = central_difference(lambda x: maxent_dual(mdp, x, phi_hat)[0], theta)
    assert rel_err(grad, fd) < 1e-6


def test_dual_consistent_with_soft_value_iteration_and_visitation():
    mdp = random_sa_mdp(11)
    rng = np.random.default_rng(11)
    theta = rng.normal(size=mdp.n_features)
    phi_hat = rng.normal(size=mdp.n_features)
    sv = soft_value_iteration(mdp, mdp.reward(theta))
    d = state_action_visitation(mdp, sv.policy)
    value, grad = maxent_dual(mdp, theta, phi_hat)
    assert value == pytest.approx(float(mdp.initial @ sv.v[0] - theta @ phi_hat), rel=1e-12)
    np.testing.assert_allclose(
        grad, expected_feature_counts(mdp, d) - phi_hat, rtol=1e-10, atol=1e-12
    )
    # the gradient is zero when phi_hat is the policy's own expectation
    _, g0 = maxent_dual(mdp, theta, expected_feature_counts(mdp, d))
    assert np.abs(g0).max() < 1e-12


# ------------------------------------------------- policies and visitation
@pytest.mark.parametrize("make", [lambda: gridworld(3, horizon=5), lambda: random_sa_mdp(3)])
def test_policies_and_visitation_normalised(make):
    mdp = make()
    rng = np.random.default_rng(5)
    theta = rng.normal(size=mdp.n_features) * 3
    sv = soft_value_iteration(mdp, mdp.reward(theta))
    assert sv.q.shape == sv.policy.shape == (mdp.horizon, mdp.n_states, mdp.n_actions)
    assert sv.v.shape == (mdp.horizon, mdp.n_states)
    assert np.all(sv.policy >= 0)
    np.testing.assert_allclose(sv.policy.sum(axis=2), 1.0, atol=1e-12)
    np.testing.assert_allclose(np.log(np.exp(sv.q).sum(axis=2)), sv.v, atol=1e-10)
    d = state_action_visitation(mdp, sv.policy)
    np.testing.assert_allclose(d.sum(axis=(1, 2)), 1.0, atol=1e-12)
    assert np.all(d >= 0)
    np.testing.assert_allclose(d[0].sum(axis=1), mdp.initial, atol=1e-14)
    # the state distribution propagates through the dynamics
    p = mdp.transition_matrix()
    for t in range(mdp.horizon - 1):
        np.testing.assert_allclose(
            d[t + 1].sum(axis=1), np.einsum("sa,sap->p", d[t], p), atol=1e-12
        )
    # counts sum to the horizon for one-hot features
    if mdp.state_only_features:
        assert expected_feature_counts(mdp, d).sum() == pytest.approx(mdp.horizon)


def test_policy_prefers_high_reward_state():
    mdp = gridworld(3, horizon=4)
    theta = np.zeros(9)
    theta[8] = 5.0
    pi = policy_for_reward(mdp, theta)
    # from state 5 (right column, middle row), "down" leads to the rewarding corner
    assert pi[0, 5].argmax() == 1
    # from state 7 (bottom row, middle), "right"
    assert pi[0, 7].argmax() == 3
    # final step: state-only features give a uniform policy
    np.testing.assert_allclose(pi[-1], 0.2, atol=1e-14)


# ---------------------------------------------------------- log-space stability
@pytest.mark.parametrize("scale", [1e3, 1e5])
@pytest.mark.parametrize("make", [lambda: gridworld(4, horizon=8), lambda: random_sa_mdp(9)])
def test_large_rewards_stay_finite(scale, make):
    mdp = make()
    rng = np.random.default_rng(0)
    theta = rng.uniform(-1, 1, mdp.n_features) * scale
    phi_hat = np.abs(rng.normal(size=mdp.n_features))
    value, grad = maxent_dual(mdp, theta, phi_hat)
    assert np.isfinite(value)
    assert np.all(np.isfinite(grad))
    sv = soft_value_iteration(mdp, mdp.reward(theta))
    assert (
        np.all(np.isfinite(sv.q)) and np.all(np.isfinite(sv.v)) and np.all(np.isfinite(sv.policy))
    )
    np.testing.assert_allclose(sv.policy.sum(axis=2), 1.0, atol=1e-12)
    d = state_action_visitation(mdp, sv.policy)
    assert np.all(np.isfinite(d))
    np.testing.assert_allclose(d.sum(axis=(1, 2)), 1.0, atol=1e-10)
    # soft values exceed the hard (max) values by at most log(A) per step
    q_hard = np.empty_like(sv.q)
    p = mdp.transition_matrix()
    r = mdp.reward(theta)
    v = np.zeros(mdp.n_states)
    for t in range(mdp.horizon - 1, -1, -1):
        q_hard[t] = r + p @ v
        v = q_hard[t].max(axis=1)
    hard_v0 = q_hard[0].max(axis=1)
    assert np.all(sv.v[0] >= hard_v0 - 1e-9 * scale)
    assert np.all(sv.v[0] <= hard_v0 + mdp.horizon * np.log(mdp.n_actions) + 1e-9 * scale)


def test_large_rewards_policy_is_greedy():
    mdp = gridworld(3, horizon=3)
    theta = np.zeros(9)
    theta[2] = 1e5  # top-right corner
    pi = policy_for_reward(mdp, theta)
    assert np.all(np.isfinite(pi))
    assert pi[0, 1, 3] == pytest.approx(1.0)  # state 1: go right
    assert pi[0, 5, 0] == pytest.approx(1.0)  # state 5: go up


# ------------------------------------------------------------ isolated IRL
@pytest.fixture(scope="module")
def isolated_problem():
    mdp = gridworld(4, horizon=6)
    rng = np.random.default_rng(42)
    true_theta = rng.uniform(0.0, 2.0, mdp.n_features)
    true_policy = policy_for_reward(mdp, true_theta)
    phi_hat = expected_feature_counts(mdp, state_action_visitation(mdp, true_policy))
    return mdp, true_theta, true_policy, phi_hat


def test_isolated_irl_from_exact_counts_recovers_policy_lbfgs(isolated_problem):
    mdp, true_theta, true_policy, phi_hat = isolated_problem
    theta, _, _ = solve_isolated(mdp, phi_hat, l2=1e-6, gtol=1e-10)
    pi = policy_for_reward(mdp, theta)
    assert np.abs(pi - true_policy).max() < 1e-3
    # the learned expected counts match the demonstrated ones
    _, grad = maxent_dual(mdp, theta, phi_hat)
    assert np.abs(grad).max() < 1e-4


def test_isolated_irl_from_exact_counts_recovers_policy_admm(isolated_problem):
    mdp, true_theta, true_policy, phi_hat = isolated_problem
    fs = FeedbackSet(mdp.n_features)
    fs.add_demonstration(SparseCounts.from_dense(phi_hat))
    np.testing.assert_allclose(fs.phi_hat, phi_hat)
    res = solve(mdp, fs, SolverSettings(model="constraints", l2=1e-6, eps_abs=1e-9, eps_rel=1e-9))
    assert res.status == SolveStatus.CONVERGED
    assert np.all(np.isfinite(res.theta))
    pi = policy_for_reward(mdp, res.theta)
    assert np.abs(pi - true_policy).max() < 1e-3
    # no constraints: nothing violated, no eta, no multipliers
    assert res.eta.size == 0
    assert all(v == 0.0 for v in res.max_violation.values())
    assert res.primal_residual == 0.0


def test_isolated_objective_not_worse_than_truth(isolated_problem):
    mdp, true_theta, _, phi_hat = isolated_problem
    l2 = 1e-3
    theta, _, _ = solve_isolated(mdp, phi_hat, l2=l2, gtol=1e-10)

    def obj(x):
        return maxent_dual(mdp, x, phi_hat)[0] + 0.5 * l2 * x @ x

    assert obj(theta) <= obj(true_theta) + 1e-10
    # shifting the one-hot reward by a constant leaves G unchanged, so l2 picks the minimum-norm shift
    g_shift = maxent_dual(mdp, true_theta + 3.0, phi_hat)[0]
    assert g_shift == pytest.approx(maxent_dual(mdp, true_theta, phi_hat)[0], abs=1e-9)


@pytest.mark.parametrize("dense", [True, False])
def test_step_covariance_is_the_sum_of_each_steps_feature_covariance(dense):
    """Against explicit loops over the visitation: ``sum_t sum_{s,a} D_t (phi - m_t)(phi - m_t)^T``."""
    mdp = random_sa_mdp(3) if dense else gridworld(4, horizon=5)
    theta = np.random.default_rng(0).normal(size=mdp.n_features)
    visitation = state_action_visitation(mdp, policy_for_reward(mdp, theta))
    feats = mdp.feature_matrix.reshape(mdp.n_states, -1, mdp.n_features)
    expected = np.zeros((mdp.n_features, mdp.n_features))
    for d_t in visitation:
        phis = [
            (d_t[s, a], feats[s, a % feats.shape[1]])
            for s in range(mdp.n_states)
            for a in range(mdp.n_actions)
        ]
        mean = sum(w * f for w, f in phis)
        expected += sum(w * np.outer(f - mean, f - mean) for w, f in phis)
    np.testing.assert_allclose(feature_step_covariance(mdp, theta), expected, atol=1e-12)


def test_step_covariance_vanishes_where_no_count_can_change():
    """One-hot state features sum to one: ``theta + c`` changes no policy, and the matrix is zero along it."""
    mdp = gridworld(5)
    theta = np.random.default_rng(1).normal(size=mdp.n_features)
    cov = feature_step_covariance(mdp, theta)
    ones = np.ones(mdp.n_features)
    assert np.abs(cov @ ones).max() < 1e-10 * np.abs(cov).max()
    assert np.linalg.eigvalsh(cov).min() > -1e-10
    assert np.diag(cov).min() > 0  # the per-feature variances (what it replaced) are all positive


def test_a_line_search_never_accepts_a_step_that_changes_nothing():
    """Backtracking to a step below the resolution of ``f`` made the Armijo bound round to ``f`` itself;
    the step was accepted though nothing moved, and the next direction was the same.  Here the
    gradient claims a descent that the values do not show (as a direction along a held entry did)."""
    from feedback_irl_ros.core.lbfgs import LBFGSMemory, minimize_lbfgs

    def lying(x: np.ndarray) -> tuple[float, np.ndarray]:
        return 1.0 + 1e6 * float(x[1]) ** 2, np.array([0.0, -1.0])

    out = minimize_lbfgs(lying, np.zeros(2), LBFGSMemory(5), gtol=1e-9, max_iterations=5)
    assert out.iterations == 0 and not out.converged
    assert out.evaluations <= 31  # one line search
    np.testing.assert_array_equal(out.x, np.zeros(2))


def test_a_memory_model_keeps_frozen_entries_in_place():
    from feedback_irl_ros.core.lbfgs import LBFGSMemory, MemoryModel

    memory = LBFGSMemory(5)
    memory.push(np.array([1.0, 2.0, 0.0]), np.array([2.0, 1.0, 0.5]))
    frozen = np.array([False, True, False])
    g = np.array([1.0, 0.0, 1.0])  # a held entry has no gradient ...
    assert MemoryModel(memory, None).direction(g)[1] != 0.0  # ... yet the pair moves it
    d = MemoryModel(memory, None, frozen=frozen).direction(g)
    assert d[1] == 0.0 and float(g @ d) < 0.0


def _nll_hessian(mdp: MDP, theta: np.ndarray, visits: np.ndarray, h: float = 1e-5) -> np.ndarray:
    """The Hessian of :func:`demonstration_nll` by central differences of its gradient."""
    k = mdp.n_features
    out = np.zeros((k, k))
    for i in range(k):
        e = np.zeros(k)
        e[i] = h
        out[:, i] = (
            demonstration_nll(mdp, theta + e, visits)[1]
            - demonstration_nll(mdp, theta - e, visits)[1]
        ) / (2 * h)
    return 0.5 * (out + out.T)


@pytest.mark.parametrize("dense", [False, True])
def test_the_demonstration_fisher_is_the_hessian_at_the_policy_own_visitation(dense: bool):
    """Where the counts are the policy's own expected visitation, the terms of the Hessian beyond the
    Fisher information (weighted by how far each demonstrated action's successors are from the
    policy's) cancel exactly: both must agree."""
    mdp = random_sa_mdp(5) if dense else gridworld(4, horizon=6)
    theta = np.random.default_rng(2).normal(size=mdp.n_features) * 2.0
    visits = 3.0 * state_action_visitation(mdp, policy_for_reward(mdp, theta))
    fisher = demonstration_fisher(mdp, theta, visits)
    hessian = _nll_hessian(mdp, theta, visits)
    np.testing.assert_allclose(fisher, hessian, atol=1e-7 * np.abs(hessian).max())
    assert np.linalg.eigvalsh(fisher).min() > -1e-10 * np.abs(fisher).max()


def test_the_demonstration_fisher_sees_only_the_demonstrated_choices():
    """One demonstrated step carries the curvature of that one choice alone; a reward shift by a constant
    (one-hot state features sum to one) changes no policy and has none; no demonstration, none."""
    mdp = gridworld(4, horizon=5)
    theta = np.random.default_rng(3).normal(size=mdp.n_features)
    visits = np.zeros((mdp.horizon, mdp.n_states, mdp.n_actions))
    assert not demonstration_fisher(mdp, theta, visits).any()
    visits[1, 5, 2] = 1.0
    fisher = demonstration_fisher(mdp, theta, visits)
    # one choice among the actions: rank at most A - 1
    assert np.linalg.matrix_rank(fisher, tol=1e-10 * np.abs(fisher).max()) <= mdp.n_actions - 1
    assert np.abs(fisher @ np.ones(mdp.n_features)).max() < 1e-10 * np.abs(fisher).max()
    # at the last step a state-only reward no longer depends on the action: nothing to learn there
    last = np.zeros_like(visits)
    last[-1, 5, 2] = 1.0
    assert not demonstration_fisher(mdp, theta, last).any()


def test_a_demonstrated_choice_value_change_is_the_first_order_change_of_its_soft_value():
    from feedback_irl_ros.core.maxent import demonstrated_choices

    mdp = random_sa_mdp(7)
    rng = np.random.default_rng(8)
    theta, step = rng.normal(size=mdp.n_features), 1e-6 * rng.normal(size=mdp.n_features)
    visits = np.zeros((mdp.horizon, mdp.n_states, mdp.n_actions))
    visits[0, 2, 1] = visits[3, 4, 0] = 1.0
    choices = demonstrated_choices(mdp, theta, visits)
    q0 = soft_value_iteration(mdp, mdp.reward(theta)).q
    q1 = soft_value_iteration(mdp, mdp.reward(theta + step)).q
    moved = np.abs(q1[[0, 3], [2, 4]] - q0[[0, 3], [2, 4]]).max()
    assert choices.value_change(step) == pytest.approx(moved, rel=1e-4)
