"""Shared helpers of the paper benchmarks (``paper_fig1``, ``paper_fig2``, ``noisy_operator``).

* :func:`make_world` builds one seed's experiment: the paper's gridworld, a true
  reward uniform in ``[0, 100]`` per state, and two expert demonstrations sampled
  from the true max-ent policy.  Every feedback stream of a seed gets its own
  random generator (:func:`stream_rng`), so runs of different feedback kinds
  share the world and the demonstrations but not their samples.
* :func:`star_edges` fixes a star scale (9 bin edges for 1..10 stars) once per
  seed from a large sample of uniform-policy returns, so that ratings stay
  consistent across iterations and the counts per rating are about equal.
* :func:`band` summarises seeds as mean and 2-sigma band.
* :class:`ResultFile` writes results as JSON after every finished unit of work
  (atomic replace), so long runs can be resumed with ``--resume``; :func:`run_seeds`
  runs, stores and summarises one record a seed with it.
* :func:`paper_settings` / :func:`solver_config`: the paper's solver settings per
  model and how a results file records them.
* :func:`save_figure` and :func:`run_and_report`: the end of a ``plot`` and of a ``main``.

Also shared by the store and bag benchmarks: :func:`preference_payload`; and by the
node benchmarks (``bench_node``, ``bench_lifelong``):
:class:`Watcher`, an in-process DDS participant (rclpy is imported only when one is made).
"""

from __future__ import annotations

import json
import os
import platform
import random
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from feedback_irl_ros.core import (  # noqa: E402
    FeedbackSet,
    SolverSettings,
    gridworld,
    policy_for_reward,
)
from feedback_irl_ros.core.mdp import MDP  # noqa: E402
from feedback_irl_ros.core.metrics import misprediction_error  # noqa: E402
from feedback_irl_ros.sim.feedback_items import SyntheticOperator  # noqa: E402
from feedback_irl_ros.sim.labeller import HiddenRewardLabeller  # noqa: E402

FIGURES = REPO / "benchmarks" / "figures"
RESULTS = REPO / "benchmarks" / "results"

#: Stream tags for :func:`stream_rng` (one independent generator per purpose).
STREAMS = {
    "world": 0,
    "oracle": 1,
    "preference": 2,
    "star_rating": 3,
    "edges": 4,
    "noise": 5,
    "mixed": 6,
}


def stream_rng(seed: int, stream: str) -> np.random.Generator:
    """An independent generator for one purpose of one seed."""
    return np.random.default_rng([int(seed), STREAMS[stream]])


@dataclass
class World:
    """One seed's experiment: MDP, hidden reward, demonstrations."""

    seed: int
    n: int
    mdp: MDP
    true_theta: np.ndarray
    demonstrations: list

    def operator(self, stream: str) -> SyntheticOperator:
        """A synthetic operator with its own random stream."""
        return SyntheticOperator(self.mdp, self.true_theta, stream_rng(self.seed, stream))

    def feedback(self) -> FeedbackSet:
        """A fresh feedback set holding only the demonstrations."""
        fb = FeedbackSet(self.mdp.n_features)
        fb.extend(self.demonstrations)
        return fb


def make_world(n: int, seed: int, n_demonstrations: int = 2) -> World:
    """The paper's setup (section IV) for one seed."""
    mdp = gridworld(n)
    rng = stream_rng(seed, "world")
    true_theta = rng.uniform(0.0, 100.0, size=mdp.n_states)
    op = SyntheticOperator(mdp, true_theta, rng)
    demos = op.demonstrations(n_demonstrations, policy_for_reward(mdp, true_theta))
    return World(seed=seed, n=n, mdp=mdp, true_theta=true_theta, demonstrations=demos)


def star_edges(world: World, n_samples: int = 20000, max_stars: int = 10) -> np.ndarray:
    """Fixed star-rating bin edges: quantiles of ``n_samples`` uniform-policy returns."""
    labeller = HiddenRewardLabeller(world.mdp, world.true_theta)
    trajs = labeller.segments(n_samples, stream_rng(world.seed, "edges"))
    return labeller.scale(trajs, max_stars).edges


def reward_correlation(theta: np.ndarray, true_theta: np.ndarray) -> float:
    """Pearson correlation of learned and true per-state reward (0 for a constant theta)."""
    if np.std(theta) == 0:
        return 0.0
    return float(np.corrcoef(theta, true_theta)[0, 1])


