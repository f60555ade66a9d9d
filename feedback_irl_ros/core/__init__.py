"""Numerical core of feedback_irl_ros: numpy/scipy only, no ROS.

Floors: :mod:`.mdp` (world model) -> :mod:`.maxent` (soft value iteration, dual)
-> :mod:`.feedback` (feedback items and the growing set) -> :mod:`.solvers` (the two
learning models behind one entry point: :mod:`.solvers.types`, the constraints model
:mod:`.solvers.constraints`, the likelihood model :mod:`.solvers.likelihood`)
-> :mod:`.metrics` (misprediction error).  Generic numerics the models share:
:mod:`.lbfgs` (L-BFGS with a persistent memory), :mod:`.buffers` (growable arrays).
"""

from .feedback import (
    KINDS,
    FeedbackError,
    FeedbackItem,
    FeedbackSet,
    SparseCounts,
    segment_feature_counts,
)
from .gridworld import gridworld, parse_gridworld_spec
from .maxent import maxent_dual, policy_for_reward, soft_value_iteration
from .mdp import MDP, MDPValidationError, load_mdp, save_mdp
from .mdp_spec import load_mdp_spec
from .solvers import (
    Conflict,
    ConstraintSolver,
    SolveResult,
    SolverSettings,
    SolverState,
    SolveStatus,
    make_solver,
    solve,
    solve_isolated,
)

__all__ = [
    "KINDS",
    "MDP",
    "Conflict",
    "ConstraintSolver",
    "FeedbackError",
    "FeedbackItem",
    "FeedbackSet",
    "MDPValidationError",
    "SolveResult",
    "SolveStatus",
    "SolverSettings",
    "SolverState",
    "SparseCounts",
    "gridworld",
    "load_mdp",
    "load_mdp_spec",
    "make_solver",
    "maxent_dual",
    "parse_gridworld_spec",
    "policy_for_reward",
    "save_mdp",
    "segment_feature_counts",
    "soft_value_iteration",
    "solve",
    "solve_isolated",
]
