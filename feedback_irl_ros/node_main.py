"""The ``main()`` of a node process: argument checks, signals, spin, ordered teardown, exit status.

Shared by the learner and the operator simulator so both behave alike: ``--help``
prints usage, stray arguments (outside ``--ros-args``) are refused with status 2, a
:class:`StartupError` (bad parameter, unusable store ...) exits with status 2 and
its message, SIGINT/SIGTERM stop cleanly with status 0, anything else is status 1.
"""
from __future__ import annotations

import signal
import sys
from typing import Any, Callable, Sequence

__all__ = ["StartupError", "run_node"]


class StartupError(RuntimeError):
    """The node cannot start (bad parameter, unusable store, ...); exit status 2."""


def run_node(program: str, argv: Sequence[str], usage: str, make_executor: Callable[[], Any],
             make_node: Callable[[], Any], teardown: Callable[[Any, Any], None]) -> int:
    """Run one node until SIGINT/SIGTERM and return the process exit status.

    Parameters
    ----------
    program : str
        Name used in messages and as ``argv[0]`` for rclpy.
    argv : sequence of str
        Arguments after the program name (``--ros-args ...`` included).
    usage : str
        Printed for ``-h`` / ``--help``.
    make_executor, make_node : callable
        Build the executor and the node (after ``rclpy.init``).
    teardown : callable
        ``teardown(node_or_None, executor_or_None)``: stop spinning and destroy, in order.
    """
    import rclpy
    from rclpy.executors import ExternalShutdownException
    from rclpy.logging import get_logger
    from rclpy.utilities import remove_ros_args

    args = list(argv)
    try:
        extra = remove_ros_args([program, *args])[1:]
    except Exception as exc:  # noqa: BLE001 - RCLInvalidROSArgsError: a malformed --ros-args section
        print(f"{program}: {exc}", file=sys.stderr)
        return 2
    if any(a in ("-h", "--help") for a in extra):
        print(usage)
        return 0
    if extra:
        print(f"{program}: unexpected arguments {extra}; parameters go after --ros-args (see --help)",
              file=sys.stderr)
        return 2
    if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:  # started in the background by a shell
        signal.signal(signal.SIGINT, signal.default_int_handler)
    rclpy.init(args=[program, *args])
    node = executor = None
    code = 0
    try:
        executor = make_executor()
        node = make_node()
        executor.add_node(node)
        executor.spin()
    except StartupError as exc:
        get_logger(program).fatal(str(exc))
        print(f"{program}: {exc}", file=sys.stderr)
        code = 2
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except Exception as exc:  # noqa: BLE001
        if rclpy.ok():
            print(f"{program}: unexpected error: {type(exc).__name__}: {exc}", file=sys.stderr)
            code = 1
        # else: SIGINT/SIGTERM arrived while starting up, a clean stop
    finally:
        teardown(node, executor)
        rclpy.try_shutdown()
    return code
