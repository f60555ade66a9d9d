"""The likelihood model as one solve call and as a solver object that keeps its problem across calls.

:func:`solve_likelihood` starts cold (at the demonstrations' own scale, then the
lapse-free warm-up) or warm from a state, runs :func:`.optimize.minimize_posterior`
and assembles the result; :class:`LikelihoodSolver` keeps the
:class:`~.problem.LikelihoodProblem`, so that a call takes in only the items
appended since the previous one.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable

import numpy as np
from threadpoolctl import threadpool_limits

from ...feedback import FeedbackSet
from ...lbfgs import LBFGSMemory
from ...mdp import MDP
from ..types import (
    BLOCKS,
    Conflict,
    LikelihoodInfo,
    SolveResult,
    SolverSettings,
    SolverState,
    SolveStatus,
)
from .optimize import (
    minimize_posterior,
    surprising_new_demonstrations,
    surprising_new_rows,
    trusting_answers_first,
    without_lapses_first,
)
from .posterior import laplace_posterior
from .problem import LikelihoodProblem

__all__ = ["MESSAGES", "REWARMUP_GROWTH", "RIVAL_SHARE", "LikelihoodSolver", "solve_likelihood"]

#: A warm start repeats the trusting warm-up once the feedback has grown by this factor since the last
#: one: else answers the earlier reward got wrong are called random (docs/decisions/002).
REWARMUP_GROWTH = 1.5

#: A warm call that warms up again (:data:`REWARMUP_GROWTH`) or meets a new kind of answers starts a
#: *rival*, a cold solve of the same feedback beside the warm chain, with at least this share of every
#: call's steps and time; once it has converged the lower negative log posterior is kept (the lapse
#: mixture has local optima, which a chain fed kind by kind can settle in; docs/decisions/002).
RIVAL_SHARE = 0.5
#: A warm chain that converges on feedback no cold solve has seen (fed in bursts since) is checked by a
#: cold restart beside it, in the calls that bring no new feedback; the lower optimum is kept.  Fed the
#: ``malformed_contradictory`` bag in random bursts, 5 of 6 chains converged 3-16 nats above the cold
#: solve without it (docs/decisions/010).
CHECK_RIVALS = True
#: A check is due once the items no converged cold solve has seen exceed this share of those it has
#: (at least one item): at 1,000,000 items a check per 10,000 new ones, not a cold solve per item.
CHECK_GROWTH = 0.01
#: Of a call's time, the share a check may take (a new item waits at most that long behind it).
CHECK_SHARE = 0.25

#: The message of each reason the optimizer stopped.
MESSAGES = {
    "converged": "converged: the gradient of the negative log posterior is within tolerance",
    "iterations": "iteration limit reached; resume with the returned state",
    "callback": "stopped by the callback; resume with the returned state",
    "time": "time budget used up; resume with the returned state",
    "stalled": "the line search made no progress before the tolerance was met; resume with the returned state",
    "numerical": "non-finite values in the objective; the starting point was kept",
}


def solve_likelihood(
    mdp: MDP,
    feedback: FeedbackSet,
    settings: SolverSettings,
    *,
    state: SolverState | None = None,
    max_iterations: int | None = None,
    max_seconds: float | None = None,
    callback: Callable[[int, float, float], bool] | None = None,
    problem: LikelihoodProblem | None = None,
    rivals: bool = True,
) -> SolveResult:
    """MAP reward weights, cut points and operator noise of the probabilistic model.

    The counterpart of the constraints model for ``settings.model == "likelihood"``
    (:func:`feedback_irl_ros.core.solvers.solve` calls it): same arguments, same result type.  ``iterations`` counts
    quasi-Newton steps; ``info.gradient_reward`` is the stationarity in ``(theta, eta)``,
    ``info.gradient_noise`` in the noise parameters; ``objective`` is the negative log
    posterior; ``conflicts`` are the surprising items (:func:`.report.surprises`)
    with their probabilities; ``noise`` the learned :class:`NoiseEstimate` s.  A state
    of the other model (or none) starts cold.  ``problem``: a problem held from an
    earlier call (:class:`LikelihoodSolver`), brought up to date with ``feedback``
    instead of built anew.  ``rivals``: a warm call may start or advance a cold restart beside
    it (:data:`RIVAL_SHARE`; False inside the rival itself).
    """
    t_start = time.perf_counter()
    deadline = None if max_seconds is None else t_start + max(0.0, float(max_seconds))
    limit = settings.max_iterations if max_iterations is None else int(max_iterations)
    if problem is None:
        problem = LikelihoodProblem(mdp, feedback, settings.l2_weight)
        appended, rebuilt = problem.n_items, False
    else:
        problem.l2 = settings.l2_weight
        appended, rebuilt = problem.sync(feedback)
    problem.n_eval = 0
    setup_seconds = time.perf_counter() - t_start
    start_state = state if state is not None and state.model == "likelihood" else None
    warm = start_state is not None
    if start_state is not None:
        if start_state.theta.shape != (mdp.n_features,):
            raise ValueError(
                f"state.theta: expected shape ({mdp.n_features},), got {start_state.theta.shape}"
            )
        x0 = problem.warm(
            start_state.theta,
            start_state.eta,
            start_state.levels,
            start_state.noise,
            start_state.point,
        )
        memory = (
            start_state.memory
            if start_state.memory is not None
            else LBFGSMemory(settings.lbfgs_memory)
        )
        if memory.pairs and memory.pairs[0][0].size != problem.size:
            memory = LBFGSMemory(
                settings.lbfgs_memory
            )  # a new source or star level changed the layout
    total_before = start_state.total_iterations if start_state is not None else 0

    def should_stop() -> bool:
        return deadline is not None and time.perf_counter() >= deadline

    def run(start: np.ndarray, mem: LBFGSMemory, budget: int, offset: int, least: int) -> tuple:
        return minimize_posterior(
            problem,
            start,
            mem,
            eps_abs=settings.eps_abs,
            eps_rel=settings.eps_rel,
            max_steps=budget,
            chunk=settings.inner_iterations,
            should_stop=should_stop,
            callback=callback,
            iteration_offset=offset,
            step_tolerance=settings.eps_abs + settings.eps_rel,
            min_steps=least,
        )

    warmup_steps, warming_up = 0, False
    warmup_items = start_state.warmup_items if start_state is not None else 0
    grown = problem.n_items >= REWARMUP_GROWTH * max(warmup_items, 1)
    rival = start_state.rival if start_state is not None and rivals else None
    # items were removed (SolverState.without): 2 = this call's chain alone, 1 = start the restart now
    due = start_state.rival_due if start_state is not None and rivals else 0
    # the items the last converged cold solve saw (a cold start's own, or a rival's), and whether the
    # rival beside the chain (running or due) checks a converged chain (CHECK_RIVALS) or is one of old
    # (a cold start checks the items it starts on; a rival, those it started on: both take in items
    # that arrive while they run as a warm chain does)
    verified = start_state.verified_items if start_state is not None else problem.n_items
    rival_items = start_state.rival_items if start_state is not None else 0
    checking = bool(start_state.rival_checks) if start_state is not None and rivals else False
    if (
        start_state is not None
        and rivals
        and ((warmup_items > 0 and grown) or _new_kinds(problem, start_state) or due == 1)
    ):
        rival = None  # a cold restart on the feedback as it is now (any older one is out of date)
        rival_pending = True
        checking = checking and due == 1
        rival_items = problem.n_items
    else:
        rival_pending = rival is not None and due != 2
    fed = start_state is None or problem.n_items != start_state.seen_items
    if rival_pending and checking and fed:
        rival_pending = False  # a check runs in calls without new feedback (the chain's latency)
    main_limit, rival_limit, rival_deadline = limit, 0, deadline
    if rival_pending and not checking:  # the rival's share of the steps and the time
        # (a bound of one step goes to either in turn)
        rival_limit = int(RIVAL_SHARE * limit) if limit > 1 else min(limit, total_before % 2)
        main_limit = limit - rival_limit
        if deadline is not None:
            deadline = time.perf_counter() + (1.0 - RIVAL_SHARE) * max(
                0.0, deadline - time.perf_counter()
            )
    if not warm:
        memory = LBFGSMemory(settings.lbfgs_memory)
        x0 = problem.cold(memory, should_stop)
    if not warm or grown:
        # cold, or the feedback grew by half since the last warm-up: the previous reward can be
        # confidently wrong about many new answers, which the lapse mixture would then call random
        x0, warmup_steps, finished = without_lapses_first(
            problem, x0, memory, settings, should_stop, main_limit
        )
        if finished:  # else the next call warms up again, from where this one stopped
            warmup_items = problem.n_items
        warming_up = not finished
    rows = (problem.pref.shape[0], problem.star.shape[0])
    demos = problem.n_trajectory_demos
    held = start_state.held_rows if start_state is not None else None
    held_demos = start_state.held_demonstrations if start_state is not None else None
    if held_demos is None or held_demos > demos:
        held_demos = demos  # (a state of an older version, or of other feedback: nothing is new)
    if (
        warmup_steps == 0
        and held is not None
        and not rebuilt
        and held[0] <= rows[0]
        and held[1] <= rows[1]
        and (
            surprising_new_rows(problem, x0, held)
            or surprising_new_demonstrations(problem, x0, held_demos)
        )
    ):
        x0, warmup_steps, finished = trusting_answers_first(
            problem, x0, memory, settings, should_stop, main_limit, held, held_demos
        )
        if not finished:  # the next call looks at these rows again
            rows, demos = held, held_demos
        warming_up = not finished
    main_limit -= warmup_steps
    if warming_up and (main_limit <= 0 or should_stop()):
        # the warm-up goes on in the next call: starting the full model here would only cost a pass
        # over the feedback (0.35 s at 1,000,000 items) before stopping again
        x, steps, r_theta, r_noise = x0, 0, np.nan, np.nan
        reason = "iterations" if main_limit <= 0 else "time"
    else:  # every call makes progress: a step of the warm-up, or one here
        x, steps, reason, r_theta, r_noise = run(
            x0, memory, main_limit, total_before + warmup_steps, 0 if warmup_steps else 1
        )
    steps += warmup_steps
    new_demonstrations = warm and held_demos < problem.n_trajectory_demos
    if (
        reason == "converged"
        and (not warm or new_demonstrations)
        and problem.source_branches() is not None
    ):
        # the sources' mixture has two basins: the other sources sharing the reward (a cold start
        # fits it to every demonstration) and their rewards their own (a start from the first
        # source's alone); the lowest of them and of a warm chain is kept, so that a warm call that
        # met new demonstrations ends where a cold solve would
        for reference_only in (True,) if not warm else (False, True):
            x_alt, alt_steps, alt_reason, alt_memory = _other_basin(
                problem,
                settings,
                should_stop,
                run,
                max(main_limit - steps, 1),
                total_before + steps,
                reference_only,
            )
            steps += alt_steps
            if alt_reason == "converged" and problem.evaluate(x_alt)[0] < problem.evaluate(x)[0]:
                x, reason, memory = x_alt, alt_reason, alt_memory
                r_theta = r_noise = np.nan
    rival_result, rival_caches = None, (None, None)
    if rival_pending and reason != "callback":  # (stopped by the callback: the node is stopping)
        rival_result, rival_caches = _advance_rival(
            mdp,
            feedback,
            settings,
            problem,
            rival,
            max(rival_limit, limit - steps),  # its share, and the steps the main chain left
            rival_deadline
            if not checking or deadline is None
            else time.perf_counter() + CHECK_SHARE * max(0.0, deadline - t_start),
            callback,
        )
        steps += rival_result.iterations
    iteration_seconds = time.perf_counter() - t_start - setup_seconds
    status = {
        "converged": SolveStatus.CONVERGED,
        "iterations": SolveStatus.ITERATION_LIMIT,
        "callback": SolveStatus.STOPPED,
        "time": SolveStatus.TIME_LIMIT,
        "stalled": SolveStatus.STALLED,
        "numerical": SolveStatus.NUMERICAL_ERROR,
    }[reason]
    message = MESSAGES[reason]
    if reason == "numerical":
        x = x0
    value, gradient, _, terms = problem.evaluate(x, terms=True)
    if np.isnan(r_theta):  # (the call ended inside a warm-up)
        r_theta = float(np.abs(gradient[: problem.sl_eta.stop]).max(initial=0.0))
        r_noise = float(np.abs(gradient[problem.sl_eta.stop :]).max(initial=0.0))
    rival_state = rival if rival_result is None else _rival_kept(rival_result)
    if rival_result is not None and rival_result.success:
        verified = max(verified, rival_items)
    # a converged rival replaces the warm chain where it is lower, also where the chain has not
    # converged yet (a chain stuck above a converged rival can only gain by it); else the chain goes on
    if (
        rival_result is not None
        and rival_result.success
        and rival_result.objective < float(value) - settings.eps_abs * max(1.0, abs(float(value)))
    ):
        problem.restore_caches(rival_caches)
        # it took in items after it began as a warm chain does: those are checked in turn
        again = _check_due(problem.n_items, verified)
        message = (
            f"{rival_result.message}; a cold restart beside the warm chain found a lower"
            f" negative log posterior ({rival_result.objective:.6g} against {float(value):.6g})"
            " and replaced it"
        )
        assert isinstance(rival_result.info, LikelihoodInfo)
        return dataclasses.replace(
            rival_result,
            status=SolveStatus.ITERATION_LIMIT if again else rival_result.status,
            message=message + ("; another checks what came since" if again else ""),
            iterations=steps,
            n_evaluations=problem.n_eval,
            seconds=time.perf_counter() - t_start,
            warm_start=warm,
            info=dataclasses.replace(rival_result.info, chain_converged=again),
            state=dataclasses.replace(
                rival_result.state,
                total_iterations=total_before + steps,
                verified_items=verified,
                rival_due=1 if again else 0,
                rival_checks=again,
                seen_items=problem.n_items,
            ),
        )
    theta, eta = x[problem.sl_theta].copy(), problem.eta_of(x)
    ids = feedback.ids
    # an iterate that is not a solution gets the plug-in conflicts and the model at hand (if any) for
    # the noise intervals: moderating every answer a poor iterate finds surprising, over a model built
    # for it, cost a cold start over 1,000,000 items 67 s per slice
    solution = reason == "converged"
    conflicts = tuple(
        Conflict(kind, i, ids[kind][i] if i < len(ids[kind]) else None, float("nan"), p, e)
        for kind, i, p, e in problem.surprises(x, terms, predictive=solution)
    )
    noise = tuple(problem.noise_estimates(x, build=solution))
    next_due = 1 if due == 2 or (due == 1 and rival_result is None) else 0
    if (
        warm
        and rivals
        and reason == "converged"
        and rival_state is None
        and next_due == 0
        and _check_due(problem.n_items, verified)
    ):
        next_due, checking = 1, True  # a chain fed since the last cold solve: check it beside
    chain_converged = (
        rival_state is not None or next_due == 1
    ) and status == SolveStatus.CONVERGED
    if chain_converged:
        # not done while the rival runs: a caller that stops at convergence would leave it unfinished
        status = SolveStatus.ITERATION_LIMIT
        message = (
            "converged; a cold restart beside the warm chain is still running: resume with the"
            " returned state"
        )
    new_state = SolverState(
        theta=theta.copy(),
        eta=eta.copy(),
        levels=problem.levels.copy(),
        multipliers={b: np.zeros(0) for b in BLOCKS},
        rho=0.0,
        total_iterations=total_before + steps,
        memory=memory,
        model="likelihood",
        noise=problem.noise_arrays(x),
        warmup_items=warmup_items,
        held_rows=rows,
        held_demonstrations=demos,
        rival=rival_state,
        point=x.copy(),
        rival_due=next_due,
        verified_items=verified,
        rival_checks=checking and (rival_state is not None or next_due == 1),
        rival_items=rival_items,
        seen_items=problem.n_items,
    )
    info = LikelihoodInfo(
        gradient_reward=r_theta,
        gradient_noise=r_noise,
        noise=noise,
        chain_converged=chain_converged,
        posterior=laplace_posterior(problem, x) if settings.posterior and solution else None,
    )
    return SolveResult(
        theta=theta,
        eta=eta,
        levels=problem.levels.copy(),
        status=status,
        message=message,
        iterations=steps,
        objective=float(value),
        max_violation=problem.violations(theta, eta),
        conflicts=conflicts,
        seconds=time.perf_counter() - t_start,
        warm_start=warm,
        state=new_state,
        info=info,
        n_evaluations=problem.n_eval,
        model="likelihood",
        setup_seconds=setup_seconds,
        iteration_seconds=iteration_seconds,
        appended_rows=appended,
        rebuilt=rebuilt,
    )


def _advance_rival(
    mdp: MDP,
    feedback: FeedbackSet,
    settings: SolverSettings,
    problem: LikelihoodProblem,
    rival: SolverState | None,
    max_iterations: int,
    deadline: float | None,
    callback: Callable[[int, float, float], bool] | None,
) -> tuple[SolveResult, tuple]:
    """One bounded call of the rival (``None``: its cold start) on the shared ``problem``.

    Returns the rival's result and the curvature model and screen it left.  The problem's own are put
    back, since the main chain's report reuses them, and the rival's evaluations are added to the
    call's count.  The callback reaches the rival too (a stop request).
    """
    evaluations = problem.n_eval
    kept, pause = problem.caches(), problem.scale_pause
    if rival is None:  # a cold start, as a fresh problem makes it (the chain's pause is its own)
        problem.scale_pause = 0
    result = solve_likelihood(
        mdp,
        feedback,
        settings,
        state=rival,
        max_iterations=max_iterations,
        max_seconds=None if deadline is None else max(0.0, deadline - time.perf_counter()),
        callback=callback,
        problem=problem,
        rivals=False,
    )
    problem.n_eval += evaluations
    left = problem.caches()
    problem.restore_caches(kept)
    problem.scale_pause = pause
    return result, left


def _rival_kept(result: SolveResult) -> SolverState | None:
    """The rival's state to go on with after a call: none once it has converged (the caller decides
    between it and the chain), stalled or failed numerically (it cannot make progress)."""
    if (
        result.success
        or result.status == SolveStatus.NUMERICAL_ERROR
        or result.status == SolveStatus.STALLED
    ):
        return None
    return result.state


def _other_basin(
    problem: LikelihoodProblem,
    settings: SolverSettings,
    should_stop: Callable[[], bool],
    run: Callable,
    budget: int,
    offset: int,
    reference_only: bool,
) -> tuple[np.ndarray, int, str, LBFGSMemory]:
    """A cold solve (:meth:`.LikelihoodProblem.cold`, from the first demonstrating source's reward
    alone with ``reference_only``): its end point, steps, stop reason and memory."""
    memory = LBFGSMemory(settings.lbfgs_memory)
    x0 = problem.cold(memory, should_stop, reference_only=reference_only)
    x0, warm_steps, finished = without_lapses_first(
        problem, x0, memory, settings, should_stop, budget
    )
    if not finished or warm_steps >= budget:
        return x0, warm_steps, "iterations", memory
    x, steps, reason, _, _ = run(x0, memory, budget - warm_steps, offset + warm_steps, 1)
    return x, steps + warm_steps, reason, memory


def _check_due(n_items: int, verified: int) -> bool:
    """Whether a chain on ``n_items`` needs a check: more items than the last converged cold solve saw,
    by over :data:`CHECK_GROWTH` of them (at least one item)."""
    return CHECK_RIVALS and n_items > verified + max(0.0, CHECK_GROWTH * verified - 1)


def _new_kinds(problem: LikelihoodProblem, state: SolverState) -> bool:
    """Whether ``problem`` holds answers of a kind that ``state`` has no noise for (none of its sources).

    A new kind adds terms (and cut points) that the warm start knows nothing of; a new source of a
    known kind only two noise parameters, started at the prior, under a reward the kind already
    shapes.  (Counting new sources too started a cold restart whenever an operator station appeared,
    on a store of any size: ``bench_lifelong.py --quick``'s first +1 item, from a new source, ran one.)
    """
    for kind, names in (
        ("preference", problem.pref_sources),
        ("star_rating", problem.star_sources),
        ("oracle", problem.oracle_sources),
    ):
        if names and not state.noise.get(kind, ([], None))[0]:
            return True
    return False


class LikelihoodSolver:
    """The probabilistic model as a solver object (a ``Solver``), for callers that solve again and again.

    Parameters
    ----------
    mdp : MDP
    settings : SolverSettings, optional
        Default settings of :meth:`solve`.
    """

    #: The learning model this solver implements (``SolverSettings.model``).
    model = "likelihood"

    def __init__(self, mdp: MDP, settings: SolverSettings | None = None) -> None:
        self.mdp = mdp
        self.settings = settings or SolverSettings(model="likelihood")
        self._problem: LikelihoodProblem | None = None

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
        """One bounded call on ``feedback``; see :func:`solve_likelihood`.

        The problem is kept across calls: a call takes in only the items appended
        since the previous one (:meth:`LikelihoodProblem.sync`), and any state
        continues (the likelihood model's state is complete: ``theta``, the cut
        points, the noise and the quasi-Newton memory).
        """
        settings = settings or self.settings
        self.settings = settings
        with threadpool_limits(limits=1, user_api="blas"):
            built: float | None = None  # seconds to build the problem, when this call built it
            if self._problem is None:
                t0 = time.perf_counter()
                self._problem = LikelihoodProblem(self.mdp, feedback, settings.l2_weight)
                built = time.perf_counter() - t0
            result = solve_likelihood(
                self.mdp,
                feedback,
                settings,
                state=state,
                max_iterations=max_iterations,
                max_seconds=max_seconds,
                callback=callback,
                problem=self._problem,
            )
            if built is None:
                return result
            return dataclasses.replace(
                result,
                setup_seconds=result.setup_seconds + built,
                seconds=result.seconds + built,
                appended_rows=self._problem.n_items,
                rebuilt=True,
            )
