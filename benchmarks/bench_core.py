"""Speed and memory of the numerical core at the paper's scale; prints a table.

Figures (all ratios are measured in the same process, against a baseline run there):

* one evaluation of the MaxEnt dual and its gradient (32x32 grid, T = 20);
* isolated MaxEnt IRL from 50 demonstrations (the baseline: the median of five solves
  before and five after the constrained ones, averaged);
* the constrained solve with 10,000 preferences + 10,000 star ratings, as a ratio to the baseline;
* a warm re-solve after appending 1% more feedback, as a ratio to the cold constrained solve
  of the same data (and the relative objective gap between the two);
* memory of 1,000,000 stored 20-step feedback items (numeric buffers, and the process RSS growth).

Each figure is measured on ``--seeds`` instances (own reward, demonstrations and
feedback) and reported as the median with the per-instance values.

Usage::

    python benchmarks/bench_core.py            # paper scale
    python benchmarks/bench_core.py --quick    # 12x12 grid, 1,000 + 1,000 items, 100k memory items
"""

from __future__ import annotations

import argparse
import json
import resource
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from feedback_irl_ros.core.feedback import FeedbackSet
from feedback_irl_ros.core.gridworld import gridworld
from feedback_irl_ros.core.maxent import maxent_dual, policy_for_reward
from feedback_irl_ros.core.solvers import SolverSettings, solve
from feedback_irl_ros.sim.feedback_items import SyntheticOperator


def _rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def bench_gradient(mdp, theta, phi_hat, repeats: int = 50) -> float:
    maxent_dual(mdp, theta, phi_hat)
    t0 = time.perf_counter()
    for _ in range(repeats):
        maxent_dual(mdp, theta, phi_hat)
    return (time.perf_counter() - t0) / repeats


def bench_memory(n_items: int, n: int = 32, seed: int = 0) -> dict:
    """Append ``n_items`` 20-step items (40% preferences, 40% ratings, 20% oracle)."""
    mdp = gridworld(n)
    rng = np.random.default_rng(seed)
    fb = FeedbackSet(mdp.n_features)
    rss0 = _rss_mb()
    t0 = time.perf_counter()
    from feedback_irl_ros.core.feedback import SparseCounts

    def seg() -> SparseCounts:
        states = rng.integers(0, mdp.n_states, 20)
        uniq, cnt = np.unique(states, return_counts=True)
        return SparseCounts(uniq.astype(np.int32), cnt.astype(float))

    for i in range(n_items):
        r = i % 5
        if r < 2:
            fb.add_preference(seg(), seg(), item_id=f"p{i}")
        elif r < 4:
            fb.add_star_rating(seg(), 1 + i % 10, item_id=f"s{i}")
        else:
            fb.add_oracle(seg(), float(i % 97), item_id=f"o{i}")
    seconds = time.perf_counter() - t0
    return {
        "items": n_items,
        "buffer_mb": fb.nbytes() / 2**20,
        "rss_growth_mb": _rss_mb() - rss0,
        "append_us": seconds / n_items * 1e6,
    }


def _isolated_median(mdp, fb: FeedbackSet, settings: SolverSettings, repeats: int = 5):
    """The baseline: median wall time of ``repeats`` isolated solves (the machine is shared and noisy)."""
    runs = [solve(mdp, fb, settings) for _ in range(repeats)]
    return float(np.median([r.seconds for r in runs])), runs[0]


