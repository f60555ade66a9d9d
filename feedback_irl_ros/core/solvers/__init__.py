"""The learning models behind one entry point: :func:`solve`, :func:`make_solver` and the shared types.

Two models, dispatched on ``SolverSettings.model``: ``"constraints"`` (the paper's
ADMM, :mod:`.constraints`) and ``"likelihood"`` (the probabilistic model with learned
operator noise, :mod:`.likelihood`).  Both take :class:`SolverSettings`, return
:class:`SolveResult` and resume from :class:`SolverState` (:mod:`.types`).

Every learning model implements :class:`Solver`: constructed once for an MDP,
it is handed the same growing :class:`~feedback_irl_ros.core.feedback.FeedbackSet` again and again.
A call appends the feedback beyond what the solver already holds (a set that is
not an extension of it, e.g. with fewer rows, is rebuilt), applies a settings
change invalidating only what that setting affects, and runs one bounded call.
Passing back the solver's own last ``result.state`` continues its run,
including an iteration a deadline cut short; any other state (a checkpoint) is
a warm start.

The node's solver backends (the worker process and the in-thread solver) hold
one such object beside their feedback set, and replace it only when
:func:`fits` says the settings ask for another model.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol

from ..feedback import FeedbackSet
from ..mdp import MDP
from .baseline import regularized_objective, solve_isolated
from .constraints import ConstraintSolver
from .likelihood import LikelihoodSolver
from .types import (
    BLOCKS,
    CONSTRAINTS_OPTIONS,
    DEFAULT_MODEL,
    MODEL_L2,
    MODELS,
    Conflict,
    ConstraintsInfo,
    LikelihoodInfo,
    NoiseEstimate,
    SolveResult,
    SolverSettings,
    SolverState,
    SolveStatus,
    UnusedOptionWarning,
)

__all__ = [
    "BLOCKS",
    "CONSTRAINTS_OPTIONS",
    "DEFAULT_MODEL",
    "MODELS",
    "MODEL_L2",
    "Conflict",
    "ConstraintSolver",
    "ConstraintsInfo",
    "LikelihoodInfo",
    "LikelihoodSolver",
    "NoiseEstimate",
    "SolveResult",
    "SolveStatus",
    "Solver",
    "SolverSettings",
    "SolverState",
    "UnusedOptionWarning",
    "fits",
    "make_solver",
    "model_of",
    "regularized_objective",
    "solve",
    "solve_isolated",
]


class Solver(Protocol):
    """What the node needs of a learning model (see the module docstring)."""

    #: Name of the model (the value of ``SolverSettings.model`` that selects it).
    model: str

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
        """One bounded call on ``feedback`` (appended to the workspace first)."""


def model_of(settings: SolverSettings | None) -> str:
    """The learning model ``settings`` ask for (:data:`DEFAULT_MODEL` without settings)."""
    return DEFAULT_MODEL if settings is None else settings.model


def make_solver(mdp: MDP, settings: SolverSettings | None = None) -> Solver:
    """A new solver for the model ``settings`` ask for (:func:`model_of`).

    Raises
    ------
    ValueError
        An unknown model.
    """
    model = model_of(settings)
    if model == ConstraintSolver.model:
        return ConstraintSolver(mdp, settings)
    if model == LikelihoodSolver.model:
        return LikelihoodSolver(mdp, settings)
    raise ValueError(f"model: unknown learning model {model!r}")


def fits(solver: Solver | None, settings: SolverSettings | None) -> bool:
    """Whether ``solver`` can go on with ``settings`` (same model), so its workspace is kept."""
    return solver is not None and solver.model == model_of(settings)


def solve(
    mdp: MDP,
    feedback: FeedbackSet,
    settings: SolverSettings | None = None,
    *,
    state: SolverState | None = None,
    max_iterations: int | None = None,
    max_seconds: float | None = None,
    callback: Callable[[int, float, float], bool] | None = None,
) -> SolveResult:
    """Learn reward weights from all feedback: one call of a fresh solver of the model ``settings`` name.

    ``settings.model`` picks the learning model (:func:`make_solver`):
    ``"likelihood"`` (the default, :data:`DEFAULT_MODEL`) or ``"constraints"``
    (the paper's method).  A ``state`` of the other model starts cold.

    Parameters
    ----------
    mdp : MDP
    feedback : FeedbackSet
    settings : SolverSettings, optional
    state : SolverState, optional
        Warm start (e.g. ``previous_result.state``), also after appending feedback.
    max_iterations : int, optional
        ADMM iterations for this call (default ``settings.max_iterations``).
    max_seconds : float, optional
        Wall-clock budget; checked inside the theta-step too.  The iterations get
        at least half of it, however long building the constraint rows took.
    callback : callable, optional
        ``callback(iteration, primal_residual, dual_residual) -> stop``; return True to stop.

    Returns
    -------
    SolveResult
        Never contains NaN: on a numerical failure the last good iterate is returned.

    Notes
    -----
    This builds the workspace over all feedback on every call; a caller that solves
    the same growing feedback again and again (the node) keeps a solver (:func:`make_solver`).
    BLAS runs single-threaded inside the call: the factorizations are small, and
    numpy's and scipy's separate OpenBLAS thread pools otherwise spin against each
    other (measured: a 144x144 Cholesky took 212 ms instead of 0.3 ms on 2 cores).
    """
    return make_solver(mdp, settings).solve(
        feedback,
        state=state,
        max_iterations=max_iterations,
        max_seconds=max_seconds,
        callback=callback,
    )
