"""Maximum-entropy IRL on a finite-horizon tabular MDP.

Soft value iteration (backward, in log space), the time-dependent max-ent policy
``pi_t(a|s) = exp(Q_t(s, a) - V_t(s))`` (paper eq. 3), forward state-action
visitation, and the MaxEnt dual (paper eq. 4)::

    G(theta) = E_{p_1}[V_1(s)] - theta . phi_hat
    dG/dtheta = phi_tilde(theta) - phi_hat

where ``phi_hat`` is the demonstrations' mean feature count over the ``T``
decision steps and ``phi_tilde`` the policy's expected feature count.  Both sum
over ``t = 1..T`` because ``theta`` is stationary.

Time is 0-based in arrays: ``policy[t]`` is the paper's ``pi_{t+1}``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from .mdp import MDP

__all__ = [
    "DemonstratedChoices",
    "SoftValues",
    "demonstrated_choices",
    "demonstration_fisher",
    "demonstration_log_likelihoods",
    "demonstration_nll",
    "expected_feature_counts",
    "feature_step_covariance",
    "maxent_dual",
    "policy_for_reward",
    "soft_value_iteration",
    "state_action_visitation",
]


@dataclass(frozen=True)
class SoftValues:
    """Result of soft value iteration.

    Attributes
    ----------
    q : (T, S, A) ndarray
        Soft state-action values ``Q_t``.
    v : (T, S) ndarray
        Soft state values ``V_t = log sum_a exp Q_t``.
    policy : (T, S, A) ndarray
        ``pi_t(a|s) = exp(Q_t - V_t)``; each ``policy[t, s]`` sums to 1.
    """

    q: np.ndarray
    v: np.ndarray
    policy: np.ndarray


def _logsumexp_rows(q: np.ndarray) -> np.ndarray:
    m = q.max(axis=1)
    m = np.where(np.isfinite(m), m, 0.0)
    return m + np.log(np.exp(q - m[:, None]).sum(axis=1))


def soft_value_iteration(mdp: MDP, reward: np.ndarray) -> SoftValues:
    """Backward soft Bellman recursion ``Q_t = r + P V_{t+1}``, ``V_{T+1} = 0``.

    Parameters
    ----------
    mdp : MDP
    reward : (S, A) ndarray
        Reward table, e.g. ``mdp.reward(theta)``.

    Returns
    -------
    SoftValues
        Computed with max-shifted log-sum-exp, stable for rewards of any size.
    """
    n_s, n_a, horizon = mdp.n_states, mdp.n_actions, mdp.horizon
    reward = np.asarray(reward, dtype=np.float64)
    q = np.empty((horizon, n_s, n_a))
    v = np.empty((horizon, n_s))
    policy = np.empty((horizon, n_s, n_a))
    p = mdp.transitions
    v_next = np.zeros(n_s)
    for t in range(horizon - 1, -1, -1):
        qt = reward + (p @ v_next).reshape(n_s, n_a) if t < horizon - 1 else reward.copy()
        vt = _logsumexp_rows(qt)
        q[t], v[t] = qt, vt
        policy[t] = np.exp(qt - vt[:, None])
        v_next = vt
    return SoftValues(q=q, v=v, policy=policy)


def state_action_visitation(mdp: MDP, policy: np.ndarray) -> np.ndarray:
    """Forward pass: ``D[t, s, a]``, the probability of ``(s_t, a_t) = (s, a)``.

    Parameters
    ----------
    mdp : MDP
    policy : (T, S, A) ndarray

    Returns
    -------
    (T, S, A) ndarray
        Each ``D[t]`` sums to 1.
    """
    n_s, n_a, horizon = mdp.n_states, mdp.n_actions, mdp.horizon
    d = np.empty((horizon, n_s, n_a))
    ds = np.asarray(mdp.initial, dtype=np.float64)
    pt = mdp.transitions.T.tocsr()
    for t in range(horizon):
        d[t] = ds[:, None] * policy[t]
        if t + 1 < horizon:
            ds = pt @ d[t].ravel()
    return d


def expected_feature_counts(mdp: MDP, visitation: np.ndarray) -> np.ndarray:
    """``phi_tilde = sum_t sum_{s,a} D[t, s, a] phi(s, a)`` of shape ``(K,)``."""
    total = visitation.sum(axis=0)
    if mdp.state_only_features:
        return mdp.features.T @ total.sum(axis=1)
    return mdp.feature_matrix.T @ total.ravel()


class _Pass:
    """Precomputed operators reused across many dual evaluations of one MDP."""

    __slots__ = ("_mixing", "feats", "feats_t", "p", "pt", "state_only")

    def __init__(self, mdp: MDP) -> None:
        self.p = mdp.transitions
        self.pt = mdp.transitions.T.tocsr()
        feats = mdp.feature_matrix
        if np.count_nonzero(feats) < 0.1 * feats.size:
            # sparse features (e.g. one-hot): products cost O(nnz) instead of O(S K)
            self.feats = sp.csr_matrix(feats)
            self.feats_t = self.feats.T.tocsr()
        else:
            self.feats = feats
            self.feats_t = np.ascontiguousarray(feats.T)
        self.state_only = mdp.state_only_features
        self._mixing: _PolicyMixing | None = None

    def mixing(self, n_actions: int) -> _PolicyMixing:
        """The sparsity pattern of the policy-averaged transitions (built on first use)."""
        if self._mixing is None:
            self._mixing = _PolicyMixing(self.p, n_actions)
        return self._mixing


class _PolicyMixing:
    """``P_pi[s, s'] = sum_a pi(a | s) P(s' | s, a)`` for many policies, on one fixed sparsity pattern.

    The pattern is the union of each state's successors; a new policy only rescales and
    sums the transition entries into it (one ``bincount``), so no sparse product is
    built per step.
    """

    def __init__(self, p: sp.csr_matrix, n_actions: int) -> None:
        n_sa, n_s = p.shape
        self.sa_of_entry = np.repeat(np.arange(n_sa), np.diff(p.indptr))
        state = self.sa_of_entry // n_actions
        key = state.astype(np.int64) * n_s + p.indices
        unique, self.slot = np.unique(key, return_inverse=True)
        self.indices = (unique % n_s).astype(p.indices.dtype)
        self.indptr = np.searchsorted(unique // n_s, np.arange(n_s + 1)).astype(p.indptr.dtype)
        self.data = p.data
        self.shape = (n_s, n_s)

    def matrix(self, policy: np.ndarray) -> sp.csr_matrix:
        """``P_pi`` for ``policy[s, a]``, shape ``(S, S)``."""
        values = np.bincount(
            self.slot,
            weights=self.data * policy.ravel()[self.sa_of_entry],
            minlength=self.indices.size,
        )
        return sp.csr_matrix((values, self.indices, self.indptr), shape=self.shape)


_PASS_CACHE: dict[int, tuple[MDP, _Pass]] = {}


def _pass_for(mdp: MDP) -> _Pass:
    hit = _PASS_CACHE.get(id(mdp))
    if hit is None or hit[0] is not mdp:
        if len(_PASS_CACHE) > 8:
            _PASS_CACHE.clear()
        hit = (mdp, _Pass(mdp))
        _PASS_CACHE[id(mdp)] = hit
    return hit[1]


def _reward_table(ops: _Pass, theta: np.ndarray, n_s: int, n_a: int) -> np.ndarray:
    """``r(s, a) = theta . phi(s, a)`` as an ``(S, A)`` array (a broadcast view for state-only features)."""
    r = ops.feats @ theta
    return np.broadcast_to(r[:, None], (n_s, n_a)) if ops.state_only else r.reshape(n_s, n_a)


def _soft_backup(
    ops: _Pass,
    reward: np.ndarray,
    horizon: int,
    on_step: Callable[[int, np.ndarray, np.ndarray], None] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """The finite-horizon soft Bellman backup of ``reward``: every step's policy, and ``V_1``.

    Max-shifted log-sum-exp, without storing ``Q``: ``on_step(t, Q_t, V_t)`` sees each step's
    values as they are computed, for callers that need them at a few states only.

    Returns
    -------
    policies : (T, S, A) ndarray
    v_first : (S,) ndarray
    """
    n_s, n_a = reward.shape
    policies = np.empty((horizon, n_s, n_a))
    v_next: np.ndarray | None = None
    for t in range(horizon - 1, -1, -1):
        qt = reward if v_next is None else reward + (ops.p @ v_next).reshape(n_s, n_a)
        m = qt.max(axis=1)
        e = np.exp(qt - m[:, None])
        z = e.sum(axis=1)
        v_next = m + np.log(z)
        policies[t] = e / z[:, None]
        if on_step is not None:
            on_step(t, qt, v_next)
    assert v_next is not None  # (a horizon of at least one step)
    return policies, v_next


def maxent_dual(mdp: MDP, theta: np.ndarray, phi_hat: np.ndarray) -> tuple[float, np.ndarray]:
    """MaxEnt dual ``G(theta)`` and its gradient, without storing ``Q``.

    Parameters
    ----------
    mdp : MDP
    theta : (K,) ndarray
    phi_hat : (K,) ndarray
        Empirical (demonstration) feature count, summed over the horizon.

    Returns
    -------
    value : float
        ``E_{p_1}[V_1] - theta . phi_hat``.
    grad : (K,) ndarray
        ``phi_tilde(theta) - phi_hat``.
    """
    ops = _pass_for(mdp)
    n_s, n_a, horizon = mdp.n_states, mdp.n_actions, mdp.horizon
    theta = np.asarray(theta, dtype=np.float64)
    policies, v_first = _soft_backup(ops, _reward_table(ops, theta, n_s, n_a), horizon)
    value = float(mdp.initial @ v_first - theta @ phi_hat)
    ds = np.asarray(mdp.initial, dtype=np.float64)
    occupancy = np.zeros((n_s, n_a)) if not ops.state_only else np.zeros(n_s)
    for t in range(horizon):
        dsa = ds[:, None] * policies[t]
        if ops.state_only:
            occupancy += ds
        else:
            occupancy += dsa
        if t + 1 < horizon:
            ds = ops.pt @ dsa.ravel()
    grad = ops.feats_t @ occupancy.ravel() - phi_hat
    return value, grad


def demonstration_nll(mdp: MDP, theta: np.ndarray, visits: np.ndarray) -> tuple[float, np.ndarray]:
    """Negative causal log-likelihood of demonstrated actions, and its gradient.

    ``L(theta) = -sum_t sum_{s,a} c[t, s, a] log pi_t(a | s)`` for the max-ent policy of
    ``theta`` (paper eq. 3), where ``c`` counts how often the demonstrations took
    action ``a`` in state ``s`` at step ``t``.  This is the MaxEnt (causal entropy)
    trajectory likelihood: ``N`` demonstrations weigh ``N`` times one.

    It differs from ``N`` times the dual :func:`maxent_dual` by the demonstrations'
    *dynamics luck*: ``-log pi(tau) = V_1(s_1) - theta . phi(tau) - sum_t (V_{t+1}(s_{t+1})
    - E[V_{t+1} | s_t, a_t])``.  The dual replaces the last sum (zero mean under the
    dynamics) by its expectation, so both have the same expected value and gradient;
    but with a few demonstrations on stochastic dynamics the dual can be lowered
    without bound by rewarding the states the demonstrations happened to reach,
    whereas this likelihood is bounded (``L >= 0``).

    Parameters
    ----------
    mdp : MDP
    theta : (K,) ndarray
    visits : (T, S, A) ndarray
        Demonstrated (step, state, action) counts; steps without a recorded action
        (e.g. the last one of a state-only trajectory) are simply absent.

    Returns
    -------
    value : float
    grad : (K,) ndarray
        By reverse-mode differentiation of soft value iteration: with
        ``m_t = c_t + (P^T m_{t-1} - e_t) pi_t`` (``e_t`` the counts per state,
        ``m_{-1} = 0``), ``dL/dtheta = -sum_t sum_{s,a} m_t(s, a) phi(s, a)``.  One
        backward and one forward sweep, like the dual.
    """
    ops = _pass_for(mdp)
    n_s, n_a, horizon = mdp.n_states, mdp.n_actions, mdp.horizon
    theta = np.asarray(theta, dtype=np.float64)
    value = 0.0

    def log_likelihood(t: int, qt: np.ndarray, vt: np.ndarray) -> None:
        nonlocal value
        value -= float((visits[t] * (qt - vt[:, None])).sum())

    policies, _ = _soft_backup(ops, _reward_table(ops, theta, n_s, n_a), horizon, log_likelihood)
    carry = np.zeros(n_s)
    total = np.zeros((n_s, n_a))
    per_state = visits.sum(axis=2)
    for t in range(horizon):
        mt = visits[t] + (carry - per_state[t])[:, None] * policies[t]
        total += mt
        if t + 1 < horizon:
            carry = ops.pt @ mt.ravel()
    weights = total.sum(axis=1) if ops.state_only else total.ravel()
    return value, -(ops.feats_t @ weights)


def demonstration_log_likelihoods(
    mdp: MDP,
    theta: np.ndarray,
    flat: np.ndarray,
    owner: np.ndarray,
    n: int,
    weigh: Callable[[np.ndarray], np.ndarray],
    beta: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Each demonstration's causal log-likelihood, and the gradient of a weighted sum of them.

    ``l_i(theta) = sum_{steps of i} log pi^beta_t(a_t | s_t)``, where ``pi^beta_t(. | s) ∝ exp(beta_i
    Q_t(s, .))`` is Boltzmann-rational in the soft values ``Q_t`` of ``theta`` with the demonstration's
    rationality ``beta_i`` (1: the max-ent policy itself, paper eq. 3); then ``w = weigh(l)`` (e.g.
    the posterior probabilities that each demonstration is the operator's, in a lapse mixture) and
    ``-d/dtheta sum_i w_i l_i`` with ``w`` held.  With every ``beta_i = 1`` that is
    :func:`demonstration_nll` of the visits weighted by ``w``.

    Everything comes from one backward sweep (the soft values; each demonstrated step reads its
    state's row) and one forward sweep (reverse-mode: the seed ``w_i beta_i (1[a = a_t] -
    pi^beta_t(a | s_t))`` at each demonstrated step, carried forward through the soft values' own
    policy), the cost of :func:`demonstration_nll` whatever the rationalities.

    Parameters
    ----------
    mdp : MDP
    theta : (K,) ndarray
    flat : (m,) int ndarray
        Every demonstrated step with an action, as a flat index into ``(T, S, A)``.
    owner : (m,) int ndarray
        The demonstration of each step, in ``[0, n)``.
    n : int
        Demonstrations.
    weigh : callable
        ``(n,) log-likelihoods -> (n,) weights``.
    beta : (n,) ndarray, optional
        Each demonstration's rationality (default 1).

    Returns
    -------
    log_likelihoods : (n,) ndarray
    weights : (n,) ndarray
    grad : (K,) ndarray
        ``-sum_i w_i d l_i / d theta``.
    beta_slopes : (n,) ndarray
        ``d l_i / d beta_i`` (unweighted).
    """
    ops = _pass_for(mdp)
    n_s, n_a, horizon = mdp.n_states, mdp.n_actions, mdp.horizon
    theta = np.asarray(theta, dtype=np.float64)
    pair, action = flat // n_a, flat % n_a  # (t * S + s) and a of every demonstrated step
    step_t = pair // n_s
    order = np.argsort(step_t, kind="stable")
    bounds = np.searchsorted(step_t[order], np.arange(horizon + 1))
    rows = np.empty((flat.size, n_a))  # Q_t(s_t, .) - V_t(s_t) at every demonstrated step

    def demonstrated_rows(t: int, qt: np.ndarray, vt: np.ndarray) -> None:
        at = order[bounds[t] : bounds[t + 1]]
        if at.size:
            states = pair[at] - t * n_s
            rows[at] = qt[states] - vt[states, None]

    policies, _ = _soft_backup(
        ops, _reward_table(ops, theta, n_s, n_a), horizon, demonstrated_rows
    )
    chosen = np.arange(flat.size)
    unit = beta is None
    if beta is None:
        step_beta = np.ones(flat.size)
        tempered = rows
    else:
        step_beta = np.asarray(beta, dtype=np.float64)[owner]
        unit = bool(np.all(step_beta == 1.0))
        tempered = step_beta[:, None] * rows
        top = tempered.max(axis=1)
        tempered = tempered - (top + np.log(np.exp(tempered - top[:, None]).sum(axis=1)))[:, None]
    step_log_p = tempered[chosen, action]
    step_policy = np.exp(tempered)
    log_likelihoods = np.bincount(owner, weights=step_log_p, minlength=n)
    beta_slopes = np.bincount(
        owner,
        weights=rows[chosen, action] - np.einsum("ma,ma->m", step_policy, rows),
        minlength=n,
    )
    weights = np.asarray(weigh(log_likelihoods), dtype=np.float64)
    step_weight = weights[owner]
    scale = step_weight * step_beta
    size = horizon * n_s * n_a
    visits = np.bincount(flat, weights=scale, minlength=size).reshape(horizon, n_s, n_a)
    # the seed is visits - sum_steps w beta pi^beta(. | s_t): for beta = 1 steps e_t(s) pi_t(. | s)
    # (their weighted counts per state times the policy, as in demonstration_nll), else per step
    plain = np.ones(flat.size, dtype=bool) if unit else step_beta == 1.0
    per_state = np.bincount(
        pair[plain], weights=step_weight[plain], minlength=horizon * n_s
    ).reshape(horizon, n_s)
    extra = None
    if not plain.all():
        other = ~plain
        extra = np.bincount(
            (pair[other, None] * n_a + np.arange(n_a)).ravel(),
            weights=(scale[other, None] * step_policy[other]).ravel(),
            minlength=size,
        ).reshape(horizon, n_s, n_a)
    carry = np.zeros(n_s)
    total = np.zeros((n_s, n_a))
    for t in range(horizon):
        mt = visits[t] + (carry - per_state[t])[:, None] * policies[t]
        if extra is not None:
            mt -= extra[t]
        total += mt
        if t + 1 < horizon:
            carry = ops.pt @ mt.ravel()
    flat_weights = total.sum(axis=1) if ops.state_only else total.ravel()
    return log_likelihoods, weights, -(ops.feats_t @ flat_weights), beta_slopes


