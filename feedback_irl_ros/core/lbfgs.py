"""L-BFGS whose curvature memory survives between calls.

The ADMM theta-step minimises a sequence of augmented Lagrangians that differ
only in their multipliers (and sometimes ``rho``): the MaxEnt dual, which
dominates the curvature, is the same every time.  ``scipy.optimize`` restarts
its quasi-Newton model on every call and spends most of its evaluations
rebuilding it; this minimiser keeps the last ``memory`` curvature pairs so each
new subproblem starts with a well-scaled model.  For a convex objective with
``l2 > 0`` every step satisfies ``s.y > 0``, so a backtracking Armijo line
search is enough.

:func:`minimize_quasi_newton` is the loop with a pluggable model (the solver's
structured model lives in :mod:`.solvers.constraints.penalty_model`); :func:`minimize_lbfgs` is that
loop with plain L-BFGS on a :class:`LBFGSMemory`.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

__all__ = [
    "LBFGSMemory",
    "LBFGSOutcome",
    "MemoryModel",
    "QuasiNewtonModel",
    "minimize_lbfgs",
    "minimize_quasi_newton",
]


@dataclass
class LBFGSMemory:
    """Curvature pairs ``(s_i, y_i)``, most recent last."""

    size: int = 20
    pairs: deque = field(default_factory=deque)

    def clear(self) -> None:
        """Forget the model (e.g. after a large change of ``rho``)."""
        self.pairs.clear()

    def push(self, s: np.ndarray, y: np.ndarray) -> None:
        """Store a pair if it carries positive curvature."""
        sy = float(s @ y)
        if sy > 1e-12 * float(np.sqrt((s @ s) * (y @ y))) and sy > 0:
            self.pairs.append((s, y, 1.0 / sy))
            while len(self.pairs) > self.size:
                self.pairs.popleft()

    def gamma(self) -> float:
        """Scale ``s.y / y.y`` of the newest pair (1 if empty)."""
        if not self.pairs:
            return 1.0
        s, y, _ = self.pairs[-1]
        return float(s @ y) / float(y @ y)

    def direction(
        self, g: np.ndarray, initial: Callable[[np.ndarray], np.ndarray] | None = None
    ) -> np.ndarray:
        """``-H g`` by the two-loop recursion.

        ``initial`` applies the initial inverse-Hessian approximation ``H0``; by
        default ``H0 = gamma I`` (steepest descent when the memory is empty).
        """
        q = g.copy()
        alphas = []
        for s, y, r in reversed(self.pairs):
            a = r * float(s @ q)
            alphas.append(a)
            q -= a * y
        if initial is not None:
            q = initial(q)
        elif self.pairs:
            q *= self.gamma()
        for (s, y, r), a in zip(self.pairs, reversed(alphas)):
            b = r * float(y @ q)
            q += (a - b) * s
        return -q


@dataclass(frozen=True)
class LBFGSOutcome:
    """Result of :func:`minimize_lbfgs`."""

    x: np.ndarray
    fun: float
    grad: np.ndarray
    iterations: int
    evaluations: int
    converged: bool
    interrupted: bool
    extra: object = None  # the objective's extra output at x, when it has one
    smooth_grad: np.ndarray | None = (
        None  # the smooth part's gradient at x (f0 of a continued minimisation)
    )


class QuasiNewtonModel(Protocol):
    """What :func:`minimize_quasi_newton` needs of a model (e.g. the constraints model's ``StructuredLBFGS``)."""

    def direction(self, g: np.ndarray) -> np.ndarray:
        """A descent direction ``-H g``."""

    def update(self, s: np.ndarray, y: np.ndarray, extra: object) -> None:
        """Record an accepted step ``s`` with the gradient difference ``y`` and the new point's extra output."""

    def reset(self) -> None:
        """Forget what was learned (after a failed line search)."""


class MemoryModel:
    """Plain L-BFGS on ``memory`` with an optional fixed initial inverse Hessian.

    ``frozen``: a mask of entries held fixed (their gradient is zero); the directions leave them
    where they are.  The two-loop recursion alone does not: pairs stored while those entries still
    moved give the direction components along them, which the line search's slope does not see.
    """

    def __init__(
        self,
        memory: LBFGSMemory,
        initial: Callable[[np.ndarray], np.ndarray] | None,
        frozen: np.ndarray | None = None,
    ) -> None:
        self.memory = memory
        self.initial = initial
        self.frozen = frozen if frozen is not None and frozen.any() else None

    def direction(self, g: np.ndarray) -> np.ndarray:
        d = self.memory.direction(g, self.initial)
        if self.frozen is not None:
            d[self.frozen] = 0.0
        return d

    def update(self, s: np.ndarray, y: np.ndarray, extra: object) -> None:
        self.memory.push(s, y)

    def reset(self) -> None:
        self.memory.clear()

    @property
    def scaled(self) -> bool:
        return bool(self.memory.pairs) or self.initial is not None


def _line_search(
    fun, x: np.ndarray, fx: float, gx: np.ndarray, d: np.ndarray, slope: float, step: float
):
    """Backtracking from ``step``: Armijo, or approximate Wolfe where values stop resolving the decrease.

    Returns ``(accepted, x_new, evaluation_at_x_new, n_evaluations)``.
    """
    tiny = 1e-10 * max(abs(fx), 1.0)
    n_eval = 0
    for _ in range(30):
        xn = x + step * d
        evaluation = fun(xn)
        fn, gn = evaluation[0], evaluation[1]
        n_eval += 1
        if np.isfinite(fn):
            # a decrease, strictly: once ``step * slope`` is below the resolution of ``fx`` the
            # Armijo bound rounds to ``fx``, and steps that changed nothing were accepted (002)
            if fn < fx and fn <= fx + 1e-4 * step * slope:
                return True, xn, evaluation, n_eval
            # approximate Wolfe (Hager-Zhang): near the optimum function values stop
            # resolving the decrease, the directional derivative still does
            slope_n = float(gn @ d)
            if fn <= fx + tiny and 0.9 * slope <= slope_n <= -0.8 * slope:
                return True, xn, evaluation, n_eval
            # safeguarded quadratic interpolation of the step
            denom = 2.0 * (fn - fx - step * slope)
            new = -slope * step * step / denom if denom > 0 else 0.5 * step
            step = float(np.clip(new, 0.1 * step, 0.5 * step))
        else:
            step *= 0.1
    return False, x, None, n_eval


def minimize_quasi_newton(
    fun: Callable[[np.ndarray], tuple],
    x0: np.ndarray,
    model,
    *,
    gtol: float,
    max_iterations: int,
    f0: tuple | None = None,
    should_stop: Callable[[], bool] | None = None,
    scaled: bool = True,
    first_step: Callable[..., float] | None = None,
    accept: Callable[[np.ndarray, np.ndarray], bool] | None = None,
) -> LBFGSOutcome:
    """Minimise a smooth convex ``fun`` from ``x0`` with the directions of ``model``.

    Parameters
    ----------
    fun : callable
        ``x -> (value, gradient)`` or ``(value, gradient, smooth_gradient, extra)``: with the
        longer form the model learns from differences of ``smooth_gradient`` and sees ``extra``.
    model : QuasiNewtonModel
    gtol : float
        Stop when ``max |grad| <= gtol``.
    max_iterations : int
        Quasi-Newton steps at most.
    f0 : tuple, optional
        ``fun(x0)`` if already known.
    should_stop : callable, optional
        Polled after every step; True interrupts (e.g. a deadline).
    scaled : bool
        The model's directions are well scaled (try the unit step first); False
        starts the line search at ``1 / max |g|``.
    first_step : callable, optional
        ``(d, g, smooth_gradient, extra) -> t``: the first trial step for a
        well-scaled direction (default 1), e.g. from a model of the objective along ``d``.
    accept : callable, optional
        ``(x, g) -> bool``, asked where the gradient test passes: False goes on (e.g. the
        step a curvature model predicts is still too long); default: accept.
    """
    x = np.asarray(x0, dtype=np.float64).copy()
    ev = f0 if f0 is not None else fun(x)
    n_eval = 0 if f0 is not None else 1
    fx, gx = ev[0], ev[1]
    sx = ev[2] if len(ev) > 2 else gx
    ex = ev[3] if len(ev) > 3 else None
    it = 0

    def done(x: np.ndarray, gx: np.ndarray) -> bool:
        return float(np.abs(gx).max(initial=0.0)) <= gtol and (accept is None or accept(x, gx))

    while it < max_iterations:
        if done(x, gx):
            return LBFGSOutcome(x, fx, gx, it, n_eval, True, False, ex, sx)
        d = model.direction(gx)
        slope = float(gx @ d)
        if not np.isfinite(slope) or slope >= 0:
            model.reset()
            d = -gx
            slope = float(gx @ d)
            scaled = False
        if not scaled:
            step = min(1.0, 1.0 / max(float(np.abs(gx).max()), 1e-300))
        elif first_step is not None and ex is not None:
            step = first_step(d, gx, sx, ex)
        else:
            step = 1.0
        accepted, xn, evn, used = _line_search(fun, x, fx, gx, d, slope, step)
        n_eval += used
        if not accepted:
            model.reset()
            return LBFGSOutcome(x, fx, gx, it, n_eval, False, False, ex, sx)
        fn, gn = evn[0], evn[1]
        sn = evn[2] if len(evn) > 2 else gn
        en = evn[3] if len(evn) > 3 else None
        model.update(xn - x, sn - sx, en)
        scaled = True
        x, fx, gx, sx, ex = xn, fn, gn, sn, en
        it += 1
        if should_stop is not None and should_stop():
            return LBFGSOutcome(x, fx, gx, it, n_eval, done(x, gx), True, ex, sx)
    return LBFGSOutcome(x, fx, gx, it, n_eval, done(x, gx), False, ex, sx)


def minimize_lbfgs(
    fun: Callable[[np.ndarray], tuple[float, np.ndarray]],
    x0: np.ndarray,
    memory: LBFGSMemory,
    *,
    gtol: float,
    max_iterations: int,
    f0: tuple[float, np.ndarray] | None = None,
    should_stop: Callable[[], bool] | None = None,
    initial: Callable[[np.ndarray], np.ndarray] | None = None,
) -> LBFGSOutcome:
    """Minimise a smooth convex ``fun`` (returning value and gradient) from ``x0`` by L-BFGS.

    Parameters
    ----------
    memory : LBFGSMemory
        Curvature pairs, used and updated (they carry over to the next call).
    gtol, max_iterations, f0, should_stop
        As in :func:`minimize_quasi_newton`.
    initial : callable, optional
        ``v -> H0 v``, a preconditioner (initial inverse Hessian) for the two-loop recursion.
    """
    model = MemoryModel(memory, initial)
    return minimize_quasi_newton(
        fun,
        x0,
        model,
        gtol=gtol,
        max_iterations=max_iterations,
        f0=f0,
        should_stop=should_stop,
        scaled=model.scaled,
    )
