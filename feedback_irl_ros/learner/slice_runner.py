"""One solver and the slices it runs: what both solver backends do with a feedback set.

The in-thread backend (:class:`~feedback_irl_ros.learner.backends.InlineSolver`) and
the worker process (:func:`~feedback_irl_ros.learner.worker.solver_worker`) each hold
one :class:`SliceRunner` beside their feedback set, so that a slice means the same
wherever it runs: the solver's workspace is kept across slices and settings
changes, and replaced only when the settings ask for another learning model.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from ..core.feedback import FeedbackSet
from ..core.maxent import policy_for_reward
from ..core.mdp import MDP
from ..core.solvers import Solver, SolveResult, SolverSettings, SolverState, fits, make_solver
from .reports import publishable

__all__ = ["LISTED_CONFLICTS", "SliceRunner"]

#: Conflicts a slice's result lists (the most surprising first; ``conflicts_total`` counts them all):
#: a poor iterate of a large store can call hundreds of thousands of answers surprising, and the
#: result crosses a pipe after every slice.
LISTED_CONFLICTS = 1000


class SliceRunner:
    """Runs bounded solver slices on a growing feedback set, with one solver per model.

    Parameters
    ----------
    mdp : MDP
    stop : Event
        A ``threading`` or ``multiprocessing`` event; once set, a running slice
        returns at its next iteration.
    """

    def __init__(self, mdp: MDP, stop: Any) -> None:
        self.mdp = mdp
        self._stop = stop
        self._solver: Solver | None = None

    def run(
        self,
        feedback: FeedbackSet,
        settings: SolverSettings,
        state: SolverState | None,
        budget: float,
    ) -> tuple[SolveResult, np.ndarray | None]:
        """One slice of at most ``budget`` seconds on ``feedback``.

        Returns
        -------
        result : SolveResult
        policy : ndarray or None
            The policy of ``result.theta`` when the result is publishable
            (:func:`~.reports.publishable`), else None.
        """
        solver = self._solver
        if solver is None or not fits(solver, settings):
            solver = self._solver = make_solver(self.mdp, settings)
        result = solver.solve(
            feedback,
            settings=settings,
            state=state,
            max_seconds=budget,
            callback=lambda *_: self._stop.is_set(),
        )
        if len(result.conflicts) > LISTED_CONFLICTS:
            result = dataclasses.replace(
                result,
                conflicts=result.conflicts[:LISTED_CONFLICTS],
                conflicts_total=result.n_conflicts,
            )
        policy = policy_for_reward(self.mdp, result.theta) if publishable(result) else None
        return result, policy
