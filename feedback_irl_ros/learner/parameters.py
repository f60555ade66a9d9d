"""The one table of the learner node's parameters, and what is derived from it.

:data:`LEARNER_PARAMETERS` gives each parameter its name, type, default, range,
description and whether it is read-only.  Everything else follows from it: the
node declares its parameters and their ``ParameterDescriptor`` from it
(:mod:`feedback_irl_ros.nodes.learner_node`), its on-set callback validates
with :func:`check_parameter_changes`, :func:`config_from_parameters` turns the
values into a :class:`~.config.LearnerConfig`, and ``config/learner.yaml`` and
the parameter table of docs/parameters.md are generated from it
(:mod:`.parameter_docs`, ``scripts/gen_params.py``).

Node defaults and library defaults
----------------------------------
Two node defaults differ on purpose from those of
:class:`~feedback_irl_ros.core.solvers.SolverSettings` (the offline ``learn``
command and the library use the latter); the descriptions say why:

* ``eps_abs`` / ``eps_rel``: 1e-4 (:data:`NODE_TOLERANCE`) against the
  library's 1e-5: the node starts a new solve whenever feedback arrives, so each
  solve may stop sooner (docs/decisions/003-node-defaults.md has the figures).
* ``multiplier_cap``: 10 against the library's ``None`` (hard constraints):
  live operators contradict themselves, and under hard constraints one
  contradiction ends every solve in ``INFEASIBLE`` and stops publication.

``rho`` is the library's default (derived); ``l2 = -1`` stands for the model's
own default (:data:`~feedback_irl_ros.core.solvers.MODEL_L2`).

Types
-----
A ``double`` stays a double (:meth:`ParameterSpec.coerce`, which the node applies
to the values given at start and to every change before rclpy checks the type):
an integer is taken as the same double (``ros2 param set ... solve_period 2``
sends an integer), and so is a string that is a decimal number.  The latter is
what ``ros2 param set ... eps_abs 1e-4`` sends: it reads its value as YAML 1.1,
where a number without a decimal point and with an exponent is a string, while
``-p eps_abs:=1e-4`` and parameter files (rcl's YAML parser) give a double; taking
the string makes the three spellings mean the same.  Any other string is refused.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Literal

from ..core.queries import DEFAULT_SCORER, SCORERS
from ..core.solvers import DEFAULT_MODEL, MODEL_L2, MODELS, SolverSettings
from .config import LearnerConfig

__all__ = [
    "CONFIG_PARAMETERS",
    "LEARNER_PARAMETERS",
    "NODE_TOLERANCE",
    "PARAMETERS",
    "ParameterSpec",
    "ParameterType",
    "as_double",
    "check_parameter_changes",
    "config_from_parameters",
    "short_number",
]

#: The ROS parameter types the learner uses.
ParameterType = Literal["string", "double", "integer", "bool"]

#: A decimal number as text (``1e-4``, ``-2.5``, ``.5``, ``3``): what :meth:`ParameterSpec.coerce` takes for a double.
_DECIMAL = re.compile(r"[+-]?(?:[0-9]+(?:\.[0-9]*)?|\.[0-9]+)(?:[eE][+-]?[0-9]+)?")

#: The node's KKT tolerance (``eps_abs`` and ``eps_rel``); the library's ``SolverSettings`` default is 1e-5
#: (see the module docstring).
NODE_TOLERANCE = 1e-4


@dataclass(frozen=True)
class ParameterSpec:
    """One node parameter.

    Attributes
    ----------
    name : str
    type : {"string", "double", "integer", "bool"}
        The ROS parameter type.  A ``double`` takes integers and decimal strings as doubles (:meth:`coerce`).
    default : str, float, int or bool
    description : str
        What it means, for ``ros2 param describe``, the YAML file and docs/parameters.md.
    read_only : bool
        Fixed once the node runs.
    low, high : float or int, optional
        Inclusive range of a ``double`` or ``integer``.
    special : float, optional
        One value outside the range that is accepted too, with a meaning of its own (``l2 = -1``: the
        model's default).
    choices : tuple of str
        The accepted values of a ``string`` (empty: any).
    constraints : str
        Text of the descriptor's ``additional_constraints``; empty: derived (:attr:`constraint_text`).
    """

    name: str
    type: ParameterType
    default: str | float | int | bool
    description: str
    read_only: bool = False
    low: float | None = None
    high: float | None = None
    choices: tuple[str, ...] = ()
    constraints: str = ""
    special: float | None = None

    def __post_init__(self) -> None:
        problem = self.check(self.default)
        if problem is not None:
            raise ValueError(f"default of {problem}")

    @property
    def ranged(self) -> bool:
        """Whether the parameter has a numeric range."""
        return self.bounds is not None

    @property
    def bounds(self) -> tuple[float, float] | None:
        """``(low, high)`` of a ranged parameter, else None."""
        if self.low is None or self.high is None:
            return None
        return self.low, self.high

    @property
    def descriptor_bounds(self) -> tuple[float, float] | None:
        """The range of the ROS descriptor: :attr:`bounds` widened to take :attr:`special` in."""
        if self.bounds is None or self.special is None:
            return self.bounds
        return min(self.bounds[0], self.special), max(self.bounds[1], self.special)

    def coerce(self, value: Any) -> Any:
        """``value`` as this parameter's type where that is unambiguous, else unchanged.

        For a ``double``: an integer becomes the same float, and so does a string
        that is a decimal number (``"1e-4"``, see the module docstring).  Every
        other value, and every value of another type, is returned as it is, for
        :meth:`check` (or rclpy's type check) to refuse.
        """
        return as_double(value) if self.type == "double" else value

    @property
    def constraint_text(self) -> str:
        """The descriptor's ``additional_constraints``: the explicit text, else derived from the range."""
        if self.constraints:
            return self.constraints
        if self.read_only:
            return "read-only after start"
        if self.choices:
            return "one of: " + ", ".join(self.choices)
        if self.ranged and self.type == "double":
            return (
                f"a number in [{short_number(self.low)}, {short_number(self.high)}] "
                "(an integer is taken as a double)"
            )
        if self.ranged and self.type == "integer":
            return f"an integer in [{short_number(self.low)}, {short_number(self.high)}]"
        return ""

    def check(self, value: Any) -> str | None:
        """Why ``value`` is not acceptable (``"name: reason"``), or None.

        Type, range (non-finite numbers are refused) and choices; the checks that
        involve several parameters are :func:`config_from_parameters`'.
        """
        name = self.name
        if self.type == "double":
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                return f"{name}: must be a number, got {value!r}"
            number = float(value)
            if number == self.special:
                return None
            if not math.isfinite(number) or (
                self.bounds is not None and not (self.bounds[0] <= number <= self.bounds[1])
            ):
                if self.ranged:
                    also = "" if self.special is None else f"{short_number(self.special)} or "
                    return (
                        f"{name}: must be {also}in [{short_number(self.low)}, "
                        f"{short_number(self.high)}], got {value!r}"
                    )
                return f"{name}: must be a finite number, got {value!r}"
        elif self.type == "integer":
            if isinstance(value, bool) or not isinstance(value, int):
                return f"{name}: must be an integer, got {value!r}"
            if self.bounds is not None and not (self.bounds[0] <= value <= self.bounds[1]):
                return (
                    f"{name}: must be in [{short_number(self.low)}, {short_number(self.high)}], "
                    f"got {value!r}"
                )
        elif self.type == "bool":
            if not isinstance(value, bool):
                return f"{name}: must be a boolean, got {value!r}"
        elif not isinstance(value, str):
            return f"{name}: must be a string, got {value!r}"
        elif self.choices and value not in self.choices:
            return f"{name}: must be one of {', '.join(self.choices)}, got {value!r}"
        return None


def as_double(value: Any) -> Any:
    """``value`` for a double parameter: an integer or a decimal string as that float, anything else unchanged.

    See the module docstring ("Types") for why a decimal string is taken.
    """
    if isinstance(value, bool):
        return value
    if isinstance(value, int):
        return float(value)
    if isinstance(value, str) and _DECIMAL.fullmatch(value.strip()):
        return float(value)
    return value


def short_number(value: float | None) -> str:
    """A range bound as people write it: ``0.01``, ``3600``, ``1e-6``, ``1e6``."""
    text = f"{value:g}"
    return text.replace("e-0", "e-").replace("e+0", "e").replace("e+", "e")


_READ_ONLY = "Read-only."

#: The learner node's parameters, in declaration order.
LEARNER_PARAMETERS: tuple[ParameterSpec, ...] = (
    ParameterSpec(
        "mdp",
        "string",
        "gridworld:8",
        "World model: 'gridworld:N' (the paper's N x N gridworld) or the path of an MDP .npz file. "
        + _READ_ONLY,
        read_only=True,
    ),
    ParameterSpec(
        "solve_period",
        "double",
        1.0,
        "Seconds between solver ticks (one time-bounded slice per tick).",
        low=0.01,
        high=3600.0,
    ),
    ParameterSpec(
        "solve_time_budget",
        "double",
        0.5,
        "Seconds one solver slice may take; an unfinished solve resumes warm on the next tick. "
        ">= solve_period = solve continuously.",
        low=0.001,
        high=600.0,
    ),
    ParameterSpec(
        "model",
        "string",
        DEFAULT_MODEL,
        "Learning model: 'likelihood' (probabilistic feedback model with learned operator noise) or "
        "'constraints' (the paper's hard constraints, solved by ADMM). A change re-solves from scratch "
        "(the two models' states do not describe each other's problem).",
        choices=MODELS,
    ),
    ParameterSpec(
        "l2",
        "double",
        -1.0,
        "Both models: weight of the l2/2 |theta|^2 regulariser (the likelihood model's prior "
        "precision); -1 = the "
        "model's default ("
        + ", ".join(f"{model} {value:g}" for model, value in MODEL_L2.items())
        + ").",
        low=0.0,
        high=1e6,
        special=-1.0,
        constraints="-1 (the model's default) or a number in [0, 1e6]",
    ),
    ParameterSpec(
        "rho",
        "double",
        SolverSettings().rho,
        "Constraints model only: initial ADMM penalty (adapted during the solve; the library's "
        "default). Larger is not faster (benchmarks/README.md).",
        low=1e-6,
        high=1e6,
    ),
    ParameterSpec(
        "multiplier_cap",
        "double",
        10.0,
        "Constraints model only: cap C on the constraint multipliers. A finite C fits contradictory "
        "feedback with an exact L1 penalty and reports items at the cap as conflicts; 0 or negative = "
        "no cap = hard constraints (contradictions end in INFEASIBLE and nothing is published until the "
        "feedback changes). The node defaults to 10, the library (SolverSettings) to hard constraints: "
        "live operators contradict themselves.",
        low=-1e12,
        high=1e12,
        constraints="any number; <= 0 means hard constraints",
    ),
    ParameterSpec(
        "eps_abs",
        "double",
        NODE_TOLERANCE,
        "Both models: absolute tolerance on the KKT residuals (constraints) or on the gradient and "
        "the quasi-Newton step (likelihood); not both "
        "tolerances 0. The node's 1e-4 is looser than the library's 1e-5 (SolverSettings): every new "
        "feedback item starts a new solve, so each solve stops sooner.",
        low=0.0,
        high=1.0,
    ),
    ParameterSpec(
        "eps_rel",
        "double",
        NODE_TOLERANCE,
        "Both models: relative tolerance on the KKT residuals (constraints) or on the gradient and "
        "the quasi-Newton step (likelihood); not both "
        "tolerances 0. 1e-4 like eps_abs (the library's default is 1e-5).",
        low=0.0,
        high=1.0,
    ),
    ParameterSpec(
        "max_stars",
        "integer",
        10,
        "Highest accepted star rating (the lowest is 1); already accepted ratings are kept when it is "
        "lowered.",
        low=1,
        high=1000,
    ),
    ParameterSpec(
        "query_count",
        "integer",
        10,
        "Queries published on query_suggestions after every converged solution of the likelihood "
        "model, best first (docs/active-queries.md); 0 = no suggestions.",
        low=0,
        high=1000,
    ),
    ParameterSpec(
        "query_scorer",
        "string",
        DEFAULT_SCORER,
        "How suggested queries are scored: 'volume_removal' (APReL's; the default, "
        "docs/decisions/008-active-queries-scorer.md) or 'information_gain' (expected information "
        "gain about the reward). Either way no query whose answer is already certain is asked.",
        choices=SCORERS,
    ),
    ParameterSpec(
        "query_budget",
        "double",
        0.05,
        "Seconds of query scoring per tick of the query timer (10 ticks a second, in a callback "
        "group of its own): scoring never holds up ingestion or the solver.",
        low=0.001,
        high=10.0,
    ),
    ParameterSpec(
        "store_path",
        "string",
        "default",
        "SQLite feedback store: 'default' = $XDG_DATA_HOME/feedback_irl_ros/<namespace>/<node "
        "name>/feedback.sqlite3 (~/.local/share/..., one store per node), '' or 'none' = no store "
        "(nothing survives a restart), else a path. A store that another running learner holds is "
        "refused. " + _READ_ONLY,
        read_only=True,
    ),
    ParameterSpec(
        "solver_process",
        "bool",
        True,
        "Run the solver in a worker process (true: ingestion never competes with the solver for the "
        "Python GIL, and the worker runs at lower CPU priority) or in a thread of the node (false). "
        + _READ_ONLY,
        read_only=True,
    ),
    ParameterSpec(
        "keyring",
        "string",
        "",
        "YAML file mapping each feedback source to the Ed25519 public keys that may sign for it "
        "('python -m feedback_irl_ros keygen' writes one; docs/signing.md); '' = none. With a "
        "keyring, a signed message must verify and a source of the keyring must sign, even when "
        "require_signed is false. " + _READ_ONLY,
        read_only=True,
    ),
    ParameterSpec(
        "require_signed",
        "bool",
        False,
        "Reject every message that is not signed with a key of its source in the keyring (needs "
        "keyring). Rejections go to feedback/rejected and are never stored. " + _READ_ONLY,
        read_only=True,
    ),
    ParameterSpec(
        "record_path",
        "string",
        "",
        "rosbag2 (MCAP) directory to record inputs and outputs into; '' or 'none' = no recording. An "
        "existing directory is never overwritten: path_1, path_2, ... is used. " + _READ_ONLY,
        read_only=True,
    ),
)

#: The table by name.
PARAMETERS: Mapping[str, ParameterSpec] = {spec.name: spec for spec in LEARNER_PARAMETERS}

#: The parameters a :class:`~.config.LearnerConfig` is made of (the numbers, and the model).
CONFIG_PARAMETERS: tuple[str, ...] = tuple(
    spec.name for spec in LEARNER_PARAMETERS if spec.type in ("double", "integer")
) + ("model", "query_scorer")

_SOLVER_PARAMETERS = ("l2", "rho", "multiplier_cap", "eps_abs", "eps_rel")


def config_from_parameters(values: Mapping[str, Any]) -> LearnerConfig:
    """The :class:`~.config.LearnerConfig` of parameter values (every name of :data:`CONFIG_PARAMETERS`).

    Raises
    ------
    ValueError
        A value, or a combination (both tolerances 0), that the solver refuses; the message names it.
    """
    settings = LearnerConfig.solver_settings(
        **{k: float(values[k]) for k in _SOLVER_PARAMETERS}, model=str(values["model"])
    )
    return LearnerConfig(
        settings=settings,
        solve_time_budget=float(values["solve_time_budget"]),
        max_stars=int(values["max_stars"]),
        solve_period=float(values["solve_period"]),
        query_count=int(values["query_count"]),
        query_scorer=str(values["query_scorer"]),
        query_budget=float(values["query_budget"]),
    )


def check_parameter_changes(changes: Mapping[str, Any], current: Mapping[str, Any]) -> str | None:
    """Why a set of parameter changes must be refused, or None.

    Parameters
    ----------
    changes : mapping of str to value
        The new values, in the order they were given (names outside the table are ignored), each
        checked as :meth:`ParameterSpec.coerce` makes it.
    current : mapping of str to value
        The values now (a missing name counts as its default).

    Returns
    -------
    str or None
        The first problem (``"name: reason"``): a type or range from the table, or a combination
        :func:`config_from_parameters` refuses.
    """
    pending: dict[str, Any] = {}
    for name, value in changes.items():
        spec = PARAMETERS.get(name)
        if spec is None:
            continue
        value = spec.coerce(value)
        problem = spec.check(value)
        if problem is not None:
            return problem
        pending[name] = value
    if any(name in pending for name in CONFIG_PARAMETERS):
        merged = {
            name: pending[name] if name in pending else current.get(name, PARAMETERS[name].default)
            for name in CONFIG_PARAMETERS
        }
        try:
            config_from_parameters(merged)
        except ValueError as exc:
            return str(exc)
    return None
