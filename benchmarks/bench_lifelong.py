#!/usr/bin/env python3
"""Lifelong learning through DDS: +1 item -> new weights, restart and memory, against the stored items.

For every mix and size (default 10,000 / 100,000 / 1,000,000 stored items on the
20x20 gridworld, consistent with one hidden reward; mixes in :data:`MIXES`:
``demos`` 20 expert demonstrations and preferences, ``preferences`` preferences
only, ``ratings`` preferences and 10% star ratings, ``all`` the four kinds with
10% ratings, 1% oracle values and 0.01% demonstrations), a feedback store is
built with the project's own API -- the messages
come from :class:`~feedback_irl_ros.sim.operator.FeedbackGenerator` and go through
:meth:`LearnerCore.ingest` into a :class:`FeedbackStore`, as the node ingests them --
and solved to convergence with the node's default settings, which leaves the
solver checkpoint a running node would have left.  Stores are cached in
``--store-dir`` (a copy is used per run, since runs append to it).

Then the learner node runs as its own process with default settings
(``solve_period`` 1 s, ``solve_time_budget`` 0.5 s, ``multiplier_cap`` 10,
solver worker process) on a copy of the store, and this script, a DDS
participant of its own, measures:

restart
    seconds from starting the process to the first ``reward_weights`` message
    (the checkpointed weights), and to the first ``learner_status`` whose last
    solve CONVERGED over every stored item;
restart without a checkpoint (``--no-checkpoint``)
    the same on a copy of the store whose checkpoint was deleted (a store written
    by another learner): the first weights then come from a cold solve;
+1 item -> new weights
    ``--trials`` times: one new consistent preference at a random phase of the
    solver timer; the latency is the time until the ``reward_weights`` that
    include it arrive (the first status with ``published.feedback_items``
    covering it), with the set-up and iteration seconds of that slice;
memory
    resident memory of the learner process and its children (the solver worker),
    sampled every 0.1 s: the peak of their sum, and each process's own peak
    (``VmHWM``).

Usage::

    python benchmarks/bench_lifelong.py                      # ~1 h the first time (building the 1M store), then ~10 min
    python benchmarks/bench_lifelong.py --sizes 10000 100000 --trials 10
    python benchmarks/bench_lifelong.py --quick               # 2,000 / 20,000 items, 4 trials
    python benchmarks/bench_lifelong.py --mix all ratings --model likelihood constraints --no-checkpoint
    python benchmarks/bench_lifelong.py --json benchmarks/results/lifelong.json --plot benchmarks/figures/lifelong.png
"""

from __future__ import annotations

import argparse
import json
import os
import random
import shutil
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

DOMAIN = int(os.environ.get("ROS_DOMAIN_ID") or random.SystemRandom().randint(100, 200))
os.environ.update(
    {
        "ROS_DOMAIN_ID": str(DOMAIN),
        "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST",
        "RMW_IMPLEMENTATION": os.environ.get("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp"),
    }
)
os.environ.pop("ROS_LOCALHOST_ONLY", None)

import numpy as np  # noqa: E402
from _common import Watcher  # noqa: E402

from feedback_irl_ros.core import gridworld  # noqa: E402
from feedback_irl_ros.io.store import FeedbackStore, MDPSignature  # noqa: E402
from feedback_irl_ros.learner import MAX_BATCH, LearnerConfig, LearnerCore  # noqa: E402
from feedback_irl_ros.nodes.demo import _Child, _child_env  # noqa: E402
from feedback_irl_ros.sim.operator import FeedbackGenerator, true_reward  # noqa: E402

