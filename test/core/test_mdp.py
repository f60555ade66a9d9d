"""Tests of the tabular MDP model, its validation, its file format and the paper's gridworld."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

from feedback_irl_ros.core.gridworld import (
    ACTIONS,
    gridworld,
    parse_gridworld_spec,
    random_state_reward,
)
from feedback_irl_ros.core.maxent import soft_value_iteration, state_action_visitation
from feedback_irl_ros.core.mdp import MDP, MDPValidationError, load_mdp, save_mdp

UP, DOWN, LEFT, RIGHT, STAY = range(5)


def reference_gridworld_transitions(n: int, p_success: float = 0.8) -> np.ndarray:
    """Straightforward loop construction of the paper's gridworld dynamics, ``(S, A, S)``."""
    moves = {UP: (-1, 0), DOWN: (1, 0), LEFT: (0, -1), RIGHT: (0, 1), STAY: (0, 0)}
    p = np.zeros((n * n, 5, n * n))
    slip = (1.0 - p_success) / 4
    for r in range(n):
        for c in range(n):
            s = r * n + c
            for chosen in range(5):
                for executed in range(5):
                    dr, dc = moves[executed]
                    rr, cc = r + dr, c + dc
                    nxt = rr * n + cc if (0 <= rr < n and 0 <= cc < n) else s
                    p[s, chosen, nxt] += p_success if executed == chosen else slip
    return p


def random_mdp(
    rng: np.random.Generator, n_states=6, n_actions=3, n_features=4, horizon=5, state_action=False
) -> MDP:
    p = rng.random((n_states, n_actions, n_states)) ** 3
    p /= p.sum(axis=2, keepdims=True)
    shape = (n_states, n_actions, n_features) if state_action else (n_states, n_features)
    feats = rng.normal(size=shape)
    init = rng.random(n_states)
    init /= init.sum()
    return MDP.from_arrays(p, feats, init, horizon)


def valid_parts(n_states=3, n_actions=2):
    p = np.zeros((n_states, n_actions, n_states))
    p[:, :, 0] = 1.0
    return p, np.eye(n_states), np.full(n_states, 1.0 / n_states), 4


# ---------------------------------------------------------------- gridworld
class TestGridworld:
    def test_dimensions_features_initial_horizon(self):
        mdp = gridworld(4)
        assert mdp.n_states == 16
        assert mdp.n_actions == 5 == len(ACTIONS)
        assert ACTIONS == ("up", "down", "left", "right", "stay")
        assert mdp.horizon == 20
        assert mdp.state_only_features
        assert mdp.n_features == 16
        np.testing.assert_array_equal(mdp.features, np.eye(16))
        np.testing.assert_allclose(mdp.initial, np.full(16, 1 / 16))
        assert gridworld(3, horizon=7).horizon == 7

    @pytest.mark.parametrize("n", [1, 2, 3, 5])
    def test_transitions_match_reference_construction(self, n):
        mdp = gridworld(n)
        np.testing.assert_allclose(
            mdp.transition_matrix(), reference_gridworld_transitions(n), atol=1e-15
        )
        np.testing.assert_allclose(mdp.transition_matrix().sum(axis=2), 1.0, atol=1e-12)

    def test_interior_probabilities_are_08_and_005(self):
        n = 5
        p = gridworld(n).transition_matrix()
        s = 2 * n + 2  # centre
        neighbours = {UP: s - n, DOWN: s + n, LEFT: s - 1, RIGHT: s + 1, STAY: s}
        for chosen, target in neighbours.items():
            row = p[s, chosen]
            assert row[target] == pytest.approx(0.8)
            for other, t2 in neighbours.items():
                if other != chosen:
                    assert row[t2] == pytest.approx(0.05)
            assert np.count_nonzero(row) == 5

    def test_walls_keep_agent_in_place(self):
        n = 4
        p = gridworld(n).transition_matrix()
        # top-left corner: up and left bump into walls
        s = 0
        assert p[s, UP, s] == pytest.approx(
            0.8 + 0.05 + 0.05
        )  # up (wall) + slip left (wall) + slip stay
        assert p[s, UP, s + n] == pytest.approx(0.05)
        assert p[s, UP, s + 1] == pytest.approx(0.05)
        assert p[s, RIGHT, s + 1] == pytest.approx(0.8)
        assert p[s, RIGHT, s] == pytest.approx(0.15)
        # bottom-right corner
        s = n * n - 1
        assert p[s, DOWN, s] == pytest.approx(0.9)
        assert p[s, LEFT, s - 1] == pytest.approx(0.8)
        # top edge, middle: only "up" hits the wall
        s = 1
        assert p[s, UP, s] == pytest.approx(0.85)
        assert p[s, STAY, s] == pytest.approx(0.85)
        # no probability ever leaves the grid
        assert p.shape == (n * n, 5, n * n)

    def test_success_probability_parameter(self):
        p = gridworld(3, success_probability=0.6).transition_matrix()
        assert p[4, UP, 1] == pytest.approx(0.6)
        assert p[4, UP, 7] == pytest.approx(0.1)

    def test_bad_size(self):
        with pytest.raises(ValueError, match="n must be >= 1"):
            gridworld(0)

    def test_spec_parsing_and_random_reward(self):
        assert parse_gridworld_spec("gridworld") == 8
        assert parse_gridworld_spec("gridworld:12") == 12
        assert parse_gridworld_spec("file.npz") is None
        with pytest.raises(ValueError, match="gridworld:N"):
            parse_gridworld_spec("gridworld:x")
        r = random_state_reward(100, np.random.default_rng(0))
        assert r.shape == (100,) and r.min() >= 0 and r.max() <= 100

    def test_duplicate_action_groups(self):
        n = 3
        g = gridworld(n).duplicate_action_groups()
        assert g.shape == (9, 5)
        # top-left corner: up, left and stay are the same choice
        assert g[0, UP] == g[0, LEFT] == g[0, STAY]
        assert len({g[0, UP], g[0, DOWN], g[0, RIGHT]}) == 3
        # bottom-right corner: down, right and stay coincide
        assert g[8, DOWN] == g[8, RIGHT] == g[8, STAY]
        assert len({g[8, DOWN], g[8, UP], g[8, LEFT]}) == 3
        # top edge middle: up == stay only
        assert g[1, UP] == g[1, STAY]
        assert len(set(g[1])) == 4
        # centre: all distinct
        assert len(set(g[4])) == 5
        np.testing.assert_array_equal(g[4], np.arange(5))

    def test_duplicate_groups_respect_state_action_features(self):
        grid = gridworld(2)
        feats = np.zeros((4, 5, 2))
        feats[:, :, 0] = 1.0
        feats[:, STAY, 1] = 1.0  # "stay" now has a distinct feature
        mdp = MDP.from_arrays(grid.transition_matrix(), feats, grid.initial, 3)
        g = mdp.duplicate_action_groups()
        assert g[0, UP] == g[0, LEFT]
        assert g[0, STAY] != g[0, UP]


