"""Plain regularised MaxEnt IRL: the objective both models report, and its minimiser without feedback.

``G(theta) + l2/2 |theta|^2`` is what the constraints model minimises subject to
the feedback; :func:`solve_isolated` minimises it alone (the paper's baseline,
demonstrations only), by scipy's L-BFGS-B, and :func:`regularized_objective`
evaluates it to compare solutions from different solvers of the same problem.
"""

from __future__ import annotations

import time

import numpy as np
from threadpoolctl import threadpool_limits

from ..feedback import FeedbackSet
from ..maxent import maxent_dual
from ..mdp import MDP
from .types import SolverSettings

__all__ = ["regularized_objective", "solve_isolated"]


def solve_isolated(
    mdp: MDP,
    phi_hat: np.ndarray,
    *,
    l2: float = 0.01,
    theta0: np.ndarray | None = None,
    gtol: float = 1e-6,
    max_iterations: int = 5000,
) -> tuple[np.ndarray, int, float]:
    """Plain regularised MaxEnt IRL: ``argmin G(theta) + l2/2 |theta|^2`` by L-BFGS.

    Returns
    -------
    theta : (K,) ndarray
    n_iterations : int
    seconds : float
    """
    from scipy.optimize import minimize  # here: the learner's processes never import it

    t0 = time.perf_counter()
    x0 = np.zeros(mdp.n_features) if theta0 is None else np.asarray(theta0, float)

    def fun(x: np.ndarray) -> tuple[float, np.ndarray]:
        v, g = maxent_dual(mdp, x, phi_hat)
        return v + 0.5 * l2 * float(x @ x), g + l2 * x

    with threadpool_limits(limits=1, user_api="blas"):  # as in the solvers: comparable timings
        res = minimize(
            fun,
            x0,
            jac=True,
            method="L-BFGS-B",
            options={"maxiter": max_iterations, "gtol": gtol, "ftol": 1e-15, "maxcor": 20},
        )
    return np.asarray(res.x), int(res.nit), time.perf_counter() - t0


def regularized_objective(
    mdp: MDP, feedback: FeedbackSet, theta: np.ndarray, settings: SolverSettings
) -> float:
    """``G(theta) + l2/2 |theta|^2``: what :attr:`SolveResult.objective` reports.

    Useful to compare solutions from different solvers of the same problem.
    """
    g, _ = maxent_dual(mdp, theta, feedback.phi_hat)
    return g + 0.5 * settings.l2_weight * float(theta @ theta)
