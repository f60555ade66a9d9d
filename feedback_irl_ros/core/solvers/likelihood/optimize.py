"""The likelihood model's optimizer: preconditioned L-BFGS in chunks, and the lapse-free warm-up.

:func:`minimize_posterior` runs quasi-Newton steps with a persistent L-BFGS memory,
preconditioned by the Gauss-Newton model (:mod:`.curvature`) rebuilt at the start
of every chunk, with trust regions on the noise parameters and the cut points, a
scale step (:mod:`.scale`) before each chunk and a new screen (:mod:`.screening`)
after it.  :func:`without_lapses_first` solves a cold start with all feedback trusted before the noise is freed.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, NamedTuple

import numpy as np
from scipy.special import logit, pdtrc  # pdtrc: poisson.sf without importing scipy.stats

from ...lbfgs import LBFGSMemory, MemoryModel, minimize_quasi_newton
from ..types import SolverSettings
from .objective import lapse_posteriors
from .priors import EPS_PRIOR, ORACLE_FLOOR, demo_lapse_mode
from .scale import SCALE_STEP_PAUSE, scale_step
from .screening import screen_at, screen_radii

if TYPE_CHECKING:
    from .problem import LikelihoodProblem

__all__ = [
    "MAX_NOISE_STEP",
    "MAX_PREDICTOR_STEP",
    "SURPRISE_TAIL",
    "PosteriorRun",
    "minimize_posterior",
    "model_step",
    "preconditioner",
    "predictor_motion",
    "step_length",
    "surprising_new_rows",
    "trusting_answers_first",
    "without_lapses_first",
]

#: Largest first trial step of a noise parameter (log beta, logit eps, log sigma) in one iteration.
MAX_NOISE_STEP = 1.0

#: Largest change of any working answer's linear predictor in the first trial step of an iteration
#: (a confident answer's likelihood is walled where the Gauss-Newton model sees no curvature; 002).
MAX_PREDICTOR_STEP = 10.0


def predictor_motion(problem: LikelihoodProblem, x: np.ndarray, d: np.ndarray) -> float:
    """The largest change of a working answer's linear predictor for the unit step ``d`` from ``x``.

    Over the screen's working rows when ``x`` is inside its ball (the frozen rows cannot reach
    their decision inside it), else over every row; 0 without preferences or ratings.  See
    :data:`MAX_PREDICTOR_STEP`.
    """
    k = problem.n_features
    screen = screen_at(problem, x)
    largest = 0.0
    if problem.pref.shape[0]:
        rows = problem.pref if screen is None else screen.pref
        g = problem.pref_group if screen is None else problem.pref_group[screen.pref_rows]
        beta = np.exp(x[problem.sl_pref][0::2])
        if rows.shape[0]:
            largest = float(np.abs(beta[g] * (rows @ d[:k])).max())
    if problem.star.shape[0] and problem.n_eta:
        rows = problem.star if screen is None else screen.star
        g = problem.star_group if screen is None else problem.star_group[screen.star_rows]
        level = problem.star_level if screen is None else problem.star_level[screen.star_rows]
        if rows.shape[0]:
            beta = np.exp(x[problem.sl_star][0::2])[g]
            cut_motion = np.zeros(problem.n_levels + 1)
            cut_motion[1:-1] = problem.eta_jacobian(x) @ d[problem.sl_eta]
            r_motion = rows @ d[:k]
            # the lowest band has no lower edge, the highest no upper one
            for edge in (level, level + 1):
                inner = (edge > 0) & (edge < problem.n_levels)
                moved = np.abs(beta * (cut_motion[edge] - r_motion))[inner]
                largest = max(largest, float(moved.max(initial=0.0)))
    return largest


def preconditioner(
    problem: LikelihoodProblem, x: np.ndarray
) -> Callable[[np.ndarray], np.ndarray]:
    """``v -> M^-1 v`` for the curvature model :meth:`LikelihoodProblem.gauss_newton` at ``x``."""
    return problem.curvature(x).solve


def model_step(problem: LikelihoodProblem, x: np.ndarray, grad: np.ndarray) -> np.ndarray:
    """The Newton step ``M^-1 g`` of the curvature model at ``x`` (held entries stay put)."""
    step = problem.curvature(x).solve(grad)
    step[problem.fixed] = 0.0
    return step


def step_length(problem: LikelihoodProblem, x: np.ndarray, step: np.ndarray) -> float:
    """How far ``step`` moves ``x``, relative to its scale: the largest change of a reward weight or
    cut point over ``max(1, max |theta|)``, or of a noise parameter over ``max(1, |it|)``."""
    k_end = problem.sl_eta.stop
    reward_scale = max(1.0, float(np.abs(x[problem.sl_theta]).max(initial=0.0)))
    reward = float(np.abs(step[:k_end]).max(initial=0.0)) / reward_scale
    noise = np.abs(step[k_end:]) / np.maximum(1.0, np.abs(x[k_end:]))
    return max(reward, float(noise.max(initial=0.0)))


class PosteriorRun(NamedTuple):
    """How a run of :func:`minimize_posterior` ended (a tuple, so that it unpacks as one)."""

    #: The final point (all variables).
    x: np.ndarray
    #: Quasi-Newton steps made.
    steps: int
    #: Why it stopped: ``converged``, ``iterations``, ``time``, ``callback``, ``stalled`` or ``numerical``.
    reason: str
    #: The largest gradient component of the reward weights and cut points, and of the noise parameters.
    gradient_theta: float
    gradient_noise: float


def minimize_posterior(
    problem: LikelihoodProblem,
    x0: np.ndarray,
    memory: LBFGSMemory,
    *,
    eps_abs: float,
    eps_rel: float,
    max_steps: int,
    chunk: int,
    should_stop: Callable[[], bool],
    callback: Callable[[int, float, float], bool] | None = None,
    iteration_offset: int = 0,
    step_tolerance: float | None = None,
    min_steps: int = 1,
) -> PosteriorRun:
    """Run L-BFGS on ``problem`` from ``x0`` in chunks of ``chunk`` steps.

    Returns ``(x, steps, reason, theta_residual, noise_residual)`` with reason one of
    ``"converged"``, ``"iterations"``, ``"time"``, ``"callback"``, ``"stalled"``,
    ``"numerical"``.  Converged means two things.  Every gradient component is within
    ``eps_abs + eps_rel * scale``, where ``scale`` is the largest gradient of any
    single part of the objective (the terms that must balance at the optimum).  And,
    with a ``step_tolerance``, the Newton step of the curvature model at the final
    point moves no variable by more than that, relative to its scale
    (:func:`step_length`): the gradient alone does not see flat directions, where a
    small gradient is still far from the optimum (states that only the weak prior
    curves).  The model is built at the final point for that test; inside a chunk,
    candidates are screened with the chunk's own model.  After a chunk the screen is made
    anew around its end only if another chunk follows, while the old one still holds
    there (a warm call after one item then makes none).  ``should_stop`` ends the run
    only after ``min_steps`` steps (a bounded call always makes progress, however large
    the problem: a step over 1,000,000 items can outlast the budget by itself).
    """
    x = np.asarray(x0, dtype=np.float64).copy()
    radii = screen_radii(problem, x, None, None)
    if (
        screen_at(problem, x) is None
    ):  # (a call that goes on where the last one ended keeps its screen)
        problem.rescreen(x, radii)
    ev = problem.evaluate(x, terms=True)
    if not np.isfinite(ev.value):
        return PosteriorRun(x, 0, "numerical", np.inf, np.inf)
    noise = slice(problem.sl_eta.stop, problem.size)
    reach = [0.0]  # how far the lowest cut point may move in one step (set per chunk)

    def objective(z: np.ndarray) -> tuple:
        # with its terms inside a screen (cheap there): the evaluation after the chunk, at its last
        # point, is then the line search's own
        value, grad = problem.evaluate(z, terms=screen_at(problem, z) is not None)[:2]
        return (
            value,
            grad,
            grad,
            z,
        )  # the long form: the line search asks first_step, which sees the point

    def first_step(d: np.ndarray, _g: object, _s: object, point: np.ndarray) -> float:
        # trust regions where the curvature model is poor far from the current point: one unit of
        # log-rationality, logit error rate, log noise scale or log cut-point gap per step, the lowest
        # cut point by the larger of the mean gap and the rated rewards' spread, and no answer's
        # predictor by more than MAX_PREDICTOR_STEP (docs/decisions/002)
        t = 1.0
        largest = max(
            float(np.abs(d[noise]).max(initial=0.0)),
            float(np.abs(d[problem.sl_eta.start + 1 : problem.sl_eta.stop]).max(initial=0.0)),
        )
        if largest > MAX_NOISE_STEP:
            t = MAX_NOISE_STEP / largest
        if problem.n_eta:
            move = abs(float(d[problem.sl_eta.start]))
            if reach[0] > 0 and move * t > reach[0]:
                t = reach[0] / move
        motion = predictor_motion(problem, point, d)
        if motion * t > MAX_PREDICTOR_STEP:
            t = MAX_PREDICTOR_STEP / motion
        return t

    steps = 0
    stalls = 0
    pending_screen = False
    # chunks left without a scale step: kept by the problem, so that a node's short calls, a chunk
    # each, do not try one every call
    pause = problem.scale_pause
    k_end = problem.sl_eta.stop

    def residuals(g: np.ndarray) -> tuple[float, float]:
        return float(np.abs(g[:k_end]).max(initial=0.0)), float(np.abs(g[k_end:]).max(initial=0.0))

    def short_step(z: np.ndarray, g: np.ndarray, model: Callable | None = None) -> bool:
        if step_tolerance is None:
            return True
        step = model_step(problem, z, g) if model is None else model(g)  # (at z: a new model)
        step[problem.fixed] = 0.0
        return step_length(problem, z, step) <= step_tolerance

    while True:
        value, grad, scale = ev.value, ev.gradient, ev.scale
        tol = eps_abs + eps_rel * max(scale, 1.0)
        r_theta, r_noise = residuals(grad)
        if max(r_theta, r_noise) <= tol and short_step(x, grad):
            return PosteriorRun(x, steps, "converged", r_theta, r_noise)
        if steps >= max_steps:
            return PosteriorRun(x, steps, "iterations", r_theta, r_noise)
        if steps >= min_steps and should_stop():
            return PosteriorRun(x, steps, "time", r_theta, r_noise)
        if pending_screen:
            problem.rescreen(x, radii)
            ev = problem.evaluate(x, terms=True)
            value, grad, scale = ev[0], ev[1], ev[2]
            pending_screen = False
        if pause > 0:
            pause -= 1
            problem.scale_pause = pause
        else:
            x_scaled, moved_by = scale_step(problem, x, value, grad, tol, should_stop)
            if moved_by != 0.0:
                x = x_scaled
                problem.rescreen(x, screen_radii(problem, x, None, None))
                ev = problem.evaluate(x, terms=True)
                value, grad, scale = ev.value, ev.gradient, ev.scale
            if abs(moved_by) < 0.01:
                pause = problem.scale_pause = SCALE_STEP_PAUSE
        solve_model = preconditioner(problem, x)
        model = MemoryModel(memory, solve_model, frozen=problem.fixed)

        def accept(z: np.ndarray, g: np.ndarray, with_model: Callable = solve_model) -> bool:
            return short_step(z, g, with_model)

        if problem.n_eta:
            eta = problem.eta_of(x)
            rated = problem.star @ x[problem.sl_theta]
            reach[0] = max(
                (float(eta[-1]) - float(eta[0])) / max(problem.n_eta - 1, 1), float(np.std(rated))
            )
        out = minimize_quasi_newton(
            objective,
            x,
            model,
            gtol=tol,
            max_iterations=min(chunk, max_steps - steps),
            f0=(value, grad, grad, x),
            should_stop=should_stop,
            first_step=first_step,
            accept=accept,
        )
        if not (np.all(np.isfinite(out.x)) and np.isfinite(out.fun)):
            return PosteriorRun(x, steps, "numerical", r_theta, r_noise)
        moved = out.iterations > 0
        if moved:  # a new screen around the new point, twice as wide as the chunk moved
            radii = screen_radii(problem, out.x, x, radii)
            if screen_at(problem, out.x) is not None:
                pending_screen = (
                    True  # the old screen still holds: a new one only if a chunk follows
                )
            else:
                problem.rescreen(out.x, radii)
        x = out.x
        steps += out.iterations
        ev = problem.evaluate(x, terms=True) if moved else ev
        r_theta, r_noise = residuals(ev.gradient)
        if callback is not None and moved and callback(iteration_offset + steps, r_noise, r_theta):
            return PosteriorRun(x, steps, "callback", r_theta, r_noise)
        if not moved and not out.converged:
            if out.interrupted:
                return PosteriorRun(x, steps, "time", r_theta, r_noise)
            stalls += 1
            if (
                stalls > 1
            ):  # a failed line search clears the memory; a second one in a row is final
                return PosteriorRun(x, steps, "stalled", r_theta, r_noise)
        else:
            stalls = 0
        if out.interrupted and not out.converged:
            return PosteriorRun(x, steps, "time", r_theta, r_noise)


#: The reasons that cut a warm-up short (the call's bound, the callback): the next call goes on with it.
#: A warm-up that converged or stalled is done.
_INTERRUPTED = ("iterations", "time", "callback")
#: Error rates during the lapse-free warm-up of a cold solve (logit: about 6e-6).
_LAPSE_FREE_LOGIT = -12.0
#: Oracle noise scale during that warm-up, as a fraction of the oracle values' RMS.
_TRUSTED_ORACLE = 0.05
#: Relative tolerance of that warm-up (it only has to find the basin).
_WARMUP_TOLERANCE = 1e-3


def _error_rate_entries(problem: LikelihoodProblem) -> np.ndarray:
    """Mask of the ``logit eps`` entries of ``x`` (every preference, rating and demonstrating source)."""
    entries = np.zeros(problem.size, dtype=bool)
    entries[problem.sl_pref.start + 1 : problem.sl_pref.stop : 2] = True
    entries[problem.sl_star.start + 1 : problem.sl_star.stop : 2] = True
    entries[problem.sl_demo.start + 1 : problem.sl_demo.stop : 2] = True
    return entries & ~problem.fixed  # (lapse rates held while demonstrations are few)


def _phase(
    problem: LikelihoodProblem,
    x: np.ndarray,
    memory: LBFGSMemory,
    settings: SolverSettings,
    should_stop: Callable[[], bool],
    max_steps: int,
    held: np.ndarray,
    trusted: dict[str, np.ndarray] | None = None,
) -> tuple[np.ndarray, int, str]:
    """One warm-up phase: :func:`minimize_posterior` to the warm-up tolerance with the ``held`` entries
    fixed (and the ``trusted`` answers, if any, without lapse terms), then the problem as it was.

    Returns ``(x, steps, reason)``.  The curvature model and the screen depend on what is held and
    trusted: the problem's own are set aside during the phase and put back after it, and the phase's
    are kept for the next call that runs the same phase on the same items (a bounded call that ends
    inside a warm-up goes on with it in the next call).  The demonstrations' curvature is the rough
    one (:attr:`~.problem.LikelihoodProblem.rough_demonstrations`).
    """
    saved = problem.fixed.copy()
    outside = problem.caches()
    problem.fixed, problem.trusted = saved | held, trusted
    context = _phase_context(problem)
    stashed = problem.phase_caches.get(context)
    problem.restore_caches(stashed)
    problem.rough_demonstrations = True
    try:
        x, steps, reason, _, _ = minimize_posterior(
            problem,
            x,
            memory,
            eps_abs=settings.eps_abs,
            eps_rel=max(settings.eps_rel, _WARMUP_TOLERANCE),
            max_steps=max_steps,
            chunk=settings.inner_iterations,
            should_stop=should_stop,
        )
    finally:
        problem.phase_caches = {context: problem.caches()}  # the latest phase only
        problem.rough_demonstrations = False
        problem.fixed, problem.trusted = saved, None
        problem.restore_caches(outside)
    return x, steps, reason


def _phase_context(problem: LikelihoodProblem) -> tuple:
    """What a phase's curvature model and screen depend on: the items, the held entries, the trusted answers."""
    trusted = problem.trusted or {}
    return (
        problem.n_items,
        problem.fixed.tobytes(),
        tuple((kind, hash(mask.tobytes())) for kind, mask in sorted(trusted.items())),
    )


