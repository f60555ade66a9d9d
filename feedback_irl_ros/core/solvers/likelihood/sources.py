"""Whether a demonstrating source shares the operator's reward: the evidence for a reward of its own.

Every demonstrating source after the first (the reference, which sets the reward's scale) is, as a
whole, either the operator's, its demonstrations explained by the shared ``theta`` (with the source's
rationality and lapse rate, :func:`.objective.demonstration_terms`), or another operator's, with a
reward ``theta_g`` of its own drawn from the same prior ``N(0, I / l2)``.  The second branch says
nothing about ``theta``; its likelihood is the Laplace evidence of the source's demonstrations alone::

    log Z_g = max_theta_g [sum_i l_i(theta_g) - l2 |theta_g|^2 / 2] - 1/2 log det(I + F_g / l2)

(``F_g`` their Fisher information at the maximum).  The first branch is the plug-in likelihood at a
``theta`` that was fitted to these demonstrations too, optimistic by about the number of reward
directions they determine (AIC's correction), ``d_g = tr((F_g + l2 I)^-1 F_g)``.  Both are computed
once per source and number of demonstrations (one fit of a few demonstrations), never per evaluation.
See docs/decisions/007 for why (a uniform-walk lapse cannot see a purposeful demonstration of another
reward) and the figures.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ...lbfgs import LBFGSMemory, minimize_lbfgs
from ...maxent import demonstration_fisher, demonstration_nll
from ...mdp import MDP

__all__ = ["OTHER_REWARD_PRIOR", "OwnReward", "own_reward"]

#: Prior probability that a demonstrating source other than the first has a reward of its own (as
#: the answers' error rates' prior mean, ``Beta(2, 18)``).
OTHER_REWARD_PRIOR = 0.1


@dataclass(frozen=True)
class OwnReward:
    """The evidence of one source's demonstrations under a reward of their own.

    Attributes
    ----------
    log_evidence : float
        ``log Z_g`` (Laplace).
    dof : float
        ``d_g``: the reward directions the demonstrations determine.
    theta : (K,) ndarray
        The maximum ``theta_g`` (a warm start when the source grows).
    n_demonstrations : int
        Its demonstrations when computed.
    l2 : float
        The prior precision it was computed with.
    """

    log_evidence: float
    dof: float
    theta: np.ndarray
    n_demonstrations: int
    l2: float


def own_reward(
    mdp: MDP, visits: np.ndarray, l2: float, n: int, start: np.ndarray | None = None
) -> OwnReward:
    """:class:`OwnReward` of ``n`` demonstrations with the (step, state, action) counts ``visits``."""

    def objective(theta: np.ndarray) -> tuple[float, np.ndarray]:
        value, grad = demonstration_nll(mdp, theta, visits)
        return value + 0.5 * l2 * float(theta @ theta), grad + l2 * theta

    x0 = np.zeros(mdp.n_features) if start is None else np.asarray(start, dtype=np.float64)
    scale = max(float(np.abs(visits).sum()), 1.0)
    out = minimize_lbfgs(objective, x0, LBFGSMemory(10), gtol=1e-6 * scale, max_iterations=1000)
    theta = out.x
    fisher = demonstration_fisher(mdp, theta, visits)
    eig = np.clip(np.linalg.eigvalsh(fisher), 0.0, None)
    occam = 0.5 * float(np.sum(np.log1p(eig / l2)))
    dof = float(np.sum(eig / (eig + l2)))
    return OwnReward(-float(objective(theta)[0]) - occam, dof, theta, int(n), float(l2))
