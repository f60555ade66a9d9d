"""Sampling trajectories from an MDP, and synthetic feedback from a true reward.

Used by the simulated operator station, the benchmarks and the tests: the
paper's experiments sample trajectories from a uniform policy and label them
with the true reward.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .feedback import FeedbackItem, SparseCounts, segment_feature_counts
from .mdp import MDP

__all__ = [
    "SyntheticOperator",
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


@dataclass
class SyntheticOperator:
    """Labels sampled trajectories with a hidden true reward, as the paper's experiments do.

    Parameters
    ----------
    mdp : MDP
    true_theta : (K,) ndarray
    rng : numpy Generator
    """

    mdp: MDP
    true_theta: np.ndarray
    rng: np.random.Generator

    def counts(self, traj: Trajectory) -> SparseCounts:
        """Feature count of a trajectory."""
        return segment_feature_counts(self.mdp, traj.states, traj.actions)

    def value(self, traj: Trajectory) -> float:
        """True return of a trajectory."""
        return self.counts(traj).dot(self.true_theta)

    def demonstrations(self, n: int, policy: np.ndarray) -> list[FeedbackItem]:
        """``n`` expert trajectories sampled from ``policy`` (e.g. the true max-ent policy)."""
        return [
            FeedbackItem("demonstration", (self.counts(t),), steps=trajectory_steps(t))
            for t in sample_trajectories(self.mdp, policy, n, self.rng)
        ]

    def preferences(
        self, n: int, *, flip_fraction: float = 0.0, length: int | None = None
    ) -> list[FeedbackItem]:
        """``n`` pairs of uniform-policy trajectories ordered by true return (a fraction flipped)."""
        trajs = sample_trajectories(self.mdp, uniform_policy(self.mdp), 2 * n, self.rng, length)
        out = []
        for i in range(n):
            a, b = self.counts(trajs[2 * i]), self.counts(trajs[2 * i + 1])
            if a.dot(self.true_theta) < b.dot(self.true_theta):
                a, b = b, a
            if self.rng.random() < flip_fraction:
                a, b = b, a
            out.append(FeedbackItem("preference", (a, b)))
        return out

    def star_ratings(
        self,
        n: int,
        *,
        max_stars: int = 10,
        bin_edges: np.ndarray | None = None,
        length: int | None = None,
    ) -> tuple[list[FeedbackItem], np.ndarray]:
        """``n`` uniform-policy trajectories rated 1..max_stars by true return.

        ``bin_edges`` (``max_stars - 1`` increasing returns) fix the rating scale; by
        default they are the quantiles of this batch, so counts per rating are about equal.
        Returns the items and the edges used.
        """
        trajs = sample_trajectories(self.mdp, uniform_policy(self.mdp), n, self.rng, length)
        counts = [self.counts(t) for t in trajs]
        values = np.array([c.dot(self.true_theta) for c in counts])
        if bin_edges is None:
            bin_edges = np.quantile(values, np.linspace(0, 1, max_stars + 1)[1:-1])
        stars = 1 + np.searchsorted(bin_edges, values, side="right")
        return [
            FeedbackItem("star_rating", (c,), float(k)) for c, k in zip(counts, stars)
        ], bin_edges

    def oracle(self, n: int, *, length: int | None = None) -> list[FeedbackItem]:
        """True returns of ``n`` uniform-policy trajectories."""
        trajs = sample_trajectories(self.mdp, uniform_policy(self.mdp), n, self.rng, length)
        return [FeedbackItem("oracle", (self.counts(t),), self.value(t)) for t in trajs]