def _answer_kinds(problem: LikelihoodProblem, held: tuple[int, int]):
    """``(kind, first new row, rows)`` of each kind whose answers have a lapse posterior (ratings need
    cut points)."""
    yield "preference", held[0], problem.pref.shape[0]
    if problem.n_eta:
        yield "star_rating", held[1], problem.star.shape[0]


def without_lapses_first(
    problem: LikelihoodProblem,
    x0: np.ndarray,
    memory: LBFGSMemory,
    settings: SolverSettings,
    should_stop: Callable[[], bool],
    max_steps: int,
) -> tuple[np.ndarray, int, bool]:
    """Solve a cold start first with all feedback trusted, then free the noise.

    The error rates are held at about zero and the oracle noise scales at 5% of the
    values' RMS.  Then every preference and rating pulls on ``theta`` (plain
    Bradley-Terry and ordered logit: convex for fixed rationalities) and the oracle
    values pin its scale, so the reward is found from all the feedback before the
    noise model may explain answers away.  Started with the noise free, the solver can
    settle in a worse local optimum where answers that contradict a poor early reward
    are called random, or the oracle values noisy (8x8 tuning seed 100, 25% flipped
    preferences: error 0.46 against 0.24 on the other seeds; a 5x5 test instance with 8
    exact oracle values: negative log posterior 116 against 88).
    Returns the warm-up's end point (error rates reset to the prior's mode), its steps
    (at most ``max_steps``: they count against the call's bound) and whether it is done
    (converged or stalled): a bounded call that ends inside the warm-up leaves it to the
    next call, which warms up again from that point.  (Handing over to the full model instead, as this did before,
    left the warm-up of a node's short slices unfinished wherever a solve needed more
    than one slice: the committed ``mixed`` bag fed in 3-30 warm steps of at most 50
    iterations each ended 4.8-10 nats above the cold solve in 4 of 11 chunkings.)
    """
    eps_entries = _error_rate_entries(problem)
    sigma_entries = np.zeros(problem.size, dtype=bool)
    sigma_entries[problem.sl_oracle] = True
    answers = eps_entries.copy()
    answers[problem.sl_demo] = False
    if not (answers.any() or sigma_entries.any()):
        # demonstrations alone: the cold start fitted theta to all of them, trusted, already
        return x0, 0, True
    x = x0.copy()
    x[eps_entries] = _LAPSE_FREE_LOGIT
    x[sigma_entries] = np.log(_TRUSTED_ORACLE * problem.oracle_floor / ORACLE_FLOOR)
    x, steps, reason = _phase(
        problem, x, memory, settings, should_stop, max_steps, eps_entries | sigma_entries
    )
    if reason == "numerical":
        return x0, 0, False
    a, b = EPS_PRIOR
    x[eps_entries] = logit((a - 1) / (a + b - 2))
    x[problem.sl_demo.start + 1 : problem.sl_demo.stop : 2] = logit(
        demo_lapse_mode(problem.demo_counts())
    )
    if (
        sigma_entries.any()
    ):  # from the residuals the warm-up left (the maximum-likelihood noise scale)
        res = problem.oracle @ x[problem.sl_theta] - problem.oracle_values
        g = problem.oracle_group
        mean_sq = np.bincount(g, weights=res * res) / np.maximum(np.bincount(g), 1)
        x[sigma_entries] = 0.5 * np.log(np.maximum(mean_sq, problem.oracle_floor**2))
    memory.clear()  # pairs of another objective
    return x, steps, reason not in _INTERRUPTED


