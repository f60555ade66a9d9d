"""Synthetic feedback as core :class:`~feedback_irl_ros.core.feedback.FeedbackItem` objects.

The paper's experiments label uniform-policy trajectories with the hidden true
reward; the numerics tests and the benchmarks need those labels as items that
go straight into a :class:`~feedback_irl_ros.core.feedback.FeedbackSet`, in batches.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..core.feedback import FeedbackItem, SparseCounts
from ..core.mdp import MDP
from ..core.sampling import Trajectory, trajectory_steps
from .labeller import HiddenRewardLabeller, ReturnScale

__all__ = ["SyntheticOperator"]


@dataclass
class SyntheticOperator:
    """Batches of feedback items about sampled trajectories, labelled by a hidden true reward.

    Parameters
    ----------
    mdp : MDP
    true_theta : (K,) ndarray
        The hidden true reward weights.
    rng : numpy Generator
        The one random stream of the trajectories and of the flips.
    """

    mdp: MDP
    true_theta: np.ndarray
    rng: np.random.Generator
    labeller: HiddenRewardLabeller = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self.labeller = HiddenRewardLabeller(self.mdp, self.true_theta)

    def counts(self, traj: Trajectory) -> SparseCounts:
        """Feature count of a trajectory."""
        return self.labeller.counts(traj)

    def value(self, traj: Trajectory) -> float:
        """True return of a trajectory."""
        return self.labeller.value(traj)

    def demonstrations(self, n: int, policy: np.ndarray) -> list[FeedbackItem]:
        """``n`` expert trajectories sampled from ``policy`` (e.g. the true max-ent policy)."""
        return [
            FeedbackItem("demonstration", (self.counts(t),), steps=trajectory_steps(t))
            for t in self.labeller.segments(n, self.rng, policy=policy)
        ]

    def preferences(
        self, n: int, *, flip_fraction: float = 0.0, length: int | None = None
    ) -> list[FeedbackItem]:
        """``n`` pairs of uniform-policy trajectories ordered by true return (a fraction flipped).

        One uniform draw per pair decides the flip, whatever ``flip_fraction`` is.
        """
        trajs = self.labeller.segments(2 * n, self.rng, length)
        out = []
        for i in range(n):
            a, b = self.labeller.preference(trajs[2 * i], trajs[2 * i + 1])
            if self.rng.random() < flip_fraction:
                a, b = b, a
            out.append(FeedbackItem("preference", (self.counts(a), self.counts(b))))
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
        trajs = self.labeller.segments(n, self.rng, length)
        counts = [self.counts(t) for t in trajs]
        values = np.array([c.dot(self.true_theta) for c in counts])
        if bin_edges is None:
            scale = ReturnScale.from_returns(values, max_stars)
        else:
            scale = ReturnScale(np.asarray(bin_edges), int(max_stars))
        stars = scale.stars(values)
        return [
            FeedbackItem("star_rating", (c,), float(k)) for c, k in zip(counts, stars)
        ], scale.edges

    def oracle(self, n: int, *, length: int | None = None) -> list[FeedbackItem]:
        """True returns of ``n`` uniform-policy trajectories."""
        trajs = self.labeller.segments(n, self.rng, length)
        return [FeedbackItem("oracle", (self.counts(t),), self.labeller.oracle(t)) for t in trajs]
