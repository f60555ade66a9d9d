"""The learner without ROS: ingest -> store -> solve slices -> status.

Modules, one idea each:

:mod:`.core`
    :class:`LearnerCore`, the feedback bookkeeping and the incremental solver.
:mod:`.backends`, :mod:`.worker`, :mod:`.slice_runner`
    Where a slice runs: :class:`InlineSolver` (the calling thread) or
    :class:`ProcessSolver` (the solver worker process of :mod:`.worker`); both
    run it with a :class:`~.slice_runner.SliceRunner`.
:mod:`.reload`
    Replaying the feedback store after a restart and vetting the solver checkpoint.
:mod:`.reports`, :mod:`.status`
    The result dataclasses, the publication rule, and the ``learner_status`` /
    ``/diagnostics`` reports.
:mod:`.config`, :mod:`.parameters`
    :class:`LearnerConfig`, and the one table of the node's parameters it is made from.
:mod:`.startup`
    Building a learner from parameter values (world model, store, backend, reload).

Nothing here imports rclpy or ROS message packages; :mod:`feedback_irl_ros.nodes`
adapts this floor to ROS 2.
"""

from .backends import InlineSolver, ProcessSolver, SolverBackend, SolverProcessError
from .config import LearnerConfig
from .core import MAX_BATCH, LearnerCore
from .parameters import LEARNER_PARAMETERS, ParameterSpec, config_from_parameters
from .reports import IngestReport, Rejection, ReloadReport, SliceOutcome, publishable
from .startup import (
    StartupError,
    StoreLocation,
    build_learner,
    mdp_from_spec,
    resolve_store_path,
)

__all__ = [
    "LEARNER_PARAMETERS",
    "MAX_BATCH",
    "IngestReport",
    "InlineSolver",
    "LearnerConfig",
    "LearnerCore",
    "ParameterSpec",
    "ProcessSolver",
    "Rejection",
    "ReloadReport",
    "SliceOutcome",
    "SolverBackend",
    "SolverProcessError",
    "StartupError",
    "StoreLocation",
    "build_learner",
    "config_from_parameters",
    "mdp_from_spec",
    "publishable",
    "resolve_store_path",
]
