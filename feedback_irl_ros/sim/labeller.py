"""The hidden-reward labeller: how a simulated operator answers, given the true reward.

One place decides what a simulated answer is, for every producer of synthetic
feedback (core items for the numerics tests and benchmarks, wire-format messages
for the example and the committed bags, the operator-sim node):

* a trajectory's true return is its feature count times the true weights;
* a preference puts the trajectory with the higher true return first;
* a star rating is ``1 + the number of scale edges <= the return``, the edges being
  the return quantiles of a sample (so that each rating is about equally frequent);
* an oracle value is the true return;
* a demonstration is a trajectory of the true reward's max-ent policy.

The deliberate errors of a noisy operator are here too (a reversed preference, a
shifted or random other rating, a random return, a uniform-policy
"demonstration").  The labeller draws no random numbers of its own except in the
methods that take a generator, so each producer keeps the order in which it
consumes its random stream.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import cast

import numpy as np

from ..core.feedback import SparseCounts, segment_feature_counts
from ..core.maxent import policy_for_reward
from ..core.mdp import MDP
from ..core.sampling import Trajectory, sample_trajectories, uniform_policy

__all__ = ["SCALE_SAMPLE", "Contradictions", "HiddenRewardLabeller", "ReturnScale", "star_edges"]

#: Uniform-policy segments whose true returns fix a station's rating scale.
SCALE_SAMPLE = 2000


def star_edges(returns: np.ndarray, max_stars: int) -> np.ndarray:
    """The ``max_stars - 1`` rating thresholds: inner quantiles of a sample of true returns.

    Parameters
    ----------
    returns : (N,) array_like
        True returns of sampled trajectories.
    max_stars : int
        Highest rating; ratings are ``1..max_stars``.

    Returns
    -------
    (max_stars - 1,) ndarray
        Increasing thresholds; ``max_stars`` ratings about equally frequent on the sample.
    """
    return np.quantile(np.asarray(returns), np.linspace(0.0, 1.0, int(max_stars) + 1)[1:-1])


@dataclass(frozen=True)
class ReturnScale:
    """What an operator knows of the range of true returns: the rating thresholds and the extremes.

    Parameters
    ----------
    edges : (max_stars - 1,) ndarray
        Rating thresholds (see :func:`star_edges`).
    max_stars : int
    lowest, highest : float
        Smallest and largest return of the sample (where a random wrong return is drawn from).
    """

    edges: np.ndarray
    max_stars: int
    lowest: float = float("nan")
    highest: float = float("nan")

    @classmethod
    def from_returns(cls, returns: np.ndarray, max_stars: int) -> ReturnScale:
        """The scale of a sample of true returns."""
        values = np.asarray(returns, dtype=np.float64)
        return cls(
            star_edges(values, max_stars), int(max_stars), float(values.min()), float(values.max())
        )

    def stars(self, values: np.ndarray | float) -> np.ndarray:
        """Ratings ``1..max_stars`` of true returns (one per value, same shape)."""
        return 1 + np.searchsorted(self.edges, values, side="right")


@dataclass
class HiddenRewardLabeller:
    """Answers feedback queries about sampled trajectories from the hidden true reward ``theta``.

    Parameters
    ----------
    mdp : MDP
        The world both the operator and the learner see.
    theta : (K,) ndarray
        The hidden true reward weights.
    """

    mdp: MDP
    theta: np.ndarray
    _expert: np.ndarray | None = field(default=None, init=False, repr=False)
    _uniform: np.ndarray | None = field(default=None, init=False, repr=False)

    # -- the true reward
    def counts(self, traj: Trajectory) -> SparseCounts:
        """Feature count of a trajectory."""
        # core.feedback declares sequences of int; integer arrays are what it is given everywhere
        states, actions = cast("Sequence[int]", traj.states), cast("Sequence[int]", traj.actions)
        return segment_feature_counts(self.mdp, states, actions)

    def value(self, traj: Trajectory) -> float:
        """True return of a trajectory."""
        return float(self.counts(traj).dot(self.theta))

    @property
    def expert_policy(self) -> np.ndarray:
        """The true reward's max-ent policy ``(T, S, A)`` (computed once, on first use)."""
        if self._expert is None:
            self._expert = policy_for_reward(self.mdp, self.theta)
        return self._expert

    @property
    def uniform_policy(self) -> np.ndarray:
        """The uniform policy ``(T, S, A)`` that the queried segments are sampled from."""
        if self._uniform is None:
            self._uniform = uniform_policy(self.mdp)
        return self._uniform

    # -- sampling
    def segments(
        self,
        n: int,
        rng: np.random.Generator,
        length: int | None = None,
        policy: np.ndarray | None = None,
    ) -> list[Trajectory]:
        """``n`` trajectories of ``length`` steps (default the horizon), uniform policy unless given."""
        return sample_trajectories(
            self.mdp, self.uniform_policy if policy is None else policy, n, rng, length
        )

    def demonstrations(
        self, n: int, rng: np.random.Generator, *, contradictory: bool = False
    ) -> list[Trajectory]:
        """``n`` full-horizon expert trajectories (uniform-policy ones if ``contradictory``)."""
        policy = self.uniform_policy if contradictory else self.expert_policy
        return self.segments(n, rng, self.mdp.horizon, policy)

    def scale(self, trajs: list[Trajectory], max_stars: int) -> ReturnScale:
        """The rating scale fixed by the true returns of ``trajs``."""
        return ReturnScale.from_returns(np.array([self.value(t) for t in trajs]), max_stars)

    # -- the answers
    def preference(
        self, a: Trajectory, b: Trajectory, *, flip: bool = False
    ) -> tuple[Trajectory, Trajectory]:
        """``(preferred, rejected)``: the higher true return first (ties keep ``a`` first); reversed if ``flip``."""
        if (self.value(a) < self.value(b)) != flip:
            a, b = b, a
        return a, b

    def star_rating(self, traj: Trajectory, scale: ReturnScale, *, offset: int = 0) -> int:
        """Rating of a trajectory on ``scale``, shifted by ``offset`` stars and clipped to ``1..max_stars``."""
        stars = int(scale.stars(self.value(traj)))
        return int(np.clip(stars + offset, 1, scale.max_stars)) if offset else stars

    def oracle(self, traj: Trajectory) -> float:
        """The oracle value of a trajectory: its true return."""
        return self.value(traj)

    # -- deliberate errors drawn from a random stream
    @staticmethod
    def wrong_star_rating(stars: int, scale: ReturnScale, rng: np.random.Generator) -> int:
        """A uniformly drawn rating other than ``stars`` (``stars`` itself when the scale has one rating)."""
        if scale.max_stars <= 1:
            return stars
        others = [k for k in range(1, scale.max_stars + 1) if k != stars]
        return int(rng.choice(others))

    @staticmethod
    def wrong_oracle(scale: ReturnScale, rng: np.random.Generator) -> float:
        """A return drawn uniformly between the lowest and highest return of the scale's sample."""
        return float(rng.uniform(scale.lowest, scale.highest))


@dataclass
class Contradictions:
    """Decides, answer by answer, whether a noisy operator answers wrongly on purpose.

    Parameters
    ----------
    fraction : float
        Probability of a wrong answer.  At 0 no random number is drawn, so a clean
        operator's stream is that of an operator without this option.
    count : int
        Wrong answers decided so far.
    """

    fraction: float = 0.0
    count: int = 0

    def draw(self, rng: np.random.Generator) -> bool:
        """Whether the next answer is wrong (one uniform draw from ``rng`` when ``fraction > 0``)."""
        wrong = self.fraction > 0 and rng.random() < self.fraction
        self.count += int(wrong)
        return bool(wrong)
