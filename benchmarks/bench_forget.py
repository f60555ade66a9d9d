#!/usr/bin/env python3
"""Forgetting on a lifelong store: the time from a forget request to new weights, at 10k and 1M items.

For every size a store is built directly through the store API (not
``LearnerCore.ingest``, which takes ~9 min at 1M): 20 expert demonstrations on the
20x20 gridworld and preferences between uniform-policy 20-step segments, ordered
by one hidden reward, received 10 a second from station ``a``; 1% of them come from
station ``b``, which had its answers reversed.  A learner (``LearnerCore`` with the
node's default settings, ``solve_time_budget`` 0.5 s, and the solver worker process,
as the node runs it) replays the store and solves it to convergence; then, per trial,
one forget request:

ids
    10 random items of station ``a``;
window
    a one-minute received-time range (600 items);
source
    every item of station ``b`` (1% of the store).

Measured per trial: the ``forget`` call (the store's transaction, the compacted
feedback set and state), the time to the first publishable slice after it (the new
weights: the node starts that slice at once) and to a converged solve.  The node
adds only the DDS hop to this: its ``feedback/forget`` callback calls the same
``forget`` and starts the slice without waiting for its timer.  Beside the wall
clock, the CPU time of that path: the ``forget`` call's (this thread) and the
worker's up to the new weights (this thread waits for it), which is what one free
core would take on a machine shared with other work; and the load average.

Usage::

    python benchmarks/bench_forget.py                         # 10,000 and 1,000,000 items, both models
    python benchmarks/bench_forget.py --quick                 # 8x8, 1,000 items, ~10 s
    python benchmarks/bench_forget.py --sizes 10000 --models constraints --json out.json

A last trial adds one preference instead (``+1 item``, its ``forget_s`` the ingest): the
reference of the same store and slices.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from feedback_irl_ros.core import gridworld  # noqa: E402
from feedback_irl_ros.core.feedback import FeedbackItem, SparseCounts  # noqa: E402
from feedback_irl_ros.core.maxent import policy_for_reward  # noqa: E402
from feedback_irl_ros.core.sampling import (  # noqa: E402
    sample_trajectories,
    trajectory_steps,
    uniform_policy,
)
from feedback_irl_ros.io.forget import ForgetRequest  # noqa: E402
from feedback_irl_ros.io.reduced import encode_item, encode_row  # noqa: E402
from feedback_irl_ros.io.store import FeedbackStore, MDPSignature, Selection  # noqa: E402
from feedback_irl_ros.learner import LearnerConfig, LearnerCore, ProcessSolver  # noqa: E402
from feedback_irl_ros.sim.operator import true_reward  # noqa: E402

SEED = 5  # not a tuning seed
T0_NS = 1_760_000_000 * 10**9
PERIOD_NS = 10**8  # 10 items a second
NODE_SETTINGS = dict(l2=-1.0, rho=30.0, multiplier_cap=10.0, eps_abs=1e-4, eps_rel=1e-4)


def build_store(path: Path, grid: int, n_items: int, n_demos: int = 20) -> dict[str, Any]:
    """A store of ``n_items`` items written with ``append_many`` (payload, row, source, receive time)."""
    mdp = gridworld(grid)
    theta = true_reward(mdp, SEED)
    rng = np.random.default_rng(SEED)
    t0 = time.perf_counter()
    with FeedbackStore(path, MDPSignature.from_mdp(mdp), synchronous="OFF", verify=False) as st:
        rows = []
        for i, traj in enumerate(
            sample_trajectories(mdp, policy_for_reward(mdp, theta), n_demos, rng)
        ):
            item = FeedbackItem(
                "demonstration",
                (SparseCounts.from_pairs(traj.states, np.ones(len(traj.states))),),
                steps=trajectory_steps(traj),
            )
            body = {
                "trajectory": {"states": traj.states.tolist(), "actions": traj.actions.tolist()},
                "id": f"demo-{i}",
                "source": "a",
            }
            rows.append(
                ("demonstration", json.dumps(body), f"demo-{i}", T0_NS, encode_item(item), "a")
            )
        st.append_many(rows)
        uniform = uniform_policy(mdp)
        left, i = n_items - n_demos, 0
        while left > 0:
            m = min(left, 50_000)
            trajs = sample_trajectories(mdp, uniform, 2 * m, rng)
            states = np.stack([t.states for t in trajs]).reshape(m, 2, -1)
            actions = np.stack([t.actions for t in trajs]).reshape(m, 2, -1)
            value = theta[states].sum(axis=2)
            bad = rng.random(m) < 0.01
            first = (value[:, 0] >= value[:, 1]) != bad  # station b reverses its answers
            rows = []
            for j in range(m):
                p, r = (0, 1) if first[j] else (1, 0)
                d = np.bincount(states[j, p], minlength=mdp.n_states) - np.bincount(
                    states[j, r], minlength=mdp.n_states
                )
                idx = np.flatnonzero(d).astype(np.int32)
                source = "b" if bad[j] else "a"
                item_id = f"pref-{i:08d}"
                body = {
                    "preferred": {
                        "states": states[j, p].tolist(),
                        "actions": actions[j, p].tolist(),
                    },
                    "rejected": {
                        "states": states[j, r].tolist(),
                        "actions": actions[j, r].tolist(),
                    },
                    "id": item_id,
                    "source": source,
                }
                rows.append(
                    (
                        "preference",
                        json.dumps(body, separators=(",", ":")),
                        item_id,
                        T0_NS + i * PERIOD_NS,
                        encode_row(idx, d[idx].astype(np.float64), 0.0),
                        source,
                    )
                )
                i += 1
            st.append_many(rows)
            left -= m
        counts = st.counts_by_kind()
    return {"items": n_items, "counts": counts, "build_seconds": time.perf_counter() - t0}


def worker_cpu(solver: ProcessSolver) -> float:
    """CPU seconds the solver worker process has used (Linux ``/proc``; 0 elsewhere)."""
    try:
        fields = Path(f"/proc/{solver.pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError, TypeError):
        return 0.0


def _converge(
    core: LearnerCore, timeout: float, solver: ProcessSolver | None = None
) -> tuple[float | None, float | None, int, float, float]:
    """Slices until one publishes and until one converges: (first weights, converged, slices, the
    first slice's set-up seconds, the worker's CPU seconds up to the first weights)."""
    t0 = time.perf_counter()
    w0 = worker_cpu(solver) if solver is not None else 0.0
    first = converged = None
    slices = 0
    setup = first_cpu = float("nan")
    while time.perf_counter() - t0 < timeout:
        out = core.solve_step(force=slices == 0)
        slices += 1
        if out is None:
            break
        if slices == 1 and out.result is not None:
            setup = out.result.setup_seconds
        if out.publish and first is None:
            first = time.perf_counter() - t0
            if solver is not None:
                first_cpu = worker_cpu(solver) - w0
        if out.converged:
            converged = time.perf_counter() - t0
            break
    return first, converged, slices, setup, first_cpu


def run_size(grid: int, n_items: int, model: str, store_dir: Path, timeout: float) -> dict:
    mdp = gridworld(grid)
    cached = store_dir / f"forget_{grid}x{grid}_{n_items}.sqlite3"
    if not cached.exists():
        print(f"building {n_items:,} items ...", flush=True)
        info = build_store(cached.with_suffix(".tmp"), grid, n_items)
        cached.with_suffix(".tmp").rename(cached)
        print(f"  built in {info['build_seconds']:.1f} s", flush=True)
    work = store_dir / f"run_{model}_{n_items}.sqlite3"
    shutil.copyfile(cached, work)
    config = LearnerConfig(
        settings=LearnerConfig.solver_settings(**NODE_SETTINGS, model=model),
        solve_time_budget=0.5,
    )
    solver = ProcessSolver(mdp)
    core = LearnerCore(
        mdp, config, store=FeedbackStore(work, MDPSignature.from_mdp(mdp)), solver=solver
    )
    try:
        t0 = time.perf_counter()
        core.reload()
        reload_s = time.perf_counter() - t0
        _, cold_s, cold_slices, _, _ = _converge(core, 10 * timeout)
        print(
            f"  {model}: reload {reload_s:.1f} s, cold solve {cold_s} s in {cold_slices} slices",
            flush=True,
        )
        rng = np.random.default_rng(SEED + 1)
        n_pref = n_items - 20
        picks = rng.choice(n_pref, 10, replace=False)
        minute = T0_NS / 1e9 + float(rng.integers(60, max(61, n_pref // 10 - 60)))
        trials = {
            "ids": Selection(ids=tuple(f"pref-{int(i):08d}" for i in picks), source="a"),
            "window": Selection(since=minute, until=minute + 60.0),
            "source": Selection(source="b"),
        }
        out = {"reload_seconds": reload_s, "cold_seconds": cold_s, "trials": {}}
        for name, selection in trials.items():
            t0, c0 = time.perf_counter(), time.thread_time()
            report = core.forget(ForgetRequest(selection, reason=f"bench {name}"))
            forget_s, forget_cpu = time.perf_counter() - t0, time.thread_time() - c0
            out["trials"][name] = _trial(
                report.total, forget_s, forget_cpu, *_converge(core, timeout, solver)
            )
            print(f"    {name}: {json.dumps(out['trials'][name])}", flush=True)
        # the reference: one new preference on the same store, as bench_lifelong times it
        t0 = time.perf_counter()
        body = {
            "preferred": {"states": [0] * mdp.horizon, "actions": [0] * mdp.horizon},
            "rejected": {"states": [1] * mdp.horizon, "actions": [0] * mdp.horizon},
            "id": "plus-one",
            "source": "a",
        }
        core.ingest("preference", [(json.dumps(body), time.time_ns())])
        ingest_s = time.perf_counter() - t0
        # (forget_seconds: here the ingest)
        out["trials"]["+1 item"] = _trial(
            0, ingest_s, float("nan"), *_converge(core, timeout, solver)
        )
        print(f"    +1 item: {json.dumps(out['trials']['+1 item'])}", flush=True)
        return out
    finally:
        core.close()
        work.unlink(missing_ok=True)
        for suffix in ("-wal", "-shm", ".lock"):
            Path(f"{work}{suffix}").unlink(missing_ok=True)


def _trial(
    forgotten: int,
    forget_s: float,
    forget_cpu: float,
    first: float | None,
    converged: float | None,
    slices: int,
    setup: float,
    first_cpu: float,
) -> dict[str, Any]:
    """One trial's record: the forget (or ingest), then :func:`_converge`'s figures after it.

    The CPU times are those of the path to the new weights: this thread's forget, then the worker's
    slice (this thread waits for it); what a free core would take.
    """
    return {
        "forgotten": forgotten,
        "forget_seconds": forget_s,
        "forget_cpu_seconds": forget_cpu,
        "worker_cpu_to_new_weights": first_cpu,
        "load_average": list(os.getloadavg()),
        "to_new_weights": None if first is None else forget_s + first,
        "to_converged": None if converged is None else forget_s + converged,
        "slices": slices,
        "first_slice_setup_seconds": setup,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="8x8, 1,000 items")
    ap.add_argument("--sizes", type=int, nargs="+")
    ap.add_argument("--models", nargs="+", default=["likelihood", "constraints"])
    ap.add_argument("--store-dir", type=Path, help="where the built stores are cached")
    ap.add_argument("--timeout", type=float, default=120.0, help="seconds per trial")
    ap.add_argument("--json", type=Path, help="write the results here")
    args = ap.parse_args(argv)
    grid = 8 if args.quick else 20
    sizes = args.sizes or ([1000] if args.quick else [10_000, 1_000_000])
    tmp = None
    if args.store_dir is None:
        tmp = tempfile.TemporaryDirectory(prefix="bench_forget_")
        args.store_dir = Path(tmp.name)
    args.store_dir.mkdir(parents=True, exist_ok=True)
    results: dict[str, Any] = {"grid": grid, "seed": SEED, "runs": {}}
    try:
        for n in sizes:
            for model in args.models:
                print(f"{model}, {n:,} items", flush=True)
                results["runs"][f"{model}/{n}"] = run_size(
                    grid, n, model, args.store_dir, args.timeout
                )
    finally:
        if tmp is not None:
            tmp.cleanup()
    rows = []
    for key, run in results["runs"].items():
        for name, t in run["trials"].items():
            rows.append(
                f"{key:<24} {name:<7} {t['forgotten']:>7} {t['forget_seconds']:8.3f} "
                f"{t['to_new_weights'] if t['to_new_weights'] is None else round(t['to_new_weights'], 3)!s:>8} "
                f"{t['to_converged'] if t['to_converged'] is None else round(t['to_converged'], 3)!s:>8}"
                f"  {t['forget_cpu_seconds']:.3f} + {t['worker_cpu_to_new_weights']:.3f}"
            )
    print(
        "model/items              trial   forgot  forget_s  weights_s converged_s  "
        "cpu: forget + worker to weights"
    )
    print("\n".join(rows))
    worst = [
        t["to_new_weights"]
        for run in results["runs"].values()
        for t in run["trials"].values()
        if t["to_new_weights"] is not None
    ]
    if worst:
        print(f"median {statistics.median(worst):.3f} s, max {max(worst):.3f} s to new weights")
    if args.json:
        args.json.write_text(json.dumps(results, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