def feature_step_covariance(mdp: MDP, theta: np.ndarray) -> np.ndarray:
    """``sum_t Cov_{D_t}[phi]``: a curvature estimate of MaxEnt IRL for preconditioning.

    The covariance of each step's features under the visitation ``D_t``, summed over
    the steps: one backward and one forward sweep.  It is not the Hessian of the
    dual (that is the sensitivity of the expected count, which leaves out what the
    dynamics randomise and adds the covariances between steps); it is a positive
    semi-definite model of it with the Hessian's null space where that matters:
    for features that sum to a constant in every state (one-hot state features sum
    to one), ``theta + c`` is the same policy, the Hessian is zero along it, and so
    is this matrix.  The per-feature variances (its diagonal, the estimate it
    replaced) put curvature there, and the likelihood model's solver crept along
    that direction for hundreds of steps (32x32, 50 demonstrations, 10,000
    preferences and 10,000 ratings, tuning seed 100: a cold solve took 894
    evaluations with the variances, 494 with this matrix).

    Returns
    -------
    (K, K) ndarray
        Symmetric positive semi-definite.
    """
    ops = _pass_for(mdp)
    policy = soft_value_iteration(mdp, mdp.reward(theta)).policy
    visitation = state_action_visitation(mdp, policy)
    horizon = mdp.horizon
    weights = visitation.sum(axis=2) if ops.state_only else visitation.reshape(horizon, -1)
    means = np.asarray(ops.feats_t @ weights.T).T  # (T, K): E_{D_t}[phi]
    total = weights.sum(axis=0)
    cov = means.T @ means  # symmetric: numpy computes a.T @ a as a symmetric rank-k update
    np.negative(cov, out=cov)
    if sp.issparse(ops.feats):
        # the second moment is as sparse as the features' co-occurrences (diagonal for one-hot ones):
        # added entry by entry rather than as a dense matrix (29 -> 11 ms per call, 32x32 grid)
        second = (ops.feats.T @ sp.diags(total) @ ops.feats).tocoo()
        np.add.at(cov, (second.row, second.col), 0.5 * second.data)
        np.add.at(cov, (second.col, second.row), 0.5 * second.data)
    else:
        second = (ops.feats_t * total) @ ops.feats
        cov += 0.5 * (second + second.T)
    return cov


