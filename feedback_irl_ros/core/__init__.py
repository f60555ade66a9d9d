"""Numerical core of feedback_irl_ros: numpy/scipy only, no ROS.

Floors: :mod:`.mdp` (world model) -> :mod:`.maxent` (soft value iteration, dual)
-> :mod:`.feedback` / :mod:`.constraints` (feedback as linear constraints)
-> :mod:`.constraint_rows` (the same rows, grown call by call) -> :mod:`.reward_levels`
(exact eta-step) -> :mod:`.admm` (the solver) -> :mod:`.solvers` (one persistent solver
per learning model) -> :mod:`.metrics` (misprediction error).
"""

from .admm import (
    Conflict,
    ConstraintSolver,
    SolveResult,
    SolverSettings,
    SolverState,
    SolveStatus,
    solve,
    solve_isolated,
)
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
from .solvers import make_solver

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
