"""Sampling trajectories from a policy on an MDP.

The paper's experiments sample trajectories from a uniform policy (and expert
ones from the true reward's max-ent policy); labelling them with a hidden reward
is :mod:`feedback_irl_ros.sim`'s business.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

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
    mdp: MDP,
    policy: np.ndarray,
    n: int,
    rng: np.random.Generator,
    length: int | None = None,
    starts: np.ndarray | None = None,
) -> list[Trajectory]:
    """Sample ``n`` trajectories of ``length`` (default T) steps, vectorised over trajectories.

    Parameters
    ----------
    policy : (T, S, A) ndarray
        Time-dependent policy; steps beyond T reuse the last step.
    starts : (n,) int ndarray, optional
        The start states (default drawn from ``mdp.initial``).
    """
    length = mdp.horizon if length is None else int(length)
    n_s, n_a = mdp.n_states, mdp.n_actions
    p = mdp.transitions
    states = np.empty((n, length), dtype=np.int64)
    actions = np.empty((n, length), dtype=np.int64)
    if starts is None:
        s = rng.choice(n_s, size=n, p=mdp.initial)
    else:
        s = np.asarray(starts, dtype=np.int64).copy()
        if s.shape != (n,) or (n and (s.min() < 0 or s.max() >= n_s)):
            raise ValueError(f"starts: must be {n} states in [0, {n_s}), got shape {s.shape}")
    cum_policy = np.cumsum(policy, axis=2)
    for t in range(length):
        states[:, t] = s
        cp = cum_policy[min(t, policy.shape[0] - 1), s]
        a = np.minimum((rng.random(n)[:, None] > cp).sum(axis=1), n_a - 1)
        actions[:, t] = a
        if t + 1 < length:
            start, running, lengths = _running_sums(p, s * n_a + a)
            u = rng.random(n)
            # searchsorted(running sums, u * total, side="right") per row: the sums <= u * total
            total = running[np.arange(n), lengths - 1]
            k = (running <= (u * total)[:, None]).sum(axis=1)
            s = p.indices[start + np.minimum(k, lengths - 1)].astype(np.int64)
    return [Trajectory(states[i], actions[i]) for i in range(n)]


def _running_sums(p: sp.csr_matrix, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The running sums of the stored entries of ``p[rows]``, one row each, padded with ``inf``.

    Returns ``(start, running, lengths)``: where each row's entries start in ``p.data``,
    the ``(len(rows), longest)`` sums, and the row lengths.  A row of ``running`` is
    ``np.cumsum`` of that row's entries alone (a cumulative sum adds along its axis, in
    the same order); the entries are positive, so counting the sums ``<= x`` is
    ``searchsorted(sums, x, side="right")`` for every row at once.
    """
    start = p.indptr[rows]
    lengths = p.indptr[rows + 1] - start
    offsets = np.arange(max(int(lengths.max(initial=0)), 1))
    inside = offsets[None, :] < lengths[:, None]
    index = np.where(inside, start[:, None] + offsets[None, :], 0)
    running = np.cumsum(np.where(inside, p.data[index], 0.0), axis=1)
    running[~inside] = np.inf
    return start, running, lengths


def trajectory_steps(traj: Trajectory) -> np.ndarray:
    """The ``(t, s_t, a_t)`` triples of a trajectory (what a demonstration's likelihood needs)."""
    n = len(traj.states)
    actions = np.full(n, -1, dtype=np.int64)
    actions[: min(n, len(traj.actions))] = traj.actions[:n]
    return np.column_stack([np.arange(n), traj.states, actions]).astype(np.int32)