def rescaled_error(world, theta: np.ndarray) -> float:
    """Misprediction error after scaling ``theta`` to the true reward's standard deviation.

    Preferences and star ratings are invariant to the reward's scale, which for a
    max-ent policy is its temperature; this diagnostic shows how much of the error
    is scale (it uses the true reward's spread, so it is not a learnable quantity).
    """
    sd = float(np.std(theta))
    scaled = theta * (float(np.std(world.true_theta)) / sd) if sd > 0 else theta
    return misprediction_error(world.mdp, scaled, world.true_theta)


def multipliers_of(result: Any) -> dict:
    """A result's multipliers per block (the constraints model's; none under the likelihood model)."""
    return result.multipliers if result.model == "constraints" else {}


def count_nonzero(multipliers: dict, tol: float = 1e-10) -> dict:
    """Non-zero multipliers per block, and the total."""
    out = {b: int((np.abs(np.asarray(v)) > tol).sum()) for b, v in multipliers.items()}
    out["total"] = int(sum(out.values()))
    return out


def band(values: np.ndarray, axis: int = 0) -> dict:
    """Mean, standard deviation (ddof=1) and the 2-sigma band over ``axis``."""
    v = np.asarray(values, dtype=float)
    mean = v.mean(axis=axis)
    std = v.std(axis=axis, ddof=1) if v.shape[axis] > 1 else np.zeros_like(mean)
    return {
        "mean": mean.tolist(),
        "std": std.tolist(),
        "lo": (mean - 2 * std).tolist(),
        "hi": (mean + 2 * std).tolist(),
    }


def environment() -> dict:
    """Where and when the numbers were measured."""
    try:
        load = os.getloadavg()
    except OSError:
        load = (float("nan"),) * 3
    return {
        "python": platform.python_version(),
        "numpy": np.__version__,
        "machine": platform.machine(),
        "cpus": os.cpu_count(),
        "loadavg": [round(x, 2) for x in load],
        "date": time.strftime("%Y-%m-%d %H:%M:%S"),
        **git_revision(),
    }


def git_revision() -> dict:
    """The commit measured and whether the numerical core differs from it (read-only git calls)."""
    import subprocess

    try:
        head = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"],
            cwd=REPO,
            capture_output=True,
            text=True,
            timeout=10,
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--", "feedback_irl_ros/core"],
            cwd=REPO,
            capture_output=True,
            text=True,
            timeout=10,
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return {"commit": None, "core_modified": None}
    return {"commit": head or None, "core_modified": bool(dirty)}


def to_jsonable(obj: Any) -> Any:
    """Numpy scalars/arrays to plain Python, recursively."""
    if isinstance(obj, dict):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return to_jsonable(obj.tolist())
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, float) and not np.isfinite(obj):
        return None if np.isnan(obj) else (1e308 if obj > 0 else -1e308)
    return obj


def _round(obj: Any, digits: int = 6) -> Any:
    if isinstance(obj, dict):
        return {k: _round(v, digits) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_round(v, digits) for v in obj]
    if isinstance(obj, float):
        return float(f"{obj:.{digits}g}")
    return obj


def dump_json(doc: Any) -> str:
    """Compact JSON (floats to 6 significant digits, one top-level key per line) for commit-sized files."""
    doc = _round(to_jsonable(doc))
    if not isinstance(doc, dict):
        return json.dumps(doc, separators=(",", ":"))
    body = ",\n".join(
        f"{json.dumps(k)}:{json.dumps(v, separators=(',', ':'))}" for k, v in doc.items()
    )
    return "{\n" + body + "\n}\n"


class ResultFile:
    """Incrementally written JSON results (atomic replace after every unit).

    ``config`` identifies the run; with ``resume=True`` an existing file with the
    same config, measured at the same commit with an unmodified numerical core,
    is reloaded and its finished ``units`` are reused (never mixing solver versions).
    """

    def __init__(self, path: Path | None, config: dict, resume: bool = False) -> None:
        self.path = path
        self.config = to_jsonable(config)
        self.units: dict[str, Any] = {}
        self.env: dict = environment()  # at start: the code that runs is the code imported now
        if path is not None and resume and path.exists():
            try:
                old = json.loads(path.read_text())
            except (OSError, ValueError):
                old = None
            env = (old or {}).get("environment", {})
            same_code = (
                env.get("commit") == self.env.get("commit")
                and self.env.get("commit") is not None
                and not env.get("core_modified")
                and not self.env.get("core_modified")
            )
            if old and old.get("config") == self.config and same_code:
                self.units = old.get("units", {})

    def has(self, key: str) -> bool:
        return key in self.units

    def get(self, key: str) -> Any:
        return self.units[key]

    def put(self, key: str, value: Any, summary: dict | None = None) -> None:
        self.units[key] = to_jsonable(value)
        self.write(summary)

    def write(self, summary: dict | None = None) -> None:
        if self.path is None:
            return
        self.path.parent.mkdir(parents=True, exist_ok=True)
        doc = {"config": self.config, "environment": self.env, "units": self.units}
        if summary is not None:
            doc["summary"] = to_jsonable(summary)
        tmp = self.path.with_suffix(self.path.suffix + ".tmp")
        tmp.write_text(dump_json(doc))
        os.replace(tmp, self.path)


