"""How well a learner's policy predicts the hidden reward's: the operator station's evaluation."""

from __future__ import annotations

import numpy as np

from ..core.maxent import policy_for_reward
from ..core.mdp import MDP
from ..core.metrics import misprediction_probability

__all__ = ["PolicyEvaluator"]


class PolicyEvaluator:
    """Misprediction error of received policies against the true reward's policy.

    Parameters
    ----------
    mdp : MDP
    theta : (K,) ndarray
        The true reward weights.
    """

    def __init__(self, mdp: MDP, theta: np.ndarray) -> None:
        self.mdp = mdp
        self.true_policy = policy_for_reward(mdp, theta)
        self.baseline = misprediction_probability(mdp, self.true_policy, self.true_policy)
        self.shape = (mdp.horizon, mdp.n_states, mdp.n_actions)

    def error(self, policy: np.ndarray) -> dict[str, float]:
        """``{"error", "misprediction", "true_misprediction"}`` for a ``(T, S, A)`` policy.

        Raises
        ------
        ValueError
            Wrong shape or non-finite values.
        """
        policy = np.asarray(policy, dtype=np.float64)
        if policy.shape != self.shape:
            raise ValueError(f"policy of shape {policy.shape}, expected (T, S, A) = {self.shape}")
        if not np.all(np.isfinite(policy)):
            raise ValueError("policy has non-finite entries")
        m = misprediction_probability(self.mdp, policy, self.true_policy)
        return {
            "error": m - self.baseline,
            "misprediction": m,
            "true_misprediction": self.baseline,
        }