# --------------------------------------------------------------- validation
class TestValidation:
    def test_valid_parts_build(self):
        mdp = MDP.from_arrays(*valid_parts())
        assert (mdp.n_states, mdp.n_actions, mdp.n_features, mdp.horizon) == (3, 2, 3, 4)

    def test_row_not_summing_to_one_names_state_and_action(self):
        p, f, i, t = valid_parts(4, 3)
        p[2, 1, 0] = 0.7
        with pytest.raises(MDPValidationError, match=r"s=2, a=1") as exc:
            MDP.from_arrays(p, f, i, t)
        assert "sums to 0.7" in str(exc.value)

    def test_row_summing_to_more_than_one(self):
        p, f, i, t = valid_parts()
        p[0, 0, 1] = 0.5
        with pytest.raises(MDPValidationError, match=r"s=0, a=0.*sums to 1\.5"):
            MDP.from_arrays(p, f, i, t)

    def test_empty_row(self):
        p, f, i, t = valid_parts()
        p[1, 1] = 0.0
        with pytest.raises(MDPValidationError, match=r"s=1, a=1"):
            MDP.from_arrays(p, f, i, t)

    def test_negative_probability(self):
        p, f, i, t = valid_parts()
        p[1, 0] = [1.5, -0.5, 0.0]  # sums to 1 but is not a distribution
        with pytest.raises(MDPValidationError, match="negative"):
            MDP.from_arrays(p, f, i, t)

    @pytest.mark.parametrize("where", ["transitions", "features", "initial"])
    @pytest.mark.parametrize("bad", [np.nan, np.inf])
    def test_non_finite(self, where, bad):
        p, f, i, t = valid_parts()
        if where == "transitions":
            p[0, 0, 0] = bad
        elif where == "features":
            f = f.copy()
            f[1, 1] = bad
        else:
            i = i.copy()
            i[0] = bad
        with pytest.raises(MDPValidationError, match=where):
            MDP.from_arrays(p, f, i, t)

    def test_wrong_transition_shapes(self):
        p, f, i, t = valid_parts()
        with pytest.raises(MDPValidationError, match=r"transitions: expected shape \(S, A, S\)"):
            MDP.from_arrays(p[:, :, :2], f, i, t)
        with pytest.raises(MDPValidationError, match="transitions"):
            MDP.from_arrays(p[0], f, i, t)
        with pytest.raises(MDPValidationError, match="need n_states and n_actions"):
            MDP.from_arrays(sp.csr_matrix(p.reshape(6, 3)), f, i, t)
        with pytest.raises(MDPValidationError, match=r"shape \(S\*A, S\)"):
            MDP.from_arrays(sp.csr_matrix(p.reshape(6, 3)), f, i, t, n_states=3, n_actions=3)
        with pytest.raises(MDPValidationError, match="sparse"):
            MDP(transitions=p, features=f, initial=i, horizon=t)

    def test_wrong_feature_shapes(self):
        p, f, i, t = valid_parts()
        with pytest.raises(MDPValidationError, match="features"):
            MDP.from_arrays(p, np.eye(4), i, t)
        with pytest.raises(MDPValidationError, match="features"):
            MDP.from_arrays(p, np.ones((3, 3, 2)), i, t)  # A is 2, not 3
        with pytest.raises(MDPValidationError, match="features"):
            MDP.from_arrays(p, np.ones(3), i, t)
        with pytest.raises(MDPValidationError, match="K must be at least 1"):
            MDP.from_arrays(p, np.ones((3, 0)), i, t)

    def test_bad_initial(self):
        p, f, i, t = valid_parts()
        with pytest.raises(MDPValidationError, match=r"initial: expected shape \(3,\)"):
            MDP.from_arrays(p, f, np.full(4, 0.25), t)
        with pytest.raises(MDPValidationError, match="initial"):
            MDP.from_arrays(p, f, np.array([0.5, 0.6, -0.1]), t)
        with pytest.raises(MDPValidationError, match="initial"):
            MDP.from_arrays(p, f, np.array([0.5, 0.2, 0.2]), t)

    @pytest.mark.parametrize("horizon", [0, -3, 2.5, True, "5", None, np.nan])
    def test_bad_horizon(self, horizon):
        p, f, i, _ = valid_parts()
        with pytest.raises(MDPValidationError, match="horizon"):
            MDP.from_arrays(p, f, i, horizon)

    @pytest.mark.parametrize("horizon", [1, 7, np.int64(3), 4.0, np.array(6)])
    def test_acceptable_horizons(self, horizon):
        p, f, i, _ = valid_parts()
        mdp = MDP.from_arrays(p, f, i, horizon)
        assert isinstance(mdp.horizon, int) and mdp.horizon == int(horizon)

    def test_validation_error_is_value_error(self):
        assert issubclass(MDPValidationError, ValueError)

    def test_arrays_are_read_only(self):
        mdp = gridworld(2)
        with pytest.raises(ValueError):
            mdp.features[0, 0] = 3.0
        with pytest.raises(ValueError):
            mdp.initial[0] = 1.0


