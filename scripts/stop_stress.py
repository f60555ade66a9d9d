#!/usr/bin/env python3
"""Stop a node many times at random moments and check that every stop is clean.

Each run starts one node process in a session (process group) of its own,
waits until it is busy, sends the signal(s) of the chosen mode to the whole
process group at a random moment, and checks that

* the node exits by itself with status 0 (within ``--exit-timeout`` seconds),
* its output holds no ``Traceback``, no ``leaked semaphore`` warning of
  multiprocessing's resource tracker and no crash report (``Fatal Python
  error``, ``Segmentation fault``, ``core dumped``),
* nothing it started is left behind: no process of its group, none of its
  children (the solver worker, which has a process group of its own, and
  multiprocessing's resource tracker).

Nodes
-----
learner
    ``feedback_irl`` with a feedback store in a temporary directory, never
    converging tolerances and a 1 s slice budget (so a solve is running at
    almost every moment), fed without pause by this script's own publishers.
    "Busy" means: items accepted, at least one slice done (the worker is up) and
    ``solver.running`` in ``learner_status``.
operator_sim
    ``operator_sim`` at high rates; this script subscribes to its feedback
    topics (so it publishes) and offers a latched policy (so it evaluates).
    "Busy" means: feedback received from it.

Modes (all signals go to the node's process group, as a terminal's Ctrl-C does)
------------------------------------------------------------------------------
sigint         one SIGINT
sigterm        one SIGTERM
double-sigint  two SIGINTs, 0-500 ms apart (a terminal under ``ros2 launch``:
               the terminal's, then launch's own)

Usage::

    python scripts/stop_stress.py --node learner --mode all --count 100 --jobs 2
    python scripts/stop_stress.py --node operator_sim --mode sigint --count 10 --json out.json

The ROS domain is the environment's ``ROS_DOMAIN_ID``; every run uses a
namespace of its own.  Exit status 0 when every run was clean, 1 otherwise.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

MODES = ("sigint", "sigterm", "double-sigint")
NODES = ("learner", "operator_sim")
#: Output that must never appear when a node stops.
BAD_OUTPUT = (
    "Traceback",
    "leaked semaphore",
    "Fatal Python error",
    "Segmentation fault",
    "core dumped",
)
_MODULE = {
    "learner": "feedback_irl_ros.nodes.learner_node",
    "operator_sim": "feedback_irl_ros.nodes.operator_sim_node",
}
_KINDS = ("demonstration", "preference", "star_rating", "oracle")


@dataclass
class RunResult:
    """The outcome of one start-and-stop."""

    node: str
    mode: str
    index: int
    returncode: int | None = None
    ready_seconds: float | None = None
    stop_seconds: float | None = None
    problems: list[str] = field(default_factory=list)
    log: str | None = None

    @property
    def clean(self) -> bool:
        """True when the stop met every check."""
        return not self.problems


# ----------------------------------------------------------------------------- the script's own participant
class Harness:
    """This script's ROS participant: feeds and watches learners, listens to operator simulators.

    Every run has a namespace of its own, so several runs can be in flight at once (``--jobs``).

    Parameters
    ----------
    mdp_size : int
        Side of the gridworld both sides use.
    """

    def __init__(self, mdp_size: int = 8) -> None:
        import numpy as np
        import rclpy
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.signals import SignalHandlerOptions

        from feedback_irl_ros.core import gridworld
        from feedback_irl_ros.core.maxent import policy_for_reward
        from feedback_irl_ros.sim.operator import FeedbackGenerator, true_reward

        self.mdp = gridworld(mdp_size)
        self._generator = FeedbackGenerator(
            self.mdp, true_reward(self.mdp, 7), np.random.default_rng(7), source="stop_stress"
        )
        self._policy = policy_for_reward(self.mdp, np.zeros(self.mdp.n_features))
        self.context = Context()
        rclpy.init(context=self.context, signal_handler_options=SignalHandlerOptions.NO)
        self.node = rclpy.create_node(f"stop_stress_{os.getpid()}", context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self._lock = threading.Lock()
        self._entities: dict[str, list[Any]] = {}
        self._pubs: dict[str, dict[str, Any]] = {}
        self._status: dict[str, dict] = {}
        self._received: dict[str, int] = {}
        self._stop = threading.Event()
        self._threads = [
            threading.Thread(target=self._spin, name="stress-spin", daemon=True),
            threading.Thread(target=self._feed, name="stress-feed", daemon=True),
        ]
        for thread in self._threads:
            thread.start()

    # -- background work
    def _spin(self) -> None:
        while not self._stop.is_set() and self.context.ok():
            try:
                self.executor.spin_once(timeout_sec=0.05)
            except Exception:
                time.sleep(0.01)

    def _feed(self) -> None:
        from std_msgs.msg import String

        batches: dict[str, list[str]] = {k: [] for k in _KINDS}
        while not self._stop.is_set():
            with self._lock:
                pubs = [
                    (kind, pub) for per_ns in self._pubs.values() for kind, pub in per_ns.items()
                ]
            for kind, pub in pubs:
                if not batches[kind]:
                    batches[kind] = self._generator.make(kind, 50)
                with contextlib.suppress(Exception):  # a publisher destroyed meanwhile
                    pub.publish(String(data=batches[kind].pop()))
            time.sleep(0.01)  # about 100 messages per second per kind and learner

    # -- per run
    def watch_learner(self, namespace: str) -> None:
        """Feed ``namespace``'s feedback topics and follow its ``learner_status``."""
        from std_msgs.msg import String

        from feedback_irl_ros.nodes.ros_conversions import FEEDBACK_QOS, LATCHED_QOS

        with self._lock:
            sub = self.node.create_subscription(
                String,
                f"{namespace}/learner_status",
                lambda msg: self._on_status(namespace, msg),
                LATCHED_QOS,
            )
            pubs = {
                k: self.node.create_publisher(String, f"{namespace}/feedback/{k}", FEEDBACK_QOS)
                for k in _KINDS
            }
            self._entities[namespace] = [sub, *pubs.values()]
            self._pubs[namespace] = pubs

    def watch_operator(self, namespace: str) -> None:
        """Listen on ``namespace``'s feedback topics and offer it a latched policy to evaluate."""
        from std_msgs.msg import Float64MultiArray, String

        from feedback_irl_ros.nodes.ros_conversions import (
            FEEDBACK_QOS,
            LATCHED_QOS,
            array_to_multiarray,
        )

        with self._lock:
            self._received[namespace] = 0
            entities = [
                self.node.create_subscription(
                    String,
                    f"{namespace}/feedback/{kind}",
                    lambda msg: self._on_feedback(namespace),
                    FEEDBACK_QOS,
                )
                for kind in _KINDS
            ]
            policy = self.node.create_publisher(
                Float64MultiArray, f"{namespace}/policy", LATCHED_QOS
            )
            policy.publish(array_to_multiarray(self._policy, ("t", "s", "a")))
            self._entities[namespace] = [*entities, policy]

    def busy(self, node: str, namespace: str) -> bool:
        """Whether the node under test is doing what the run needs (see the module docstring)."""
        with self._lock:
            if node == "operator_sim":
                return self._received.get(namespace, 0) > 0
            status = self._status.get(namespace)
        solver = (status or {}).get("solver", {})
        # a slice already came back from the worker (so it is up and solving) and the next one is running
        return bool(
            status
            and status.get("accepted", 0) > 0
            and solver.get("solves", 0) >= 1
            and solver.get("running")
        )

    def forget(self, namespace: str) -> None:
        """Destroy one run's publishers and subscriptions."""
        with self._lock:
            self._pubs.pop(namespace, None)
            self._status.pop(namespace, None)
            self._received.pop(namespace, None)
            entities = self._entities.pop(namespace, [])
        for entity in entities:
            with contextlib.suppress(Exception):
                if hasattr(entity, "publish"):
                    self.node.destroy_publisher(entity)
                else:
                    self.node.destroy_subscription(entity)

    def _on_status(self, namespace: str, msg: Any) -> None:
        with contextlib.suppress(ValueError):
            report = json.loads(msg.data)
            with self._lock:
                if namespace in self._entities:
                    self._status[namespace] = report

    def _on_feedback(self, namespace: str) -> None:
        with self._lock:
            if namespace in self._received:
                self._received[namespace] += 1

    def close(self) -> None:
        """Stop the threads and release the participant."""
        self._stop.set()
        for thread in self._threads:
            thread.join(timeout=5)
        for namespace in list(self._entities):
            self.forget(namespace)
        self.executor.shutdown(timeout_sec=2)
        self.node.destroy_node()
        self.context.try_shutdown()