GRID = 20
N_DEMONSTRATIONS = 20
SEED = 0
#: The node's default solver settings (its parameter defaults; SolverSettings' own eps are tighter).
#: ``l2 = -1``: the model's own default, as the node's parameter.
NODE_SETTINGS = dict(l2=-1.0, rho=30.0, multiplier_cap=10.0, eps_abs=1e-4, eps_rel=1e-4)
MODELS = ("likelihood", "constraints")
#: Store mixes: each kind's share of the items (preferences take the rest); ``demos`` is a number of
#: demonstrations, not a share.  At least one demonstration where a share asks for some.
MIXES: dict[str, dict[str, float]] = {
    "demos": {"demonstration": N_DEMONSTRATIONS},
    "preferences": {},
    "ratings": {"star_rating": 0.10},
    "all": {"star_rating": 0.10, "oracle": 0.01, "demonstration": 0.0001},
}
#: Items per ingestion round of a mixed store (each round holds every kind in its share).
ROUND = 20_000


def store_name(n_items: int, model: str, mix: str = "demos") -> str:
    """The cached store's file name (the first stores, constraints and ``demos``, keep their names)."""
    suffix = "" if model == "constraints" else f"_{model}"
    tag = "" if mix == "demos" else f"_{mix}"
    return f"lifelong_{GRID}x{GRID}_{n_items}{tag}{suffix}.sqlite3"


def mix_counts(n_items: int, mix: str) -> dict[str, int]:
    """How many items of each kind a store of ``n_items`` in ``mix`` holds."""
    shares = MIXES[mix]
    counts = {}
    for kind, share in shares.items():
        if kind == "demonstration" and mix == "demos":
            counts[kind] = int(share)
        else:
            counts[kind] = max(1, round(share * n_items))
    counts["preference"] = n_items - sum(counts.values())
    return counts


