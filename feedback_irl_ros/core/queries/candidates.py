"""Candidate segments for queries: sampled from the learner's policies, or given by a station.

A query shows the operator one segment (a rating) or two (a preference).  Candidates are drawn
from three kinds of policy, each a third of the pool by default:

* the current policy, the max-ent policy of the learned reward (what the robot would do: the
  behaviour whose ranking matters most);
* exploratory policies, the same reward at a higher temperature (``theta / tau``), near the
  current behaviour but varied;
* the uniform policy (what the learner knows least about).

A station that knows which motions it can show publishes them instead (``query_candidates``);
:func:`segments_from_payloads` turns those into the same :class:`QuerySegment` s.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..feedback import SparseCounts, segment_feature_counts
from ..maxent import policy_for_reward
from ..mdp import MDP
from ..sampling import sample_trajectories, uniform_policy

__all__ = [
    "EXPLORATION_TEMPERATURES",
    "QuerySegment",
    "count_matrix",
    "sample_segments",
]

#: Temperatures of the exploratory policies (``theta / tau``); the current policy is ``tau = 1``.
EXPLORATION_TEMPERATURES: tuple[float, ...] = (4.0,)


@dataclass(frozen=True)
class QuerySegment:
    """One segment a query can show.

    Attributes
    ----------
    segment_id : str
    counts : SparseCounts
        Its feature count ``phi(segment)``.
    payload : dict
        The segment as a message carries it (``{"states", "actions"}`` or ``{"feature_counts"}``),
        what a station shows and echoes in its answer.
    origin : str
        ``"policy"``, ``"explore"``, ``"uniform"`` or ``"station"``.
    source : str or None
        The station that offered it (its noise scores the queries made of it).
    """

    segment_id: str
    counts: SparseCounts
    payload: dict[str, Any] = field(compare=False, repr=False)
    origin: str = "policy"
    source: str | None = None


def sample_segments(
    mdp: MDP,
    theta: np.ndarray | None,
    n: int,
    rng: np.random.Generator,
    *,
    length: int | None = None,
    temperatures: Sequence[float] = EXPLORATION_TEMPERATURES,
    prefix: str = "seg",
    per_start: int = 1,
) -> list[QuerySegment]:
    """``n`` segments of ``length`` steps (default the horizon) from the current, exploratory and
    uniform policies in equal shares (only uniform without a reward ``theta``).

    ``per_start`` > 1: the segments come in groups of that many from one start state (drawn from
    ``mdp.initial``), spread over the policies at random, so that the pool holds pairs that differ
    only after their common start.
    """
    policies: list[tuple[str, np.ndarray]] = []
    if theta is not None and np.all(np.isfinite(theta)):
        policies.append(("policy", policy_for_reward(mdp, theta)))
        policies.extend(
            ("explore", policy_for_reward(mdp, theta / float(t))) for t in temperatures
        )
    policies.append(("uniform", uniform_policy(mdp)))
    shares = np.full(len(policies), n // len(policies))
    shares[: n - int(shares.sum())] += 1
    starts = None
    if int(per_start) > 1 and n > 0:
        groups = rng.choice(mdp.n_states, size=-(-n // int(per_start)), p=mdp.initial)
        starts = rng.permutation(np.repeat(groups, int(per_start))[:n])
    out: list[QuerySegment] = []
    offset = 0
    for (origin, policy), m in zip(policies, shares):
        own = None if starts is None else starts[offset : offset + int(m)]
        offset += int(m)
        for traj in sample_trajectories(mdp, policy, int(m), rng, length, own):
            states, actions = traj.states.tolist(), traj.actions.tolist()
            out.append(
                QuerySegment(
                    f"{prefix}{len(out)}",
                    segment_feature_counts(mdp, traj.states, traj.actions),
                    {"states": states, "actions": actions},
                    origin,
                )
            )
    return out


def count_matrix(segments: Sequence[QuerySegment], n_features: int) -> np.ndarray:
    """The segments' feature counts as a dense ``(N, K)`` array."""
    out = np.zeros((len(segments), n_features))
    for i, seg in enumerate(segments):
        out[i, seg.counts.indices] = seg.counts.values
    return out