# ----------------------------------------------------------------------------- one run
def _group_alive(pgid: int) -> bool:
    try:
        os.killpg(pgid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _proc_stat(pid: int) -> tuple[str, int] | None:
    """``(state, parent pid)`` of a process from ``/proc``, or None when it is gone."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = text.rsplit(")", 1)[1].split()  # the command name may hold spaces and parentheses
    return fields[0], int(fields[1])


def children_of(pid: int) -> list[int]:
    """The direct children of ``pid`` (the solver worker, multiprocessing's resource tracker)."""
    found = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            stat = _proc_stat(int(entry.name))
            if stat is not None and stat[1] == pid:
                found.append(int(entry.name))
    return found


def _gone(pid: int) -> bool:
    stat = _proc_stat(pid)
    return stat is None or stat[0] in ("Z", "X")  # a zombie waits only for its reaper


def _wait(predicate: Callable[[], bool], timeout: float, interval: float = 0.02) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(interval)
    return predicate()


def node_command(
    node: str, namespace: str, workdir: Path, index: int, executable: Sequence[str] | None = None
) -> list[str]:
    """The command line of one run's node process."""
    base = list(executable) if executable else [sys.executable, "-m", _MODULE[node]]
    args = ["--ros-args", "-r", f"__ns:={namespace}"]
    if node == "learner":
        params = {
            "store_path": str(workdir / f"feedback_{index}.sqlite3"),
            "solve_period": "0.05",
            "solve_time_budget": "0.3",
            "eps_abs": "0.0",
            "eps_rel": "1e-300",
        }
    else:
        params = {
            "demonstration_rate": "20.0",
            "preference_rate": "200.0",
            "star_rating_rate": "50.0",
            "oracle_rate": "50.0",
        }
    for key, value in params.items():
        args += ["-p", f"{key}:={value}"]
    return base + args


def node_env() -> dict[str, str]:
    """The node's environment: this one, the repository first on ``PYTHONPATH``, crash reports on."""
    env = dict(os.environ)
    paths = [str(REPO)] + [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p]
    env["PYTHONPATH"] = os.pathsep.join(dict.fromkeys(paths))
    env.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    env["PYTHONUNBUFFERED"] = "1"
    env["PYTHONFAULTHANDLER"] = "1"
    env["RCUTILS_COLORIZED_OUTPUT"] = "0"
    return env


def send(pgid: int, mode: str, rng: random.Random) -> None:
    """The signal(s) of ``mode`` to the process group."""
    sig = signal.SIGTERM if mode == "sigterm" else signal.SIGINT
    with contextlib.suppress(ProcessLookupError):
        os.killpg(pgid, sig)
    if mode == "double-sigint":
        time.sleep(rng.uniform(0.0, 0.5))
        with contextlib.suppress(ProcessLookupError):
            os.killpg(pgid, signal.SIGINT)


def run_once(
    harness: Harness,
    node: str,
    mode: str,
    index: int,
    workdir: Path,
    rng: random.Random,
    ready_timeout: float,
    exit_timeout: float,
    executable: Sequence[str] | None = None,
) -> RunResult:
    """Start the node, wait until it is busy, stop it at a random moment and check the stop."""
    result = RunResult(node=node, mode=mode, index=index)
    children: list[int] = []
    namespace = f"/stop_stress_{os.getpid()}_{index}"
    log_path = workdir / f"{node}_{mode}_{index}.log"
    (harness.watch_learner if node == "learner" else harness.watch_operator)(namespace)
    t0 = time.monotonic()
    with open(log_path, "wb") as log:
        proc = subprocess.Popen(
            node_command(node, namespace, workdir, index, executable),
            env=node_env(),
            cwd=str(workdir),
            stdin=subprocess.DEVNULL,
            stdout=log,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )
    try:
        if not _wait(
            lambda: harness.busy(node, namespace) or proc.poll() is not None, ready_timeout
        ):
            result.problems.append(f"not busy within {ready_timeout:.0f} s")
        elif proc.poll() is not None:
            result.problems.append("exited before it was stopped")
        else:
            result.ready_seconds = round(time.monotonic() - t0, 3)
            time.sleep(rng.uniform(0.0, 1.0))  # a random moment of the busy node's life
            children = children_of(proc.pid)
            t_stop = time.monotonic()
            send(proc.pid, mode, rng)
            try:
                result.returncode = proc.wait(timeout=exit_timeout)
                result.stop_seconds = round(time.monotonic() - t_stop, 3)
            except subprocess.TimeoutExpired:
                result.problems.append(f"still running {exit_timeout:.0f} s after the signal")
    finally:
        if proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=10)
            result.returncode = proc.returncode if result.returncode is None else result.returncode
        if not _wait(lambda: not _group_alive(proc.pid), 5.0):
            result.problems.append("processes of its group still alive after it exited")
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGKILL)
        if not _wait(lambda: all(_gone(child) for child in children), 5.0):
            result.problems.append("child processes (solver worker?) still alive after it exited")
            for child in children:
                with contextlib.suppress(ProcessLookupError):
                    os.kill(child, signal.SIGKILL)
        harness.forget(namespace)
    if result.returncode not in (0, None):
        result.problems.append(f"exit status {result.returncode}")
    text = log_path.read_text(encoding="utf-8", errors="replace")
    result.problems += [f"output contains {bad!r}" for bad in BAD_OUTPUT if bad in text]
    if result.clean:
        log_path.unlink()
        with contextlib.suppress(FileNotFoundError):
            for stale in workdir.glob(f"feedback_{index}.sqlite3*"):
                stale.unlink()
    else:
        result.log = str(log_path)
    return result


