"""The two-process demo: a learner and a simulated operator on a private ROS domain.

``python -m feedback_irl_ros.nodes.demo`` (or ``python -m feedback_irl_ros demo``)

1. picks a private ``ROS_DOMAIN_ID`` (random in 100..200 unless ``--domain-id``)
   with localhost-only discovery;
2. starts the learner node (durable store and rosbag2 recording in the output
   directory) and the operator simulator as two processes;
3. watches ``learner_status`` and ``operator_sim/evaluation`` from a third
   participant and prints a progress line every few seconds (feedback
   received, solves, misprediction error);
4. after ``--duration`` seconds of learning (counted from the first feedback the learner
   accepts, so that a slow start-up on a loaded machine does not eat them) stops both (SIGINT, then SIGTERM, then
   SIGKILL, each with a deadline) and writes, into ``--out`` (default
   ``out/demo``):

   ``learning_curve.png``
       misprediction error against the number of feedback items, and both against time;
   ``reward_maps.png``
       true and learned reward side by side (gridworlds);
   ``summary.json``
       final figures; plus ``learner.log``, ``operator_sim.log``,
       ``feedback.sqlite3`` (the learner's store), ``bag/`` (the recording) and ``keys/``
       (the operator's signing key and the learner's keyring; the learner requires
       signatures unless ``--unsigned``, docs/signing.md).

Exit status 0 when both processes ran and stopped cleanly and the learner
published weights, 1 otherwise.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..core.solvers import DEFAULT_MODEL, MODELS

__all__ = ["DemoHistory", "main"]

_PACKAGE_ROOT = Path(__file__).resolve().parents[2]
#: Seconds within which both processes must start and the first feedback reach the learner.
START_WITHIN = 90.0


# ----------------------------------------------------------------------------- child processes
class _Child:
    """A child process with a log file and an ordered, bounded stop."""

    def __init__(
        self, name: str, args: Sequence[str], env: dict[str, str], log_path: Path
    ) -> None:
        self.name = name
        self.log_path = log_path
        self._log = open(log_path, "wb")  # noqa: SIM115 (closed in stop())
        self.proc = subprocess.Popen(
            [sys.executable, *args],
            env=env,
            stdin=subprocess.DEVNULL,
            stdout=self._log,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )

    def alive(self) -> bool:
        return self.proc.poll() is None

    def stop(self, sigint_timeout: float = 15.0, sigterm_timeout: float = 5.0) -> tuple[int, str]:
        """SIGINT, SIGTERM, SIGKILL; ``(returncode, how it ended)``."""
        how = "exited by itself"
        if self.proc.poll() is None:
            how = "sigkill"
            for sig, timeout, name in (
                (signal.SIGINT, sigint_timeout, "SIGINT"),
                (signal.SIGTERM, sigterm_timeout, "SIGTERM"),
            ):
                try:
                    os.kill(self.proc.pid, sig)
                except ProcessLookupError:
                    break
                try:
                    self.proc.wait(timeout=timeout)
                    how = f"stopped by {name}"
                    break
                except subprocess.TimeoutExpired:
                    continue
            if self.proc.poll() is None:
                try:
                    os.killpg(self.proc.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
                self.proc.wait(timeout=10)
        self._log.close()
        return int(self.proc.returncode), how


def _child_env(domain_id: int) -> dict[str, str]:
    env = dict(os.environ)
    env["ROS_DOMAIN_ID"] = str(domain_id)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env.pop("ROS_LOCALHOST_ONLY", None)
    env.setdefault("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp")
    env["PYTHONUNBUFFERED"] = "1"
    env["RCUTILS_COLORIZED_OUTPUT"] = "0"
    paths = [str(_PACKAGE_ROOT)] + [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p]
    env["PYTHONPATH"] = os.pathsep.join(dict.fromkeys(paths))
    return env


# ----------------------------------------------------------------------------- monitoring
@dataclass
class DemoHistory:
    """What the monitor saw, for the progress lines and the plots.

    Attributes
    ----------
    status : list of (t, dict)
        Learner status reports with their arrival time (s since the start).
    evaluation : list of (t, dict)
        Operator evaluation reports.
    weights : ndarray or None
        The latest published reward weights.
    """

    status: list = field(default_factory=list)
    evaluation: list = field(default_factory=list)
    weights: np.ndarray | None = None
    lock: threading.Lock = field(default_factory=threading.Lock)

    def latest_status(self) -> dict:
        with self.lock:
            return self.status[-1][1] if self.status else {}

    def latest_evaluation(self) -> dict:
        with self.lock:
            return self.evaluation[-1][1] if self.evaluation else {}


class _Monitor:
    """A third DDS participant that listens to the learner and the operator."""

    def __init__(self, history: DemoHistory, t0: float) -> None:
        import rclpy
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.signals import SignalHandlerOptions
        from std_msgs.msg import Float64MultiArray, String

        from .operator_sim_node import EVALUATION_TOPIC
        from .ros_conversions import EVENT_QOS, LATCHED_QOS, multiarray_to_array

        self._history, self._t0 = history, t0
        self._to_array = multiarray_to_array
        self.context = Context()
        rclpy.init(context=self.context, signal_handler_options=SignalHandlerOptions.NO)
        self.node = rclpy.create_node("demo_monitor", context=self.context)
        self.node.create_subscription(String, "learner_status", self._on_status, LATCHED_QOS)
        self.node.create_subscription(String, EVALUATION_TOPIC, self._on_evaluation, EVENT_QOS)
        self.node.create_subscription(
            Float64MultiArray, "reward_weights", self._on_weights, LATCHED_QOS
        )
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._spin, name="demo-monitor", daemon=True)
        self._thread.start()

    def _spin(self) -> None:
        while not self._stop.is_set() and self.context.ok():
            try:
                self.executor.spin_once(timeout_sec=0.1)
            except Exception:
                time.sleep(0.05)

    def _now(self) -> float:
        return time.monotonic() - self._t0

    def _on_status(self, msg: Any) -> None:
        self._record_report(msg, self._history.status)

    def _on_evaluation(self, msg: Any) -> None:
        self._record_report(msg, self._history.evaluation)

    def _record_report(self, msg: Any, series: list) -> None:
        """Append a JSON report (a ``String`` message) with its time to ``series``; skip one that is not JSON."""
        try:
            report = json.loads(msg.data)
        except ValueError:
            return
        with self._history.lock:
            series.append((self._now(), report))

    def _on_weights(self, msg: Any) -> None:
        try:
            weights, _ = self._to_array(msg)
        except ValueError:
            return
        with self._history.lock:
            self._history.weights = weights

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
        self.executor.shutdown(timeout_sec=2)
        self.node.destroy_node()
        self.context.try_shutdown()


def _progress_line(t: float, history: DemoHistory) -> str:
    st = history.latest_status()
    ev = history.latest_evaluation()
    counts = st.get("counts") or {}
    solver = st.get("solver") or {}
    last = st.get("last_solve") or {}
    error = ev.get("error")
    noise = "".join(
        f", {n['kind'][:4]} error rate {n['error_rate']:.2f}"
        for n in last.get("noise") or []
        if n.get("error_rate") is not None
    )
    return (
        f"[{t:6.1f} s] feedback {st.get('accepted', 0):5d} "
        f"(demo {counts.get('demonstration', 0)}, pref {counts.get('preference', 0)}, "
        f"stars {counts.get('star_rating', 0)}, oracle {counts.get('oracle', 0)}; "
        f"rejected {st.get('rejected', 0)}) | solves {solver.get('solves', 0)} "
        f"(converged {solver.get('converged', 0)}, last {last.get('status', '-').lower()}, "
        f"conflicts {last.get('n_conflicts', 0)}{noise}) | "
        f"misprediction error {'-' if error is None else f'{error:.4f}'}"
    )


# ----------------------------------------------------------------------------- plots
def _plot(out: Path, history: DemoHistory, mdp_spec: str, seed: int) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ..core.gridworld import parse_gridworld_spec
    from ..learner.startup import mdp_from_spec
    from ..sim.operator import true_reward

    written: list[Path] = []
    with history.lock:
        status = list(history.status)
        evaluation = list(history.evaluation)
        weights = None if history.weights is None else history.weights.copy()

    # learning curve: pair every evaluation with the learner's accepted count at that time
    st_t = np.array([t for t, _ in status]) if status else np.zeros(0)
    st_n = np.array([s.get("accepted", 0) for _, s in status]) if status else np.zeros(0)
    ev_t = np.array([t for t, _ in evaluation]) if evaluation else np.zeros(0)
    ev_e = np.array([e.get("error", np.nan) for _, e in evaluation]) if evaluation else np.zeros(0)
    ev_n = (
        np.array(
            [
                st_n[max(0, int(np.searchsorted(st_t, t, side="right")) - 1)] if st_n.size else 0
                for t in ev_t
            ]
        )
        if ev_t.size
        else np.zeros(0)
    )
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4.2))
    if ev_t.size:
        ax1.plot(ev_n, ev_e, ".-", color="tab:red")
    ax1.set_xlabel("feedback items accepted by the learner")
    ax1.set_ylabel("misprediction error")
    ax1.set_title("error vs feedback")
    ax1.grid(alpha=0.3)
    if st_t.size:
        ax2.plot(st_t, st_n, color="tab:blue", label="feedback items")
    ax2.set_xlabel("time [s]")
    ax2.set_ylabel("feedback items", color="tab:blue")
    ax2.grid(alpha=0.3)
    ax3 = ax2.twinx()
    if ev_t.size:
        ax3.plot(ev_t, ev_e, color="tab:red", label="misprediction error")
    ax3.set_ylabel("misprediction error", color="tab:red")
    ax2.set_title("over time")
    fig.suptitle(f"feedback IRL demo on {mdp_spec}")
    fig.tight_layout()
    path = out / "learning_curve.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    written.append(path)

    n = parse_gridworld_spec(mdp_spec)
    if n is not None:
        mdp = mdp_from_spec(mdp_spec)
        truth = true_reward(mdp, seed)
        fig, axes = plt.subplots(1, 2, figsize=(9.5, 4.2))
        panels = [
            ("true reward (hidden from the learner)", truth),
            (
                "learned reward weights",
                weights if weights is not None and weights.size == truth.size else None,
            ),
        ]
        for ax, (title, values) in zip(axes, panels):
            ax.set_title(title)
            ax.set_xticks([])
            ax.set_yticks([])
            if values is None:
                ax.text(
                    0.5, 0.5, "nothing published", ha="center", va="center", transform=ax.transAxes
                )
                continue
            im = ax.imshow(np.asarray(values).reshape(n, n), cmap="viridis")
            fig.colorbar(im, ax=ax, fraction=0.046, pad=0.04)
        fig.suptitle(
            "reward per grid cell (learned weights are identifiable up to shift and scale)"
        )
        fig.tight_layout()
        path = out / "reward_maps.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        written.append(path)
    return written


# ----------------------------------------------------------------------------- main
def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="demo",
        description="Run the learner and a simulated operator for a while, "
        "then plot how the learner did.",
    )
    p.add_argument("--duration", type=float, default=75.0, help="seconds of learning (default 75)")
    p.add_argument(
        "--out", type=Path, default=Path("out/demo"), help="output directory (default out/demo)"
    )
    p.add_argument("--mdp", default="gridworld:8", help="world model (default gridworld:8)")
    p.add_argument(
        "--seed", type=int, default=0, help="seed of the operator's hidden reward (default 0)"
    )
    p.add_argument(
        "--domain-id", type=int, default=None, help="ROS_DOMAIN_ID (default: random in 100..200)"
    )
    p.add_argument(
        "--solve-period", type=float, default=1.0, help="learner solve_period in s (default 1.0)"
    )
    p.add_argument(
        "--solve-time-budget", type=float, default=0.8, help="learner solve_time_budget in s"
    )
    p.add_argument(
        "--rate-scale",
        type=float,
        default=1.0,
        help="multiply the operator's default rates (0.5 demos, 5 preferences, 2 ratings, 1 oracle /s)",
    )
    p.add_argument(
        "--contradiction",
        type=float,
        default=0.05,
        help="fraction of wrong answers (default 0.05)",
    )
    p.add_argument(
        "--model",
        choices=MODELS,
        default=DEFAULT_MODEL,
        help=f"the learner's model (default {DEFAULT_MODEL}); compare both with --contradiction 0.2",
    )
    p.add_argument(
        "--progress-every", type=float, default=5.0, help="seconds between progress lines"
    )
    p.add_argument("--no-record", action="store_true", help="do not record a rosbag2 bag")
    p.add_argument(
        "--unsigned",
        action="store_true",
        help="the operator does not sign and the learner does not require signatures (default: "
        "a fresh key in OUT/keys, require_signed on; docs/signing.md)",
    )
    return p


def main(argv: list[str] | None = None) -> int:
    """Run the demo; see the module docstring.  Returns the exit status."""
    args = _parser().parse_args(argv)
    if args.duration <= 0:
        print("demo: --duration must be > 0", file=sys.stderr)
        return 2
    out: Path = args.out.expanduser()
    out.mkdir(parents=True, exist_ok=True)
    for stale in [out / "bag", *out.glob("bag_*"), *out.glob("feedback.sqlite3*")]:
        if stale.is_dir():
            shutil.rmtree(stale)
        elif stale.exists():
            stale.unlink()
    domain = (
        args.domain_id if args.domain_id is not None else random.SystemRandom().randint(100, 200)
    )
    env = _child_env(domain)
    # the monitor runs in this process: same domain, set before rclpy creates a participant
    for key in ("ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE", "RMW_IMPLEMENTATION"):
        os.environ[key] = env[key]
    os.environ.pop("ROS_LOCALHOST_ONLY", None)

    learner_params = {
        "mdp": args.mdp,
        "model": args.model,
        "store_path": str(out / "feedback.sqlite3"),
        "solve_period": args.solve_period,
        "solve_time_budget": args.solve_time_budget,
    }
    if not args.no_record:
        learner_params["record_path"] = str(out / "bag")
    signing_params: dict[str, Any] = {}
    if not args.unsigned:
        from ..io.signing import keygen

        key_path, keyring_path = keygen("operator_sim", out / "keys", force=True)
        learner_params.update(keyring=str(keyring_path), require_signed=True)
        signing_params["signing_key"] = str(key_path)
    rates = {
        "demonstration_rate": 0.5,
        "preference_rate": 5.0,
        "star_rating_rate": 2.0,
        "oracle_rate": 1.0,
    }
    sim_params = {
        "mdp": args.mdp,
        "seed": args.seed,
        "contradiction_fraction": args.contradiction,
        **{k: v * args.rate_scale for k, v in rates.items()},
        **signing_params,
    }

    def ros_args(params: dict[str, Any]) -> list[str]:
        out_args = ["--ros-args"]
        for key, value in params.items():
            out_args += ["-p", f"{key}:={value}"]
        return out_args

    print(
        f"demo: ROS_DOMAIN_ID={domain} (localhost only), {args.mdp}, {args.model} model, {args.duration:g} s, "
        f"{args.contradiction:g} contradictory answers, "
        f"{'unsigned' if args.unsigned else 'signed (require_signed on)'}, output in {out}",
        flush=True,
    )
    t0 = time.monotonic()
    history = DemoHistory()
    monitor = _Monitor(history, t0)
    learner = _Child(
        "learner",
        ["-m", "feedback_irl_ros.nodes.learner_node", *ros_args(learner_params)],
        env,
        out / "learner.log",
    )
    sim = _Child(
        "operator_sim",
        ["-m", "feedback_irl_ros.nodes.operator_sim_node", *ros_args(sim_params)],
        env,
        out / "operator_sim.log",
    )
    interrupted = False
    try:
        next_line = t0 + args.progress_every
        end: float | None = None  # set when learning starts
        while end is None or time.monotonic() < end:
            if end is None and history.latest_status().get("accepted", 0) > 0:
                end = time.monotonic() + args.duration
            elif end is None and time.monotonic() > t0 + START_WITHIN:
                print(
                    f"demo: no feedback reached the learner within {START_WITHIN:g} s; see the logs",
                    file=sys.stderr,
                    flush=True,
                )
                break
            if not learner.alive() or not sim.alive():
                print("demo: a process exited early; see the logs", file=sys.stderr, flush=True)
                break
            time.sleep(0.2 if end is None else min(0.2, max(0.0, end - time.monotonic())))
            if time.monotonic() >= next_line:
                print(_progress_line(time.monotonic() - t0, history), flush=True)
                next_line += args.progress_every
    except KeyboardInterrupt:
        interrupted = True
        print("demo: interrupted, stopping", flush=True)
    finally:
        # Stopping is bounded (SIGINT, SIGTERM, SIGKILL deadlines): a second Ctrl-C must not interrupt it
        # half-way and leave the children and the monitor's participant behind.
        previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
        try:
            sim_code, sim_how = sim.stop()
            learner_code, learner_how = learner.stop()
            time.sleep(0.2)
            monitor.close()
        finally:
            signal.signal(signal.SIGINT, previous)
    print(_progress_line(time.monotonic() - t0, history), flush=True)
    print(
        f"demo: operator_sim exit {sim_code} ({sim_how}); learner exit {learner_code} ({learner_how})",
        flush=True,
    )

    written = _plot(out, history, args.mdp, args.seed)
    summary: dict[str, Any] = {
        "domain_id": domain,
        "mdp": args.mdp,
        "model": args.model,
        "contradiction": args.contradiction,
        "seed": args.seed,
        "duration": args.duration,
        "signed": not args.unsigned,
        "learner_exit": learner_code,
        "operator_sim_exit": sim_code,
        "final_status": history.latest_status(),
        "final_evaluation": history.latest_evaluation(),
        "first_error": history.evaluation[0][1].get("error") if history.evaluation else None,
        "plots": [p.name for p in written],
    }
    bag_dir = out / "bag"
    if bag_dir.is_dir():
        try:
            import warnings

            from ..io.bag import BagReader

            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                reader = BagReader(bag_dir)
            summary["bag"] = {
                "path": str(bag_dir),
                "messages": reader.message_count,
                "per_topic": reader.message_counts,
                "complete": reader.complete,
            }
            print(f"demo: recorded {reader.message_count} messages in {bag_dir}", flush=True)
        except Exception as exc:
            summary["bag"] = {"path": str(bag_dir), "error": str(exc)}
    (out / "summary.json").write_text(
        json.dumps(summary, indent=2, default=str) + "\n", encoding="utf-8"
    )
    for path in written:
        print(f"demo: wrote {path}", flush=True)
    ok = not interrupted and learner_code == 0 and sim_code == 0 and history.weights is not None
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
