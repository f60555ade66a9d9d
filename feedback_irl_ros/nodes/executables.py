"""The installed executables ``learner`` and ``operator_sim``: own the signals, then import the node.

Importing a node module loads rclpy, numpy, scipy and the package: 1.4-6 s
before ``main()`` runs.  A Ctrl-C in that time would meet Python's default
handler: a ``KeyboardInterrupt`` traceback and a failed exit status.
These entry points (``setup.py``'s ``console_scripts``, and ``python -m
feedback_irl_ros learner|operator-sim``) install
:class:`~.run.StopSignals` first, with only the standard library loaded, and
import the node inside :meth:`~.run.StopSignals.exiting_at_once`: a SIGINT or
SIGTERM during the imports ends the process at once with status 0, the status of
every clean stop (nothing has started that would need stopping), and one line on
stderr.  Once the node module is imported the same handler turns signals into
stop requests, which :func:`~.run.run_node` serves, so there is no moment in
which a signal meets Python's default handler.

``python -m feedback_irl_ros.nodes.learner_node`` (what the tests run) skips
this: its imports happen before any code of the package can run.
"""

from __future__ import annotations

import importlib
import sys
from collections.abc import Sequence

from .run import StopSignals

__all__ = ["NODE_MODULES", "learner", "operator_sim", "run_executable"]

#: Executable name -> the module whose ``main(argv, stop)`` runs it.
NODE_MODULES = {
    "learner": "feedback_irl_ros.nodes.learner_node",
    "operator_sim": "feedback_irl_ros.nodes.operator_sim_node",
}


def run_executable(program: str, argv: Sequence[str] | None = None) -> int:
    """Own SIGINT/SIGTERM, import the node of ``program`` and run it; the exit status.

    Parameters
    ----------
    program : {"learner", "operator_sim"}
    argv : sequence of str, optional
        Arguments after the program name; default ``sys.argv[1:]``.
    """
    stop = StopSignals()
    stop.install()
    try:
        with stop.exiting_at_once(program):
            module = importlib.import_module(NODE_MODULES[program])
    except BaseException:
        stop.release()
        raise
    return int(module.main(list(sys.argv[1:] if argv is None else argv), stop=stop))


def learner(argv: Sequence[str] | None = None) -> int:
    """The ``learner`` executable (:mod:`.learner_node`)."""
    return run_executable("learner", argv)


def operator_sim(argv: Sequence[str] | None = None) -> int:
    """The ``operator_sim`` executable (:mod:`.operator_sim_node`)."""
    return run_executable("operator_sim", argv)
