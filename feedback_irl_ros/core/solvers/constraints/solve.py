"""The constraints model as a solver object: its workspace and run kept across calls, and its loop.

:class:`ConstraintSolver` appends the feedback that is new since the previous call
to its :class:`~.workspace.Workspace`, applies a settings change invalidating only
what that setting affects, and runs one bounded call of the outer iteration
(:mod:`.steps`).  The result is assembled by :mod:`.report`.
"""

from __future__ import annotations

import dataclasses
import time
import uuid
from collections.abc import Callable

import numpy as np
from threadpoolctl import threadpool_limits

from ...feedback import FeedbackSet
from ...mdp import MDP
from ..types import SolveResult, SolverSettings, SolverState, SolveStatus
from .lagrangian import ThetaExtra, lagrangian_value_grad
from .report import constraint_result
from .run import Iteration, Run
from .steps import adapt_rho, infeasible, multiplier_update, screen_for_iteration, theta_step
from .workspace import Workspace

__all__ = ["ConstraintSolver"]

# the iterations of a call get at least this share of its time budget, however long the set-up took
_ITERATION_SHARE = 0.5
# settings whose change alters the theta-step's objective or model: an outer iteration in flight restarts
_THETA_STEP_SETTINGS = (
    "l2",
    "multiplier_cap",
    "screening",
    "precondition",
    "inner_iterations",
    "lbfgs_memory",
)


