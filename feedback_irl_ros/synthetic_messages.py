"""Feedback *messages* (the JSON bodies of the topics) from a hidden true reward.

The offline example, the committed bags and the tests need wire-format messages
rather than core items: this module samples uniform-policy trajectories (expert
ones for demonstrations) and labels them the way the paper's experiments do.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .core.feedback import segment_feature_counts
from .core.maxent import policy_for_reward
from .core.mdp import MDP
from .core.sampling import Trajectory, sample_trajectories, uniform_policy

__all__ = ["SyntheticStation", "segment_json"]


def segment_json(traj: Trajectory) -> dict:
    """``{"states": [...], "actions": [...]}`` of a trajectory."""
    return {"states": [int(s) for s in traj.states], "actions": [int(a) for a in traj.actions]}


@dataclass
class SyntheticStation:
    """Makes ``(kind, body)`` messages labelled by ``true_theta``; ids are ``<prefix><kind>-<n>``.

    Parameters
    ----------
    mdp : MDP
    true_theta : (K,) ndarray
    rng : numpy Generator
    max_stars : int
    id_prefix : str
    source : str or None
        Put into every message's ``source`` field.
    """

    mdp: MDP
    true_theta: np.ndarray
    rng: np.random.Generator
    max_stars: int = 10
    id_prefix: str = ""
    source: str | None = None
    _counter: dict = field(default_factory=dict, repr=False)
    _edges: np.ndarray | None = field(default=None, repr=False)
    _expert: np.ndarray | None = field(default=None, repr=False)

    def value(self, traj: Trajectory) -> float:
        """True return of a trajectory."""
        return segment_feature_counts(self.mdp, traj.states, traj.actions).dot(self.true_theta)

    def _meta(self, kind: str, body: dict) -> dict:
        n = self._counter.get(kind, 0)
        self._counter[kind] = n + 1
        body["id"] = f"{self.id_prefix}{kind}-{n}"
        if self.source is not None:
            body["source"] = self.source
        return body

    def _uniform(self, n: int) -> list[Trajectory]:
        return sample_trajectories(self.mdp, uniform_policy(self.mdp), n, self.rng)

    def star_edges(self) -> np.ndarray:
        """Return thresholds of the rating scale: quantiles of 2,000 uniform-policy returns (fixed once)."""
        if self._edges is None:
            values = np.array([self.value(t) for t in self._uniform(2000)])
            self._edges = np.quantile(values, np.linspace(0, 1, self.max_stars + 1)[1:-1])
        return self._edges

    def demonstration(self) -> tuple[str, dict]:
        """A full-horizon trajectory of the true max-ent policy."""
        if self._expert is None:
            self._expert = policy_for_reward(self.mdp, self.true_theta)
        traj = sample_trajectories(self.mdp, self._expert, 1, self.rng)[0]
        return "demonstration", self._meta("demonstration", {"trajectory": segment_json(traj)})

    def preference(self, *, flip: bool = False) -> tuple[str, dict]:
        """Two uniform-policy trajectories ordered by true return (reversed if ``flip``)."""
        a, b = self._uniform(2)
        if (self.value(a) < self.value(b)) != flip:
            a, b = b, a
        return "preference", self._meta(
            "preference", {"preferred": segment_json(a), "rejected": segment_json(b)}
        )

    def star_rating(self, *, offset: int = 0) -> tuple[str, dict]:
        """A uniform-policy trajectory rated on the fixed scale (shifted by ``offset`` stars, clipped)."""
        traj = self._uniform(1)[0]
        stars = int(1 + np.searchsorted(self.star_edges(), self.value(traj), side="right"))
        stars = int(np.clip(stars + offset, 1, self.max_stars))
        return "star_rating", self._meta(
            "star_rating", {"segment": segment_json(traj), "stars": stars}
        )

    def oracle(self, *, bias: float = 0.0) -> tuple[str, dict]:
        """The true return of a uniform-policy trajectory (plus ``bias``)."""
        traj = self._uniform(1)[0]
        return "oracle", self._meta(
            "oracle", {"segment": segment_json(traj), "reward": round(self.value(traj) + bias, 9)}
        )