#: A warm call trusts its answers first (:func:`trusting_answers_first`) when its starting point
#: calls more of its new answers random than the learned error rates explain: when at least that many
#: random answers among them has a Poisson probability below this.
SURPRISE_TAIL = 1e-3


def surprising_new_rows(problem: LikelihoodProblem, x: np.ndarray, held: tuple[int, int]) -> bool:
    """Whether ``x`` calls more of the rows beyond ``held`` random than their error rates explain.

    A new answer is called random when its posterior probability of being one is
    above 1/2.  Under the model the number of random answers among the new ones
    that disagree with ``x`` is about Poisson with mean ``sum eps (1 - c)`` (``c`` the
    chance that a random answer agrees anyway); more of them than that (tail
    :data:`SURPRISE_TAIL`) means the reward of the previous call is wrong about
    them, not the operator.  The lapse mixture cannot tell from ``x``: an answer
    far on the wrong side of its decision has no gradient, and a warm start leaves
    it there.  Measured (32x32, 10,000 + 10,000 consistent items then +1%, seed
    102): two new ratings the previous reward put 1-2 reward units outside their
    band were called random at a cost of 10 nats each; the warm re-solve ended 20.7
    nats (5%) above the cold solve of the same data.
    """
    observed, expected = 0, 0.0
    for kind, first, n in _answer_kinds(problem, held):
        if n <= first:
            continue
        posterior, eps, c = lapse_posteriors(problem, x, kind, np.arange(first, n))
        observed += int(np.count_nonzero(posterior > 0.5))
        expected += float(np.sum(eps)) * (1.0 - c)
    return observed > 0 and float(pdtrc(observed - 1, expected)) < SURPRISE_TAIL