class ConstraintSolver:
    """The paper's model (MaxEnt IRL with feedback as constraints, ADMM) with a workspace kept across calls.

    Each :meth:`solve` call appends the feedback rows that are new since the
    previous call to the workspace (:mod:`.rows`; cost: the new rows),
    applies a settings change, and runs one bounded call of the iteration.  A call
    cut short inside an outer iteration leaves that iteration *in flight*: the next
    call that passes this solver's own last state continues it (its theta-step,
    model and factorization), also after feedback was appended meanwhile.

    Parameters
    ----------
    mdp : MDP
    settings : SolverSettings, optional
        Default settings of :meth:`solve`.

    Notes
    -----
    What a change invalidates:

    * appended feedback: nothing held; the new rows start at ``lam = 0``, the screen
      is redone, an iteration in flight rebuilds its model and re-evaluates;
    * a feedback set that is not an extension of the one held: everything (rebuilt);
    * a new star level: the star rows' level coupling (rewritten for every rating);
    * ``multiplier_cap``: the multipliers' bounds (rewritten) and the screen;
    * ``l2``, ``screening``, ``precondition``, ``inner_iterations``, ``lbfgs_memory``:
      only an iteration in flight (theta keeps its progress);
    * ``rho``, ``eps_*``, the other settings: nothing.
    """

    #: The learning model this solver implements (``SolverSettings.model`` picks it in ``make_solver``).
    model = "constraints"

    def __init__(self, mdp: MDP, settings: SolverSettings | None = None) -> None:
        self.mdp = mdp
        self.settings = settings or SolverSettings(model="constraints")
        self._ws = Workspace(mdp, settings=self.settings)
        self._run: Run | None = None
        self._uid = uuid.uuid4().hex[:12]
        self._calls = 0
        self._token: str | None = None  # the token of the state returned last

    @property
    def workspace(self) -> Workspace:
        """The persistent workspace (rows held, bounds, screen, counters)."""
        return self._ws

    def reset(self) -> None:
        """Forget the workspace and the run (the next call rebuilds everything)."""
        self._ws = Workspace(self.mdp, settings=self.settings)
        self._run, self._token = None, None

    def solve(
        self,
        feedback: FeedbackSet,
        *,
        settings: SolverSettings | None = None,
        state: SolverState | None = None,
        max_iterations: int | None = None,
        max_seconds: float | None = None,
        callback: Callable[[int, float, float], bool] | None = None,
    ) -> SolveResult:
        """One bounded call on ``feedback`` (which only ever grows between calls).

        Parameters
        ----------
        feedback : FeedbackSet
            Rows beyond those held are appended; a set that is not an extension of
            the one held (e.g. fewer rows) is rebuilt from scratch.
        settings : SolverSettings, optional
            Default: the settings of the previous call (or of the constructor).
        state : SolverState, optional
            None: a cold start.  This solver's own last ``result.state``: continue its
            run (an iteration in flight included).  Any other state (a checkpoint,
            another solver's): start from it, as :func:`~feedback_irl_ros.core.solvers.solve` does.
        max_iterations, max_seconds, callback
            As in :func:`~feedback_irl_ros.core.solvers.solve`.  The iterations get at least half of ``max_seconds``
            after the set-up, and a call that starts iterating takes at least one
            theta-step, so consecutive calls always advance (``max_seconds=0`` does
            nothing).

        Returns
        -------
        SolveResult
            With ``setup_seconds`` (workspace and run set-up) and ``iteration_seconds``.
        """
        with threadpool_limits(limits=1, user_api="blas"):
            return self._solve(
                feedback, settings or self.settings, state, max_iterations, max_seconds, callback
            )

    def _solve(
        self,
        feedback: FeedbackSet,
        settings: SolverSettings,
        state: SolverState | None,
        max_iterations: int | None,
        max_seconds: float | None,
        callback: Callable[[int, float, float], bool] | None,
    ) -> SolveResult:
        t_start = time.perf_counter()
        if state is not None and state.model != self.model:
            state = None  # another model's state: a clean (cold) solve
        ws = self._ws
        ws.n_eval = ws.n_full = 0
        previous = self.settings
        ws.configure(settings)
        radius = ws.screen.radius if ws.screen is not None else None
        report = ws.sync(feedback)
        held = self._run
        own = (
            state is not None
            and held is not None
            and state.token is not None
            and state.token == self._token
            and not report.rebuilt
        )
        continued = False
        if not own or held is None:  # (own implies a run held)
            run = self._run = Run.start(ws, settings, state)
        else:
            run = held
            if report.appended_rows:
                run.lam = np.concatenate([run.lam, np.zeros(report.appended_rows)])
                run.last_good = (
                    *run.last_good[:2],
                    np.concatenate([run.last_good[2], np.zeros(report.appended_rows)]),
                )
            if report.appended_rows or report.levels_changed:
                run.grown = run.restart_pending = True
            if settings != previous:
                run.restart_pending = True
            it = run.inflight
            if it is not None and (
                report.levels_changed
                or any(
                    getattr(settings, name) != getattr(previous, name)
                    for name in _THETA_STEP_SETTINGS
                )
            ):
                run.inflight = it = None
            if it is not None and report.appended_rows:
                # the theta-step goes on with the new rows in its objective: new model, fresh evaluation,
                # and a screen of the same size around the current point (the new rows were never screened)
                it.model = it.current = None
                if settings.screening:
                    ws.rescreen(run.theta, run.eta, run.lam, radius)
            continued = it is not None
            if it is None and run.restart_pending:
                run.restart(ws, settings)
        self.settings = settings
        t_iterate = time.perf_counter()
        deadline = None
        if max_seconds is not None:
            budget = max(0.0, float(max_seconds))
            deadline = max(t_start + budget, t_iterate + _ITERATION_SHARE * budget)
        limit = settings.max_iterations if max_iterations is None else int(max_iterations)
        status, iterations = self._advance(
            run,
            ws,
            settings,
            limit,
            deadline,
            callback,
            must_step=max_seconds is None or max_seconds > 0,
        )
        run.total_iterations += iterations
        t_report = time.perf_counter()
        self._calls += 1
        self._token = f"{self._uid}-{self._calls}"
        result = constraint_result(ws, settings, run, status, iterations, feedback, self._token)
        seconds = time.perf_counter() - t_start
        return dataclasses.replace(
            result,
            warm_start=state is not None,
            seconds=seconds,
            setup_seconds=t_iterate - t_start,
            iteration_seconds=t_report - t_iterate,
            appended_rows=report.appended_rows,
            rebuilt=report.rebuilt,
            continued=continued,
        )

    def _advance(
        self,
        run: Run,
        ws: Workspace,
        settings: SolverSettings,
        limit: int,
        deadline: float | None,
        callback: Callable[[int, float, float], bool] | None,
        must_step: bool,
    ) -> tuple[SolveStatus, int]:
        """Outer iterations until convergence, a limit, the deadline or the callback; returns (status, count).

        With ``must_step`` the first pass ignores the deadline, so the call takes at
        least one theta-step (the theta-step polls the deadline only after a step).
        """
        status = SolveStatus.ITERATION_LIMIT
        iterations = 0
        n_rows = ws.n_rows
        memory = run.memory

        def deadline_passed() -> bool:
            return deadline is not None and time.perf_counter() >= deadline

        first = must_step
        while iterations < limit:
            if deadline_passed() and not first:
                status = SolveStatus.TIME_LIMIT
                break
            first = False
            if run.inflight is None:
                if run.restart_pending:
                    run.restart(ws, settings)
                if settings.screening and n_rows:
                    screen_for_iteration(ws, run)
                run.theta_before, run.eta_before = run.theta.copy(), run.eta.copy()
                # theta-step (eta minimised exactly inside every evaluation), inexact early, exact late
                run.inflight = Iteration(
                    gtol=run.dual_tol * float(np.clip(0.3 * run.r_prim_norm, 0.5, 1e3))
                )
            it = run.inflight
            theta, lam, rho = run.theta, run.lam, run.rho
            out = theta_step(ws, it, theta, lam, rho, memory, settings, deadline_passed)
            if not (np.all(np.isfinite(out.x)) and np.isfinite(out.fun)):
                run.theta, run.eta, run.lam = (a.copy() for a in run.last_good)
                run.inflight = None
                status = SolveStatus.NUMERICAL_ERROR
                break
            theta = run.theta = out.x
            it.inner_done += out.iterations
            if isinstance(out.extra, ThetaExtra):  # the theta-step's last evaluation is at theta
                grad_al, mu, eta = out.grad, out.extra.mu, out.extra.eta
            else:
                _, grad_al, mu, eta = lagrangian_value_grad(ws, theta, lam, rho)
            run.eta = eta
            if out.interrupted and not out.converged:
                # cut short by the deadline: keep theta, leave the multipliers; the next call continues here
                it.current = (
                    (out.fun, out.grad, out.smooth_grad, out.extra)
                    if out.extra is not None
                    else (out.fun, out.grad)
                )
                status = SolveStatus.TIME_LIMIT
                break
            run.inflight = None
            update = multiplier_update(ws, theta, lam, rho, mu, grad_al)
            lam_new, r_prim, r_dual = update.lam, update.r_prim, update.r_dual
            if not (
                np.isfinite(r_prim)
                and np.isfinite(r_dual)
                and np.all(np.isfinite(lam_new))
                and np.all(np.isfinite(eta))
            ):
                run.theta, run.eta, run.lam = (a.copy() for a in run.last_good)
                status = SolveStatus.NUMERICAL_ERROR
                break
            run.lam = lam = lam_new
            run.r_prim, run.r_dual = r_prim, r_dual
            iterations += 1
            run.last_good = (theta.copy(), eta.copy(), lam.copy())
            prim_tol = settings.eps_abs + settings.eps_rel * update.prim_scale
            run.dual_tol = settings.eps_abs + settings.eps_rel * update.dual_scale
            run.r_prim_norm = r_prim / prim_tol
            if r_prim <= prim_tol and r_dual <= run.dual_tol:
                status = SolveStatus.CONVERGED
                break
            if callback is not None and callback(
                run.total_iterations + iterations, r_prim, r_dual
            ):
                status = SolveStatus.STOPPED
                break
            if infeasible(run, settings, iterations, out.converged, n_rows):
                status = SolveStatus.INFEASIBLE
                break
            if settings.adaptive_rho and n_rows:
                adapt_rho(run, settings)
        return status, iterations
