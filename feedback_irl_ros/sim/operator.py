"""The simulated operator station without ROS: its hidden reward and the messages it publishes.

The station holds a true reward ``theta*`` on the same MDP as the learner
(drawn from a seed: uniform in ``[0, 100]`` per feature, as in the paper) and
makes the four feedback kinds as JSON message texts, labelled by the
:class:`~.labeller.HiddenRewardLabeller`:

demonstration
    A full-horizon trajectory of the true max-ent policy (states and actions).
preference
    Two uniform-policy segments, the one with the higher true return preferred.
star_rating
    A uniform-policy segment rated ``1..max_stars`` by its true return, with
    rating boundaries fixed at start-up from the return quantiles of 2,000
    sampled segments (so ratings are about equally frequent).
oracle
    A uniform-policy segment with its true return.

A fraction ``contradiction_fraction`` of the answers is deliberately wrong
(preference reversed, a random other star rating, a random return, a
uniform-policy "demonstration").  Every message has a unique ``id``
(``<source>-<run token>-<kind>-<n>``), the ``source`` and a ``stamp``.
The ROS node that publishes them is
:class:`feedback_irl_ros.nodes.operator_sim_node.OperatorSimNode`.
"""

from __future__ import annotations

import os
import time
from typing import Any

import numpy as np

from ..core.feedback import KINDS, SparseCounts, segment_feature_counts
from ..core.gridworld import random_state_reward
from ..core.mdp import MDP
from ..core.sampling import Trajectory
from ..io.messages import encode_message
from ..io.signing import StationKey
from .labeller import SCALE_SAMPLE, Contradictions, HiddenRewardLabeller

__all__ = ["FeedbackGenerator", "true_reward"]


def true_reward(mdp: MDP, seed: int) -> np.ndarray:
    """The hidden reward of a simulated operator with this ``seed``: ``U[0, 100]`` per feature."""
    return random_state_reward(mdp.n_features, np.random.default_rng([int(seed), 0x5EED]))


