#!/usr/bin/env python3
"""Reproduce the rclpy race behind the learner's crash on Ctrl-C (issue 12), without any of our code.

With its default options, ``rclpy.init()`` installs C handlers for SIGINT and
SIGTERM that wake rclpy's deferred signal thread, which calls
``rcl_trigger_guard_condition`` on every registered "SIGINT guard condition".
Every executor registers one and ``executor.shutdown()`` unregisters and
destroys it, unsynchronised with that thread.  This script registers many
(``count`` executors), sends itself SIGINTs from a thread and shuts the
executors down meanwhile: it dies with SIGSEGV in ``rcl_trigger_guard_condition``
on the signal thread in a good fraction of the runs (5 of 16 runs of
``3000`` here, rclpy 7.1.6).  With ``--no-rclpy-handlers`` (what
``feedback_irl_ros.nodes.run`` does: ``SignalHandlerOptions.NO`` and a Python
handler of its own) the signal thread never runs and it survives.

Usage::

    python scripts/rclpy_signal_race.py 3000; echo "exit $?"          # often 139 (SIGSEGV)
    python scripts/rclpy_signal_race.py 3000 --no-rclpy-handlers; echo "exit $?"   # 0
"""

from __future__ import annotations

import argparse
import os
import signal
import threading
import time


def main() -> int:
    """Run the race once; 0 when the process survived it."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "count", type=int, nargs="?", default=3000, help="executors to create and shut down"
    )
    parser.add_argument(
        "--no-rclpy-handlers", action="store_true", help="rclpy.init(signal_handler_options=NO)"
    )
    args = parser.parse_args()

    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.signals import SignalHandlerOptions

    signal.signal(signal.SIGINT, lambda signum, frame: None)  # Python's side: no KeyboardInterrupt
    rclpy.init(signal_handler_options=SignalHandlerOptions.NO if args.no_rclpy_handlers else None)
    executors = [
        SingleThreadedExecutor() for _ in range(args.count)
    ]  # each registers a SIGINT guard condition
    done = threading.Event()

    def storm() -> None:
        while not done.is_set():
            os.kill(
                os.getpid(), signal.SIGINT
            )  # with rclpy's handlers: wakes its deferred signal thread
            time.sleep(0.0002)

    threading.Thread(target=storm, daemon=True).start()
    time.sleep(0.05)
    for executor in executors:
        executor.shutdown()  # unregisters (reallocating the list) and destroys its guard condition
    done.set()
    print(f"survived {args.count} executor shutdowns under SIGINTs", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