def matplotlib_pyplot():
    """``matplotlib.pyplot`` on the Agg backend."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def print_table(headers: list[str], rows: list[list[Any]]) -> str:
    """Print (and return) a GitHub-markdown table."""

    def fmt(x: Any) -> str:
        if isinstance(x, float):
            return f"{x:.4g}"
        return str(x)

    cells = [[fmt(c) for c in r] for r in rows]
    widths = [
        max(len(h), *(len(r[i]) for r in cells)) if cells else len(h)
        for i, h in enumerate(headers)
    ]
    lines = [
        "| " + " | ".join(h.ljust(w) for h, w in zip(headers, widths)) + " |",
        "|" + "|".join("-" * (w + 2) for w in widths) + "|",
    ]
    lines += ["| " + " | ".join(c.ljust(w) for c, w in zip(r, widths)) + " |" for r in cells]
    text = "\n".join(lines)
    print(text)
    return text


def mode_with(quick: bool, quick_mode: dict, full_mode: dict, **overrides: Any) -> dict:
    """A copy of the quick or the full mode, with the ``overrides`` that are not None
    (lists and tuples copied into lists)."""
    mode = dict(quick_mode if quick else full_mode)
    for key, value in overrides.items():
        if value is not None:
            mode[key] = list(value) if isinstance(value, list | tuple) else value
    return mode


def preference_payload(i: int, rng: random.Random, steps: int = 20) -> str:
    """A 20-step preference message as the operator tools send it (~400 bytes);
    the payload of the store and bag benchmarks."""

    def segment() -> dict:
        return {
            "states": [rng.randrange(400) for _ in range(steps)],
            "actions": [rng.randrange(5) for _ in range(steps)],
        }

    msg = {
        "kind": "preference",
        "id": f"pref-{i:09d}",
        "preferred": segment(),
        "rejected": segment(),
        "operator": "operator-1",
        "stamp": 1_760_000_000.0 + i * 0.25,
    }
    return json.dumps(msg, separators=(",", ":"))


def paper_settings(model: str) -> SolverSettings:
    """The solver settings of the paper experiments: the paper's l2 for the constraints model,
    the model's defaults otherwise."""
    return (
        SolverSettings(model="constraints", l2=0.01)
        if model == "constraints"
        else SolverSettings(model=model)
    )


def solver_config(model: str) -> dict:
    """How a results file's config records :func:`paper_settings` (no multiplier cap)."""
    s = paper_settings(model)
    return {
        "model": model,
        "l2": s.l2,
        "multiplier_cap": None,
        "eps_abs": s.eps_abs,
        "eps_rel": s.eps_rel,
    }


def run_seeds(
    config: dict,
    seeds: list[int],
    run_seed: Callable[..., dict],
    summarize: Callable[[dict], dict],
    out: Path | None,
    resume: bool,
    is_done: Callable[[dict], bool] = lambda rec: True,
) -> dict:
    """One record a seed, stored in ``out`` (a :class:`ResultFile`) after each, then summarised.

    ``run_seed(seed, on_partial)`` returns the seed's record; it may hand an unfinished
    record to ``on_partial(record)`` to have it stored (and summarised) on the way.
    With ``resume``, a stored record that ``is_done`` is reused instead of run again.
    Returns ``{"config", "summary", "runs"}``.
    """
    store = ResultFile(out, config, resume=resume)
    runs: dict = {}
    for seed in seeds:
        key = str(seed)
        if store.has(key) and is_done(store.get(key)):
            runs[key] = store.get(key)
            continue

        def on_partial(rec: dict, key: str = key) -> None:
            runs[key] = rec
            store.put(key, rec, summarize(runs))

        runs[key] = run_seed(seed, on_partial)
        store.put(key, runs[key], summarize(runs))
    summary = summarize(runs)
    store.write(summary)
    return {"config": config, "summary": summary, "runs": runs}


