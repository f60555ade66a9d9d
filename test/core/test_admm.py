"""The ADMM solver against an independent constrained solver, plus warm starts, limits, conflicts, metrics.

The reference solver is scipy's SLSQP over ``(theta, eta)`` jointly, with the exact
objective ``G(theta) + l2/2 |theta|^2`` from :func:`maxent_dual` and the constraint
rows of :func:`build_constraints` -- nothing of the ADMM machinery (multipliers,
penalties, eta-step, L-BFGS) is shared.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.linalg as sla
from scipy.optimize import minimize

from feedback_irl_ros.core.feedback import FeedbackItem, FeedbackSet, SparseCounts
from feedback_irl_ros.core.gridworld import gridworld
from feedback_irl_ros.core.maxent import maxent_dual, policy_for_reward
from feedback_irl_ros.core.metrics import misprediction_error, misprediction_probability
from feedback_irl_ros.core.sampling import sample_trajectories, uniform_policy
from feedback_irl_ros.core.solvers import (
    SolveResult,
    SolverSettings,
    SolverState,
    SolveStatus,
    regularized_objective,
    solve,
    solve_isolated,
)
from feedback_irl_ros.core.solvers.constraints.system import build_constraints
from feedback_irl_ros.sim.feedback_items import SyntheticOperator

TIGHT = dict(eps_abs=1e-8, eps_rel=1e-8)
L2 = 0.01


# ------------------------------------------------------------------ helpers
def make_problem(
    n,
    horizon,
    seed,
    n_pref=0,
    n_star=0,
    n_oracle=0,
    *,
    n_demo=3,
    scale=1.0,
    oracle_length=3,
    max_stars=4,
):
    mdp = gridworld(n, horizon=horizon)
    rng = np.random.default_rng(seed)
    theta = rng.uniform(0.0, scale, mdp.n_features)
    op = SyntheticOperator(mdp, theta, rng)
    fs = FeedbackSet(mdp.n_features)
    fs.extend(op.demonstrations(n_demo, policy_for_reward(mdp, theta)))
    edges = None
    if n_pref:
        fs.extend(op.preferences(n_pref))
    if n_star:
        items, edges = op.star_ratings(n_star, max_stars=max_stars)
        fs.extend(items)
    if n_oracle:
        fs.extend(op.oracle(n_oracle, length=oracle_length))
    return mdp, fs, theta, op, edges


def objective(mdp, fs, theta, l2=L2):
    return maxent_dual(mdp, theta, fs.phi_hat)[0] + 0.5 * l2 * float(theta @ theta)


def independent_rows(a: np.ndarray) -> np.ndarray:
    """Indices of a maximal linearly independent subset of the rows of ``a`` (QR with pivoting)."""
    if a.shape[0] == 0:
        return np.zeros(0, int)
    _, r, piv = sla.qr(a.T, pivoting=True, mode="economic")
    d = np.abs(np.diag(r))
    rank = int(np.sum(d > 1e-10 * d.max()))
    return np.sort(piv[:rank])


def reference_solve(mdp, fs, l2=L2):
    """SLSQP on min G + l2/2|theta|^2 s.t. the constraint rows; returns (theta, eta, objective)."""
    sys_ = build_constraints(fs)
    k, n_eta = mdp.n_features, sys_.n_thresholds
    jac = np.zeros((sys_.n_rows, k + n_eta))
    jac[:, :k] = sys_.a.toarray()
    has = np.flatnonzero(sys_.eta_index >= 0)
    jac[has, k + sys_.eta_index[has]] = sys_.eta_coef[has]
    ineq = np.flatnonzero(sys_.active & ~sys_.equality)
    eq = np.flatnonzero(sys_.equality)
    eq = eq[
        independent_rows(jac[eq])
    ]  # consistent data: dependent equalities carry no information

    def fun(z):
        v, g = maxent_dual(mdp, z[:k], fs.phi_hat)
        th = z[:k]
        return v + 0.5 * l2 * th @ th, np.concatenate([g + l2 * th, np.zeros(n_eta)])

    cons = []
    if ineq.size:
        cons.append(
            dict(
                type="ineq",
                fun=lambda z: -sys_.residual(z[:k], z[k:])[ineq],
                jac=lambda z: -jac[ineq],
            )
        )
    if eq.size:
        cons.append(
            dict(type="eq", fun=lambda z: sys_.residual(z[:k], z[k:])[eq], jac=lambda z: jac[eq])
        )
    z0 = np.zeros(k + n_eta)
    if n_eta:
        z0[k:] = np.arange(n_eta)  # any increasing start
    res = minimize(
        fun, z0, jac=True, method="SLSQP", constraints=cons, options=dict(maxiter=2000, ftol=1e-14)
    )
    assert res.success or res.status == 8, res.message
    theta, eta = res.x[:k], res.x[k:]
    h = sys_.residual(theta, eta)
    viol = np.where(sys_.equality, np.abs(h), np.maximum(h, 0.0))
    assert float(viol[sys_.active].max(initial=0.0)) < 1e-7, "reference solution infeasible"
    return theta, eta, objective(mdp, fs, theta, l2)


def natural_violations(
    fs: FeedbackSet, theta: np.ndarray, eta: np.ndarray, levels: np.ndarray
) -> dict:
    """Largest violation per kind in reward units, computed from the raw feedback rows (not constraints.py)."""
    out = {"preference": 0.0, "oracle": 0.0, "star_rating": 0.0}
    if fs.preferences.n_rows:
        out["preference"] = float(np.maximum(-(fs.preferences.matrix() @ theta), 0.0).max())
    if fs.oracle.n_rows:
        out["oracle"] = float(np.abs(fs.oracle.matrix() @ theta - fs.oracle.values).max())
    if fs.star_ratings.n_rows:
        x = fs.star_ratings.matrix() @ theta
        stars = fs.star_ratings.values
        lv = np.unique(stars)
        np.testing.assert_array_equal(lv, levels)
        assert eta.shape == (lv.size - 1,)
        worst = 0.0
        for j in range(lv.size - 1):
            worst = max(
                worst,
                float(np.max(x[stars == lv[j]] - eta[j])),
                float(np.max(eta[j] - x[stars == lv[j + 1]])),
            )
        out["star_rating"] = max(worst, 0.0)
    return out


def assert_finite_result(res: SolveResult) -> None:
    assert np.all(np.isfinite(res.theta)), res.theta
    assert np.all(np.isfinite(res.eta))
    for lam in res.multipliers.values():
        assert np.all(np.isfinite(lam))
    assert math.isfinite(res.objective) and math.isfinite(res.penalty) and math.isfinite(res.rho)
    assert not math.isnan(res.primal_residual) and not math.isnan(res.dual_residual)
    assert all(math.isfinite(v) for v in res.max_violation.values())
    assert np.all(np.isfinite(res.state.theta)) and np.all(np.isfinite(res.state.eta))
    assert isinstance(res.message, str) and res.message


def rel(a: float, b: float) -> float:
    return abs(a - b) / max(1.0, abs(b))


MIXES = {"prefs": (20, 0, 0), "stars": (0, 20, 0), "oracle": (0, 0, 12), "all": (15, 15, 6)}

# (grid side, horizon, mix, seed): small instances that exercise every constraint kind
REFERENCE_CASES = [
    (3, 5, "prefs", 0),
    (3, 5, "prefs", 1),
    (4, 5, "prefs", 1),
    (5, 4, "prefs", 2),
    (3, 4, "stars", 0),
    (3, 4, "stars", 2),
    (4, 5, "stars", 1),
    (3, 5, "oracle", 0),
    (3, 5, "oracle", 2),
    (4, 5, "oracle", 2),
    (5, 4, "oracle", 2),
    (3, 4, "all", 0),
    (3, 4, "all", 2),
    (3, 5, "all", 1),
    (4, 5, "all", 1),
    (5, 8, "all", 0),
]


# ------------------------------------------- agreement with an independent solver
@pytest.mark.parametrize("n, horizon, mix, seed", REFERENCE_CASES)
def test_matches_independent_constrained_solver(n, horizon, mix, seed):
    n_pref, n_star, n_oracle = MIXES[mix]
    if (n, horizon) == (5, 8):
        n_pref, n_star, n_oracle = 30, 30, 10
    mdp, fs, _, _, _ = make_problem(n, horizon, seed, n_pref, n_star, n_oracle)
    res = solve(mdp, fs, SolverSettings(model="constraints", l2=L2, **TIGHT))
    assert_finite_result(res)
    assert res.status == SolveStatus.CONVERGED, res.message
    assert res.success
    ref_theta, _, ref_obj = reference_solve(mdp, fs)
    # the objective reported is G + l2/2 |theta|^2 at the returned theta
    assert res.objective == pytest.approx(objective(mdp, fs, res.theta), rel=1e-12, abs=1e-12)
    assert rel(res.objective, ref_obj) < 1e-5, (res.objective, ref_obj)
    # strictly convex objective: theta itself is unique
    assert np.abs(res.theta - ref_theta).max() < 1e-3
    # every constraint holds, checked from the raw feedback with the returned reward levels
    viol = natural_violations(fs, res.theta, res.eta, res.levels)
    assert max(viol.values()) < 1e-4, viol
    assert max(res.max_violation.values()) < 1e-4, res.max_violation
    for kind in viol:
        assert res.max_violation[kind] == pytest.approx(viol[kind], abs=1e-9)


def test_constraints_are_binding_in_reference_cases():
    """Guard against a vacuous comparison: the constraints change the optimum."""
    for n, horizon, mix, seed in [(3, 5, "prefs", 0), (3, 4, "stars", 0), (3, 5, "oracle", 0)]:
        mdp, fs, _, _, _ = make_problem(n, horizon, seed, *MIXES[mix])
        res = solve(mdp, fs, SolverSettings(model="constraints", l2=L2, **TIGHT))
        free_theta, _, _ = solve_isolated(mdp, fs.phi_hat, l2=L2, gtol=1e-10)
        assert res.objective > objective(mdp, fs, free_theta) + 1e-6
        assert max(np.abs(m).max(initial=0.0) for m in res.multipliers.values()) > 1e-6


def _newton_polish(
    mdp, phi_hat: np.ndarray, theta: np.ndarray, l2: float, h: float = 1e-5
) -> np.ndarray:
    """One Newton step on G + l2/2 |theta|^2 with a central-difference Hessian (K is tiny here).

    scipy's L-BFGS-B stops on its relative-decrease test near |grad| ~ 1e-8, a little above or below
    depending on the scipy version (1.01e-8 with Ubuntu 24.04's scipy 1.11.4, 9.6e-9 with 1.17); from
    there one Newton step reaches the float64 floor, so the reference does not depend on scipy.
    """

    def grad(x: np.ndarray) -> np.ndarray:
        return maxent_dual(mdp, x, phi_hat)[1] + l2 * x

    eye = np.eye(theta.size) * h
    hessian = np.column_stack([(grad(theta + e) - grad(theta - e)) / (2 * h) for e in eye])
    return theta - np.linalg.solve(0.5 * (hessian + hessian.T), grad(theta))


def test_demonstrations_only_tight_tolerance_converges():
    """No constraints, eps = 1e-8: a smooth strongly convex problem whose optimum is attainable to
    |grad| < 1e-8 in float64; ADMM should report CONVERGED within a few iterations, not stall."""
    mdp, fs, _, _, _ = make_problem(3, 4, 0)
    assert fs.n_constraint_rows == 0
    ref_theta, _, _ = solve_isolated(mdp, fs.phi_hat, l2=L2, gtol=1e-12)
    ref_theta = _newton_polish(mdp, fs.phi_hat, ref_theta, L2)
    v, g = maxent_dual(mdp, ref_theta, fs.phi_hat)
    assert np.abs(g + L2 * ref_theta).max() < 1e-8  # the tolerance is attainable in float64
    res = solve(mdp, fs, SolverSettings(model="constraints", l2=L2, **TIGHT), max_iterations=50)
    assert_finite_result(res)
    assert np.abs(res.theta - ref_theta).max() < 1e-5
    assert res.status == SolveStatus.CONVERGED, (
        res.status,
        res.iterations,
        res.n_evaluations,
        res.dual_residual,
    )


def test_constrained_optimum_satisfies_kkt():
    mdp, fs, _, _, _ = make_problem(4, 5, 1, *MIXES["all"])
    res = solve(mdp, fs, SolverSettings(model="constraints", l2=L2, **TIGHT))
    assert res.status == SolveStatus.CONVERGED
    sys_ = build_constraints(fs)
    lam = np.concatenate(
        [res.multipliers[b] for b in ("preference", "oracle", "star_under", "star_over")]
    )
    h = sys_.residual(res.theta, res.eta)
    ineq = sys_.active & ~sys_.equality
    assert np.all(lam[ineq] >= 0)
    assert np.all(lam[~sys_.active] == 0)
    # complementary slackness
    assert np.abs(lam[ineq] * h[ineq]).max() < 1e-5
    # stationarity in theta and in eta
    _, g = maxent_dual(mdp, res.theta, fs.phi_hat)
    grad = g + L2 * res.theta + sys_.a.T @ lam
    assert np.abs(grad).max() < 1e-5
    has = sys_.eta_index >= 0
    g_eta = np.bincount(
        sys_.eta_index[has], weights=sys_.eta_coef[has] * lam[has], minlength=sys_.n_thresholds
    )
    assert np.abs(g_eta).max() < 1e-5


# --------------------------------------------------------------- warm starts
@pytest.fixture(scope="module")
def growing_problem():
    mdp, fs, theta, op, edges = make_problem(4, 5, 1, 20, 20, 6)
    settings = SolverSettings(model="constraints", l2=L2, **TIGHT)
    first = solve(mdp, fs, settings)
    assert first.status == SolveStatus.CONVERGED
    before = fs.snapshot()
    # append 10% more of every kind (same rating scale)
    fs.extend(op.preferences(2))
    fs.extend(op.star_ratings(2, max_stars=4, bin_edges=edges)[0])
    fs.extend(op.oracle(1, length=3))
    return mdp, before, fs, settings, first


def test_warm_start_after_append_equals_cold(growing_problem):
    mdp, before, fs, settings, first = growing_problem
    assert fs.counts_by_kind()["preference"] == before.counts_by_kind()["preference"] + 2
    warm = solve(mdp, fs, settings, state=first.state)
    cold = solve(mdp, fs, settings)
    for r in (warm, cold):
        assert_finite_result(r)
        assert r.status == SolveStatus.CONVERGED
    assert warm.warm_start and not cold.warm_start
    assert rel(warm.objective, cold.objective) < 1e-6
    assert np.abs(warm.theta - cold.theta).max() < 1e-3
    # the multiplier layout grew with the feedback
    for block, size in build_constraints(fs).block_sizes.items():
        assert warm.multipliers[block].shape == (size,)
    assert warm.state.total_iterations == first.state.total_iterations + warm.iterations


def test_warm_start_on_unchanged_feedback_stays_put(growing_problem):
    mdp, before, _, settings, first = growing_problem
    again = solve(mdp, before, settings, state=first.state)
    assert again.status == SolveStatus.CONVERGED
    assert rel(again.objective, first.objective) < 1e-8
    assert np.abs(again.theta - first.theta).max() < 1e-6
    # resuming a converged state on the same feedback should be (almost) free
    assert again.iterations <= 5, (again.iterations, again.n_evaluations)


def test_warm_start_when_a_new_rating_level_appears():
    """A new middle star level re-indexes the reward levels; the warm start must still reach the optimum."""
    mdp, fs, theta, op, _ = make_problem(3, 4, 0, 10, 0, 0)
    rng = np.random.default_rng(5)
    segs = [op.counts(t) for t in sample_trajectories(mdp, uniform_policy(mdp), 12, rng)]
    vals = np.array([c.dot(theta) for c in segs])
    order = np.argsort(vals)
    for i in order[:4]:
        fs.add_star_rating(segs[i], 1)
    for i in order[8:]:
        fs.add_star_rating(segs[i], 5)
    settings = SolverSettings(model="constraints", l2=L2, **TIGHT)
    first = solve(mdp, fs, settings)
    assert first.status == SolveStatus.CONVERGED
    np.testing.assert_array_equal(first.levels, [1, 5])
    for i in order[4:8]:
        fs.add_star_rating(segs[i], 3)
    warm = solve(mdp, fs, settings, state=first.state)
    cold = solve(mdp, fs, settings)
    assert warm.status == cold.status == SolveStatus.CONVERGED
    np.testing.assert_array_equal(warm.levels, [1, 3, 5])
    assert warm.eta.shape == (2,)
    assert rel(warm.objective, cold.objective) < 1e-6
    assert np.abs(warm.theta - cold.theta).max() < 1e-3
    assert max(natural_violations(fs, warm.theta, warm.eta, warm.levels).values()) < 1e-4


def test_state_round_trips_through_arrays(growing_problem):
    mdp, before, fs, settings, first = growing_problem
    arrays = first.state.to_arrays()
    restored = SolverState.from_arrays({k: np.asarray(v) for k, v in arrays.items()})
    np.testing.assert_array_equal(restored.theta, first.state.theta)
    for b, lam in first.state.multipliers.items():
        np.testing.assert_array_equal(restored.multipliers[b], lam)
    res = solve(mdp, fs, settings, state=restored)  # no L-BFGS memory: still reaches the optimum
    cold = solve(mdp, fs, settings)
    assert res.status == SolveStatus.CONVERGED
    assert rel(res.objective, cold.objective) < 1e-6


def test_state_arrays_hold_the_multipliers_sparsely_and_dense_ones_still_load(growing_problem):
    mdp, before, fs, settings, first = growing_problem
    arrays = first.state.to_arrays()
    for b, lam in first.state.multipliers.items():
        assert int(arrays[f"lam_{b}_size"]) == lam.size
        assert (
            arrays[f"lam_{b}_index"].size == arrays[f"lam_{b}_value"].size == np.count_nonzero(lam)
        )
    dense = {k: v for k, v in arrays.items() if not k.startswith("lam_")}
    dense.update(
        {f"lam_{b}": lam for b, lam in first.state.multipliers.items()}
    )  # a checkpoint of before
    for form in (arrays, dense):
        restored = SolverState.from_arrays(form)
        for b, lam in first.state.multipliers.items():
            np.testing.assert_array_equal(restored.multipliers[b], lam)
    bad = dict(arrays, lam_preference_index=np.asarray([10**6]))
    with pytest.raises(ValueError, match="lam_preference_index"):
        SolverState.from_arrays(bad)


def test_state_from_a_larger_feedback_set_is_rejected(growing_problem):
    mdp, before, fs, settings, _ = growing_problem
    big = solve(mdp, fs, settings, max_iterations=1)
    with pytest.raises(ValueError, match="multipliers"):
        solve(mdp, before, settings, state=big.state)
    bad = SolverState(
        theta=np.zeros(3), eta=np.zeros(0), levels=np.zeros(0), multipliers={}, rho=1.0
    )
    with pytest.raises(ValueError, match="theta"):
        solve(mdp, fs, settings, state=bad)


# ----------------------------------------------------------- bounded slices
@pytest.fixture(scope="module")
def slice_problem():
    mdp, fs, _, _, _ = make_problem(3, 5, 1, 15, 15, 6)
    settings = SolverSettings(model="constraints", l2=L2, **TIGHT)
    one = solve(mdp, fs, settings)
    assert one.status == SolveStatus.CONVERGED
    return mdp, fs, settings, one


def test_iteration_slices_reach_the_same_optimum(slice_problem):
    mdp, fs, settings, one = slice_problem
    res = solve(mdp, fs, settings, max_iterations=2)
    calls = 1
    while res.status == SolveStatus.ITERATION_LIMIT:
        assert res.iterations == 2
        assert res.resumable and not res.success
        assert_finite_result(res)
        res = solve(mdp, fs, settings, state=res.state, max_iterations=2)
        calls += 1
        assert calls < 200
    assert res.status == SolveStatus.CONVERGED
    assert calls > 1
    assert rel(res.objective, one.objective) < 1e-6
    assert np.abs(res.theta - one.theta).max() < 1e-3


def run_in_time_slices(mdp, fs, settings, seconds, max_calls):
    res = solve(mdp, fs, settings, max_seconds=seconds)
    calls = 1
    while res.status != SolveStatus.CONVERGED and calls < max_calls:
        assert res.status == SolveStatus.TIME_LIMIT, res.message
        assert res.resumable
        assert_finite_result(res)
        res = solve(mdp, fs, settings, state=res.state, max_seconds=seconds)
        calls += 1
    return res, calls


def test_time_slices_reach_the_same_optimum(slice_problem):
    """Tight tolerance, wall-clock slices of a fifth of what one unbounded call takes."""
    mdp, fs, settings, one = slice_problem
    seconds = max(one.seconds / 5, 0.003)
    res, calls = run_in_time_slices(mdp, fs, settings, seconds, 150)
    assert res.status == SolveStatus.CONVERGED, (calls, res.state.total_iterations, one.iterations)
    assert calls > 1
    assert rel(res.objective, one.objective) < 1e-6
    assert np.abs(res.theta - one.theta).max() < 1e-3


def test_time_slices_reach_the_same_optimum_moderate_tolerance(medium_problem):
    mdp, fs, _, _, _ = medium_problem
    settings = SolverSettings(model="constraints", l2=L2, eps_abs=1e-6, eps_rel=1e-6)
    one = solve(mdp, fs, settings)
    assert one.status == SolveStatus.CONVERGED
    res, calls = run_in_time_slices(mdp, fs, settings, max(one.seconds / 5, 0.003), 200)
    assert res.status == SolveStatus.CONVERGED, (calls, res.state.total_iterations, one.iterations)
    assert calls > 1
    assert rel(res.objective, one.objective) < 1e-5
    assert np.abs(res.theta - one.theta).max() < 1e-2


def test_callback_can_stop_and_resume(slice_problem):
    mdp, fs, settings, one = slice_problem
    seen = []

    def cb(it, rp, rd):
        seen.append((it, rp, rd))
        return len(seen) >= 1

    res = solve(mdp, fs, settings, callback=cb)
    if res.status != SolveStatus.CONVERGED:
        assert res.status == SolveStatus.STOPPED and res.resumable
        assert res.iterations == 1 and len(seen) == 1
        assert seen[0][0] == 1 and seen[0][1] >= 0 and seen[0][2] >= 0
        res = solve(mdp, fs, settings, state=res.state)
    assert res.status == SolveStatus.CONVERGED
    assert rel(res.objective, one.objective) < 1e-6


# ------------------------------------------------------------ time budget
@pytest.fixture(scope="module")
def medium_problem():
    return make_problem(6, 10, 0, 100, 60, 10)


@pytest.fixture(scope="module")
def large_problem():
    """A 16x16 grid, T = 20, 720 constraints: one solve takes far longer than 0.05 s."""
    return make_problem(16, 20, 0, 500, 200, 20, oracle_length=5, n_demo=5)


def test_time_limit_returns_resumable_state(large_problem):
    mdp, fs, _, _, _ = large_problem
    settings = SolverSettings(model="constraints", l2=L2, eps_abs=1e-7, eps_rel=1e-7)
    res = solve(mdp, fs, settings, max_seconds=0.05)
    assert res.status == SolveStatus.TIME_LIMIT
    assert res.resumable and not res.success
    assert "time" in res.message
    assert_finite_result(res)
    assert res.state.theta.shape == (mdp.n_features,)
    for block, size in build_constraints(fs).block_sizes.items():
        assert res.state.multipliers[block].shape == (size,)
    # the state resumes: further iterations continue from it
    more = solve(mdp, fs, settings, state=res.state, max_iterations=2)
    assert more.status in (SolveStatus.ITERATION_LIMIT, SolveStatus.CONVERGED)
    assert more.iterations >= 1
    assert more.state.total_iterations == res.state.total_iterations + more.iterations
    assert_finite_result(more)
    assert more.objective != res.objective


def test_zero_time_budget(medium_problem):
    mdp, fs, _, _, _ = medium_problem
    res = solve(mdp, fs, SolverSettings(model="constraints"), max_seconds=0.0)
    assert res.status == SolveStatus.TIME_LIMIT
    assert res.iterations == 0
    assert_finite_result(res)
    np.testing.assert_array_equal(res.theta, np.zeros(mdp.n_features))


# -------------------------------------------------------- contradictory data
def flipped_preference_problem(seed, n_pref=30, flip_fraction=0.3):
    mdp = gridworld(4, horizon=8)
    rng = np.random.default_rng(seed)
    theta = rng.uniform(0.0, 10.0, mdp.n_features)
    op = SyntheticOperator(mdp, theta, rng)
    fs = FeedbackSet(mdp.n_features)
    fs.extend(op.demonstrations(20, policy_for_reward(mdp, theta)))
    prefs = op.preferences(n_pref)
    flipped = np.zeros(n_pref, bool)
    flipped[rng.permutation(n_pref)[: round(flip_fraction * n_pref)]] = True
    for i, item in enumerate(prefs):
        a, b = item.counts
        if flipped[i]:
            a, b = b, a
        fs.add(FeedbackItem("preference", (a, b), item_id=f"pref-{i}"))
    return mdp, fs, theta, flipped


@pytest.mark.parametrize("cap", [0.1, 1.0])
def test_flipped_preferences_with_cap_converge_and_flag_conflicts(cap):
    n_conf = n_conf_flipped = n_flipped = n_total = 0
    for seed in range(4):
        mdp, fs, _, flipped = flipped_preference_problem(seed)
        res = solve(mdp, fs, SolverSettings(model="constraints", multiplier_cap=cap))
        assert_finite_result(res)
        assert res.status == SolveStatus.CONVERGED, res.message
        assert np.all(res.multipliers["preference"] <= cap + 1e-12)
        assert np.all(res.multipliers["preference"] >= 0)
        for c in res.conflicts:
            assert c.kind == "preference"
            assert c.item_id == f"pref-{c.index}"
            # a conflict is a multiplier within 1e-9 of the cap (report.py)
            assert c.multiplier == pytest.approx(cap, rel=1e-9)
        idx = np.array([c.index for c in res.conflicts], int)
        assert len(set(idx.tolist())) == idx.size
        n_conf += idx.size
        n_conf_flipped += int(flipped[idx].sum())
        n_flipped += int(flipped.sum())
        n_total += flipped.size
        assert res.penalty >= 0
    base_rate = n_flipped / n_total
    assert n_conf > 0
    precision = n_conf_flipped / n_conf
    assert precision > base_rate + 0.15, (precision, base_rate)


def l1_reference(mdp, fs, l2, cap):
    """SLSQP with slacks: min G + l2/2|theta|^2 + C sum t  s.t. t >= h(theta), t >= 0 (preference rows)."""
    sys_ = build_constraints(fs)
    k, m = mdp.n_features, sys_.n_rows
    a = sys_.a.toarray()

    def fun(z):
        v, g = maxent_dual(mdp, z[:k], fs.phi_hat)
        return v + 0.5 * l2 * z[:k] @ z[:k] + cap * z[k:].sum(), np.concatenate(
            [g + l2 * z[:k], np.full(m, cap)]
        )

    jac = np.hstack([-a, np.eye(m)])
    res = minimize(
        fun,
        np.zeros(k + m),
        jac=True,
        method="SLSQP",
        constraints=[dict(type="ineq", fun=lambda z: z[k:] - a @ z[:k], jac=lambda z: jac)],
        bounds=[(None, None)] * k + [(0, None)] * m,
        options=dict(maxiter=3000, ftol=1e-15),
    )
    assert res.success or res.status == 8, res.message
    assert np.all(res.x[k:] - a @ res.x[:k] >= -1e-8)
    return res.x[:k], float(res.fun)


@pytest.mark.parametrize("seed, cap", [(0, 1.0), (1, 0.1)])
def test_capped_solution_is_the_exact_l1_penalty_optimum(seed, cap):
    mdp, fs, _, _ = flipped_preference_problem(seed)
    res = solve(mdp, fs, SolverSettings(model="constraints", l2=L2, multiplier_cap=cap, **TIGHT))
    assert res.status == SolveStatus.CONVERGED
    ref_theta, ref_val = l1_reference(mdp, fs, L2, cap)
    sys_ = build_constraints(fs)
    viol = np.maximum(sys_.residual(res.theta, res.eta), 0.0)
    assert res.penalty == pytest.approx(cap * viol.sum(), rel=1e-9, abs=1e-12)
    assert rel(res.objective + res.penalty, ref_val) < 1e-6
    assert np.abs(res.theta - ref_theta).max() < 1e-3


def test_capped_consistent_data_has_no_conflicts():
    mdp, fs, _, _, _ = make_problem(3, 5, 0, *MIXES["prefs"])
    hard = solve(mdp, fs, SolverSettings(model="constraints", l2=L2, **TIGHT))
    capped = solve(
        mdp, fs, SolverSettings(model="constraints", l2=L2, multiplier_cap=100.0, **TIGHT)
    )
    assert capped.status == SolveStatus.CONVERGED
    assert capped.conflicts == ()
    assert rel(capped.objective, hard.objective) < 1e-6


def test_hard_constraints_never_report_conflicts():
    mdp, fs, _, _ = flipped_preference_problem(0, n_pref=10)
    res = solve(mdp, fs, SolverSettings(model="constraints"), max_iterations=300)
    assert res.conflicts == ()
    assert_finite_result(res)


def _demo_set(mdp, seed=0):
    rng = np.random.default_rng(seed)
    theta = rng.uniform(0, 1, mdp.n_features)
    op = SyntheticOperator(mdp, theta, rng)
    fs = FeedbackSet(mdp.n_features)
    fs.extend(op.demonstrations(3, policy_for_reward(mdp, theta)))
    return fs


def test_two_oracle_values_for_one_segment_are_infeasible():
    mdp = gridworld(3, horizon=5)
    fs = _demo_set(mdp)
    seg = SparseCounts.from_pairs([0, 1, 4], [1.0, 2.0, 1.0])
    fs.add_oracle(seg, 1.0, item_id="a")
    fs.add_oracle(seg, 2.0, item_id="b")
    res = solve(mdp, fs, SolverSettings(model="constraints"), max_iterations=400)
    assert res.status == SolveStatus.INFEASIBLE
    assert res.iterations < 400
    assert "infeasible" in res.message
    assert not res.success and not res.resumable
    assert_finite_result(res)
    assert res.max_violation["oracle"] > 0.1


def test_a_residual_stalled_by_cut_short_theta_steps_is_not_called_infeasible():
    # feasible feedback, but every theta-step is cut to one quasi-Newton step at the maximum penalty:
    # the primal residual stalls for want of theta-steps, not because the constraints contradict
    mdp = gridworld(5, horizon=8)
    rng = np.random.default_rng(0)
    theta = rng.uniform(0, 100, mdp.n_features)
    op = SyntheticOperator(mdp, theta, rng)
    fs = FeedbackSet(mdp.n_features)
    fs.extend(op.demonstrations(3, policy_for_reward(mdp, theta)))
    fs.extend(op.preferences(200))
    fs.extend(op.star_ratings(100)[0])
    settings = SolverSettings(model="constraints", rho=1e5, rho_max=1e5, inner_iterations=1)
    res = solve(mdp, fs, settings, max_iterations=60)
    assert res.status == SolveStatus.ITERATION_LIMIT and res.resumable
    assert_finite_result(res)
    # given real theta-steps, the same data converges
    assert solve(mdp, fs, SolverSettings(model="constraints")).success


def test_oracle_values_contradicting_a_preference_are_infeasible():
    mdp = gridworld(3, horizon=5)
    fs = _demo_set(mdp, seed=1)
    a = SparseCounts.from_pairs([0, 3], [2.0, 1.0])
    b = SparseCounts.from_pairs([4, 8], [1.0, 2.0])
    fs.add_oracle(a, 1.0)
    fs.add_oracle(b, 2.0)
    fs.add_preference(a, b)  # a >= b contradicts r(a) = 1 < r(b) = 2
    res = solve(mdp, fs, SolverSettings(model="constraints"), max_iterations=400)
    assert res.status == SolveStatus.INFEASIBLE
    assert res.iterations < 400
    assert "infeasible" in res.message
    assert_finite_result(res)


def test_infeasible_data_with_cap_converges():
    mdp = gridworld(3, horizon=5)
    fs = _demo_set(mdp)
    seg = SparseCounts.from_pairs([0, 1, 4], [1.0, 2.0, 1.0])
    fs.add_oracle(seg, 1.0, item_id="a")
    fs.add_oracle(seg, 2.0, item_id="b")
    res = solve(mdp, fs, SolverSettings(model="constraints", multiplier_cap=1.0))
    assert res.status == SolveStatus.CONVERGED
    assert_finite_result(res)
    # the L1 fit puts the segment's reward between the two values; the disagreeing row(s) sit at the cap
    r = seg.dot(res.theta)
    assert 1.0 - 1e-4 <= r <= 2.0 + 1e-4
    flagged = {c.item_id for c in res.conflicts}
    assert flagged and flagged <= {"a", "b"}
    for c in res.conflicts:
        assert c.kind == "oracle" and abs(c.multiplier) == pytest.approx(1.0)


# --------------------------------------------------------- no NaN, ever
def test_large_reward_scale_stays_finite():
    mdp, fs, theta, _, _ = make_problem(4, 10, 3, 20, 20, 6, scale=100.0, oracle_length=10)
    assert np.abs(fs.oracle.values).max() > 100
    res = solve(mdp, fs, SolverSettings(model="constraints"), max_iterations=200)
    assert_finite_result(res)
    assert res.status in (SolveStatus.CONVERGED, SolveStatus.ITERATION_LIMIT)


def test_demonstrations_only_and_empty_feedback():
    mdp = gridworld(3, horizon=4)
    fs = FeedbackSet(mdp.n_features)
    res = solve(mdp, fs, SolverSettings(model="constraints"))  # no feedback at all: phi_hat = 0
    assert_finite_result(res)
    assert res.status == SolveStatus.CONVERGED
    # G = E[V_1] falls without bound along theta = -c 1; only l2 keeps the optimum finite:
    # by symmetry theta = -c 1 with T + l2 K c ... = 0, i.e. c = T / (l2 K)
    np.testing.assert_allclose(
        res.theta,
        -mdp.horizon / (SolverSettings(model="constraints").l2 * mdp.n_features),
        rtol=1e-4,
    )


@pytest.mark.parametrize(
    "kwargs, field",
    [
        (dict(l2=-1.0), "l2"),
        (dict(l2=np.nan), "l2"),
        (dict(rho=0.0), "rho"),
        (dict(rho=np.inf), "rho"),
        (dict(rho=-2.0), "rho"),
        (dict(eps_abs=-1e-6), "eps_abs"),
        (dict(eps_rel=np.nan), "eps_rel"),
        (dict(eps_abs=0.0, eps_rel=0.0), "eps_abs"),
        (dict(multiplier_cap=0.0), "multiplier_cap"),
        (dict(multiplier_cap=-1.0), "multiplier_cap"),
        (dict(multiplier_cap=np.nan), "multiplier_cap"),
        (dict(max_iterations=0), "max_iterations"),
        (dict(inner_iterations=0), "inner_iterations"),
        (dict(rho_min=0.0), "rho_min"),
        (dict(rho_max=-1.0), "rho_max"),
        (dict(rho_min=10.0, rho_max=1.0), "rho_min"),
        (dict(rho_growth=np.nan), "rho_growth"),
        (dict(rho_growth=0.5), "rho_growth"),
        (dict(balance_ratio=np.nan), "balance_ratio"),
        (dict(stall_iterations=0), "stall_iterations"),
    ],
    ids=lambda v: v if isinstance(v, str) else "-".join(f"{k}={w}" for k, w in v.items()),
)
def test_settings_reject_bad_values(kwargs, field):
    with pytest.raises(ValueError, match=field):
        SolverSettings(model="constraints", **kwargs)


def test_settings_defaults_and_cap():
    s = SolverSettings(model="constraints")
    assert s.cap == np.inf
    assert SolverSettings(model="constraints", multiplier_cap=2.5).cap == 2.5
    assert s.l2 > 0


# ------------------------------------------------------------- misprediction
def test_misprediction_error_basics():
    mdp = gridworld(5, horizon=20)
    rng = np.random.default_rng(0)
    theta = rng.uniform(0, 100, mdp.n_features)
    assert misprediction_error(mdp, theta, theta) == 0.0
    assert misprediction_error(mdp, np.zeros(mdp.n_features), theta) > 0.3
    # shifting a one-hot reward by a constant does not change the policy
    assert misprediction_error(mdp, theta + 7.0, theta) == pytest.approx(0.0, abs=1e-9)
    # an inverted reward is worse than no reward
    assert misprediction_error(mdp, -theta, theta) > misprediction_error(
        mdp, np.zeros(mdp.n_features), theta
    )


def test_misprediction_counts_equivalent_actions_as_correct():
    mdp = gridworld(3, horizon=3)
    theta = np.zeros(9)
    theta[0] = 10.0  # top-left corner
    true_pi = policy_for_reward(mdp, theta)
    # in the corner the best move is "up" (index 0, first on ties); "left" and "stay" are the same choice
    assert true_pi[0, 0].argmax() == 0
    pi = true_pi.copy()
    pi[:, 0] = 0.0
    pi[:, 0, 4] = 1.0  # always "stay" in the corner
    det = true_pi.copy()
    det[:, 0] = 0.0
    det[:, 0, 0] = 1.0  # always "up" in the corner
    assert misprediction_probability(mdp, pi, true_pi) == pytest.approx(
        misprediction_probability(mdp, det, true_pi)
    )
    wrong = det.copy()
    wrong[:, 0] = 0.0
    wrong[:, 0, 1] = 1.0  # "down": a different choice
    diff = misprediction_probability(mdp, wrong, true_pi) - misprediction_probability(
        mdp, det, true_pi
    )
    assert diff == pytest.approx(1.0 / 9.0)  # one of 9 states wrong at every step t < T


@pytest.mark.parametrize("seed", [0, 1])
def test_misprediction_falls_when_preferences_are_added(seed):
    mdp = gridworld(5, horizon=20)
    rng = np.random.default_rng(seed)
    theta = rng.uniform(0, 100, mdp.n_features)
    op = SyntheticOperator(mdp, theta, rng)
    fs = FeedbackSet(mdp.n_features)
    fs.extend(op.demonstrations(2, policy_for_reward(mdp, theta)))
    demos_only = solve(mdp, fs, SolverSettings(model="constraints"))
    assert demos_only.status == SolveStatus.CONVERGED
    fs.extend(op.preferences(500))
    with_prefs = solve(mdp, fs, SolverSettings(model="constraints"), state=demos_only.state)
    assert with_prefs.status == SolveStatus.CONVERGED
    assert_finite_result(with_prefs)
    e0 = misprediction_error(mdp, demos_only.theta, theta)
    e1 = misprediction_error(mdp, with_prefs.theta, theta)
    assert e0 > 0
    assert e1 < e0 - 0.1, (e0, e1)
    # every preference holds to the solver's primal tolerance: eps_abs + eps_rel max|A theta| in scaled
    # units, i.e. times the row norm in reward units
    settings = SolverSettings(model="constraints")
    sys_ = build_constraints(fs)
    h = sys_.residual(with_prefs.theta, with_prefs.eta)
    tol = settings.eps_abs + settings.eps_rel * max(
        float(np.abs(sys_.a @ with_prefs.theta).max()), 1.0
    )
    assert float(np.max(h)) <= tol * (1 + 1e-9), (float(np.max(h)), tol)
    assert with_prefs.max_violation["preference"] <= float(
        np.max(np.maximum(h, 0) * sys_.scale)
    ) * (1 + 1e-9)


def test_regularized_objective_matches_reported_objective():
    mdp, fs, _, _, _ = make_problem(3, 4, 0, *MIXES["all"])
    settings = SolverSettings(model="constraints", l2=L2)
    res = solve(mdp, fs, settings)
    assert regularized_objective(mdp, fs, res.theta, settings) == pytest.approx(
        res.objective, rel=1e-12
    )


def test_warm_resolve_after_a_small_append_needs_far_fewer_evaluations():
    """The node's regime: re-solve after ~1% more feedback, warm from the last state.

    Counts evaluations (deterministic), not seconds.  Measured: warm/cold = 0.25 (108 of 434) summed over
    these seeds; the paper-scale figures are in benchmarks/README.md.
    """
    warm_total = cold_total = 0
    for seed in range(4):
        rng = np.random.default_rng(seed)
        mdp = gridworld(8)
        theta = rng.uniform(0, 100, mdp.n_features)
        op = SyntheticOperator(mdp, theta, rng)
        fs = FeedbackSet(mdp.n_features)
        fs.extend(op.demonstrations(10, policy_for_reward(mdp, theta)))
        fs.extend(op.preferences(400))
        stars, edges = op.star_ratings(400)
        fs.extend(stars)
        first = solve(mdp, fs, SolverSettings(model="constraints"))
        fs.extend(op.preferences(4))
        fs.extend(op.star_ratings(4, bin_edges=edges)[0])
        warm, cold = (
            solve(mdp, fs, SolverSettings(model="constraints"), state=first.state),
            solve(mdp, fs, SolverSettings(model="constraints")),
        )
        assert warm.success and cold.success
        assert abs(warm.objective - cold.objective) <= 1e-4 * abs(cold.objective)
        warm_total += warm.n_evaluations
        cold_total += cold.n_evaluations
    assert warm_total < 0.5 * cold_total, (warm_total, cold_total)