@dataclass(frozen=True)
class DemonstratedChoices:
    """The successor features of every demonstrated choice: what their Fisher information is built from.

    Attributes
    ----------
    successors : (n, A, K) ndarray
        ``F_t(s, a) = d Q_t(s, a) / d theta`` for each of the ``n`` demonstrated (step, state) pairs
        and every action: the expected feature counts from step ``t`` on after taking ``a`` in ``s``.
    policy : (n, A) ndarray
        ``pi_t(. | s)`` at those pairs.
    counts : (n,) ndarray
        ``e_t(s)``, how many demonstrations were there.
    """

    successors: np.ndarray
    policy: np.ndarray
    counts: np.ndarray

    def fisher(self) -> np.ndarray:
        """``sum_t sum_s e_t(s) Cov_{a ~ pi_t(.|s)}[F_t(s, a)]``, ``(K, K)``, symmetric positive semi-definite."""
        k = self.successors.shape[2]
        if not self.counts.size:
            return np.zeros((k, k))
        w = self.policy
        centred = self.successors - np.einsum("na,nak->nk", w, self.successors)[:, None, :]
        rows = (centred * np.sqrt(w * self.counts[:, None])[:, :, None]).reshape(-1, k)
        return rows.T @ rows  # symmetric: numpy computes a.T @ a as a rank-k update

    def value_change(self, d_theta: np.ndarray) -> float:
        """The largest change of a demonstrated choice's soft value ``Q_t(s, a)`` for a step
        ``d_theta``, to first order: how far the policy those choices see has moved."""
        if not self.counts.size:
            return 0.0
        return float(np.abs(self.successors @ d_theta).max())


