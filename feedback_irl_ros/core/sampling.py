"""Sampling trajectories from a policy on an MDP.

The paper's experiments sample trajectories from a uniform policy (and expert
ones from the true reward's max-ent policy); labelling them with a hidden reward
is :mod:`feedback_irl_ros.sim`'s business.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .mdp import MDP

__all__ = [
    "Trajectory",
    "sample_trajectories",
    "trajectory_steps",
    "uniform_policy",
]


@dataclass(frozen=True)
class Trajectory:
    """States ``s_1..s_L`` and actions ``a_1..a_L``."""

    states: np.ndarray
    actions: np.ndarray


def uniform_policy(mdp: MDP) -> np.ndarray:
    """``pi[t, s, a] = 1/A`` of shape ``(T, S, A)``."""
    return np.full((mdp.horizon, mdp.n_states, mdp.n_actions), 1.0 / mdp.n_actions)


def sample_trajectories(
    mdp: MDP, policy: np.ndarray, n: int, rng: np.random.Generator, length: int | None = None
) -> list[Trajectory]:
    """Sample ``n`` trajectories of ``length`` (default T) steps, vectorised over trajectories.

    Parameters
    ----------
    policy : (T, S, A) ndarray
        Time-dependent policy; steps beyond T reuse the last step.
    """
    length = mdp.horizon if length is None else int(length)
    n_s, n_a = mdp.n_states, mdp.n_actions
    p_dense_rows = mdp.transitions
    states = np.empty((n, length), dtype=np.int64)
    actions = np.empty((n, length), dtype=np.int64)
    s = rng.choice(n_s, size=n, p=mdp.initial)
    cum_policy = np.cumsum(policy, axis=2)
    for t in range(length):
        states[:, t] = s
        cp = cum_policy[min(t, policy.shape[0] - 1), s]
        a = np.minimum((rng.random(n)[:, None] > cp).sum(axis=1), n_a - 1)
        actions[:, t] = a
        if t + 1 < length:
            rows = p_dense_rows[s * n_a + a]
            nxt = np.empty(n, dtype=np.int64)
            u = rng.random(n)
            for i in range(n):
                lo, hi = rows.indptr[i], rows.indptr[i + 1]
                c = np.cumsum(rows.data[lo:hi])
                nxt[i] = rows.indices[
                    lo + min(int(np.searchsorted(c, u[i] * c[-1], side="right")), hi - lo - 1)
                ]
            s = nxt
    return [Trajectory(states[i], actions[i]) for i in range(n)]


def trajectory_steps(traj: Trajectory) -> np.ndarray:
    """The ``(t, s_t, a_t)`` triples of a trajectory (what a demonstration's likelihood needs)."""
    n = len(traj.states)
    actions = np.full(n, -1, dtype=np.int64)
    actions[: min(n, len(traj.actions))] = traj.actions[:n]
    return np.column_stack([np.arange(n), traj.states, actions]).astype(np.int32)