# ---------------------------------------------------------------- file I/O
def assert_same_mdp(a: MDP, b: MDP) -> None:
    assert (a.n_states, a.n_actions, a.n_features, a.horizon) == (
        b.n_states,
        b.n_actions,
        b.n_features,
        b.horizon,
    )
    np.testing.assert_array_equal(a.transition_matrix(), b.transition_matrix())
    np.testing.assert_array_equal(a.features, b.features)
    np.testing.assert_array_equal(a.initial, b.initial)
    assert a.signature() == b.signature()


class TestFileFormat:
    @pytest.mark.parametrize("sparse", [False, True])
    def test_round_trip_gridworld(self, tmp_path, sparse):
        mdp = gridworld(4, horizon=9)
        path = tmp_path / "m.npz"
        save_mdp(mdp, path, sparse=sparse)
        with np.load(path) as data:
            keys = set(data.files)
            if sparse:
                assert {
                    "transitions_data",
                    "transitions_indices",
                    "transitions_indptr",
                    "transitions_shape",
                } <= keys
                assert "transitions" not in keys
                np.testing.assert_array_equal(data["transitions_shape"], [16, 5])
            else:
                assert "transitions" in keys
                assert data["transitions"].shape == (16, 5, 16)
            assert {"features", "initial", "horizon"} <= keys
            assert int(data["horizon"]) == 9
        assert_same_mdp(load_mdp(path), mdp)

    @pytest.mark.parametrize("sparse", [False, True])
    def test_round_trip_state_action_features(self, tmp_path, sparse):
        mdp = random_mdp(np.random.default_rng(3), state_action=True)
        path = tmp_path / "sa.npz"
        save_mdp(mdp, path, sparse=sparse)
        back = load_mdp(path)
        assert not back.state_only_features
        assert_same_mdp(back, mdp)

    def test_hand_written_dense_file(self, tmp_path):
        p, f, i, t = valid_parts()
        path = tmp_path / "hand.npz"
        np.savez(path, transitions=p, features=f, initial=i, horizon=t)
        mdp = load_mdp(path)
        np.testing.assert_array_equal(mdp.transition_matrix(), p)
        assert mdp.horizon == 4

    def test_hand_written_sparse_file(self, tmp_path):
        p, f, i, t = valid_parts()
        csr = sp.csr_matrix(p.reshape(6, 3))
        path = tmp_path / "hand_sparse.npz"
        np.savez(
            path,
            transitions_data=csr.data,
            transitions_indices=csr.indices,
            transitions_indptr=csr.indptr,
            transitions_shape=np.array([3, 2]),
            features=f,
            initial=i,
            horizon=t,
        )
        np.testing.assert_array_equal(load_mdp(path).transition_matrix(), p)

    def test_missing_keys(self, tmp_path):
        p, f, i, t = valid_parts()
        path = tmp_path / "nofeat.npz"
        np.savez(path, transitions=p, initial=i, horizon=t)
        with pytest.raises(MDPValidationError, match="features"):
            load_mdp(path)
        path2 = tmp_path / "notrans.npz"
        np.savez(path2, features=f, initial=i, horizon=t)
        with pytest.raises(MDPValidationError, match="transitions"):
            load_mdp(path2)

    def test_invalid_content_in_file(self, tmp_path):
        p, f, i, t = valid_parts()
        p[2, 0, 0] = 0.5
        path = tmp_path / "bad.npz"
        np.savez(path, transitions=p, features=f, initial=i, horizon=t)
        with pytest.raises(MDPValidationError, match=r"s=2, a=0"):
            load_mdp(path)

    def test_unreadable_file(self, tmp_path):
        path = tmp_path / "garbage.npz"
        path.write_bytes(b"not a zip file at all")
        with pytest.raises(MDPValidationError, match="cannot read"):
            load_mdp(path)
        with pytest.raises(MDPValidationError):
            load_mdp(tmp_path / "does_not_exist.npz")