def run_seed(n: int, n_items: int, seed: int, model: str = "constraints") -> dict:
    """One instance: baseline, cold solve of ``model``, +1% then warm and cold re-solves.

    The baseline is always the isolated MaxEnt solve (demonstrations only, the paper's
    solver), so that both models are measured against the same yardstick.
    """
    rng = np.random.default_rng(seed)
    mdp = gridworld(n)
    true_theta = rng.uniform(0, 100, mdp.n_features)
    op = SyntheticOperator(mdp, true_theta, rng)
    expert = policy_for_reward(mdp, true_theta)
    demos = op.demonstrations(50, expert)
    prefs = op.preferences(n_items)
    stars, edges = op.star_ratings(n_items)
    more_prefs = op.preferences(n_items // 100)
    more_stars, _ = op.star_ratings(n_items // 100, bin_edges=edges)
    baseline = SolverSettings(model="constraints")
    settings = SolverSettings(model=model)
    fb = FeedbackSet(mdp.n_features)
    fb.extend(demos)
    grad_s = bench_gradient(mdp, np.zeros(mdp.n_features), fb.phi_hat)
    iso_before, iso = _isolated_median(mdp, fb, baseline)
    demos_only = fb.snapshot()
    fb.extend(prefs)
    fb.extend(stars)
    cold = solve(mdp, fb, settings)
    cold_rows = fb.n_constraint_rows
    fb.extend(more_prefs)
    fb.extend(more_stars)
    warm = solve(mdp, fb, settings, state=cold.state)
    cold2 = solve(mdp, fb, settings)
    iso_after = _isolated_median(mdp, demos_only, baseline)[0]
    iso_s = 0.5 * (
        iso_before + iso_after
    )  # the same machine load as the constrained solves, on average
    return {
        "seed": seed,
        "gradient_ms": grad_s * 1e3,
        "isolated_s": iso_s,
        "isolated_evaluations": iso.n_evaluations,
        "constrained_s": cold.seconds,
        "constrained_ratio": cold.seconds / iso_s,
        "constrained_iterations": cold.iterations,
        "constrained_evaluations": cold.n_evaluations,
        "constrained_status": cold.status.name,
        "nonzero_multipliers": int(
            sum((np.abs(v) > 0).sum() for v in cold.multipliers.values())
            if cold.model == "constraints"
            else 0
        ),
        "constraint_rows": int(cold_rows),
        "warm_s": warm.seconds,
        "warm_evaluations": warm.n_evaluations,
        "warm_status": warm.status.name,
        "cold_same_data_s": cold2.seconds,
        "cold_same_data_evaluations": cold2.n_evaluations,
        "warm_ratio": warm.seconds / cold2.seconds,
        "objective_gap": abs(warm.objective - cold2.objective) / abs(cold2.objective),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--seed", type=int, default=0, help="first seed")
    ap.add_argument(
        "--seeds", type=int, default=3, help="instances (each its own reward and feedback)"
    )
    ap.add_argument(
        "--model",
        choices=("constraints", "likelihood"),
        default="constraints",
        help="the learning model of the solves measured against the isolated MaxEnt baseline",
    )
    ap.add_argument("--json", type=Path, default=None, help="also write the figures as JSON")
    args = ap.parse_args(argv)
    n, n_items, n_mem = (12, 1000, 100_000) if args.quick else (32, 10_000, 1_000_000)
    runs = [run_seed(n, n_items, args.seed + i, args.model) for i in range(args.seeds)]
    mem = bench_memory(n_mem, n=32, seed=args.seed)

    def med(key: str) -> float:
        return float(np.median([r[key] for r in runs]))

    def each(key: str, fmt: str) -> str:
        return ", ".join(format(r[key], fmt) for r in runs)

    rows = [
        (
            "grid",
            f"{n}x{n}, T=20, K={n * n}; {args.seeds} instances (seeds {args.seed}..{args.seed + args.seeds - 1})",
        ),
        ("gradient evaluation", f"{med('gradient_ms'):.2f} ms"),
        (
            "isolated IRL, 50 demos (baseline)",
            f"{med('isolated_s'):.3f} s median ({each('isolated_evaluations', 'd')} evaluations)",
        ),
        (
            f"{args.model} model, {n_items} prefs + {n_items} ratings",
            f"{med('constrained_ratio'):.1f}x isolated, median (per instance {each('constrained_ratio', '.1f')}; "
            f"{each('constrained_s', '.2f')} s; {each('constrained_evaluations', 'd')} evaluations; "
            f"{each('constrained_status', 's')})",
        ),
        (
            "non-zero multipliers",
            f"{each('nonzero_multipliers', 'd')} of {runs[0]['constraint_rows']} rows",
        ),
        (
            "warm re-solve after +1%",
            f"{med('warm_ratio'):.2f}x the cold solve of the same data, median (per instance "
            f"{each('warm_ratio', '.2f')}; {each('warm_evaluations', 'd')} vs "
            f"{each('cold_same_data_evaluations', 'd')} evaluations); objective gap <= "
            f"{max(r['objective_gap'] for r in runs):.1e}",
        ),
        (
            f"memory, {mem['items']:,} items",
            f"{mem['buffer_mb']:.0f} MB buffers, {mem['rss_growth_mb']:.0f} MB RSS "
            f"growth, {mem['append_us']:.1f} us per append",
        ),
    ]
    width = max(len(r[0]) for r in rows)
    print("| figure".ljust(width + 2) + " | value |")
    print("|" + "-" * (width + 2) + "|-------|")
    for name, value in rows:
        print(f"| {name.ljust(width)} | {value} |")
    if args.json:
        args.json.write_text(
            json.dumps(
                {
                    "grid": n,
                    "model": args.model,
                    "gradient_ms": med("gradient_ms"),
                    "isolated_s": med("isolated_s"),
                    "constrained_ratio": med("constrained_ratio"),
                    "warm_ratio": med("warm_ratio"),
                    "instances": runs,
                    "memory": mem,
                },
                indent=2,
            )
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
