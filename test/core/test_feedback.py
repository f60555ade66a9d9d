"""Tests of feature counts, sparse count vectors and the append-only feedback set."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

from feedback_irl_ros.core.feedback import (
    KINDS,
    FeedbackError,
    FeedbackItem,
    FeedbackSet,
    GrowableRows,
    SparseCounts,
    segment_feature_counts,
)
from feedback_irl_ros.core.gridworld import gridworld
from feedback_irl_ros.core.mdp import MDP


def general_state_mdp(seed=0, n_states=5, n_actions=3, n_features=4) -> MDP:
    rng = np.random.default_rng(seed)
    p = rng.random((n_states, n_actions, n_states))
    p /= p.sum(axis=2, keepdims=True)
    return MDP.from_arrays(
        p, rng.normal(size=(n_states, n_features)), np.full(n_states, 1 / n_states), 4
    )


def state_action_mdp(seed=0, n_states=5, n_actions=3, n_features=4) -> MDP:
    rng = np.random.default_rng(seed)
    p = rng.random((n_states, n_actions, n_states))
    p /= p.sum(axis=2, keepdims=True)
    return MDP.from_arrays(
        p, rng.normal(size=(n_states, n_actions, n_features)), np.full(n_states, 1 / n_states), 4
    )


def random_counts(rng: np.random.Generator, k: int, max_nnz: int = 12) -> SparseCounts:
    nnz = int(rng.integers(0, max_nnz + 1))
    idx = np.sort(rng.choice(k, size=min(nnz, k), replace=False))
    vals = rng.integers(1, 5, size=idx.size).astype(float)
    return SparseCounts(idx.astype(np.int32), vals)


# ------------------------------------------------------ segment feature counts
class TestSegmentFeatureCounts:
    def test_one_hot_counts_visits(self):
        mdp = gridworld(3)
        c = segment_feature_counts(mdp, [0, 1, 1, 4, 1, 8])
        np.testing.assert_array_equal(c.indices, [0, 1, 4, 8])
        np.testing.assert_array_equal(c.values, [1, 3, 1, 1])
        assert c.indices.dtype == np.int32
        np.testing.assert_array_equal(c.to_dense(9), [1, 3, 0, 0, 1, 0, 0, 0, 1])

    def test_one_hot_actions_ignored_and_final_action_optional(self):
        mdp = gridworld(3)
        states = [4, 5, 2]
        full = segment_feature_counts(mdp, states, [3, 0, 4])
        short = segment_feature_counts(mdp, states, [3, 0])
        none = segment_feature_counts(mdp, states)
        for c in (full, short):
            np.testing.assert_array_equal(c.indices, none.indices)
            np.testing.assert_array_equal(c.values, none.values)

    def test_general_state_features(self):
        mdp = general_state_mdp()
        states = [0, 3, 3, 2]
        c = segment_feature_counts(mdp, states, [1, 2, 0])
        np.testing.assert_allclose(c.to_dense(4), mdp.features[states].sum(axis=0))
        c2 = segment_feature_counts(mdp, states)
        np.testing.assert_allclose(c2.to_dense(4), c.to_dense(4))

    def test_state_action_features(self):
        mdp = state_action_mdp()
        states, actions = [0, 3, 3, 2], [1, 2, 0, 2]
        c = segment_feature_counts(mdp, states, actions)
        expect = sum(mdp.features[s, a] for s, a in zip(states, actions))
        np.testing.assert_allclose(c.to_dense(4), expect)
        assert np.all(np.diff(c.indices) > 0)

    def test_state_action_features_need_every_action(self):
        mdp = state_action_mdp()
        with pytest.raises(FeedbackError) as exc:
            segment_feature_counts(mdp, [0, 1, 2])
        assert exc.value.field == "actions"
        with pytest.raises(FeedbackError) as exc:
            segment_feature_counts(mdp, [0, 1, 2], [0, 1])  # final action may not be omitted here
        assert exc.value.field == "actions"
        assert "expected 3 actions" in str(exc.value)

    @pytest.mark.parametrize(
        "states, field, text",
        [
            ([], "states", "empty"),
            ([0, 9], "states", "9 out of range"),
            ([-1, 0], "states", "-1 out of range"),
        ],
    )
    def test_bad_states(self, states, field, text):
        with pytest.raises(FeedbackError) as exc:
            segment_feature_counts(gridworld(3), states)
        assert exc.value.field == field
        assert text in str(exc.value)
        assert str(exc.value).startswith(f"{field}:")

    @pytest.mark.parametrize("make", [lambda: gridworld(3), general_state_mdp, state_action_mdp])
    def test_bad_actions(self, make):
        mdp = make()
        with pytest.raises(FeedbackError) as exc:
            segment_feature_counts(mdp, [0, 1, 2], [0, 1, mdp.n_actions])
        assert exc.value.field == "actions"
        assert "out of range" in str(exc.value)
        with pytest.raises(FeedbackError) as exc:
            segment_feature_counts(mdp, [0, 1, 2], [0, -1, 0])
        assert exc.value.field == "actions"
        with pytest.raises(FeedbackError) as exc:
            segment_feature_counts(mdp, [0, 1, 2], [0])
        assert exc.value.field == "actions"

    def test_feedback_error_is_value_error(self):
        err = FeedbackError("segment", "bad")
        assert isinstance(err, ValueError)
        assert (err.field, err.reason, str(err)) == ("segment", "bad", "segment: bad")


# ------------------------------------------------------------- SparseCounts
class TestSparseCounts:
    def test_from_pairs_sums_duplicates_and_sorts(self):
        c = SparseCounts.from_pairs([5, 1, 5, 3, 1], [1.0, 2.0, 0.5, 4.0, 1.0])
        np.testing.assert_array_equal(c.indices, [1, 3, 5])
        np.testing.assert_allclose(c.values, [3.0, 4.0, 1.5])
        assert c.indices.dtype == np.int32

    def test_from_pairs_drops_cancelled_entries(self):
        c = SparseCounts.from_pairs([2, 2, 4], [1.0, -1.0, 3.0])
        np.testing.assert_array_equal(c.indices, [4])
        np.testing.assert_allclose(c.values, [3.0])

    def test_from_pairs_length_mismatch(self):
        with pytest.raises(FeedbackError) as exc:
            SparseCounts.from_pairs([1, 2], [1.0])
        assert exc.value.field == "feature_counts"

    def test_dense_round_trip_and_dot(self):
        v = np.array([0.0, 2.0, 0.0, -1.5, 3.0])
        c = SparseCounts.from_dense(v)
        np.testing.assert_array_equal(c.indices, [1, 3, 4])
        np.testing.assert_array_equal(c.to_dense(5), v)
        theta = np.array([1.0, 2.0, 3.0, 4.0, 5.0])
        assert c.dot(theta) == pytest.approx(v @ theta)

    def test_empty(self):
        c = SparseCounts.from_pairs([], [])
        assert c.indices.size == 0
        assert c.dot(np.ones(3)) == 0.0


# ------------------------------------------------------------- FeedbackItem
class TestFeedbackItem:
    def test_kinds(self):
        assert KINDS == ("demonstration", "preference", "star_rating", "oracle")
        c = SparseCounts.from_dense([1.0])
        with pytest.raises(FeedbackError) as exc:
            FeedbackItem("thumbs_up", (c,))
        assert exc.value.field == "kind"
        with pytest.raises(FeedbackError) as exc:
            FeedbackItem("preference", (c,))
        assert exc.value.field == "counts"
        with pytest.raises(FeedbackError):
            FeedbackItem("oracle", (c, c), 1.0)


# -------------------------------------------------------------- FeedbackSet
def build_random_set(rng: np.random.Generator, k: int, n: int):
    """A FeedbackSet plus a dense reference of what it must contain."""
    fs = FeedbackSet(k)
    ref = {"pref": [], "star": [], "star_v": [], "orc": [], "orc_v": [], "demo": []}
    for i in range(n):
        kind = KINDS[int(rng.integers(0, 4))]
        if kind == "demonstration":
            c = random_counts(rng, k)
            fs.add(FeedbackItem(kind, (c,), item_id=f"d{i}"))
            ref["demo"].append(c.to_dense(k))
        elif kind == "preference":
            a, b = random_counts(rng, k), random_counts(rng, k)
            fs.add(FeedbackItem(kind, (a, b), item_id=f"p{i}"))
            ref["pref"].append(a.to_dense(k) - b.to_dense(k))
        elif kind == "star_rating":
            c = random_counts(rng, k)
            stars = int(rng.integers(1, 6))
            fs.add(FeedbackItem(kind, (c,), float(stars), item_id=f"s{i}"))
            ref["star"].append(c.to_dense(k))
            ref["star_v"].append(stars)
        else:
            c = random_counts(rng, k)
            r = float(rng.normal())
            fs.add(FeedbackItem(kind, (c,), r, item_id=f"o{i}"))
            ref["orc"].append(c.to_dense(k))
            ref["orc_v"].append(r)
    return fs, ref


def dense_rows(rows, k):
    return np.array(rows).reshape(-1, k)


def row_norms(m):
    n = np.linalg.norm(m, axis=1)
    return np.where(n > 0, n, 1.0)


class TestFeedbackSet:
    def test_csr_views_equal_from_scratch_build(self):
        rng = np.random.default_rng(0)
        k = 40
        fs, ref = build_random_set(rng, k, 1500)  # enough to force several buffer doublings
        pref = fs.preferences.matrix()
        assert isinstance(pref, sp.csr_matrix)
        assert pref.shape == (len(ref["pref"]), k)
        np.testing.assert_array_equal(pref.toarray(), dense_rows(ref["pref"], k))
        np.testing.assert_array_equal(
            fs.star_ratings.matrix().toarray(), dense_rows(ref["star"], k)
        )
        np.testing.assert_array_equal(fs.star_ratings.values, ref["star_v"])
        np.testing.assert_array_equal(fs.oracle.matrix().toarray(), dense_rows(ref["orc"], k))
        np.testing.assert_array_equal(fs.oracle.values, ref["orc_v"])
        np.testing.assert_allclose(fs.preferences.norms, row_norms(dense_rows(ref["pref"], k)))
        np.testing.assert_allclose(fs.oracle.norms, row_norms(dense_rows(ref["orc"], k)))
        np.testing.assert_allclose(fs.phi_hat, np.mean(ref["demo"], axis=0))
        # the CSR structure itself is canonical: same as scipy's own build
        scratch = sp.csr_matrix(dense_rows(ref["pref"], k))
        np.testing.assert_array_equal(pref.indptr, scratch.indptr)
        np.testing.assert_array_equal(pref.indices, scratch.indices)
        np.testing.assert_array_equal(pref.data, scratch.data)
        # matrix products work on the zero-copy view
        x = rng.normal(size=k)
        np.testing.assert_allclose(pref @ x, dense_rows(ref["pref"], k) @ x)
        np.testing.assert_allclose(
            pref.T @ np.ones(pref.shape[0]), dense_rows(ref["pref"], k).sum(axis=0)
        )

    def test_row_access(self):
        rng = np.random.default_rng(1)
        fs, ref = build_random_set(rng, 10, 200)
        for i in range(0, len(ref["orc"]), 7):
            np.testing.assert_array_equal(fs.oracle.row(i).to_dense(10), ref["orc"][i])

    def test_preference_row_is_difference(self):
        fs = FeedbackSet(5)
        fs.add_preference(
            SparseCounts.from_pairs([0, 2], [2.0, 1.0]),
            SparseCounts.from_pairs([2, 4], [1.0, 3.0]),
        )
        np.testing.assert_array_equal(fs.preferences.matrix().toarray(), [[2, 0, 0, 0, -3]])
        assert fs.preferences.norms[0] == pytest.approx(np.sqrt(13))
        # identical segments: an empty row, norm 1
        c = SparseCounts.from_pairs([1], [1.0])
        fs.add_preference(c, c)
        assert fs.preferences.matrix()[1].nnz == 0
        assert fs.preferences.norms[1] == 1.0

    def test_matrix_taken_before_append_is_unchanged(self):
        rng = np.random.default_rng(2)
        k = 30
        fs = FeedbackSet(k)
        for _ in range(50):
            fs.add_preference(random_counts(rng, k), random_counts(rng, k))
        m1 = fs.preferences.matrix()
        before = m1.toarray().copy()
        v1 = fs.oracle.values.copy()
        # appends without growth (capacity 64 rows) and with several reallocations
        for _ in range(500):
            fs.add_preference(random_counts(rng, k), random_counts(rng, k))
            fs.add_oracle(random_counts(rng, k), 1.0)
        assert m1.shape == (50, k)
        np.testing.assert_array_equal(m1.toarray(), before)
        assert v1.size == 0
        m2 = fs.preferences.matrix()
        assert m2.shape == (550, k)
        np.testing.assert_array_equal(m2.toarray()[:50], before)

    def test_matrix_view_cached_until_append(self):
        fs = FeedbackSet(4)
        fs.add_oracle(SparseCounts.from_dense([1, 0, 0, 0]), 2.0)
        assert fs.oracle.matrix() is fs.oracle.matrix()
        m = fs.oracle.matrix()
        fs.add_oracle(SparseCounts.from_dense([0, 1, 0, 0]), 3.0)
        assert fs.oracle.matrix() is not m
        assert fs.oracle.matrix().shape == (2, 4)

    def test_snapshot_unaffected_by_later_appends(self):
        rng = np.random.default_rng(3)
        k = 20
        fs, ref = build_random_set(rng, k, 120)
        snap = fs.snapshot()
        counts = snap.counts_by_kind()
        pref = snap.preferences.matrix().toarray().copy()
        orc_v = snap.oracle.values.copy()
        phi_hat = snap.phi_hat.copy()
        ids = {kk: list(v) for kk, v in snap.ids.items()}
        for i in range(2000):  # grows every buffer
            fs.add_preference(random_counts(rng, k), random_counts(rng, k), item_id=f"new{i}")
            fs.add_oracle(random_counts(rng, k), 5.0)
            fs.add_star_rating(random_counts(rng, k), 3)
            fs.add_demonstration(random_counts(rng, k))
        assert snap.counts_by_kind() == counts
        np.testing.assert_array_equal(snap.preferences.matrix().toarray(), pref)
        np.testing.assert_array_equal(snap.oracle.values, orc_v)
        np.testing.assert_array_equal(snap.phi_hat, phi_hat)
        assert snap.ids == ids
        assert fs.counts_by_kind()["preference"] == counts["preference"] + 2000

    def test_snapshot_taken_after_matrix_view(self):
        fs = FeedbackSet(3)
        fs.add_oracle(SparseCounts.from_dense([1, 0, 0]), 1.0)
        _ = fs.oracle.matrix()
        snap = fs.snapshot()
        fs.add_oracle(SparseCounts.from_dense([0, 1, 0]), 2.0)
        assert snap.oracle.matrix().shape == (1, 3)
        assert fs.oracle.matrix().shape == (2, 3)

    def test_snapshot_and_original_independent_both_ways(self):
        """FeedbackSet.snapshot(): 'afterwards both objects are independent'.

        Appending to the snapshot must not corrupt rows appended to the original (and
        vice versa), although both share buffers with spare capacity.
        """
        fs = FeedbackSet(4)
        fs.add_preference(
            SparseCounts.from_dense([1, 0, 0, 0]), SparseCounts.from_dense([0, 1, 0, 0])
        )
        snap = fs.snapshot()
        fs.add_preference(
            SparseCounts.from_dense([0, 0, 1, 0]), SparseCounts.from_dense([0, 0, 0, 1])
        )
        snap.add_preference(
            SparseCounts.from_dense([0, 0, 0, 2]), SparseCounts.from_dense([3, 0, 0, 0])
        )
        np.testing.assert_array_equal(
            fs.preferences.matrix().toarray(), [[1, -1, 0, 0], [0, 0, 1, -1]]
        )
        np.testing.assert_array_equal(
            snap.preferences.matrix().toarray(), [[1, -1, 0, 0], [-3, 0, 0, 2]]
        )

    def test_snapshot_demo_sum_is_copied(self):
        fs = FeedbackSet(2)
        fs.add_demonstration(SparseCounts.from_dense([2.0, 0.0]))
        snap = fs.snapshot()
        fs.add_demonstration(SparseCounts.from_dense([0.0, 4.0]))
        np.testing.assert_array_equal(snap.phi_hat, [2.0, 0.0])
        np.testing.assert_array_equal(fs.phi_hat, [1.0, 2.0])
        assert snap.n_demonstrations == 1

    def test_counts_by_kind_len_and_rows(self):
        fs = FeedbackSet(3)
        c = SparseCounts.from_dense([1, 1, 0])
        for _ in range(2):
            fs.add_demonstration(c)
        for _ in range(3):
            fs.add_preference(c, SparseCounts.from_dense([0, 0, 1]))
        for s in (1, 2, 2, 5):
            fs.add_star_rating(c, s)
        fs.add_oracle(c, 1.5, item_id="or")
        assert fs.counts_by_kind() == {
            "demonstration": 2,
            "preference": 3,
            "star_rating": 4,
            "oracle": 1,
        }
        assert list(fs.counts_by_kind()) == list(KINDS)
        assert len(fs) == 10
        assert fs.n_constraint_rows == 3 + 2 * 4 + 1
        assert fs.ids["oracle"] == ["or"]
        assert fs.ids["preference"] == [None] * 3

    def test_phi_hat_without_demonstrations(self):
        fs = FeedbackSet(3)
        np.testing.assert_array_equal(fs.phi_hat, np.zeros(3))

    @pytest.mark.parametrize(
        "call, field",
        [
            (lambda fs: fs.add_demonstration(SparseCounts.from_pairs([3], [1.0])), "trajectory"),
            (
                lambda fs: fs.add_preference(
                    SparseCounts.from_pairs([3], [1.0]), SparseCounts.from_pairs([0], [1.0])
                ),
                "preferred",
            ),
            (
                lambda fs: fs.add_preference(
                    SparseCounts.from_pairs([0], [1.0]), SparseCounts.from_pairs([-1], [1.0])
                ),
                "rejected",
            ),
            (lambda fs: fs.add_star_rating(SparseCounts.from_pairs([0], [np.nan]), 2), "segment"),
            (lambda fs: fs.add_star_rating(SparseCounts.from_pairs([0], [1.0]), 2.5), "stars"),
            (lambda fs: fs.add_oracle(SparseCounts.from_pairs([0], [1.0]), np.inf), "reward"),
            (lambda fs: fs.add_oracle(SparseCounts.from_pairs([5], [1.0]), 1.0), "segment"),
        ],
    )
    def test_rejects_bad_items_without_side_effects(self, call, field):
        fs = FeedbackSet(3)
        fs.add_oracle(SparseCounts.from_pairs([0], [1.0]), 1.0)
        before = fs.counts_by_kind()
        with pytest.raises(FeedbackError) as exc:
            call(fs)
        assert exc.value.field == field
        assert fs.counts_by_kind() == before
        assert fs.oracle.matrix().shape == (1, 3)

    def test_growable_rows_snapshot_o1_and_nbytes(self):
        g = GrowableRows(8, capacity_rows=4, capacity_nnz=4)
        base = g.nbytes()
        for i in range(100):
            g.append(np.array([i % 8], np.int32), np.array([1.0]), value=float(i))
        assert g.n_rows == 100 and g.nnz == 100
        assert g.nbytes() > base
        # amortised doubling: capacity at most ~2x what is needed
        assert g.nbytes() <= 2 * (101 * 8 + 100 * 12 + 2 * 100 * 8) + base
        snap = g.snapshot()
        g.append(np.array([0], np.int32), np.array([9.0]), value=-1.0)
        assert snap.n_rows == 100
        np.testing.assert_array_equal(snap.values, np.arange(100.0))


# ------------------------------------------------------------------ memory
@pytest.mark.slow
def test_memory_100k_preferences_32x32():
    """100,000 preferences of 20-step segments on a 32x32 grid fit in < 100 MB (=> < 1 GB at 1M)."""
    n, length, n_pref = 32, 20, 100_000
    mdp = gridworld(n)
    rng = np.random.default_rng(0)
    pool = 4000
    moves = np.array([(-1, 0), (1, 0), (0, -1), (0, 1), (0, 0)])
    s = rng.integers(0, n * n, pool)
    states = np.empty((pool, length), dtype=np.int64)
    for t in range(length):  # uniform random walks, vectorised
        states[:, t] = s
        m = moves[rng.integers(0, 5, pool)]
        s = np.clip(s // n + m[:, 0], 0, n - 1) * n + np.clip(s % n + m[:, 1], 0, n - 1)
    segments = [segment_feature_counts(mdp, st) for st in states]
    assert np.mean([c.indices.size for c in segments]) > 5
    fs = FeedbackSet(mdp.n_features)
    first = rng.integers(0, pool, n_pref)
    second = rng.integers(0, pool, n_pref)
    for i, j in zip(first, second):
        fs.add_preference(segments[i], segments[j])
    assert fs.counts_by_kind()["preference"] == n_pref
    m = fs.preferences.matrix()
    assert m.shape == (n_pref, n * n)
    assert m.nnz == fs.preferences.nnz > 10 * n_pref
    # spot check rows against a dense difference
    for r in (0, 12345, n_pref - 1):
        expect = segments[first[r]].to_dense(n * n) - segments[second[r]].to_dense(n * n)
        np.testing.assert_array_equal(m[r].toarray().ravel(), expect)
    nbytes = fs.nbytes()
    assert nbytes < 100e6
    assert nbytes / n_pref * 1_000_000 < 1e9