# ------------------------------------------------------ state-action features
class TestStateActionFeatures:
    def test_reward_and_feature_matrix(self):
        rng = np.random.default_rng(0)
        mdp = random_mdp(rng, n_states=5, n_actions=3, n_features=4, state_action=True)
        theta = rng.normal(size=4)
        r = mdp.reward(theta)
        assert r.shape == (5, 3)
        np.testing.assert_allclose(r, np.einsum("sak,k->sa", mdp.features, theta))
        assert mdp.feature_matrix.shape == (15, 4)
        assert not mdp.state_only_features

    def test_state_only_reward_broadcasts(self):
        rng = np.random.default_rng(1)
        mdp = random_mdp(rng, n_states=5, n_actions=3, n_features=4)
        theta = rng.normal(size=4)
        r = mdp.reward(theta)
        assert r.shape == (5, 3)
        np.testing.assert_allclose(r, (mdp.features @ theta)[:, None] * np.ones(3))

    def test_soft_value_iteration_and_visitation(self):
        rng = np.random.default_rng(2)
        mdp = random_mdp(rng, n_states=6, n_actions=3, n_features=4, horizon=5, state_action=True)
        theta = rng.normal(size=4)
        sv = soft_value_iteration(mdp, mdp.reward(theta))
        assert sv.policy.shape == (5, 6, 3)
        np.testing.assert_allclose(sv.policy.sum(axis=2), 1.0, atol=1e-12)
        # last step: Q_T = r, so the policy is softmax of the state-action reward
        r = mdp.reward(theta)
        expect = np.exp(r - r.max(axis=1, keepdims=True))
        np.testing.assert_allclose(
            sv.policy[-1], expect / expect.sum(axis=1, keepdims=True), atol=1e-12
        )
        d = state_action_visitation(mdp, sv.policy)
        np.testing.assert_allclose(d.sum(axis=(1, 2)), 1.0, atol=1e-12)

    def test_signature_changes_with_content(self):
        rng = np.random.default_rng(4)
        a = random_mdp(rng, state_action=True)
        b = MDP.from_arrays(a.transition_matrix(), a.features * 2, a.initial, a.horizon)
        c = MDP.from_arrays(a.transition_matrix(), a.features, a.initial, a.horizon + 1)
        assert len({a.signature(), b.signature(), c.signature()}) == 3
        same = MDP.from_arrays(
            a.transition_matrix(), a.features.copy(), a.initial.copy(), a.horizon
        )
        assert same.signature() == a.signature()
