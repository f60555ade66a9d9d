"""Every use of rclpy internals, one function each, so that a change of rclpy breaks one place.

rclpy (Jazzy, 7.x) has no public API for three things the nodes need:

* :func:`parameter_overrides`: the parameter values given to a node at start
  (``Node._parameter_overrides``, since Dashing);
* :func:`take_queued`: taking the messages already queued on a subscription
  from inside its callback (``Subscription.handle.take_message``, the binding
  the executor itself takes with), so that a burst is one batch;
* :func:`executor_thread_pool`: the ``ThreadPoolExecutor`` of a
  ``MultiThreadedExecutor`` (``MultiThreadedExecutor._executor``), to drain it
  before the executor's guard conditions are destroyed at shutdown.

Each degrades to the public behaviour when the internal is missing (no overrides,
nothing taken, no pool), and ``test/ros/test_rclpy_private.py`` fails loudly when
any of them is missing or has changed shape on the rclpy installed.
"""

from __future__ import annotations

from typing import Any

__all__ = ["executor_thread_pool", "parameter_overrides", "take_queued"]


def parameter_overrides(node: Any) -> dict[str, Any]:
    """The values given to ``node`` at start (``-p``, ``--params-file``, ``parameter_overrides``), by name."""
    overrides = getattr(node, "_parameter_overrides", {})
    return {name: parameter.value for name, parameter in overrides.items()}


def take_queued(subscription: Any, limit: int) -> list[tuple[Any, dict]]:
    """Take up to ``limit`` messages already queued on ``subscription``, as ``(message, info)``.

    ``message`` as the subscription delivers it (bytes for ``raw=True``), ``info`` the rmw
    message info dict (``received_timestamp`` ...).  Empty when nothing is queued, or when this
    rclpy lacks the take binding.
    """
    out: list[tuple[Any, dict]] = []
    handle = getattr(subscription, "handle", None)
    if handle is None or limit <= 0:
        return out
    try:
        with handle:
            while len(out) < limit:
                taken = handle.take_message(subscription.msg_type, subscription.raw)
                if taken is None:
                    break
                out.append((taken[0], taken[1] if len(taken) > 1 else {}))
    except (AttributeError, TypeError):  # an rclpy without Subscription.handle.take_message
        pass
    return out


def executor_thread_pool(executor: Any) -> Any:
    """The ``concurrent.futures.ThreadPoolExecutor`` of a ``MultiThreadedExecutor``, or None."""
    return getattr(executor, "_executor", None)
