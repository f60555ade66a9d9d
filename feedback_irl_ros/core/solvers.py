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

from typing import Callable, Optional, Protocol

from .admm import ConstraintSolver, SolverSettings, SolverState, SolveResult
from .feedback import FeedbackSet
from .mdp import MDP

__all__ = ["Solver", "make_solver", "fits", "model_of"]


class Solver(Protocol):
    """What the node needs of a learning model (see the module docstring)."""

    #: Name of the model (the value of ``SolverSettings.model`` that selects it).
    model: str

    def solve(self, feedback: FeedbackSet, *, settings: Optional[SolverSettings] = None,
              state: Optional[SolverState] = None, max_iterations: Optional[int] = None,
              max_seconds: Optional[float] = None,
              callback: Optional[Callable[[int, float, float], bool]] = None) -> SolveResult:
        """One bounded call on ``feedback`` (appended to the workspace first)."""


def model_of(settings: Optional[SolverSettings]) -> str:
    """The learning model ``settings`` ask for (``"constraints"`` until settings name another)."""
    return str(getattr(settings, "model", "constraints") or "constraints")


def make_solver(mdp: MDP, settings: Optional[SolverSettings] = None) -> Solver:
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


def fits(solver: Optional[Solver], settings: Optional[SolverSettings]) -> bool:
    """Whether ``solver`` can go on with ``settings`` (same model), so its workspace is kept."""
    return solver is not None and solver.model == model_of(settings)
