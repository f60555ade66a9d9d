"""A learning model as a solver object that keeps its workspace across calls, and the factory that picks one.

Every learning model implements :class:`Solver`: constructed once for an MDP,
it is handed the same growing :class:`~.feedback.FeedbackSet` again and again.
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

from .admm import ConstraintSolver, SolveResult, SolverSettings, SolverState
from .feedback import FeedbackSet
from .mdp import MDP

__all__ = ["Solver", "fits", "make_solver", "model_of"]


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
    """The learning model ``settings`` ask for (``"constraints"`` until settings name another)."""
    return str(getattr(settings, "model", "constraints") or "constraints")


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
    if model == "likelihood":
        from .likelihood import LikelihoodSolver  # it imports the types of .admm

        return LikelihoodSolver(mdp, settings)
    raise ValueError(f"model: unknown learning model {model!r}")


def fits(solver: Solver | None, settings: SolverSettings | None) -> bool:
    """Whether ``solver`` can go on with ``settings`` (same model), so its workspace is kept."""
    return solver is not None and solver.model == model_of(settings)