# ----------------------------------------------------------------------------- stores
def build_store(
    path: Path, n_items: int, seed: int = SEED, model: str = "constraints", mix: str = "demos"
) -> dict[str, Any]:
    """A store of ``n_items`` items in ``mix`` (:data:`MIXES`), solved to convergence.

    Cached: a store whose sidecar ``.json`` matches is reused.  The items do not depend on
    the model: a model's store starts as a copy of another model's cached store of the same
    items, when there is one, and only its solve (the checkpoint) is redone.
    """
    info_path = path.with_suffix(".json")

    def cached(p: Path) -> dict[str, Any] | None:
        info_p = p.with_suffix(".json")
        if not (p.exists() and info_p.exists()):
            return None
        info = json.loads(info_p.read_text())
        ok = (
            info.get("items") == n_items
            and info.get("seed") == seed
            and info.get("mix", "demos") == mix
            and info.get("converged")
        )
        return info if ok else None

    info = cached(path)
    if info is not None and info.get("model", "constraints") == model:
        return info
    for p in (path, info_path, Path(f"{path}-wal"), Path(f"{path}-shm")):
        p.unlink(missing_ok=True)
    mdp = gridworld(GRID)
    settings = dict(NODE_SETTINGS, model=model)
    config = LearnerConfig(
        settings=LearnerConfig.solver_settings(**settings), solve_time_budget=120.0
    )
    others = [path.with_name(store_name(n_items, m, mix)) for m in MODELS if m != model]
    source = next((p for p in others if cached(p) is not None), None)
    t0 = time.perf_counter()
    if source is not None:
        print(f"  items copied from {source}", flush=True)
        shutil.copyfile(source, path)
        store = FeedbackStore(path, MDPSignature.from_mdp(mdp), synchronous="OFF")
        core = LearnerCore(mdp, config, store=store, mdp_spec=f"gridworld:{GRID}")
        core.reload()
    else:
        gen = FeedbackGenerator(
            mdp, true_reward(mdp, seed), np.random.default_rng(seed), source="stored"
        )
        store = FeedbackStore(path, MDPSignature.from_mdp(mdp), synchronous="OFF")
        core = LearnerCore(mdp, config, store=store, mdp_spec=f"gridworld:{GRID}")
        core.reload()
        # in rounds that each hold every kind in its share, as a store fills over a working life
        left = mix_counts(n_items, mix)
        rounds = max(1, -(-n_items // ROUND))
        for r in range(rounds, 0, -1):
            for kind in ("demonstration", "star_rating", "oracle", "preference"):
                take = -(-left.get(kind, 0) // r)  # an even share of what is left
                left[kind] = left.get(kind, 0) - take
                while take > 0:
                    texts = gen.make(kind, min(MAX_BATCH, take))
                    report = core.ingest(kind, [(t, time.time_ns()) for t in texts])
                    assert report.accepted == len(texts), report
                    take -= len(texts)
    ingest_s = time.perf_counter() - t0
    print(
        f"  built {n_items:,} items in {ingest_s:.0f} s; solving them to convergence", flush=True
    )
    t0 = time.perf_counter()
    slices = 0
    while True:
        out = core.solve_step(force=True)
        slices += 1
        assert out is not None and out.error is None, out and out.summary
        if out.converged:
            break
    solve_s = time.perf_counter() - t0
    last = core.status()["last_solve"]
    core.close()
    info = {
        "items": n_items,
        "seed": seed,
        "grid": GRID,
        "mix": mix,
        "counts": mix_counts(n_items, mix),
        "ingest_seconds": round(ingest_s, 1),
        "converge_seconds": round(solve_s, 1),
        "converge_slices": slices,
        "converge_iterations": last["total_iterations"],
        "converged": True,
        "model": model,
        "settings": settings,
    }
    info_path.write_text(json.dumps(info, indent=2) + "\n")
    return info


# ----------------------------------------------------------------------------- DDS side
class MemorySampler:
    """Resident memory of a process and its descendants, sampled in a thread from /proc."""

    def __init__(self, pid: int, period: float = 0.1) -> None:
        self.pid = pid
        self.period = period
        self.peak_sum = 0
        self.peak_hwm: dict[int, int] = {}
        self.names: dict[int, str] = {}
        self.samples: list[tuple[float, int]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    @staticmethod
    def _status(pid: int) -> dict[str, str]:
        out = {}
        try:
            with open(f"/proc/{pid}/status") as fh:
                for line in fh:
                    key, _, value = line.partition(":")
                    out[key] = value.strip()
        except OSError:
            pass
        return out

    def _tree(self) -> list[int]:
        children: dict[int, list[int]] = {}
        for entry in os.listdir("/proc"):
            if entry.isdigit():
                try:
                    with open(f"/proc/{entry}/stat") as fh:
                        ppid = int(fh.read().rsplit(")", 1)[1].split()[1])
                except (OSError, ValueError, IndexError):
                    continue
                children.setdefault(ppid, []).append(int(entry))
        out, todo = [], [self.pid]
        while todo:
            pid = todo.pop()
            out.append(pid)
            todo += children.get(pid, [])
        return out

    def _run(self) -> None:
        while not self._stop.is_set():
            total = 0
            for pid in self._tree():
                st = self._status(pid)
                if not st:
                    continue
                rss = int(st.get("VmRSS", "0 kB").split()[0]) * 1024
                hwm = int(st.get("VmHWM", "0 kB").split()[0]) * 1024
                total += rss
                self.peak_hwm[pid] = max(self.peak_hwm.get(pid, 0), hwm)
                self.names[pid] = st.get("Name", "?")
            self.peak_sum = max(self.peak_sum, total)
            self.samples.append((time.monotonic(), total))
            self._stop.wait(self.period)

    def stop(self) -> dict[str, Any]:
        self._stop.set()
        self._thread.join(timeout=5)
        return {
            "peak_sum_mb": round(self.peak_sum / 1e6, 1),
            "peak_per_process_mb": {
                f"{self.names.get(p, '?')}[{p}]": round(v / 1e6, 1)
                for p, v in self.peak_hwm.items()
            },
            "sum_of_process_peaks_mb": round(sum(self.peak_hwm.values()) / 1e6, 1),
        }


def run_node(
    store: Path,
    n_items: int,
    trials: int,
    tmp: Path,
    seed: int = SEED,
    timeout: float = 120.0,
    model: str = "likelihood",
    mix: str = "demos",
    checkpoint: bool = True,
) -> dict[str, Any]:
    """Restart the learner on ``store`` and measure restart, +1 latency and memory (``None``: not within
    ``timeout`` seconds)."""
    ns = "/lifelong"
    mdp = gridworld(GRID)
    gen = FeedbackGenerator(
        mdp, true_reward(mdp, seed), np.random.default_rng(seed + 1000), source="trial"
    )
    extra = gen.preferences(trials)
    watcher = Watcher(ns, "lifelong_watcher")
    t_start = time.monotonic()
    node = _Child(
        "learner",
        [
            "-m",
            "feedback_irl_ros.nodes.learner_node",
            "--ros-args",
            "-r",
            f"__ns:={ns}",
            "-p",
            f"mdp:=gridworld:{GRID}",
            "-p",
            f"store_path:={store}",
            "-p",
            f"model:={model}",
        ],
        _child_env(DOMAIN),
        tmp / f"learner_{n_items}.log",
    )
    memory = MemorySampler(node.proc.pid)
    out: dict[str, Any] = {
        "items": n_items,
        "model": model,
        "mix": mix,
        "checkpoint": checkpoint,
    }
    try:
        deadline = time.monotonic() + timeout
        while not watcher.weights and time.monotonic() < deadline:
            if not node.alive():
                raise RuntimeError(f"learner exited: {node.log_path.read_text()[-2000:]}")
            time.sleep(0.01)
        if not watcher.weights:
            raise TimeoutError(f"no weights within {timeout:.0f} s")
        out["restart_first_weights_s"] = round(watcher.weights[0] - t_start, 2)
        try:
            t_conv, st = watcher.wait_fresh(
                lambda s: (
                    (s.get("last_solve") or {}).get("status") == "CONVERGED"
                    and s["last_solve"]["feedback_items"] == n_items
                ),
                timeout,
                "the first converged solve",
            )
            out["restart_first_converged_s"] = round(t_conv - t_start, 2)
        except TimeoutError:
            st = watcher.latest()
            out["restart_first_converged_s"] = None  # not within the timeout
        out["restart_reload_s"] = (st.get("store") or {}).get("reload_seconds")
        out["restart_checkpoint"] = (st.get("store") or {}).get("checkpoint")
        out["first_solve"] = {
            k: (st.get("last_solve") or {}).get(k)
            for k in (
                "status",
                "seconds",
                "setup_seconds",
                "iteration_seconds",
                "slice_seconds",
                "iterations",
                "warm_source",
            )
        }
        deadline = time.monotonic() + 20
        while watcher.pref_pub.get_subscription_count() == 0 and time.monotonic() < deadline:
            time.sleep(0.05)
        rng = random.Random(0)
        latencies, slices = [], []
        n = n_items
        for text in extra:
            time.sleep(rng.uniform(0.3, 1.3))  # a random phase of the 1 s solver timer
            with watcher.lock:
                n_weights = len(watcher.weights)
            t_pub = time.monotonic()
            watcher.publish_preference(text)
            n += 1
            try:
                _, st = watcher.wait_fresh(
                    lambda s, n=n: s["published"]["feedback_items"] >= n,
                    timeout,
                    "the new weights",
                )
            except TimeoutError:
                latencies.append(None)  # never within the timeout: no more trials
                slices.append({"status": "no new weights", "seconds_waited": timeout})
                break
            with watcher.lock:
                arrivals = watcher.weights[n_weights:]
            latencies.append((arrivals[-1] if arrivals else time.monotonic()) - t_pub)
            last = st.get("last_solve") or {}
            slices.append(
                {
                    k: last.get(k)
                    for k in (
                        "status",
                        "iterations",
                        "seconds",
                        "setup_seconds",
                        "iteration_seconds",
                        "slice_seconds",
                        "appended_rows",
                        "continued_iteration",
                    )
                }
            )
        out["latency_s"] = [None if x is None else round(x, 3) for x in latencies]
        done = [x for x in latencies if x is not None]
        out["latency_median_s"] = (
            round(statistics.median(done), 3) if done and len(done) == len(latencies) else None
        )
        out["latency_max_s"] = (
            round(max(done), 3) if done and len(done) == len(latencies) else None
        )
        out["slices"] = slices
        final = watcher.latest()
        out["lag_at_end"] = final.get("lag")
        out["solves"] = (final.get("solver") or {}).get("solves")
    finally:
        out["exit"] = node.stop(sigint_timeout=30)
        out["memory"] = memory.stop()
        watcher.close()
    return out


# ----------------------------------------------------------------------------- report
def summary_rows(runs: list[dict]) -> list[str]:
    rows = [
        "| mix | model | stored items | +1 item -> new weights, median / max | set-up / iterations "
        "per slice (median of the trials' slices) | restart: first weights / first converged solve | "
        "peak memory, learner + worker (sum of per-process peaks) |",
        "|---|---|---|---|---|---|---|",
    ]

    def sec(x: float | None, digits: int = 2) -> str:
        return "never" if x is None else f"{x:.{digits}f}"

    for r in runs:
        latency = (
            f"{sec(r['latency_median_s'])} / {sec(r['latency_max_s'])} s"
            if r["latency_s"]
            else "-"
        )
        setup = [s["setup_seconds"] for s in r["slices"] if s.get("setup_seconds") is not None]
        iters = [
            s["iteration_seconds"] for s in r["slices"] if s.get("iteration_seconds") is not None
        ]
        split = (
            f"{statistics.median(setup):.3f} / {statistics.median(iters):.3f} s"
            if setup and iters
            else "n/a (not reported)"
        )
        restart = "restart" if r.get("checkpoint", True) else "restart, no checkpoint"
        rows.append(
            f"| {r.get('mix', 'demos')} | {r.get('model', '')} ({restart}) | {r['items']:,} | "
            f"{latency} | {split} | "
            f"{sec(r['restart_first_weights_s'], 1)} / {sec(r['restart_first_converged_s'], 1)} s | "
            f"{r['memory']['peak_sum_mb'] / 1e3:.2f} GB ({r['memory']['sum_of_process_peaks_mb'] / 1e3:.2f} GB) |"
        )
    return rows


def plot(runs: list[dict], path: Path) -> None:
    """+1 item -> new weights (median, and max dotted) against stored items, one line per mix and model."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.0, 4.4))
    groups: dict[tuple[str, str], list[dict]] = {}
    for r in runs:
        if r.get("checkpoint", True) and r["latency_s"]:
            groups.setdefault((r.get("mix", "demos"), r["model"]), []).append(r)
    for (mix, model), data in sorted(groups.items()):
        data = sorted(data, key=lambda r: r["items"])
        done = [r for r in data if r.get("latency_median_s") is not None]
        x = [r["items"] for r in done]
        (line,) = ax.plot(x, [r["latency_median_s"] for r in done], "o-", label=f"{mix}, {model}")
        ax.plot(x, [r["latency_max_s"] for r in done], ":", color=line.get_color(), alpha=0.7)
        for r in data:
            if r.get("latency_median_s") is None:
                ax.plot([r["items"]], [2.6], "v", color=line.get_color())
    for seconds, target in ((1.0, "median <= 1 s"), (2.0, "max <= 2 s")):
        ax.axhline(seconds, color="grey", lw=0.8, ls=":")
        ax.text(
            1.05 * min(r["items"] for r in runs),
            seconds + 0.04,
            f"target at 1M: {target}",
            fontsize=7,
            color="grey",
        )
    ax.set_ylim(0, 2.8)
    ax.set_xscale("log")
    ax.set_xlabel("stored feedback items (20x20 gridworld)")
    ax.set_ylabel("+1 item -> new weights [s] (dotted: max)")
    ax.set_title("Learner latency through DDS (solve_period 1 s, budget 0.5 s)")
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)


def write_json(path: Path, runs: list[dict], builds: list[dict]) -> None:
    """The runs so far, the stores they ran on and the machine, as JSON."""
    from _common import environment

    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {"runs": runs, "stores": builds, "environment": environment()}
    path.write_text(json.dumps(payload, indent=2) + "\n")


def drop_checkpoint(store: Path) -> None:
    """Delete the checkpoint of ``store`` (as if another learner had written it, or a user removed it)."""
    import sqlite3

    with sqlite3.connect(store) as conn:
        conn.execute("DELETE FROM checkpoint")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--sizes", type=int, nargs="+", default=None, help="stored items per run")
    ap.add_argument("--trials", type=int, default=10, help="+1 item trials per size")
    ap.add_argument("--quick", action="store_true", help="2,000 and 20,000 items, 4 trials")
    ap.add_argument(
        "--store-dir",
        type=Path,
        default=Path(tempfile.gettempdir()) / "feedback_irl_lifelong",
        help="where the built stores are cached",
    )
    ap.add_argument(
        "--model",
        choices=MODELS,
        nargs="+",
        default=[MODELS[0]],
        help="the learner's models (default: the node's default, likelihood)",
    )
    ap.add_argument(
        "--mix",
        choices=sorted(MIXES),
        nargs="+",
        default=["demos"],
        help="store mixes (MIXES; default: demos, 20 demonstrations and preferences)",
    )
    ap.add_argument(
        "--no-checkpoint",
        action="store_true",
        help="also restart on each store with its checkpoint deleted (no +1 trials there)",
    )
    ap.add_argument("--json", type=Path, default=None, help="also write the figures as JSON")
    ap.add_argument("--plot", type=Path, default=None, help="PNG of latency against stored items")
    ap.add_argument(
        "--timeout", type=float, default=120.0, help="seconds to wait for a result before 'never'"
    )
    args = ap.parse_args(argv)
    sizes = args.sizes or ([2_000, 20_000] if args.quick else [10_000, 100_000, 1_000_000])
    trials = 4 if args.quick else args.trials
    args.store_dir.mkdir(parents=True, exist_ok=True)
    print(f"ROS_DOMAIN_ID={DOMAIN}; stores in {args.store_dir}", flush=True)
    runs, builds = [], []
    for mix in args.mix:
        for model in args.model:
            for n in sizes:
                cached = args.store_dir / store_name(n, model, mix)
                print(f"{mix} store of {n:,} items, {model}: {cached}", flush=True)
                builds.append(build_store(cached, n, model=model, mix=mix))
                for checkpoint in (True, False) if args.no_checkpoint else (True,):
                    with tempfile.TemporaryDirectory(prefix="lifelong_", dir=args.store_dir) as t:
                        tmp = Path(t)
                        store = tmp / "store.sqlite3"
                        shutil.copyfile(cached, store)
                        if not checkpoint:
                            drop_checkpoint(store)
                        what = f"{trials} trials of +1 item" if checkpoint else "no checkpoint"
                        print(f"  learner node on a copy: restart, {what}", flush=True)
                        try:
                            run = run_node(
                                store,
                                n,
                                trials if checkpoint else 0,
                                tmp,
                                timeout=args.timeout,
                                model=model,
                                mix=mix,
                                checkpoint=checkpoint,
                            )
                        except Exception:
                            logs = sorted(tmp.glob("*.log"))
                            if logs:
                                print(logs[0].read_text()[-3000:], flush=True)
                            raise
                    runs.append(run)
                    shown = {k: v for k, v in run.items() if k != "slices"}
                    print(json.dumps(shown, indent=1), flush=True)
                    if args.json:  # after every run: a long benchmark keeps what it measured
                        write_json(args.json, runs, builds)
    print("\n".join(summary_rows(runs)))
    if args.plot:
        plot(runs, args.plot)
    return 0


if __name__ == "__main__":
    sys.exit(main())