class FeedbackGenerator:
    """Makes feedback messages (JSON text) from a hidden true reward.

    Parameters
    ----------
    mdp : MDP
    theta : (K,) ndarray
        The true reward weights.
    rng : numpy Generator
    source : str
        Written into every message, and the first part of every id.
    max_stars : int
    segment_length : int, optional
        Length of the rated / compared / valued segments (default: the horizon).
    contradiction_fraction : float
        Probability that an answer is wrong on purpose (may be changed at any time).
    key : StationKey, optional
        Sign every message with it (:mod:`feedback_irl_ros.io.signing`); its station must be
        ``source``.
    """

    def __init__(
        self,
        mdp: MDP,
        theta: np.ndarray,
        rng: np.random.Generator,
        *,
        source: str = "operator_sim",
        max_stars: int = 10,
        segment_length: int | None = None,
        contradiction_fraction: float = 0.0,
        key: StationKey | None = None,
    ) -> None:
        if key is not None and key.station != source:
            raise ValueError(
                f"source {source!r}: the signing key is station {key.station!r}'s; they must agree"
            )
        self.key = key
        self.mdp = mdp
        self.theta = np.asarray(theta, dtype=np.float64)
        self.rng = rng
        self.source = source
        self.max_stars = int(max_stars)
        self.segment_length = int(segment_length or mdp.horizon)
        self._contradictions = Contradictions(float(contradiction_fraction))
        self.run_token = os.urandom(4).hex()
        self.sent = {k: 0 for k in KINDS}
        self.labeller = HiddenRewardLabeller(mdp, self.theta)
        self.labeller.expert_policy  # noqa: B018 - computed at start-up, not at the first demonstration
        self.scale = self.labeller.scale(self._segments(SCALE_SAMPLE), self.max_stars)

    @property
    def contradiction_fraction(self) -> float:
        """Probability that an answer is wrong on purpose."""
        return self._contradictions.fraction

    @contradiction_fraction.setter
    def contradiction_fraction(self, value: float) -> None:
        self._contradictions.fraction = float(value)

    @property
    def contradictory(self) -> int:
        """Answers made wrong on purpose so far."""
        return self._contradictions.count

    # -- helpers
    def _segments(self, n: int) -> list[Trajectory]:
        return self.labeller.segments(n, self.rng, self.segment_length)

    def _contradict(self) -> bool:
        return self._contradictions.draw(self.rng)

    def _meta(self, kind: str) -> dict[str, Any]:
        self.sent[kind] += 1
        return {
            "id": f"{self.source}-{self.run_token}-{kind}-{self.sent[kind]}",
            "source": self.source,
            "stamp": time.time(),
        }

    def _encode(self, kind: str, body: dict[str, Any]) -> str:
        """The message's JSON text, signed when the generator has a key."""
        if self.key is not None:
            body = self.key.sign(kind, body)
        return encode_message(kind, body)

    @staticmethod
    def _segment(traj: Trajectory) -> dict[str, list[int]]:
        return {"states": traj.states.tolist(), "actions": traj.actions.tolist()}

    # -- the four kinds
    def demonstrations(self, n: int) -> list[str]:
        """``n`` full-horizon expert trajectories (a contradictory one comes from the uniform policy)."""
        out = []
        for _ in range(n):
            traj = self.labeller.demonstrations(1, self.rng, contradictory=self._contradict())[0]
            body = {"trajectory": self._segment(traj), **self._meta("demonstration")}
            out.append(self._encode("demonstration", body))
        return out

    def preferences(self, n: int) -> list[str]:
        """``n`` pairs ordered by true return (reversed when contradictory)."""
        out = []
        trajs = self._segments(2 * n)
        for i in range(n):
            a, b = self.labeller.preference(trajs[2 * i], trajs[2 * i + 1])
            if self._contradict():
                a, b = b, a
            out.append(
                self._encode(
                    "preference",
                    {
                        "preferred": self._segment(a),
                        "rejected": self._segment(b),
                        **self._meta("preference"),
                    },
                )
            )
        return out

    def star_ratings(self, n: int) -> list[str]:
        """``n`` segments rated by true return (a random other rating when contradictory)."""
        out = []
        for traj in self._segments(n):
            stars = self.labeller.star_rating(traj, self.scale)
            if self._contradict():
                stars = self.labeller.wrong_star_rating(stars, self.scale, self.rng)
            out.append(
                self._encode(
                    "star_rating",
                    {"segment": self._segment(traj), "stars": stars, **self._meta("star_rating")},
                )
            )
        return out

    def oracle(self, n: int) -> list[str]:
        """``n`` segments with their true return (a random return when contradictory)."""
        out = []
        for traj in self._segments(n):
            value = self.labeller.oracle(traj)
            if self._contradict():
                value = self.labeller.wrong_oracle(self.scale, self.rng)
            out.append(
                self._encode(
                    "oracle",
                    {"segment": self._segment(traj), "reward": value, **self._meta("oracle")},
                )
            )
        return out

    def answer(self, query: dict[str, Any]) -> tuple[str, str]:
        """The answer to a suggested query (an entry of ``query_suggestions``), with ``query_id``.

        A preference puts the segment of higher true return first, a rating rates it on the
        station's scale; a fraction ``contradiction_fraction`` of the answers is wrong on purpose,
        as for the station's own queries.  Returns ``(kind, message text)``.

        Raises
        ------
        ValueError
            A query of another kind, or whose segments do not fit the MDP.
        """
        kind = query.get("kind")
        segments = query.get("segments") or []
        values = [self._true_return(seg) for seg in segments]
        meta = {**self._meta(str(kind)), "query_id": str(query["id"])}
        if kind == "preference" and len(values) == 2:
            first = values[0] >= values[1]
            if self._contradict():
                first = not first
            preferred, rejected = (
                (segments[0], segments[1]) if first else (segments[1], segments[0])
            )
            body = {"preferred": preferred, "rejected": rejected, **meta}
            return "preference", encode_message("preference", body)
        if kind == "star_rating" and len(values) == 1:
            stars = int(self.scale.stars(values[0]))
            if self._contradict():
                stars = self.labeller.wrong_star_rating(stars, self.scale, self.rng)
            body = {"segment": segments[0], "stars": stars, **meta}
            return "star_rating", encode_message("star_rating", body)
        raise ValueError(f"query {query.get('id')!r}: cannot answer a {kind!r} query")

    def _true_return(self, segment: dict[str, Any]) -> float:
        """True return of a segment in message form."""
        if "feature_counts" in segment:
            counts = segment["feature_counts"]
            if isinstance(counts, dict):
                sparse = SparseCounts.from_pairs(counts["indices"], counts["values"])
                return sparse.dot(self.theta)
            return float(np.asarray(counts, dtype=float) @ self.theta)
        return segment_feature_counts(self.mdp, segment["states"], segment["actions"]).dot(
            self.theta
        )

    def make(self, kind: str, n: int) -> list[str]:
        """``n`` messages of ``kind``."""
        return {
            "demonstration": self.demonstrations,
            "preference": self.preferences,
            "star_rating": self.star_ratings,
            "oracle": self.oracle,
        }[kind](n)
