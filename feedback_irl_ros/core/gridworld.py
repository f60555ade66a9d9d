"""The paper's stochastic gridworld (section IV).

An ``n x n`` grid; actions up, down, left, right, stay.  The chosen action is
executed with probability 0.8, otherwise one of the 4 other actions is executed,
uniformly.  A move off the grid leaves the agent in place.  Features are one-hot
per state, the horizon is T = 20 and the initial distribution is uniform.  The
true reward of each state is drawn uniformly from [0, 100].
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from .mdp import MDP

__all__ = ["ACTIONS", "gridworld", "parse_gridworld_spec", "random_state_reward"]

#: Action names in index order.
ACTIONS: tuple[str, ...] = ("up", "down", "left", "right", "stay")
_MOVES = np.array([(-1, 0), (1, 0), (0, -1), (0, 1), (0, 0)])


def gridworld(n: int, *, horizon: int = 20, success_probability: float = 0.8) -> MDP:
    """Build the paper's ``n x n`` gridworld.

    Parameters
    ----------
    n : int
        Side length; states are ``row * n + col``.
    horizon : int
        Decision steps ``T`` (paper: 20).
    success_probability : float
        Probability that the chosen action is executed (paper: 0.8).

    Returns
    -------
    MDP
        With one-hot state features (``K = n*n``) and a uniform initial state.
    """
    if n < 1:
        raise ValueError(f"gridworld: n must be >= 1, got {n}")
    n_states, n_actions = n * n, len(ACTIONS)
    rows = np.arange(n_states) // n
    cols = np.arange(n_states) % n
    # next_state[s, m] for executing move m in s
    nr = np.clip(rows[:, None] + _MOVES[None, :, 0], -1, n)
    nc = np.clip(cols[:, None] + _MOVES[None, :, 1], -1, n)
    off = (nr < 0) | (nr >= n) | (nc < 0) | (nc >= n)
    nxt = np.where(off, np.arange(n_states)[:, None], nr * n + nc)
    slip = (1.0 - success_probability) / (n_actions - 1)
    prob = np.full((n_actions, n_actions), slip)
    np.fill_diagonal(prob, success_probability)  # prob[chosen, executed]
    r_idx = np.repeat(np.arange(n_states * n_actions), n_actions)
    c_idx = nxt[
        np.repeat(np.arange(n_states), n_actions * n_actions),
        np.tile(np.arange(n_actions), n_states * n_actions),
    ]
    vals = np.tile(prob.ravel(), n_states)
    transitions = sp.csr_matrix((vals, (r_idx, c_idx)), shape=(n_states * n_actions, n_states))
    features = sp.identity(n_states, format="csr").toarray()
    initial = np.full(n_states, 1.0 / n_states)
    return MDP(transitions=transitions, features=features, initial=initial, horizon=horizon)


def random_state_reward(
    n_states: int, rng: np.random.Generator, low: float = 0.0, high: float = 100.0
) -> np.ndarray:
    """True reward per state, uniform in ``[low, high]`` as in the paper."""
    return rng.uniform(low, high, size=n_states)


def parse_gridworld_spec(spec: str) -> int | None:
    """Return ``n`` for a spec ``"gridworld:N"`` (or ``"gridworld"`` = 8), else None."""
    if spec == "gridworld":
        return 8
    if spec.startswith("gridworld:"):
        tail = spec.split(":", 1)[1]
        if not tail.isdigit() or int(tail) < 1:
            raise ValueError(f"mdp spec {spec!r}: expected gridworld:N with an integer N >= 1")
        return int(tail)
    return None