def demonstrated_choices(mdp: MDP, theta: np.ndarray, visits: np.ndarray) -> DemonstratedChoices:
    """The successor features of the demonstrated (step, state) pairs under the policy of ``theta``.

    They come from one sweep: backward over every state (``F_bar_t = phi_bar_t + P_pi
    F_bar_{t+1}``, ``(S, K)`` dense), or, with state-only features and fewer successors of
    demonstrated states than half the features (a few demonstrations), forward from those
    successors alone.

    Parameters
    ----------
    mdp : MDP
    theta : (K,) ndarray
    visits : (T, S, A) ndarray
        Demonstrated (step, state, action) counts (weights may be fractional); only their
        per-state sums ``e_t(s)`` matter.
    """
    ops = _pass_for(mdp)
    n_a, horizon, k = mdp.n_actions, mdp.horizon, mdp.n_features
    policy = soft_value_iteration(mdp, mdp.reward(theta)).policy
    at_state = np.asarray(visits, dtype=np.float64).sum(axis=2)
    visited = [np.flatnonzero(at_state[t]) for t in range(horizon)]
    # the successors of each step's demonstrated states: where F_bar_{t+1} is needed
    successors = [
        np.unique(ops.p[_state_actions(states, n_a)].indices)
        if states.size and t + 1 < horizon
        else np.zeros(0, np.int64)
        for t, states in enumerate(visited)
    ]
    if ops.state_only and sum(map(len, successors)) < k // 2:
        succ = _successor_features_forward(mdp, ops, policy, visited, successors)
    else:
        succ = _successor_features_backward(mdp, ops, policy, visited)
    steps = [t for t, states in enumerate(visited) if states.size]
    if not steps:
        return DemonstratedChoices(np.zeros((0, n_a, k)), np.zeros((0, n_a)), np.zeros(0))
    return DemonstratedChoices(
        successors=np.concatenate([succ[t] for t in steps]),
        policy=np.concatenate([policy[t][visited[t]] for t in steps]),
        counts=np.concatenate([at_state[t, visited[t]] for t in steps]),
    )