# ----------------------------------------------------------------------------- command line
def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--node", choices=(*NODES, "both"), default="learner")
    p.add_argument("--mode", choices=(*MODES, "all"), default="all")
    p.add_argument("--count", type=int, default=10, help="runs per node and mode (default 10)")
    p.add_argument(
        "--jobs", type=int, default=1, help="runs in flight at once, each in its own namespace"
    )
    p.add_argument(
        "--seed", type=int, default=None, help="seed of the random moments (default: random)"
    )
    p.add_argument(
        "--ready-timeout", type=float, default=60.0, help="seconds to wait for a busy node"
    )
    p.add_argument(
        "--exit-timeout", type=float, default=20.0, help="seconds a stopped node may take to exit"
    )
    p.add_argument(
        "--workdir",
        type=Path,
        default=None,
        help="stores and logs of failed runs (default: a temporary directory, kept if a run failed)",
    )
    p.add_argument(
        "--executable",
        nargs="+",
        default=None,
        help="command of the node instead of 'python -m <module>' (e.g. an installed learner)",
    )
    p.add_argument("--json", type=Path, default=None, help="write every run's result here")
    p.add_argument("--quiet", action="store_true", help="print only the summary")
    return p


def main(argv: list[str] | None = None) -> int:
    """Run the stress and print one summary line per node and mode; 0 when every run was clean."""
    args = _parser().parse_args(argv)
    if args.count < 1 or args.jobs < 1:
        print("stop_stress: --count and --jobs must be >= 1", file=sys.stderr)
        return 2
    nodes = NODES if args.node == "both" else (args.node,)
    modes = MODES if args.mode == "all" else (args.mode,)
    seed = args.seed if args.seed is not None else random.SystemRandom().randrange(2**31)
    workdir = args.workdir or Path(tempfile.mkdtemp(prefix="stop_stress_"))
    workdir.mkdir(parents=True, exist_ok=True)
    print(
        f"stop_stress: seed {seed}, {args.jobs} job(s), ROS_DOMAIN_ID={os.environ.get('ROS_DOMAIN_ID', '0')}, "
        f"workdir {workdir}",
        flush=True,
    )
    harness = Harness()
    results: list[RunResult] = []
    t0 = time.monotonic()
    try:
        # every run of every node and mode goes to one pool, so that --jobs runs are always in flight
        plan = [(node, mode) for node in nodes for mode in modes for _ in range(args.count)]
        with ThreadPoolExecutor(max_workers=args.jobs) as pool:
            runs = [
                pool.submit(
                    run_once,
                    harness,
                    node,
                    mode,
                    i,
                    workdir,
                    random.Random(f"{seed}/{i}"),
                    args.ready_timeout,
                    args.exit_timeout,
                    args.executable,
                )
                for i, (node, mode) in enumerate(plan)
            ]
            for future in runs:
                result = future.result()
                results.append(result)
                if not args.quiet or not result.clean:
                    print(
                        f"  {result.node} {result.mode} #{result.index}: "
                        + (
                            "clean"
                            if result.clean
                            else "; ".join(result.problems) + f" (log {result.log})"
                        )
                        + f" [exit {result.returncode}, stopped in {result.stop_seconds} s]",
                        flush=True,
                    )
        for node in nodes:
            for mode in modes:
                done = [r for r in results if r.node == node and r.mode == mode]
                stops = sorted(r.stop_seconds for r in done if r.stop_seconds is not None)
                timing = (
                    f", stopped in {stops[len(stops) // 2]:.2f} s median, {stops[-1]:.2f} s max"
                    if stops
                    else ""
                )
                print(
                    f"stop_stress: {node} {mode}: {sum(r.clean for r in done)}/{len(done)} clean{timing}",
                    flush=True,
                )
    finally:
        harness.close()
    failed = [r for r in results if not r.clean]
    print(
        f"stop_stress: {len(results) - len(failed)}/{len(results)} clean in {time.monotonic() - t0:.0f} s",
        flush=True,
    )
    if args.json is not None:
        args.json.write_text(
            json.dumps({"seed": seed, "runs": [asdict(r) for r in results]}, indent=1) + "\n",
            encoding="utf-8",
        )
    if not failed and args.workdir is None:
        shutil.rmtree(workdir, ignore_errors=True)
    return 0 if not failed else 1


if __name__ == "__main__":
    sys.exit(main())
