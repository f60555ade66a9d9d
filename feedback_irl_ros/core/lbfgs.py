"""L-BFGS whose curvature memory survives between calls.

The ADMM theta-step minimises a sequence of augmented Lagrangians that differ
only in their multipliers (and sometimes ``rho``): the MaxEnt dual, which
dominates the curvature, is the same every time.  ``scipy.optimize`` restarts
its quasi-Newton model on every call and spends most of its evaluations
rebuilding it; this minimiser keeps the last ``memory`` curvature pairs so each
new subproblem starts with a well-scaled model.  For a convex objective with
``l2 > 0`` every step satisfies ``s.y > 0``, so a backtracking Armijo line
search is enough.
"""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from typing import Callable, Optional

import numpy as np

__all__ = ["LBFGSMemory", "LBFGSOutcome", "minimize_lbfgs"]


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

    def direction(self, g: np.ndarray, initial: Optional[Callable[[np.ndarray], np.ndarray]] = None) -> np.ndarray:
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


def minimize_lbfgs(fun: Callable[[np.ndarray], tuple[float, np.ndarray]], x0: np.ndarray, memory: LBFGSMemory, *,
                   gtol: float, max_iterations: int, f0: Optional[tuple[float, np.ndarray]] = None,
                   should_stop: Optional[Callable[[], bool]] = None,
                   initial: Optional[Callable[[np.ndarray], np.ndarray]] = None) -> LBFGSOutcome:
    """Minimise a smooth convex ``fun`` (returning value and gradient) from ``x0``.

    Parameters
    ----------
    gtol : float
        Stop when ``max |grad| <= gtol``.
    max_iterations : int
        Quasi-Newton steps at most.
    f0 : (float, ndarray), optional
        ``fun(x0)`` if already known.
    should_stop : callable, optional
        Polled after every step; True interrupts (e.g. a deadline).
    initial : callable, optional
        ``v -> H0 v``, a preconditioner (initial inverse Hessian) for the two-loop recursion.
    """
    x = np.asarray(x0, dtype=np.float64).copy()
    fx, gx = f0 if f0 is not None else fun(x)
    n_eval = 0 if f0 is not None else 1
    it = 0
    while it < max_iterations:
        if float(np.abs(gx).max(initial=0.0)) <= gtol:
            return LBFGSOutcome(x, fx, gx, it, n_eval, True, False)
        d = memory.direction(gx, initial)
        slope = float(gx @ d)
        if not np.isfinite(slope) or slope >= 0:
            memory.clear()
            d = -gx
            slope = float(gx @ d)
        step = 1.0 if (memory.pairs or initial is not None) else min(1.0, 1.0 / max(float(np.abs(gx).max()), 1e-300))
        accepted = False
        tiny = 1e-10 * max(abs(fx), 1.0)
        for _ in range(30):
            xn = x + step * d
            fn, gn = fun(xn)
            n_eval += 1
            if np.isfinite(fn):
                if fn <= fx + 1e-4 * step * slope:
                    accepted = True
                    break
                # approximate Wolfe (Hager-Zhang): near the optimum function values stop
                # resolving the decrease, the directional derivative still does
                slope_n = float(gn @ d)
                if fn <= fx + tiny and 0.9 * slope <= slope_n <= -0.8 * slope:
                    accepted = True
                    break
                # safeguarded quadratic interpolation of the step
                denom = 2.0 * (fn - fx - step * slope)
                new = -slope * step * step / denom if denom > 0 else 0.5 * step
                step = float(np.clip(new, 0.1 * step, 0.5 * step))
            else:
                step *= 0.1
        if not accepted:
            memory.clear()
            return LBFGSOutcome(x, fx, gx, it, n_eval, False, False)
        memory.push(xn - x, gn - gx)
        x, fx, gx = xn, fn, gn
        it += 1
        if should_stop is not None and should_stop():
            return LBFGSOutcome(x, fx, gx, it, n_eval, float(np.abs(gx).max(initial=0.0)) <= gtol, True)
    return LBFGSOutcome(x, fx, gx, it, n_eval, float(np.abs(gx).max(initial=0.0)) <= gtol, False)