def demonstration_fisher(mdp: MDP, theta: np.ndarray, visits: np.ndarray) -> np.ndarray:
    """Fisher information of the causal demonstration likelihood :func:`demonstration_nll`.

    ``sum_t sum_s e_t(s) Cov_{a ~ pi_t(.|s)}[F_t(s, a)]``, where ``e_t(s)`` counts the
    demonstrations in state ``s`` at step ``t`` and ``F_t(s, a)`` are the successor features
    (:func:`demonstrated_choices`).  It is the Gauss-Newton part of the likelihood's Hessian: the
    Hessian is this plus terms weighted by how far each demonstrated action's successor
    distribution is from the policy's, which vanish in expectation.  Unlike a covariance of the
    policy's own visitation from the initial distribution, it has curvature only where the
    demonstrated choices depend on ``theta``: a state that no demonstration can reach carries
    none, as in the likelihood itself.

    Returns
    -------
    (K, K) ndarray
        Symmetric positive semi-definite.
    """
    return demonstrated_choices(mdp, theta, visits).fisher()


def _state_actions(states: np.ndarray, n_actions: int) -> np.ndarray:
    """The transition rows ``s * A + a`` of ``states``, all actions, state by state."""
    return (states[:, None] * n_actions + np.arange(n_actions)).ravel()