def surprising_new_demonstrations(problem: LikelihoodProblem, x: np.ndarray, held: int) -> bool:
    """Whether ``x`` calls any trajectory demonstration beyond the first ``held`` a lapse.

    A cold solve trusts every demonstration first (:meth:`.LikelihoodProblem.cold` fits ``theta`` to
    them all, :func:`without_lapses_first` holds the lapse rates at about zero); a warm start whose
    reward already calls a new demonstration a lapse never lets it pull, and can settle in another
    local optimum of the mixture (8x8, 6 clean demonstrations and 100 preferences, then a uniform
    walk: the warm call flagged it and ended 3.4 nats above the cold solve, which trusted it).
    """
    n = problem.n_trajectory_demos
    if n <= held or problem.demo_lapse_cap == 0:
        return False
    lapse = problem.evaluate(x, terms=True).terms.demo_lapses()
    return bool(np.any(lapse[held:] > 0.5))


def trusting_answers_first(
    problem: LikelihoodProblem,
    x0: np.ndarray,
    memory: LBFGSMemory,
    settings: SolverSettings,
    should_stop: Callable[[], bool],
    max_steps: int,
    held: tuple[int, int],
    held_demonstrations: int | None = None,
) -> tuple[np.ndarray, int, bool]:
    """Solve with the new answers and those ``x0`` explains trusted, the error rates held; then hand over.

    The warm call's counterpart of :func:`without_lapses_first`, for when new answers
    surprised its start (:func:`surprising_new_rows`) or it calls a new demonstration a lapse
    (:func:`surprising_new_demonstrations`; trajectory demonstrations are trusted alike: the new
    ones and the old ones ``x0`` calls the operator's, with ``held_demonstrations`` held).  A
    trusted answer has no lapse term: on the wrong side of its decision it pulls the reward with the full
    Bradley-Terry (ordered-logit) gradient.  Trusted are every new answer (the rows
    beyond ``held``) and every old one that ``x0`` calls rational (posterior of a
    random answer at most 1/2); the old answers ``x0`` calls random keep their mixture.
    Trusting the new answers alone is not enough: the reward that fits them can push
    an old answer out of its band, where the mixture calls it random and it never
    pulls back (32x32, 10,000 + 10,000 consistent items then +1%, seed 1: 10.9 nats
    above the cold solve).  Trusting every answer is too much: with wrong answers
    among them, plain Bradley-Terry shrinks the reward to explain them, and the full
    model stays in that basin (the committed ``mixed`` bag fed in 3-30 warm steps:
    every chain ended 94-99 nats above the cold solve, its rewards 4x smaller).  The
    error rates are held because no trusted answer informs them (a screen's frozen
    answers then add only constants).  Returns the end point, the steps (counted
    against the call's bound) and whether the phase is done (a bounded call that
    ends inside it checks the same rows again on the next call).
    """
    trusted = {
        "preference": np.ones(problem.pref.shape[0], dtype=bool),
        "star_rating": np.ones(problem.star.shape[0], dtype=bool),
    }
    for kind, first, _ in _answer_kinds(problem, held):
        if first > 0:
            posterior, _, _ = lapse_posteriors(problem, x0, kind, np.arange(first))
            trusted[kind][:first] = posterior <= 0.5
    if problem.n_trajectory_demos and problem.demo_lapse_cap > 0:
        # demonstrations alike: the new ones and those x0 calls the operator's
        first = min(held_demonstrations or 0, problem.n_trajectory_demos)
        trusted["demonstration"] = np.ones(problem.n_trajectory_demos, dtype=bool)
        if first:
            lapse = problem.evaluate(x0, terms=True).terms.demo_lapses()
            trusted["demonstration"][:first] = lapse[:first] <= 0.5
    x, steps, reason = _phase(
        problem,
        x0,
        memory,
        settings,
        should_stop,
        max_steps,
        _error_rate_entries(problem),
        trusted,
    )
    if reason == "numerical":
        return x0, 0, False
    memory.clear()  # pairs of another objective
    return x, steps, reason not in _INTERRUPTED
