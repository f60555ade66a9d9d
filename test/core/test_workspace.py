"""The solver's persistent workspace (core/solvers/constraints/: rows.py, workspace.py, ConstraintSolver in solve.py).

The claims checked here:

* a workspace grown by appends equals one built fresh from the same feedback, row
  for row (compared per block, in feedback order) and in every solver quantity:
  bounds, level coupling, norms, products, residuals, eta-step, evaluations,
  screens, penalty curvature;
* an append costs its own rows: the rows written do not depend on the rows held,
  and buffer growth is amortised;
* a feedback set that is not an extension of the one held is detected and rebuilt;
* settings that do not touch the rows keep the workspace; a new cap rewrites the bounds;
* a slice whose budget is smaller than one set-up still advances, call after call,
  also while feedback keeps arriving, and reaches the optimum of one unbounded solve.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from feedback_irl_ros.core import FeedbackSet, gridworld, policy_for_reward
from feedback_irl_ros.core.feedback import SparseCounts
from feedback_irl_ros.core.solvers import (
    ConstraintSolver,
    SolverSettings,
    SolveStatus,
    fits,
    make_solver,
    solve,
)
from feedback_irl_ros.core.solvers.constraints.penalty_model import PenaltyCurvature
from feedback_irl_ros.core.solvers.constraints.rows import ConstraintRows
from feedback_irl_ros.core.solvers.constraints.screening import Radii
from feedback_irl_ros.core.solvers.constraints.system import BLOCKS, build_constraints
from feedback_irl_ros.core.solvers.constraints.workspace import Workspace as _Workspace
from feedback_irl_ros.sim.feedback_items import SyntheticOperator

RHO = 30.0
PER_ROW = ("c", "scale", "eta_index", "eta_coef", "active", "equality", "norm_1", "norm_2")


def world(n: int = 6, seed: int = 0, horizon: int = 8):
    mdp = gridworld(n, horizon=horizon)
    rng = np.random.default_rng(seed)
    theta = rng.uniform(0.0, 10.0, mdp.n_features)
    op = SyntheticOperator(mdp, theta, rng)
    fs = FeedbackSet(mdp.n_features)
    fs.extend(op.demonstrations(3, policy_for_reward(mdp, theta)))
    return mdp, fs, op, rng, theta


def grow(
    fs: FeedbackSet, op: SyntheticOperator, rng: np.random.Generator, stars: list, step: int
) -> None:
    """One irregular append: a few preferences, ratings (new levels appear on the way) and oracle values."""
    fs.extend(op.preferences(int(rng.integers(0, 6))))
    fs.extend(stars[3 * step : 3 * step + 3])
    fs.extend(op.oracle(int(rng.integers(0, 2)), length=3))


def by_block(ws_rows: ConstraintRows, values: np.ndarray, block: str) -> np.ndarray:
    return values[ws_rows.block_rows(block)]


def assert_same_workspace(grown: _Workspace, fresh: _Workspace, rng: np.random.Generator) -> None:
    """Every per-row array, every product and every evaluation agree, block by block in feedback order."""
    a, b = grown.rows, fresh.rows
    assert a.n_rows == b.n_rows and a.block_sizes() == b.block_sizes()
    # the same arithmetic: each row's entries come from that row alone (elementwise, one reduceat per row)
    np.testing.assert_array_equal(a.levels, b.levels)
    np.testing.assert_array_equal(a.phi_hat, b.phi_hat)
    for block in BLOCKS:
        for name in PER_ROW:
            np.testing.assert_array_equal(
                by_block(a, getattr(a, name), block),
                by_block(b, getattr(b, name), block),
                err_msg=f"{block}.{name}",
            )
        np.testing.assert_array_equal(by_block(a, grown.lo, block), by_block(b, fresh.lo, block))
        ra, rb = a.take(a.block_rows(block)), b.take(b.block_rows(block))
        assert (ra != rb).nnz == 0, block

    # the inactive rows and the eta-step's terms are the same rows (compared as (block, feedback row))
    def keyed(rows: ConstraintRows, ids: np.ndarray) -> set:
        return set(zip(rows.block[ids].tolist(), rows._local.view[ids].tolist()))

    assert keyed(a, a.inactive_rows) == keyed(b, b.inactive_rows)
    assert keyed(a, a.eta_rows) == keyed(b, b.eta_rows)
    # products, residuals, the exact eta-step and an evaluation at a random point, with random multipliers
    k = grown.mdp.n_features
    theta = rng.normal(0.0, 3.0, k)
    eta = np.sort(rng.normal(0.0, 3.0, a.n_thresholds))
    lam_blocks = {
        blk: np.where(rng.random(n) < 0.3, rng.uniform(0.0, 2.0, n), 0.0)
        for blk, n in a.block_sizes().items()
    }
    lam_a, lam_b = a.flatten(lam_blocks), b.flatten(lam_blocks)
    lam_a[~a.active], lam_b[~b.active] = 0.0, 0.0
    for blk in BLOCKS:
        # the same arithmetic: both multiply fs's own rows, and scipy's CSR product sums each row alone
        np.testing.assert_array_equal(
            by_block(a, a.products(theta)[0], blk), by_block(b, b.products(theta)[0], blk)
        )
        np.testing.assert_array_equal(
            by_block(a, a.residual(theta, eta), blk), by_block(b, b.residual(theta, eta), blk)
        )
    # sums over the rows run in another id order from here on: one evaluation each, rounding only
    np.testing.assert_allclose(a.rmatvec(lam_a), b.rmatvec(lam_b), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(
        grown.eta_step(theta, lam_a, RHO),
        fresh.eta_step(theta, lam_b, RHO),
        rtol=1e-12,
        atol=1e-12,
    )
    for ws in (grown, fresh):
        ws.screen = None
    va, ga, mua, ea = grown.evaluate(theta, lam_a, RHO)[:4]
    vb, gb, mub, eb = fresh.evaluate(theta, lam_b, RHO)[:4]
    assert va == pytest.approx(vb, rel=1e-12)
    np.testing.assert_allclose(ga, gb, rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(ea, eb, rtol=1e-12, atol=1e-12)
    for blk in BLOCKS:
        np.testing.assert_allclose(
            by_block(a, mua, blk), by_block(b, mub, blk), rtol=1e-12, atol=1e-12
        )
    # the screen of a ball around the point keeps the same rows
    grown.rescreen(theta, ea, lam_a, Radii(0.5, 0.2, 0.2))
    fresh.rescreen(theta, eb, lam_b, Radii(0.5, 0.2, 0.2))
    assert (grown.screen is None) == (fresh.screen is None)
    if grown.screen is not None:
        assert keyed(a, grown.screen.rows) == keyed(b, fresh.screen.rows)
    # the penalty model of the quadratic-region rows has the same curvature
    quad_a, quad_b = grown.quad_rows(mua), fresh.quad_rows(mub)
    if quad_a.any():
        x = rng.normal(size=(k, 2))
        pa = PenaltyCurvature(grown.penalty_rows, quad_a, RHO, 0.05)
        pb = PenaltyCurvature(fresh.penalty_rows, quad_b, RHO, 0.05)
        np.testing.assert_allclose(pa.times(x), pb.times(x), rtol=1e-10, atol=1e-10)
        np.testing.assert_allclose(pa.solve(x[:, 0]), pb.solve(x[:, 0]), rtol=1e-8, atol=1e-10)


def test_an_appended_workspace_equals_a_freshly_built_one():
    mdp, fs, op, rng, _ = world()
    stars, _ = op.star_ratings(60, max_stars=6)
    order = np.argsort([s.value for s in stars], kind="stable")
    stars = [
        stars[i] for i in np.r_[order[20:40], order[:20], order[40:]]
    ]  # the lowest and top levels come later
    settings = SolverSettings(model="constraints", multiplier_cap=3.0)
    grown = _Workspace(mdp, settings=settings)
    saw_level_change = False
    for step in range(20):
        grow(fs, op, rng, stars, step)
        report = grown.sync(fs)
        assert not report.rebuilt
        saw_level_change |= report.levels_changed
        if step % 4 == 3:
            assert_same_workspace(grown, _Workspace(mdp, fs, settings), rng)
    assert saw_level_change
    # the rows equal the block-ordered reference system of constraints.py
    ref = build_constraints(fs)
    for block in BLOCKS:
        sl = ref.block_slice(block)
        # x * (1 / |phi|) against x / |phi|: an ulp apart at most
        np.testing.assert_allclose(
            grown.rows.take(grown.rows.block_rows(block)).toarray(),
            ref.a[sl].toarray(),
            rtol=1e-15,
            atol=0,
        )
        for name in ("c", "scale", "eta_index", "eta_coef", "active", "equality"):
            np.testing.assert_array_equal(
                getattr(grown.rows, name)[grown.rows.block_rows(block)], getattr(ref, name)[sl]
            )


def test_the_cached_product_grows_with_the_rows_and_equals_a_fresh_one():
    mdp, fs, op, rng, _ = world(5, 17)
    fs.extend(op.preferences(30))
    stars, edges = op.star_ratings(40, max_stars=4)
    fs.extend(stars[:20])
    ws = _Workspace(mdp, fs)
    theta = rng.normal(size=mdp.n_features)
    ws.a_times(theta)
    for step in range(4):
        fs.extend(op.preferences(2))
        fs.extend(op.oracle(1, length=3))
        fs.extend(stars[20 + 5 * step : 25 + 5 * step])
        assert not ws.sync(fs).levels_changed
        cached = ws._products
        assert cached is not None  # extended, not dropped
        a_theta, x_star = ws.rows.products(theta)
        # the same arithmetic: products_since sums the new rows with the same CSR product as products
        np.testing.assert_array_equal(cached[1], a_theta)
        np.testing.assert_array_equal(cached[2], x_star)


def test_an_append_writes_its_own_rows_whatever_is_stored():
    """The rows written by an append are those of the new items, for 300 or 12,000 stored items."""
    written = {}
    for n_items in (300, 12_000):
        mdp, fs, op, rng, _ = world(5, n_items)
        fs.extend(op.preferences(n_items // 2))
        stars, edges = op.star_ratings(n_items // 2, max_stars=4)
        fs.extend(stars)
        rows = ConstraintRows(mdp.n_features)
        first = rows.sync(fs)
        assert first.rows_written == first.appended_rows == fs.n_constraint_rows
        costs = []
        for _ in range(5):
            fs.extend(op.preferences(1))
            fs.extend(op.star_ratings(1, bin_edges=edges)[0])
            report = rows.sync(fs)
            assert not report.rebuilt and not report.levels_changed
            costs.append((report.appended_rows, report.rows_written))
        written[n_items] = costs
        assert rows.n_rows == fs.n_constraint_rows
    assert written[300] == written[12_000] == [(3, 3)] * 5


def test_buffer_growth_is_amortised():
    """Grown one item at a time, the entries moved by buffer growth stay a constant multiple of the rows."""
    mdp, fs, op, rng, _ = world(4, 7)
    items = op.preferences(1500)
    stars, _ = op.star_ratings(1500, max_stars=4)
    rows = ConstraintRows(mdp.n_features)
    moved = written = level_changes = 0
    for p, s in zip(items, stars):
        fs.add(p)
        fs.add(s)
        report = rows.sync(fs)
        moved += report.entries_moved
        # a new star level rewrites the coupling of every rating held (at most once per level)
        written += report.rows_written - (
            2 * fs.star_ratings.n_rows if report.levels_changed else 0
        )
        level_changes += report.levels_changed
    assert written == rows.n_rows == 4500 and level_changes <= 3
    assert 0 < moved <= 64 * rows.n_rows, moved


def test_a_feedback_set_that_is_not_an_extension_is_rebuilt():
    mdp, fs, op, rng, theta = world(5, 3)
    fs.extend(op.preferences(40))
    fs.extend(op.star_ratings(20, max_stars=4)[0])
    solver = ConstraintSolver(mdp)
    first = solver.solve(fs)
    assert first.success and first.appended_rows == fs.n_constraint_rows
    shorter = FeedbackSet(mdp.n_features)
    shorter.extend(op.demonstrations(3, policy_for_reward(mdp, theta)))
    shorter.extend(op.preferences(10))
    res = solver.solve(shorter)
    assert res.rebuilt and res.success
    assert res.objective == pytest.approx(
        solve(mdp, shorter, SolverSettings(model="constraints")).objective, rel=1e-6
    )
    # same counts, different rows (the preferences reversed): detected by the probes
    flipped = FeedbackSet(mdp.n_features)
    flipped.extend(op.demonstrations(3, policy_for_reward(mdp, theta)))
    rows = shorter.preferences
    for i in range(rows.n_rows):
        r = rows.row(i)
        flipped.add_preference(SparseCounts(np.zeros(0, np.int32), np.zeros(0)), r)
    again = solver.solve(flipped)
    assert again.rebuilt
    assert again.objective == pytest.approx(
        solve(mdp, flipped, SolverSettings(model="constraints")).objective, rel=1e-6
    )


def test_settings_that_do_not_touch_the_rows_keep_the_workspace():
    mdp, fs, op, _, _ = world(5, 11)
    fs.extend(op.preferences(60))
    fs.extend(op.oracle(5, length=3))
    solver = ConstraintSolver(mdp, SolverSettings(model="constraints", multiplier_cap=1.0))
    first = solver.solve(fs)
    assert first.success
    written = solver.workspace.rows.total_rows_written
    for change in (
        dict(l2=0.05),
        dict(eps_abs=1e-6, eps_rel=1e-6),
        dict(rho=10.0),
        dict(multiplier_cap=0.5),
    ):
        settings = replace(solver.settings, **change)
        res = solver.solve(fs, settings=settings, state=first.state)
        assert not res.rebuilt and res.appended_rows == 0
        assert solver.workspace.rows.total_rows_written == written, change
        assert res.success
        assert res.objective == pytest.approx(solve(mdp, fs, settings).objective, rel=1e-5), change
        first = res
    oracle_rows = solver.workspace.rows.block_rows("oracle")
    np.testing.assert_array_equal(solver.workspace.lo[oracle_rows], -0.5)  # the new cap's bounds


def test_continuing_calls_reach_the_optimum_of_one_solve_as_feedback_grows():
    mdp, fs, op, rng, _ = world(6, 5)
    stars, edges = op.star_ratings(80, max_stars=5)
    fs.extend(op.preferences(80))
    fs.extend(stars[:40])
    settings = SolverSettings(model="constraints", eps_abs=1e-7, eps_rel=1e-7)
    solver = ConstraintSolver(mdp, settings)
    res = solver.solve(fs)
    for step in range(6):
        fs.extend(op.preferences(3))
        fs.extend(stars[40 + 5 * step : 45 + 5 * step])
        res = solver.solve(fs, state=res.state, max_iterations=3)
        assert res.appended_rows == 3 + 2 * 5 and not res.rebuilt
    res = solver.solve(fs, state=res.state)
    reference = solve(mdp, fs, settings)
    assert res.success and reference.success
    assert res.objective == pytest.approx(reference.objective, rel=1e-6)
    np.testing.assert_allclose(
        res.theta, reference.theta, atol=1e-3 * np.abs(reference.theta).max()
    )
    for block, lam in res.multipliers.items():
        assert lam.shape == reference.multipliers[block].shape


@pytest.fixture(scope="module")
def sliced_problem():
    mdp, fs, op, rng, _ = world(8, 21, horizon=10)
    fs.extend(op.preferences(300))
    stars, edges = op.star_ratings(200, max_stars=5)
    fs.extend(stars)
    settings = SolverSettings(model="constraints", eps_abs=1e-6, eps_rel=1e-6)
    one = solve(mdp, fs, settings)
    assert one.success
    return mdp, fs, op, edges, settings, one


def test_a_slice_smaller_than_one_set_up_still_advances_over_consecutive_ticks(sliced_problem):
    """With a budget far below the set-up, every call takes a theta-step and iterations complete across calls."""
    mdp, fs, _, _, settings, one = sliced_problem
    solver = ConstraintSolver(mdp, settings)
    res = solver.solve(fs, max_seconds=1e-6)
    assert res.setup_seconds > 1e-6  # building the workspace alone took longer than the budget
    assert res.status == SolveStatus.TIME_LIMIT and np.abs(res.theta).max() > 0  # yet theta moved
    thetas, completed, continued = [res.theta], res.iterations, 0
    for _ in range(2000):
        res = solver.solve(fs, state=res.state, max_seconds=1e-6)
        assert res.status in (SolveStatus.TIME_LIMIT, SolveStatus.CONVERGED), res.message
        assert (
            not np.array_equal(res.theta, thetas[-1]) or res.iterations > 0
        )  # every call advances
        thetas.append(res.theta)
        completed += res.iterations
        continued += res.continued
        if res.success:
            break
    assert res.success, (completed, len(thetas))
    assert continued > 0  # iterations were finished by later calls
    assert res.state.total_iterations == completed
    assert res.objective == pytest.approx(one.objective, rel=1e-5)
    np.testing.assert_allclose(res.theta, one.theta, atol=1e-2 * np.abs(one.theta).max())


def test_tiny_slices_complete_iterations_while_feedback_keeps_arriving(sliced_problem):
    """An item per call, a budget below one evaluation: iterations still complete (the node publishes)."""
    mdp, fs0, op, edges, settings, _ = sliced_problem
    fs = fs0.snapshot()
    solver = ConstraintSolver(mdp, settings)
    res = solver.solve(fs)
    assert res.success
    completed_while_growing = 0
    for step in range(150):
        fs.extend(op.preferences(1) if step % 2 else op.star_ratings(1, bin_edges=edges)[0])
        res = solver.solve(fs, state=res.state, max_seconds=1e-6)
        assert res.appended_rows in (1, 2) and not res.rebuilt
        completed_while_growing += res.iterations
    assert completed_while_growing >= 3
    for _ in range(2000):
        if res.success:
            break
        res = solver.solve(fs, state=res.state, max_seconds=1e-6)
    assert res.success
    assert res.objective == pytest.approx(solve(mdp, fs, settings).objective, rel=1e-5)


def test_the_functional_solve_is_one_call_of_a_fresh_solver(sliced_problem):
    mdp, fs, _, _, settings, one = sliced_problem
    fresh = ConstraintSolver(mdp, settings).solve(fs)
    # the same arithmetic: solve() makes this call (a fresh solver on the same feedback, BLAS on one thread)
    assert fresh.status == one.status and fresh.iterations == one.iterations
    assert fresh.n_evaluations == one.n_evaluations and fresh.objective == one.objective
    assert (
        one.setup_seconds > 0
        and one.iteration_seconds > 0
        and one.appended_rows == fs.n_constraint_rows
    )
    # a state from another solver (e.g. a checkpoint) starts a run; it does not continue one
    solver = ConstraintSolver(mdp, settings)
    res = solver.solve(fs, state=one.state)
    assert res.success and not res.continued and res.iterations <= 2


def test_make_solver_picks_the_constraint_model():
    mdp = gridworld(3, horizon=4)
    solver = make_solver(mdp, SolverSettings(model="constraints"))
    assert isinstance(solver, ConstraintSolver) and solver.model == "constraints"
    assert fits(solver, SolverSettings(model="constraints", l2=0.5)) and not fits(
        None, SolverSettings(model="constraints")
    )
