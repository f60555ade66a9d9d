"""ROS parameters of the nodes: a double stays a double, the values given at start, unknown names.

rclpy types a parameter by its declaration.  With static typing (what the nodes
use), a double refuses an integer, which is what ``ros2 param set x 2`` and
``-p x:=2`` send; with ``dynamic_typing`` it takes it, but the parameter then
*becomes* an integer (``ros2 param describe`` says so), and even a refused value
changes the type the descriptor reports.  So the nodes declare doubles
statically and hand rclpy every value of a double as
:func:`~feedback_irl_ros.learner.parameters.as_double` makes it:

* changes go through :func:`coerce_doubles`, registered as a pre-set callback
  (``add_pre_set_parameters_callback``, rclpy >= Jazzy), which rclpy runs before
  its type and range checks;
* the values given at start (``-p``, ``--params-file``, ``parameter_overrides``)
  are never seen by that callback: :func:`parameter_overrides` reads them, and
  the node declares each parameter with its coerced value
  (``ignore_override=True``).

rclpy declares only what a node declares: :func:`unknown_parameters_warning`
names the start values no parameter took (``solve_perod: 2.0`` in a parameter file).
"""

from __future__ import annotations

import difflib
from collections.abc import Callable, Collection, Sequence

from rclpy.node import Node
from rclpy.parameter import Parameter

from ..learner.parameters import as_double
from .rclpy_private import parameter_overrides

__all__ = [
    "coerce_doubles",
    "parameter_overrides",
    "unknown_parameters_warning",
]  # (the first from .rclpy_private)


def coerce_doubles(doubles: Collection[str]) -> Callable[[list[Parameter]], list[Parameter]]:
    """A pre-set callback that gives each parameter named in ``doubles`` its value as a double.

    Integers and decimal strings become floats (:func:`~feedback_irl_ros.learner.parameters.as_double`);
    other values and other parameters pass unchanged, for rclpy's type check and the
    node's on-set callback.
    """

    def coerce(parameters: list[Parameter]) -> list[Parameter]:
        out = []
        for parameter in parameters:
            value = as_double(parameter.value) if parameter.name in doubles else parameter.value
            same = value is parameter.value
            out.append(parameter if same else Parameter(parameter.name, value=value))
        return out

    return coerce


def unknown_parameters_warning(node: Node, known: Sequence[str]) -> str | None:
    """A warning naming the start values of ``node`` that no declared parameter took, or None.

    Each unknown name comes with the closest known one (``solve_perod (did you mean
    solve_period?)``), then the list of ``known`` names.  Call it after declaring.
    """
    unknown = sorted(name for name in parameter_overrides(node) if not node.has_parameter(name))
    if not unknown:
        return None
    hints = []
    for name in unknown:
        close = difflib.get_close_matches(name, known, n=1)
        hints.append(f"{name} (did you mean {close[0]}?)" if close else name)
    return (
        f"ignoring unknown parameter{'s' if len(unknown) > 1 else ''} {', '.join(hints)}; "
        f"the parameters of {node.get_name()} are: {', '.join(known)}"
    )