def _successor_features_backward(
    mdp: MDP, ops: _Pass, policy: np.ndarray, visited: list[np.ndarray]
) -> dict[int, np.ndarray]:
    """``F_t(s, a)`` of the ``visited[t]`` states, ``(n_t, A, K)`` per step, by one backward sweep of
    ``F_bar`` over every state."""
    n_s, n_a, horizon, k = mdp.n_states, mdp.n_actions, mdp.horizon, mdp.n_features
    feats = ops.feats.toarray() if sp.issparse(ops.feats) else np.asarray(ops.feats)
    mixing = ops.mixing(n_a)
    out: dict[int, np.ndarray] = {}
    later: np.ndarray | None = None  # F_bar_{t+1}, (S, K)
    for t in range(horizon - 1, -1, -1):
        pi, states = policy[t], visited[t]
        if states.size:
            sa = _state_actions(states, n_a)
            succ = np.zeros((sa.size, k)) if later is None else np.asarray(ops.p[sa] @ later)
            if not ops.state_only:  # a state-only feature is the same for every action
                succ += feats[sa]
            out[t] = succ.reshape(states.size, n_a, k)
        if t > 0 and any(v.size for v in visited[:t]):
            base = (
                feats
                if ops.state_only
                else np.einsum("sa,sak->sk", pi, feats.reshape(n_s, n_a, k))
            )
            later = base.copy() if later is None else base + mixing.matrix(pi) @ later
    return out


