"""Misprediction error (paper section IV), defined precisely.

For every decision step ``t = 1..T-1`` (array index ``0..T-2``) and every state
``s``, let ``a*`` be the true policy's most likely action (the first one on
ties) and ``E(s)`` the set of actions indistinguishable from it in ``s``
(identical transition row and features; e.g. "stay" and "up" against the top
wall).  The misprediction probability of a policy ``pi`` is

    m(pi) = mean_{t < T, s}  (1 - sum_{a in E(s)} pi_t(a | s)),

the probability of choosing an action other than the true best one, averaged
uniformly over steps and states.  The final step is excluded: with state-only
features its policy is uniform whatever the reward.  The misprediction *error*
is ``m(pi_learned) - m(pi_true)``, which removes the stochasticity the max-ent
true policy has itself; 0 means as good as the true reward.
"""

from __future__ import annotations

import numpy as np

from .maxent import policy_for_reward
from .mdp import MDP

__all__ = ["argmax_disagreement", "misprediction_error", "misprediction_probability"]


def misprediction_probability(mdp: MDP, policy: np.ndarray, true_policy: np.ndarray) -> float:
    """``m(policy)`` with respect to the best actions of ``true_policy`` (both ``(T, S, A)``)."""
    groups = mdp.duplicate_action_groups()
    horizon = max(mdp.horizon - 1, 1)
    best = true_policy[:horizon].argmax(axis=2)  # (T-1, S)
    same = groups[None, :, :] == np.take_along_axis(
        np.broadcast_to(groups, (horizon,) + groups.shape), best[:, :, None], axis=2
    )  # (T-1, S, A)
    correct = (policy[:horizon] * same).sum(axis=2)
    return float(1.0 - correct.mean())


def misprediction_error(mdp: MDP, learned_theta: np.ndarray, true_theta: np.ndarray) -> float:
    """``m(pi_learned) - m(pi_true)`` for max-ent policies of two weight vectors."""
    true_policy = policy_for_reward(mdp, true_theta)
    learned = policy_for_reward(mdp, learned_theta)
    return misprediction_probability(mdp, learned, true_policy) - misprediction_probability(
        mdp, true_policy, true_policy
    )


def argmax_disagreement(mdp: MDP, learned_theta: np.ndarray, true_theta: np.ndarray) -> float:
    """Fraction of decision steps and states where the learned policy's most likely action is wrong.

    The same steps and action equivalences as :func:`misprediction_probability`, but
    scoring the learned policy's argmax instead of its probabilities: it does not
    depend on the policy's temperature (the scale of the learned reward), only on
    its ranking of the actions.
    """
    groups = mdp.duplicate_action_groups()
    horizon = max(mdp.horizon - 1, 1)
    true_policy = policy_for_reward(mdp, true_theta)[:horizon]
    learned = policy_for_reward(mdp, learned_theta)[:horizon]
    best = np.take_along_axis(
        np.broadcast_to(groups, (horizon,) + groups.shape),
        true_policy.argmax(axis=2)[:, :, None],
        axis=2,
    )[:, :, 0]
    # the learned policy's probability per group of equivalent actions; its argmax group
    n_groups = int(groups.max()) + 1
    mass = np.zeros((horizon, mdp.n_states, n_groups))
    rows = np.broadcast_to(groups, (horizon,) + groups.shape)
    np.add.at(
        mass,
        (np.arange(horizon)[:, None, None], np.arange(mdp.n_states)[None, :, None], rows),
        learned,
    )
    return float(np.mean(mass.argmax(axis=2) != best))
