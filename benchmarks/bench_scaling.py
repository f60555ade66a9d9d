"""Solver cost against the number of stored feedback items, with and without safe screening; prints a table.

A learner keeps every item it ever received, while only the rows near activity
shape the optimum.  For each size (half preferences, half star ratings, sampled
from uniform-policy trajectories on the 32x32 gridworld with 50 demonstrations)
this runs a cold solve and a warm re-solve after +1% more feedback, once with
``SolverSettings(screening=True)`` (the default) and once with ``False``, in the
same process, and reports the times, their ratio, the evaluations, how many of
them were screened, and the agreement of the two optima.

Usage::

    python benchmarks/bench_scaling.py            # 20,000 / 100,000 / 200,000 items at 32x32
    python benchmarks/bench_scaling.py --quick    # 2,000 / 10,000 items at 12x12
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from feedback_irl_ros.core.feedback import FeedbackSet
from feedback_irl_ros.core.gridworld import gridworld
from feedback_irl_ros.core.maxent import policy_for_reward
from feedback_irl_ros.core.solvers import SolverSettings, solve
from feedback_irl_ros.sim.feedback_items import SyntheticOperator


def run_size(n: int, n_items: int, seed: int) -> dict:
    """One size: cold and +1% warm solves, screened and not."""
    rng = np.random.default_rng(seed)
    mdp = gridworld(n)
    true_theta = rng.uniform(0, 100, mdp.n_features)
    op = SyntheticOperator(mdp, true_theta, rng)
    fb = FeedbackSet(mdp.n_features)
    fb.extend(op.demonstrations(50, policy_for_reward(mdp, true_theta)))
    fb.extend(op.preferences(n_items // 2))
    stars, edges = op.star_ratings(n_items // 2)
    fb.extend(stars)
    grown = fb.snapshot()
    grown.extend(op.preferences(n_items // 200))
    grown.extend(op.star_ratings(n_items // 200, bin_edges=edges)[0])
    out: dict = {"items": n_items, "rows": None}
    for label, settings in (
        ("screened", SolverSettings(model="constraints")),
        ("unscreened", replace(SolverSettings(model="constraints"), screening=False)),
    ):
        cold = solve(mdp, fb, settings)
        warm = solve(mdp, grown, settings, state=cold.state)
        out["rows"] = int(sum(v.size for v in cold.multipliers.values()))
        out[label] = {
            "cold_s": cold.seconds,
            "cold_evaluations": cold.n_evaluations,
            "cold_screened": cold.n_screened,
            "cold_status": cold.status.name,
            "cold_objective": cold.objective,
            "warm_s": warm.seconds,
            "warm_evaluations": warm.n_evaluations,
            "warm_screened": warm.n_screened,
            "warm_status": warm.status.name,
            "warm_objective": warm.objective,
        }
    on, off = out["screened"], out["unscreened"]
    out["cold_ratio"] = on["cold_s"] / off["cold_s"]
    out["warm_ratio"] = on["warm_s"] / off["warm_s"]
    out["objective_gap"] = max(
        abs(on["cold_objective"] - off["cold_objective"]) / abs(off["cold_objective"]),
        abs(on["warm_objective"] - off["warm_objective"]) / abs(off["warm_objective"]),
    )
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", type=Path, default=None, help="also write the figures as JSON")
    args = ap.parse_args(argv)
    n, sizes = (12, (2_000, 10_000)) if args.quick else (32, (20_000, 100_000, 200_000))
    runs = []
    print(
        "| items (rows) | cold: screened / unscreened | warm +1%: screened / unscreened | evaluations "
        "(screened of them) cold; warm | objective gap |"
    )
    print("|---|---|---|---|---|")
    for size in sizes:
        r = run_size(n, size, args.seed)
        runs.append(r)
        on, off = r["screened"], r["unscreened"]
        print(
            f"| {size:,} ({r['rows']:,}) | {on['cold_s']:.2f} / {off['cold_s']:.2f} s = {r['cold_ratio']:.2f}x "
            f"| {on['warm_s']:.2f} / {off['warm_s']:.2f} s = {r['warm_ratio']:.2f}x "
            f"| {on['cold_evaluations']} ({on['cold_screened']}) vs {off['cold_evaluations']}; "
            f"{on['warm_evaluations']} ({on['warm_screened']}) vs {off['warm_evaluations']} "
            f"| {r['objective_gap']:.1e} |",
            flush=True,
        )
    if args.json:
        args.json.write_text(json.dumps({"grid": n, "seed": args.seed, "runs": runs}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
