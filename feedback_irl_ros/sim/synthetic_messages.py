"""Feedback *messages* (the JSON bodies of the topics) from a hidden true reward.

The offline example, the committed bags and the tests need wire-format messages
rather than core items: this module samples uniform-policy trajectories (expert
ones for demonstrations) and has the :class:`~.labeller.HiddenRewardLabeller`
label them the way the paper's experiments do, one message per call.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..core.mdp import MDP
from ..core.sampling import Trajectory
from .labeller import SCALE_SAMPLE, HiddenRewardLabeller, ReturnScale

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
    _scale: ReturnScale | None = field(default=None, repr=False)
    _labeller: HiddenRewardLabeller = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self._labeller = HiddenRewardLabeller(self.mdp, self.true_theta)

    def value(self, traj: Trajectory) -> float:
        """True return of a trajectory."""
        return self._labeller.value(traj)

    def _meta(self, kind: str, body: dict) -> dict:
        n = self._counter.get(kind, 0)
        self._counter[kind] = n + 1
        body["id"] = f"{self.id_prefix}{kind}-{n}"
        if self.source is not None:
            body["source"] = self.source
        return body

    def _uniform(self, n: int) -> list[Trajectory]:
        return self._labeller.segments(n, self.rng)

    def scale(self) -> ReturnScale:
        """The rating scale: from 2,000 uniform-policy returns, sampled at the first need (fixed once)."""
        if self._scale is None:
            self._scale = self._labeller.scale(self._uniform(SCALE_SAMPLE), self.max_stars)
        return self._scale

    def star_edges(self) -> np.ndarray:
        """Return thresholds of the rating scale (see :meth:`scale`)."""
        return self.scale().edges

    def demonstration(self) -> tuple[str, dict]:
        """A full-horizon trajectory of the true max-ent policy."""
        traj = self._labeller.demonstrations(1, self.rng)[0]
        return "demonstration", self._meta("demonstration", {"trajectory": segment_json(traj)})

    def preference(self, *, flip: bool = False) -> tuple[str, dict]:
        """Two uniform-policy trajectories ordered by true return (reversed if ``flip``)."""
        a, b = self._labeller.preference(*self._uniform(2), flip=flip)
        return "preference", self._meta(
            "preference", {"preferred": segment_json(a), "rejected": segment_json(b)}
        )

    def star_rating(self, *, offset: int = 0) -> tuple[str, dict]:
        """A uniform-policy trajectory rated on the fixed scale (shifted by ``offset`` stars, clipped)."""
        traj = self._uniform(1)[0]
        stars = self._labeller.star_rating(traj, self.scale(), offset=offset)
        return "star_rating", self._meta(
            "star_rating", {"segment": segment_json(traj), "stars": stars}
        )

    def oracle(self, *, bias: float = 0.0) -> tuple[str, dict]:
        """The true return of a uniform-policy trajectory (plus ``bias``)."""
        traj = self._uniform(1)[0]
        reward = round(self._labeller.oracle(traj) + bias, 9)
        return "oracle", self._meta("oracle", {"segment": segment_json(traj), "reward": reward})