def save_figure(fig: Any, figdir: Path, prefix: str) -> Path:
    """Lay out ``fig``, write it to ``<figdir>/<prefix>.png`` and close it."""
    fig.tight_layout()
    p = figdir / f"{prefix}.png"
    fig.savefig(p)
    matplotlib_pyplot().close(fig)
    return p


def run_and_report(
    run: Callable[..., dict],
    table: Callable[[dict], Any],
    plot: Callable[..., Path],
    args: Any,
    name: str,
    options: dict,
) -> int:
    """A benchmark's ``main`` after its arguments: run (printing progress), table, figure.

    ``args`` are the parsed ``--quick``, ``--out`` (default ``results/<name>.json``),
    ``--figures`` and ``--resume``; ``options`` the script's own keywords of ``run``.
    """
    out = args.out or RESULTS / f"{name}.json"
    t0 = time.perf_counter()
    result = run(
        quick=args.quick,
        out=out,
        resume=args.resume,
        progress=lambda m: print(m, flush=True),
        **options,
    )
    table(result)
    p = plot(result, args.figures, prefix=name)
    print(f"wrote {out} and {p} in {time.perf_counter() - t0:.1f}s")
    return 0


class Watcher:
    """An in-process DDS participant: learner_status and reward_weights arrivals, and a preference publisher.

    ``status`` holds ``(arrival time, parsed status)`` and ``weights`` the arrival
    times of reward_weights; read them under ``lock``.
    """

    def __init__(self, namespace: str, node_name: str) -> None:
        import rclpy
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.signals import SignalHandlerOptions
        from std_msgs.msg import Float64MultiArray, String

        from feedback_irl_ros.nodes.ros_conversions import FEEDBACK_QOS, LATCHED_QOS

        self.status: list[tuple[float, dict]] = []
        self.weights: list[float] = []
        self.lock = threading.Lock()
        self.context = Context()
        rclpy.init(context=self.context, signal_handler_options=SignalHandlerOptions.NO)
        self.node = rclpy.create_node(node_name, context=self.context)
        self.node.create_subscription(
            String, f"{namespace}/learner_status", self._on_status, LATCHED_QOS
        )
        self.node.create_subscription(
            Float64MultiArray, f"{namespace}/reward_weights", self._on_weights, LATCHED_QOS
        )
        self.pref_pub = self.node.create_publisher(
            String, f"{namespace}/feedback/preference", FEEDBACK_QOS
        )
        self.String = String
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._spin, daemon=True)
        self._thread.start()

    def _spin(self) -> None:
        while not self._stop.is_set() and self.context.ok():
            self.executor.spin_once(timeout_sec=0.02)

    def _on_status(self, msg: Any) -> None:
        with self.lock:
            self.status.append((time.monotonic(), json.loads(msg.data)))

    def _on_weights(self, _msg: Any) -> None:
        with self.lock:
            self.weights.append(time.monotonic())

    def latest(self) -> dict:
        with self.lock:
            return self.status[-1][1] if self.status else {}

    def _timed_out(self, timeout: float, what: str) -> TimeoutError:
        return TimeoutError(
            f"timed out after {timeout:.0f} s waiting for {what}; last status: "
            f"{json.dumps(self.latest())[:600]}"
        )

    def wait_latest(self, predicate, timeout: float, what: str) -> dict:
        """The latest status once it satisfies ``predicate`` (it may have arrived before the call)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            st = self.latest()
            if st and predicate(st):
                return st
            time.sleep(0.02)
        raise self._timed_out(timeout, what)

    def wait_fresh(self, predicate, timeout: float, what: str) -> tuple[float, dict]:
        """The arrival time and content of the first status (from now on) that satisfies ``predicate``."""
        deadline = time.monotonic() + timeout
        seen = 0
        while time.monotonic() < deadline:
            with self.lock:
                fresh = self.status[seen:]
                seen = len(self.status)
            for t, st in fresh:
                if predicate(st):
                    return t, st
            time.sleep(0.01)
        raise self._timed_out(timeout, what)

    def publish_preference(self, text: str) -> None:
        self.pref_pub.publish(self.String(data=text))

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
        self.executor.shutdown(timeout_sec=2)
        self.node.destroy_node()
        self.context.try_shutdown()
