"""Numerical core of feedback_irl_ros: numpy/scipy only, no ROS.

Floors: :mod:`.mdp` (world model) -> :mod:`.maxent` (soft value iteration, dual)
-> :mod:`.feedback` / :mod:`.constraints` (feedback as linear constraints)
-> :mod:`.reward_levels` (exact eta-step) -> :mod:`.admm` (the solver)
-> :mod:`.metrics` (misprediction error).
"""
from .admm import Conflict, SolverSettings, SolverState, SolveResult, SolveStatus, solve, solve_isolated
from .feedback import KINDS, FeedbackError, FeedbackItem, FeedbackSet, SparseCounts, segment_feature_counts
from .gridworld import gridworld, parse_gridworld_spec
from .maxent import maxent_dual, policy_for_reward, soft_value_iteration
from .mdp import MDP, MDPValidationError, load_mdp, save_mdp

__all__ = ["Conflict", "SolverSettings", "SolverState", "SolveResult", "SolveStatus", "solve", "solve_isolated",
           "KINDS", "FeedbackError", "FeedbackItem", "FeedbackSet", "SparseCounts", "segment_feature_counts",
           "gridworld", "parse_gridworld_spec", "maxent_dual", "policy_for_reward", "soft_value_iteration",
           "MDP", "MDPValidationError", "load_mdp", "save_mdp"]
