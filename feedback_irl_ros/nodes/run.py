"""The ``main()`` of a node process: argument checks, signals, spin, ordered teardown, exit status.

Shared by the learner and the operator simulator so both behave alike: ``--help``
prints usage, stray arguments (outside ``--ros-args``) are refused with status 2, a
:class:`~feedback_irl_ros.learner.startup.StartupError` (bad parameter, unusable
store ...) exits with status 2 and its message, logged once under the node's name,
SIGINT/SIGTERM stop cleanly with status 0, anything else is status 1.

This module imports only the standard library, so that the executables
(:mod:`.executables`) can own the signals before they import the node, numpy and
rclpy (1.4-6 s): a signal during those imports ends the process at once with
status 0 (:meth:`StopSignals.exiting_at_once`).

Why the process owns SIGINT and SIGTERM instead of rclpy
--------------------------------------------------------
With its default options, ``rclpy.init`` installs C-level handlers for both
signals.  Each signal chains to Python's handler (``KeyboardInterrupt`` in the
main thread) and wakes a *deferred signal thread* that walks a global list of
"SIGINT guard conditions" and calls ``rcl_trigger_guard_condition`` on each.
Every executor registers one such guard condition and ``executor.shutdown()``
unregisters and destroys it.  Nothing orders the two threads: when the signal
thread has loaded the list just before the main thread's teardown frees it, it
triggers freed memory and the process dies with SIGSEGV (exit -11, and the
multiprocessing resource tracker then reports the solver's semaphores as
leaked).  The learner's teardown is long enough (it joins its solver worker in
``ProcessSolver.close``) for the window to be hit in about one stop in ten.  A
second signal (a terminal under ``ros2 launch`` sends SIGINT twice) raises a
second ``KeyboardInterrupt`` wherever the teardown happens to be: a traceback
and exit -2.

So :func:`run_node` initialises rclpy with ``SignalHandlerOptions.NO`` and
installs :class:`StopSignals` before ``rclpy.init``: its Python handler only
records the signal.  The main thread spins in short slices
(:data:`SPIN_SLICE`), sees the request between two slices and then tears down
in a fixed order with nobody else touching the executor; rclpy's signal thread
never runs.  Later signals are recorded and change nothing, and once the
teardown is done both signals are ignored until the process has exited (the
interpreter would otherwise restore their default, fatal, action while it
finalises).
"""

from __future__ import annotations

import contextlib
import os
import signal
import sys
from collections.abc import Callable, Iterator, Sequence
from typing import Any

__all__ = ["SPIN_SLICE", "StopSignals", "reported_under", "run_node", "spin_until_stopped"]

#: Longest wait of one executor slice: the latency of a stop request.
SPIN_SLICE = 0.1


class StopSignals:
    """SIGINT and SIGTERM as stop requests: the handler records the signal and does nothing else.

    Python runs the handler in the main thread between two bytecodes, so it
    must not take locks, log or raise; appending to a list is all it does.
    The first signal asks for an orderly stop, later ones are harmless.

    Parameters
    ----------
    signals : sequence of int
        The signals to own (default SIGINT and SIGTERM).
    """

    def __init__(self, signals: Sequence[int] = (signal.SIGINT, signal.SIGTERM)) -> None:
        self.signals = tuple(signals)
        self.received: list[int] = []
        self._previous: dict[int, Any] = {}
        self._exit_line: str | None = None

    @property
    def requested(self) -> bool:
        """Whether a stop signal arrived."""
        return bool(self.received)

    def first_name(self) -> str | None:
        """Name of the first signal received (``"SIGINT"``), or None."""
        return signal.Signals(self.received[0]).name if self.received else None

    def _record(self, signum: int, frame: Any) -> None:
        if self._exit_line is not None:
            # nothing to clean up yet: one unbuffered write, then end the process
            os.write(2, self._exit_line.format(signal.Signals(signum).name).encode())
            os._exit(0)
        self.received.append(signum)

    @property
    def installed(self) -> bool:
        """Whether :meth:`install` was called and :meth:`release` not yet."""
        return bool(self._previous)

    @contextlib.contextmanager
    def exiting_at_once(self, program: str) -> Iterator[None]:
        """Within the block, a signal ends the process at once with status 0 instead of being recorded.

        For the imports before a node starts: nothing is open that needs closing (no
        DDS, no store, no worker, no output buffered), and Python writes its bytecode
        caches atomically, so ending the process is the clean stop.  One line to
        stderr says so.  After the block, signals are stop requests again.
        """
        self._exit_line = f"{program}: {{}} received while starting: exiting\n"
        try:
            yield
        finally:
            self._exit_line = None

    def install(self) -> None:
        """Own the signals (main thread only); a signal ignored by the parent shell is owned too.

        Raises
        ------
        ValueError
            Not called from the main thread.
        """
        for sig in self.signals:
            self._previous[sig] = signal.signal(sig, self._record)

    def release(self) -> None:
        """Give the signals back: ignored for good after a stop request, else the previous handlers."""
        for sig, previous in self._previous.items():
            signal.signal(sig, signal.SIG_IGN if self.requested else previous)
        self._previous.clear()