def _successor_features_forward(
    mdp: MDP,
    ops: _Pass,
    policy: np.ndarray,
    visited: list[np.ndarray],
    successors: list[np.ndarray],
) -> dict[int, np.ndarray]:
    """As :func:`_successor_features_backward` for state-only features, by propagating the state
    distributions from each successor ``successors[t]`` at step ``t + 1`` forward: their sum over
    the remaining steps, times the features, is ``F_bar_{t+1}`` there."""
    n_s, n_a, horizon, k = mdp.n_states, mdp.n_actions, mdp.horizon, mdp.n_features
    mixing = ops.mixing(n_a)
    first = np.cumsum([0] + [len(j) for j in successors])  # column of each step's first start
    spread = np.zeros((n_s, int(first[-1])))  # each start's state distribution at the current step
    occupancy = np.zeros_like(spread)
    begun = [t + 1 for t, j in enumerate(successors) if j.size]
    for tau in range(min(begun, default=horizon), horizon):
        t = tau - 1
        if successors[t].size:  # the starts of step tau: one-hot at their states
            spread[successors[t], np.arange(first[t], first[t + 1])] = 1.0
        occupancy += spread
        if tau + 1 < horizon:
            spread = mixing.matrix(policy[tau]).T @ spread
    later = np.asarray(ops.feats_t @ occupancy).T  # F_bar at every start, (starts, K)
    out: dict[int, np.ndarray] = {}
    for t, states in enumerate(visited):
        if not states.size:
            continue
        sa = _state_actions(states, n_a)
        if successors[t].size:
            local = ops.p[sa][:, successors[t]]
            out[t] = np.asarray(local @ later[first[t] : first[t + 1]]).reshape(
                states.size, n_a, k
            )
        else:  # the last step: nothing follows
            out[t] = np.zeros((states.size, n_a, k))
    return out


def policy_for_reward(mdp: MDP, theta: np.ndarray) -> np.ndarray:
    """Max-ent policy ``pi[t, s, a]`` (shape ``(T, S, A)``) for weights ``theta``."""
    return soft_value_iteration(mdp, mdp.reward(theta)).policy
