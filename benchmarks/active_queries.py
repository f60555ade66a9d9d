#!/usr/bin/env python3
"""Active queries against random ones: misprediction error per answered preference query.

Setup per seed (the paper's, section IV): an N x N gridworld, T = 20, true reward uniform in
[0, 100] per state, two expert demonstrations from the true max-ent policy.  Then rounds of
``K`` = 10 preference queries, each answered by a simulated operator who gives the wrong answer
with probability ``f`` (0 or 0.2), and the likelihood model solved again (warm, one solver per run)
after every round.  Three ways to choose a round's queries, all from the same kind of candidate
pool (``POOL`` segments of ``SEGMENT_LENGTH`` = 5 steps in groups of ``PER_START`` = 8 from one start
state, a third each from the current policy, the policy at temperature 4 and the uniform policy,
sampled afresh every round):

``information_gain``  the batch of :func:`~feedback_irl_ros.core.queries.suggest_queries` by expected
                      information gain;
``volume_removal``    the same by APReL's volume removal;
``random``            ``K`` random pairs of the pool (pairs of equal counts excluded);
``random_long``       the same from a pool of whole-horizon segments with independent starts (the
                      candidates before issue #23's second session, the first yardstick).

Reported per size, noise level and method: the error (mean and 2-sigma band over seeds) at every
answered count, the answered queries at which active selection first reaches random selection's
error at ``RANDOM_QUERIES`` (the target is at most 150, i.e. 3x fewer), and the seconds per
suggestion round.  Tuning seeds 100-102 (``--tune``); the reported figures come from seeds 3-7.

Usage::

    PYTHONPATH=. python benchmarks/active_queries.py --quick     # 8x8, 2 seeds, short: ~1 minute
    PYTHONPATH=. python benchmarks/active_queries.py             # 8x8 and 16x16, 5 seeds, 0 and 20%
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import FIGURES, RESULTS, band, make_world, matplotlib_pyplot, save_figure

from feedback_irl_ros.core import FeedbackItem
from feedback_irl_ros.core.metrics import misprediction_error
from feedback_irl_ros.core.queries import (
    SuggestionSettings,
    count_matrix,
    sample_segments,
    suggest_queries,
)
from feedback_irl_ros.core.solvers import LikelihoodSolver, SolverSettings

METHODS = ("information_gain", "volume_removal", "random", "random_long")
K = 10
POOL = 120
#: The candidates' segments: steps, and segments per start state (see ``sample_segments``).
SEGMENT_LENGTH = 5
PER_START = 8
FULL = {
    "sizes": [8, 16],
    "noise": [0.0, 0.2],
    "seeds": [3, 4, 5, 6, 7],
    "active_queries": 200,
    "random_queries": 500,
}
QUICK = {
    "sizes": [8],
    "noise": [0.0],
    "seeds": [3, 4],
    "active_queries": 60,
    "random_queries": 120,
}
TUNE_SEEDS = [100, 101, 102]
SETTINGS = SolverSettings(model="likelihood", posterior=True)


def run_one(n: int, seed: int, f: float, method: str, n_queries: int) -> dict:
    """One run: error after every round of ``K`` answers, and the seconds per suggestion round."""
    world = make_world(n, seed)
    fb = world.feedback()
    solver = LikelihoodSolver(world.mdp, SETTINGS)
    rng = np.random.default_rng([seed, 23, round(100 * f), METHODS.index(method)])
    answers = np.random.default_rng([seed, 24, round(100 * f)])  # the operator's own stream
    theta = world.true_theta
    result = solver.solve(fb)
    answered, errors, rounds, suggest_seconds = [0], [], 0, []
    errors.append(misprediction_error(world.mdp, result.theta, theta))
    while answered[-1] < n_queries:
        post = result.posterior
        if method.startswith("random") or post is None:
            pool = (
                sample_segments(world.mdp, result.theta, POOL, rng)
                if method == "random_long"
                else sample_segments(
                    world.mdp,
                    result.theta,
                    POOL,
                    rng,
                    length=SEGMENT_LENGTH,
                    per_start=PER_START,
                )
            )
            counts = count_matrix(pool, world.mdp.n_features)
            pairs = []
            while len(pairs) < K:
                i, j = rng.choice(len(pool), size=2, replace=False)
                if np.abs(counts[i] - counts[j]).sum() > 1e-9:
                    pairs.append((pool[i].counts, pool[j].counts))
        else:
            t0 = time.perf_counter()
            out = suggest_queries(
                world.mdp,
                post,
                SuggestionSettings(
                    k=K,
                    scorer=method,
                    kinds=("preference",),
                    pool=POOL,
                    segment_length=SEGMENT_LENGTH,
                    per_start=PER_START,
                ),
                rng,
            )
            suggest_seconds.append(time.perf_counter() - t0)
            pairs = [(q.segments[0].counts, q.segments[1].counts) for q in out.queries]
        for a, b in pairs:
            if a.dot(theta) < b.dot(theta):
                a, b = b, a
            if f > 0 and answers.random() < f:
                a, b = b, a
            fb.add(FeedbackItem("preference", (a, b), source="operator"))
        rounds += 1
        result = solver.solve(fb, state=result.state)
        for _ in range(20):  # a round's solve to convergence (the node's slices would go on too)
            if result.success:
                break
            result = solver.solve(fb, state=result.state)
        answered.append(answered[-1] + len(pairs))
        errors.append(misprediction_error(world.mdp, result.theta, theta))
    return {"answered": answered, "error": errors, "suggest_seconds": suggest_seconds}


def first_reach(answered: list, errors: np.ndarray, target: float) -> float:
    """The first answered count (after the first round) at which the (mean) error is at or below
    ``target`` (inf: never)."""
    hit = np.flatnonzero(np.asarray(errors)[1:] <= target)
    return float(answered[1 + hit[0]]) if hit.size else float("inf")


def run(
    quick: bool = False,
    tune: bool = False,
    out: Path | None = None,
    sizes: list | None = None,
    noise: list | None = None,
    methods: list | None = None,
) -> dict:
    """All runs; returns the results document (also written to ``benchmarks/results``)."""
    mode = dict(QUICK if quick else FULL)
    if tune:
        mode["seeds"] = TUNE_SEEDS
    if sizes:
        mode["sizes"] = list(sizes)
    if noise:
        mode["noise"] = list(noise)
    tag = ("_quick" if quick else "") + ("_tune" if tune else "")
    tag += "" if sizes is None else "_" + "_".join(str(n) for n in sizes)
    tag += "" if noise is None else "_f" + "_".join(f"{f:g}" for f in noise)
    tag += "" if methods is None else "_" + "_".join(methods)
    path = out or RESULTS / f"active_queries{tag}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    doc: dict = {"mode": "quick" if quick else "full", "config": mode, "cells": {}}
    for n in mode["sizes"]:
        for f in mode["noise"]:
            cell: dict = {}
            for method in methods or METHODS:
                limit = (
                    mode["random_queries"]
                    if method.startswith("random")
                    else mode["active_queries"]
                )
                runs = [run_one(n, s, f, method, limit) for s in mode["seeds"]]
                err = np.array([r["error"] for r in runs])
                secs = [x for r in runs for x in r["suggest_seconds"]]
                cell[method] = {
                    "answered": runs[0]["answered"],
                    "error": band(err),
                    "suggest_seconds": {
                        "mean": float(np.mean(secs)) if secs else 0.0,
                        "max": float(np.max(secs)) if secs else 0.0,
                    },
                }
                print(f"{n}x{n} f={f} {method}: final error {err[:, -1].mean():.4f}", flush=True)
            for method in [m for m in METHODS[:2] if m in cell]:
                for baseline in [m for m in METHODS[2:] if m in cell]:
                    reach = first_reach(
                        cell[method]["answered"],
                        cell[method]["error"]["mean"],
                        cell[baseline]["error"]["mean"][-1],
                    )
                    suffix = "" if baseline == "random" else "_long"
                    cell[method][f"reaches_random{suffix}_final_at"] = reach
                    cell[method][f"fewer_factor{suffix}"] = (
                        cell[baseline]["answered"][-1] / reach if np.isfinite(reach) else 0.0
                    )
            doc["cells"][f"{n}x{n}/f={f}"] = cell
            # after every cell, so that a long run keeps what it has measured
            path.write_text(json.dumps(doc, indent=1))
    doc["path"] = str(path)
    return doc


def node_timing(
    n: int, n_preferences: int, budget: float = 0.05, seed: int = 3, process: bool = True
) -> dict:
    """The learner's suggestion round as the node runs it, without DDS.

    A :class:`~feedback_irl_ros.learner.core.LearnerCore` (solver in the calling thread) learns
    from 2 demonstrations and ``n_preferences`` preferences; then the round that its converged
    solution starts is advanced as the node's query timer does (a tick every ``QUERY_TICK``
    seconds, ``budget`` seconds of scoring each: in the scoring worker process with ``process``,
    the node's default, else in the ticking thread).  Reported: the ticks until the batch and the
    latency they make, the longest tick, and the ingest rate of preference messages (parse, check,
    append; no store) while rounds are scored back to back, against the rate without.
    """
    import threading

    from feedback_irl_ros.core import gridworld
    from feedback_irl_ros.learner import LearnerConfig, LearnerCore
    from feedback_irl_ros.nodes.learner_node import QUERY_TICK
    from feedback_irl_ros.sim.operator import FeedbackGenerator, true_reward

    mdp = gridworld(n)
    gen = FeedbackGenerator(mdp, true_reward(mdp, seed), np.random.default_rng(seed))
    from feedback_irl_ros.learner.backends import ProcessSolver

    config = LearnerConfig(solve_time_budget=600.0, query_count=K, query_budget=budget)
    core = LearnerCore(mdp, config, solver=ProcessSolver(mdp) if process else None)
    now = time.time_ns()
    core.ingest("demonstration", [(t, now) for t in gen.make("demonstration", 2)])
    core.ingest("preference", [(t, now) for t in gen.make("preference", n_preferences)])
    t0 = time.perf_counter()
    outcome = core.solve_step()
    while outcome is not None and not outcome.converged:
        outcome = core.solve_step()
    solve_seconds = time.perf_counter() - t0
    assert core.queries.pending, "the solve did not converge"
    posterior = outcome.result.posterior if outcome is not None and outcome.result else None

    def round_by_ticks(stop: threading.Event | None = None) -> tuple[int, float]:
        ticks, longest = 0, 0.0
        while True:
            start = time.perf_counter()
            done = core.queries.step(budget) is not None
            took = time.perf_counter() - start
            ticks, longest = ticks + 1, max(longest, took)
            if done or (stop is not None and stop.is_set()):
                return ticks, longest
            time.sleep(max(0.0, QUERY_TICK - took))

    round_by_ticks()  # the first round (a scoring worker's imports may still be running)
    core.queries.start(posterior, SuggestionSettings(k=K, scorer=config.query_scorer), budget)
    ticks, longest = round_by_ticks()
    messages = [(t, now) for t in gen.make("preference", 3000)]

    def ingest_rate(chunk: list) -> float:
        start = time.perf_counter()
        for i in range(0, len(chunk), 50):
            core.ingest("preference", chunk[i : i + 50])
        return len(chunk) / (time.perf_counter() - start)

    idle_rate = ingest_rate(messages[:1500])
    settings = SuggestionSettings(k=K, scorer=config.query_scorer)
    stop = threading.Event()
    scored: list = []

    def scorer() -> None:
        while not stop.is_set():  # rounds back to back, as if solutions came without pause
            core.queries.start(posterior, settings, budget)
            scored.append(round_by_ticks(stop))

    thread = threading.Thread(target=scorer, daemon=True)
    thread.start()
    time.sleep(QUERY_TICK)
    busy_rate = ingest_rate(messages[1500:])
    stop.set()
    thread.join()
    core.close()
    return {
        "grid": f"{n}x{n}",
        "scoring": "process" if process else "thread",
        "feedback_items": 2 + n_preferences,
        "solve_seconds": solve_seconds,
        "budget": budget,
        "tick": QUERY_TICK,
        "ticks_to_batch": ticks,
        "latency_seconds": ticks * QUERY_TICK,
        "longest_tick_seconds": longest,
        "round_cpu_seconds": core.queries.last_seconds,
        "ingest_per_second_idle": idle_rate,
        "ingest_per_second_scoring": busy_rate,
        "rounds_during_ingest": len(scored),
    }


def plot(doc: dict, figdir: Path = FIGURES) -> Path:
    """Error against answered queries, one panel per size and noise level, 2-sigma bands."""
    plt = matplotlib_pyplot()
    cells = doc["cells"]
    fig, axes = plt.subplots(1, len(cells), figsize=(4.2 * len(cells), 3.6), squeeze=False)
    colours = {
        "information_gain": "C0",
        "volume_removal": "C2",
        "random": "C3",
        "random_long": "C7",
    }
    for ax, (name, cell) in zip(axes[0], cells.items()):
        for method in METHODS:
            if method not in cell:
                continue
            c = cell[method]
            x = c["answered"]
            label = {"random": "random", "random_long": "random, 20-step segments"}.get(
                method, method.replace("_", " ")
            )
            ax.plot(x, c["error"]["mean"], color=colours[method], label=label)
            ax.fill_between(
                x, c["error"]["lo"], c["error"]["hi"], color=colours[method], alpha=0.15
            )
        if "random" in cell:
            ax.axhline(cell["random"]["error"]["mean"][-1], color="C3", ls=":", lw=0.8)
        ax.set_title(name)
        ax.set_xlabel("answered preference queries")
        ax.set_ylabel("misprediction error")
    axes[0][0].legend()
    figdir.mkdir(parents=True, exist_ok=True)
    return save_figure(fig, figdir, f"active_queries{'_quick' if doc['mode'] == 'quick' else ''}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--tune", action="store_true", help="tuning seeds 100-102")
    parser.add_argument("--no-plot", action="store_true")
    parser.add_argument("--sizes", type=int, nargs="+", help="grid sizes (default 8 16)")
    parser.add_argument(
        "--noise", type=float, nargs="+", help="wrong-answer rates (default 0 0.2)"
    )
    parser.add_argument("--methods", nargs="+", choices=METHODS, help="default: all")
    parser.add_argument("--plot-only", nargs="+", type=Path, help="plot these results files")
    parser.add_argument(
        "--node", action="store_true", help="the node's suggestion rounds at 8x8 and 32x32"
    )
    args = parser.parse_args(argv)
    if args.node:
        sizes = [(8, 100)] if args.quick else [(8, 100), (32, 300)]
        rows = [node_timing(n, m, process=p) for n, m in sizes for p in (True, False)]
        for row in rows:
            print(
                json.dumps({k: round(v, 4) if isinstance(v, float) else v for k, v in row.items()})
            )
        path = RESULTS / f"active_queries_node{'_quick' if args.quick else ''}.json"
        path.write_text(json.dumps(rows, indent=1))
        print(f"wrote {path}")
        return 0
    if args.plot_only:
        merged: dict = {"mode": "full", "cells": {}}
        for p in args.plot_only:
            for name, cell in json.loads(p.read_text())["cells"].items():
                merged["cells"].setdefault(name, {}).update(cell)
        print(f"wrote {plot(merged)}")
        return 0
    doc = run(
        quick=args.quick, tune=args.tune, sizes=args.sizes, noise=args.noise, methods=args.methods
    )
    for name, cell in doc["cells"].items():
        for method in [m for m in METHODS[:2] if m in cell and "fewer_factor" in cell[m]]:
            c = cell[method]
            print(
                f"{name} {method}: reaches random's error at {doc['config']['random_queries']}"
                f" with {c['reaches_random_final_at']} answers ({c['fewer_factor']:.2f}x fewer);"
                f" {c['suggest_seconds']['mean']:.3f} s per round (max {c['suggest_seconds']['max']:.3f})"
            )
    if not args.no_plot:
        print(f"wrote {plot(doc)}")
    print(f"wrote {doc['path']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
