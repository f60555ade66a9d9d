"""The theta-step preconditioner equals the inverse of the penalty curvature it claims to model.

``penalty_preconditioner`` applies ``(I/gamma + rho (B^T B - V^T V))^-1`` either by
two nested Woodbury identities (few rows in the quadratic region) or by a direct
K x K Cholesky factorization (many rows).  Both are checked against a dense
inverse built here from the definition: the rows with ``0 < lam + rho h < C``, and
per reward level the direction ``sum_i c_i b_i / |c|`` that the nested eta-step removes.
"""
from __future__ import annotations

import numpy as np
import pytest

from feedback_irl_ros.core import FeedbackSet, gridworld, policy_for_reward
from feedback_irl_ros.core.admm import SolverSettings, _Workspace
from feedback_irl_ros.core.lbfgs import LBFGSMemory
from feedback_irl_ros.core.sampling import SyntheticOperator

RHO = 30.0


def dense_curvature(ws: _Workspace, theta: np.ndarray, lam: np.ndarray, rho: float) -> tuple[np.ndarray, int]:
    eta = ws.eta_step(theta, lam, rho)
    inner = lam + rho * np.where(ws.active, ws.h(theta, eta), -np.inf)
    rows = np.flatnonzero(ws.active & (inner > 0) & (inner < ws.cap))
    b = ws.sys.a[rows].toarray()
    hess = b.T @ b
    idx = ws.sys.eta_index[rows]
    for j in np.unique(idx[idx >= 0]):
        sel = idx == j
        c = ws.sys.eta_coef[rows][sel]
        v = c @ b[sel] / np.linalg.norm(c)
        hess -= np.outer(v, v)
    return rho * hess, rows.size


@pytest.mark.parametrize("n_items, branch", [(4, "woodbury"), (12, "woodbury"), (400, "direct")])
def test_preconditioner_is_the_inverse_of_the_modelled_curvature(n_items, branch):
    rng = np.random.default_rng(n_items)
    mdp = gridworld(8)
    true_theta = rng.uniform(0, 100, mdp.n_features)
    op = SyntheticOperator(mdp, true_theta, rng)
    fb = FeedbackSet(mdp.n_features)
    fb.extend(op.demonstrations(5, policy_for_reward(mdp, true_theta)))
    fb.extend(op.preferences(n_items))
    fb.extend(op.star_ratings(n_items)[0])
    settings = SolverSettings()
    ws = _Workspace(mdp, fb, settings)
    theta = rng.normal(0.0, 20.0, mdp.n_features)  # violates many rows
    lam = np.zeros(ws.sys.n_rows)
    apply = ws.penalty_preconditioner(theta, lam, RHO, LBFGSMemory())
    assert apply is not None
    curvature, n_rows = dense_curvature(ws, theta, lam, RHO)
    assert (n_rows <= mdp.n_features) == (branch == "woodbury"), n_rows
    # an empty memory models the MaxEnt curvature as max(l2, 1e-3) I
    model = curvature + max(settings.l2, 1e-3) * np.eye(mdp.n_features)
    for _ in range(3):
        x = rng.normal(size=mdp.n_features)
        expected = np.linalg.solve(model, x)
        np.testing.assert_allclose(apply(x), expected, rtol=1e-6, atol=1e-8 * np.abs(expected).max())