@contextlib.contextmanager
def reported_under(node: Any) -> Iterator[None]:
    """Within the block (a node's construction), a ``StartupError`` gets ``node``'s logger name.

    :func:`run_node` logs it once under that name (``robot1.feedback_irl``) rather than the program's.
    """
    from ..learner.startup import StartupError

    try:
        yield
    except StartupError as exc:
        exc.logger_name = node.get_logger().name
        raise


def spin_until_stopped(
    executor: Any, stop: StopSignals, slice_seconds: float = SPIN_SLICE
) -> None:
    """Spin ``executor`` in the calling thread until a stop is requested or its context is shut down.

    Parameters
    ----------
    executor : rclpy.executors.Executor
        With a multi-threaded executor the callbacks run in its pool; this thread only waits and dispatches.
    stop : StopSignals
    slice_seconds : float
        Longest wait of one slice, hence the latency of a stop request.
    """
    while not stop.requested and executor.context.ok():
        executor.spin_once(timeout_sec=slice_seconds)


def run_node(
    program: str,
    argv: Sequence[str],
    usage: str,
    make_executor: Callable[[], Any],
    make_node: Callable[[], Any],
    teardown: Callable[[Any, Any], None],
    stop: StopSignals | None = None,
) -> int:
    """Run one node until SIGINT/SIGTERM and return the process exit status.

    Meant as the body of a process's ``main()`` (see the module docstring): it
    must run in the main thread, and after a stop signal it leaves SIGINT and
    SIGTERM ignored so that nothing interrupts the exit.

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
        ``teardown(node_or_None, executor_or_None)``: destroy in order; called once spinning has stopped,
        before ``rclpy.try_shutdown()``.
    stop : StopSignals, optional
        Signals already owned by the caller (installed before the imports, :mod:`.executables`); a
        stop requested before this call ends it with status 0 before rclpy starts.  Default: owned here.
    """
    if stop is None:
        stop = StopSignals()
    try:
        import rclpy
        from rclpy.executors import ExternalShutdownException
        from rclpy.logging import get_logger
        from rclpy.signals import SignalHandlerOptions
        from rclpy.utilities import remove_ros_args

        from ..learner.startup import StartupError

        args = list(argv)
        try:
            extra = remove_ros_args([program, *args])[1:]
        except Exception as exc:
            print(f"{program}: {exc}", file=sys.stderr)
            return 2
        if any(a in ("-h", "--help") for a in extra):
            print(usage)
            return 0
        if extra:
            print(
                f"{program}: unexpected arguments {extra}; parameters go after --ros-args (see --help)",
                file=sys.stderr,
            )
            return 2
        if not stop.installed:
            stop.install()  # before rclpy.init: a signal while DDS starts is a stop request like any other
        if stop.requested:
            print(
                f"{program}: {stop.first_name()} received while starting: exiting", file=sys.stderr
            )
            return 0
        rclpy.init(args=[program, *args], signal_handler_options=SignalHandlerOptions.NO)
        node = executor = None
        code = 0
        try:
            executor = make_executor()
            node = make_node()  # a signal meanwhile is served as soon as the node exists
            executor.add_node(node)
            spin_until_stopped(executor, stop)
            if stop.requested:
                node.get_logger().info(f"{stop.first_name()} received: shutting down")
        except StartupError as exc:
            # once, under the node's name when it has one (rclpy logs to stderr, and to the log file)
            get_logger(exc.logger_name or program).fatal(str(exc))
            code = 2
        except ExternalShutdownException:
            pass
        except Exception as exc:
            print(f"{program}: unexpected error: {type(exc).__name__}: {exc}", file=sys.stderr)
            code = 1
        finally:
            try:
                teardown(node, executor)
            finally:
                rclpy.try_shutdown()
        return code
    finally:
        stop.release()
