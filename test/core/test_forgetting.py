"""Removing items from a feedback set, and both models' solution after it (issue 24, forgetting).

The solution a solver reaches after forgetting (its workspace rebuilt for the new
generation, warm from the compacted state) must equal a fresh solver's solve of the
items that remain, within the solver's tolerance.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from feedback_irl_ros.core import FeedbackSet, gridworld
from feedback_irl_ros.core.feedback import FeedbackError, FeedbackItem
from feedback_irl_ros.core.maxent import policy_for_reward
from feedback_irl_ros.core.solvers import SolverSettings, make_solver, solve
from feedback_irl_ros.sim.feedback_items import SyntheticOperator


@pytest.fixture(scope="module")
def world():
    mdp = gridworld(4, horizon=8)
    theta = np.random.default_rng(3).uniform(0, 5, mdp.n_features)
    op = SyntheticOperator(mdp, theta, np.random.default_rng(4))
    items = list(op.demonstrations(3, policy_for_reward(mdp, theta)))
    items.append(
        FeedbackItem(
            "demonstration", op.demonstrations(1, policy_for_reward(mdp, theta))[0].counts
        )
    )
    items += op.preferences(40, flip_fraction=0.1)
    stars, _ = op.star_ratings(20, max_stars=4)
    items += stars
    items += op.oracle(6)
    tagged = []
    for i, it in enumerate(items):
        tagged.append(
            dataclasses.replace(it, item_id=f"i{i}", source="bad" if i % 7 == 3 else "ok")
        )
    return mdp, tagged


def _set(mdp, items):
    fs = FeedbackSet(mdp.n_features)
    fs.extend(items)
    return fs


def _positions(fs: FeedbackSet, drop: set[str]) -> dict[str, np.ndarray]:
    return {
        k: np.array([i for i, x in enumerate(ids) if x in drop], np.int64)
        for k, ids in fs.ids.items()
    }


def test_without_equals_a_set_built_from_the_rest(world):
    mdp, items = world
    full = _set(mdp, items)
    drop = {it.item_id for it in items if it.source == "bad"} | {
        "i0",
        "i3",
    }  # a trajectory, a count demo
    rest = _set(mdp, [it for it in items if it.item_id not in drop])
    out = full.without(_positions(full, drop))
    assert out.generation == full.generation + 1 and len(full) == len(
        items
    )  # the original is kept
    assert out.counts_by_kind() == rest.counts_by_kind()
    np.testing.assert_allclose(out.demo_sum, rest.demo_sum, atol=1e-12)
    np.testing.assert_allclose(out.count_demo_sum, rest.count_demo_sum, atol=1e-12)
    assert len(out.demo_steps) == len(rest.demo_steps)
    # which demonstration each steps entry is (the per-source demonstration noise groups by it)
    assert out.demo_step_items == rest.demo_step_items
    assert full.without(_positions(full, {"i1"})).demo_step_items == [0, 1]
    for a, b in zip(out.demo_steps, rest.demo_steps):
        np.testing.assert_array_equal(a, b)
    for attr in ("preferences", "star_ratings", "oracle"):
        x, y = getattr(out, attr), getattr(rest, attr)
        assert (x.matrix() != y.matrix()).nnz == 0
        np.testing.assert_array_equal(x.values, y.values)
        np.testing.assert_allclose(x.norms, y.norms)
    assert out.ids == rest.ids and out.sources == rest.sources
    with pytest.raises(FeedbackError, match="position outside"):
        full.without({"oracle": np.array([99])})


@pytest.mark.parametrize("model", ["constraints", "likelihood"])
def test_solution_after_forgetting_equals_the_offline_solve_of_the_rest(world, model):
    mdp, items = world
    settings = SolverSettings(model=model, multiplier_cap=10.0 if model == "constraints" else None)
    full = _set(mdp, items)
    solver = make_solver(mdp, settings)
    before = solver.solve(full, settings=settings)
    assert before.success
    drop = {it.item_id for it in items if it.source == "bad"}
    removed = _positions(full, drop)
    forgotten = full.without(removed)
    state = before.state.without(removed)
    for b, lam in state.multipliers.items():
        assert lam.size in (
            0,
            {"preference": forgotten.preferences.n_rows, "oracle": forgotten.oracle.n_rows}.get(
                b, forgotten.star_ratings.n_rows
            ),
        )
    # one more item after the removal: the same row counts again must not pass for an extension
    extra = items[len(items) // 2]
    forgotten.add(dataclasses.replace(extra, item_id="again"))
    after = solver.solve(forgotten, settings=settings, state=state)
    assert after.rebuilt  # the workspace of the old generation is not reused
    for _ in range(5):
        if after.success:
            break
        after = solver.solve(forgotten, settings=settings, state=after.state)
    assert after.success
    rest = [it for it in items if it.item_id not in drop] + [
        dataclasses.replace(extra, item_id="again")
    ]
    offline = solve(mdp, _set(mdp, rest), settings)
    assert offline.success
    scale = max(1.0, float(np.abs(offline.theta).max()))
    np.testing.assert_allclose(after.theta, offline.theta, atol=2e-3 * scale)
    assert abs(after.objective - offline.objective) <= 1e-4 * max(1.0, abs(offline.objective))
    # the forgotten items changed the answer: the test can tell the two solutions apart
    assert (
        np.abs(before.theta - offline.theta).max() > 10 * np.abs(after.theta - offline.theta).max()
    )


# every entry masked / the runs between removed rows copied
@pytest.mark.parametrize("limit", [0, 4096])
def test_select_keeps_the_rows_and_room_to_grow(monkeypatch, limit):
    from feedback_irl_ros.core import sparse_rows
    from feedback_irl_ros.core.sparse_rows import GrowableRows

    monkeypatch.setattr(sparse_rows, "_RUN_COPY_LIMIT", limit)
    rng = np.random.default_rng(100)
    rows = GrowableRows(50)
    for i in range(3000):
        k = int(rng.integers(0, 6))
        rows.append(
            np.sort(rng.choice(50, k, replace=False)).astype(np.int32), rng.random(k), float(i)
        )
    for fraction in (0.001, 0.5, 1.0):
        keep = rng.random(3000) >= fraction
        out = rows.select(keep)
        assert out.n_rows == keep.sum() and (out.matrix() != rows.matrix()[keep]).nnz == 0
        np.testing.assert_array_equal(out.values, rows.values[keep])
        np.testing.assert_array_equal(out.norms, rows.norms[keep])
        before = out.nbytes()
        out.append(np.array([1, 2], np.int32), np.array([1.0, 2.0]), 7.0)
        assert out.nbytes() == before and out.values[-1] == 7.0  # the spare capacity was kept


@pytest.mark.parametrize("limit", [0, 4096])
def test_select_in_place_equals_the_copy(monkeypatch, limit):
    """Compressing within the buffers gives the rows the copy gives, removed first and last rows
    and empty rows included, and the result grows as any set does."""
    from feedback_irl_ros.core import sparse_rows
    from feedback_irl_ros.core.sparse_rows import GrowableRows

    monkeypatch.setattr(sparse_rows, "_RUN_COPY_LIMIT", limit)
    rng = np.random.default_rng(101)

    def filled() -> GrowableRows:
        out = GrowableRows(50)
        local = np.random.default_rng(102)
        for i in range(2000):
            k = int(local.integers(0, 6))
            out.append(
                np.sort(local.choice(50, k, replace=False)).astype(np.int32),
                local.random(k),
                float(i),
            )
        return out

    for fraction in (0.001, 0.3, 1.0):
        reference = filled()
        keep = rng.random(2000) >= fraction
        keep[0] = keep[-1] = False
        expected = reference.select(keep)
        rows = filled()
        out = rows.select(keep, in_place=True)
        assert out is rows and out.n_rows == expected.n_rows and out.nnz == expected.nnz
        assert (out.matrix() != expected.matrix()).nnz == 0
        np.testing.assert_array_equal(out.values, expected.values)
        np.testing.assert_array_equal(out.norms, expected.norms)
        out.append(np.array([1, 2], np.int32), np.array([1.0, 2.0]), 7.0)
        expected.append(np.array([1, 2], np.int32), np.array([1.0, 2.0]), 7.0)
        assert (out.matrix() != expected.matrix()).nnz == 0 and out.values[-1] == 7.0
    # a snapshot shares its buffers with another set: it is copied, not compressed in place
    rows = filled()
    snap = rows.snapshot()
    out = snap.select(np.arange(2000) % 2 == 0, in_place=True)
    assert out is not snap and rows.n_rows == 2000
    assert (rows.matrix() != filled().matrix()).nnz == 0


def test_without_in_place_equals_without(world):
    mdp, items = world
    drop = {it.item_id for it in items if it.source == "bad"} | {"i0", "i3"}
    full = _set(mdp, items)
    expected = full.without(_positions(full, drop))
    other = _set(mdp, items)
    out = other.without(_positions(other, drop), in_place=True)
    assert (
        out.generation == expected.generation and out.counts_by_kind() == expected.counts_by_kind()
    )
    np.testing.assert_allclose(out.demo_sum, expected.demo_sum, atol=1e-12)
    assert out.demo_step_items == expected.demo_step_items and out.ids == expected.ids
    for attr in ("preferences", "star_ratings", "oracle"):
        x, y = getattr(out, attr), getattr(expected, attr)
        assert (x.matrix() != y.matrix()).nnz == 0
        np.testing.assert_array_equal(x.values, y.values)
    # a kind without removals is handed over as it is, not as a snapshot to copy on the next append
    only_oracle = _set(mdp, items)
    prefs = only_oracle.preferences
    kept = only_oracle.without({"oracle": np.array([0])}, in_place=True)
    assert kept.preferences is prefs
