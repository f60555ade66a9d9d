"""The constraints model's result: objective, violations, the conflicts at the multiplier cap, the state.

Assembled once per call from the workspace and the run (the timings and the
workspace's growth are added by :meth:`.solve.ConstraintSolver.solve`).
"""

from __future__ import annotations

import numpy as np

from ...feedback import FeedbackSet
from ...maxent import maxent_dual
from ..types import (
    BLOCKS,
    Conflict,
    ConstraintsInfo,
    SolveResult,
    SolverSettings,
    SolverState,
    SolveStatus,
)
from .run import Run
from .workspace import Workspace

__all__ = ["MESSAGES", "constraint_result"]

#: The feedback kind of each constraint block's rows.
BLOCK_KIND = {
    "preference": "preference",
    "oracle": "oracle",
    "star_under": "star_rating",
    "star_over": "star_rating",
}

#: The message of each status.
MESSAGES = {
    SolveStatus.CONVERGED: "converged: primal and dual residuals within tolerance",
    SolveStatus.ITERATION_LIMIT: "iteration limit reached; resume with the returned state",
    SolveStatus.TIME_LIMIT: "time budget used up; resume with the returned state",
    SolveStatus.INFEASIBLE: "constraints appear infeasible: primal residual stalled at the maximum penalty "
    "(contradictory hard constraints; set a multiplier cap to get an L1 fit)",
    SolveStatus.NUMERICAL_ERROR: "non-finite values in the solver; the last good state was kept",
    SolveStatus.STOPPED: "stopped by the callback; resume with the returned state",
}


def constraint_result(
    ws: Workspace,
    settings: SolverSettings,
    run: Run,
    status: SolveStatus,
    iterations: int,
    feedback: FeedbackSet,
    token: str | None,
) -> SolveResult:
    """The result of a call that ended with ``status`` after ``iterations``; its state carries ``token``."""
    theta, eta, lam, rho = run.theta, run.eta, run.lam, run.rho
    g, _ = maxent_dual(ws.mdp, theta, ws.phi_hat)
    objective = g + 0.5 * settings.l2_weight * float(theta @ theta)
    max_violation = {"preference": 0.0, "star_rating": 0.0, "oracle": 0.0}
    penalty = 0.0
    conflicts: list[Conflict] = []
    rows = ws.rows
    if rows.n_rows:
        h = ws.h(theta, eta)
        viol = np.where(rows.equality, np.abs(h), np.maximum(h, 0.0))
        viol[rows.inactive_rows] = 0.0
        if settings.multiplier_cap is not None:
            penalty = float(settings.multiplier_cap * viol.sum())
        for b in BLOCKS:
            pos = rows.block_rows(b)
            if pos.size:
                kind = BLOCK_KIND[b]
                max_violation[kind] = max(
                    max_violation[kind], float((viol[pos] * rows.scale[pos]).max())
                )
                if settings.multiplier_cap is not None:
                    lam_b = lam[pos]
                    at_cap = np.flatnonzero(np.abs(lam_b) >= ws.cap * (1 - 1e-9))
                    ids = feedback.ids[kind]
                    conflicts += [
                        Conflict(kind, int(i), ids[i] if i < len(ids) else None, float(lam_b[i]))
                        for i in at_cap
                    ]
    # one conflict per item (a star item may hit the cap on both sides)
    seen: set = set()
    unique = []
    for c in conflicts:
        if (c.kind, c.index) not in seen:
            seen.add((c.kind, c.index))
            unique.append(c)
    message = MESSAGES[status]
    multipliers = rows.split(lam)
    new_state = SolverState(
        theta=theta.copy(),
        eta=eta.copy(),
        levels=rows.levels.copy(),
        multipliers=multipliers,
        rho=rho,
        total_iterations=run.total_iterations,
        memory=run.memory,
        token=token,
    )
    info = ConstraintsInfo(
        multipliers=multipliers,
        rho=rho,
        primal_residual=float(run.r_prim if iterations else np.inf),
        dual_residual=float(run.r_dual if iterations else np.inf),
        penalty=penalty,
        n_screened=ws.n_eval - ws.n_full,
    )
    return SolveResult(
        theta=theta.copy(),
        eta=eta.copy(),
        levels=rows.levels.copy(),
        status=status,
        message=message,
        iterations=iterations,
        objective=float(objective),
        max_violation=max_violation,
        conflicts=tuple(unique),
        seconds=0.0,
        warm_start=run.warm,
        state=new_state,
        info=info,
        n_evaluations=ws.n_eval,
    )
