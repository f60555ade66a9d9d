#!/usr/bin/env python3
"""Does more consistent feedback ever make the learned reward worse?  20x20, up to 100,000 preferences.

Setup per seed: the paper's gridworld at 20x20 (``--quick``: 12x12), T = 20, true reward
uniform in [0, 100] per state, 20 demonstrations from the true max-ent policy, then
consistent preferences (pairs of uniform-policy segments ordered by their true return)
appended in chunks up to each of the sizes ``SIZES``.  At every size each model solves
warm-started from its previous solution, as the node does.  Reported per model and
size: the misprediction error (mean and 2-sigma band over seeds), the correlation of
learned and true reward, the learned reward's spread (its scale is the max-ent policy's
temperature), solve seconds and evaluations.

Usage::

    PYTHONPATH=. python benchmarks/scale_trend.py --quick       # 12x12 up to 10,000, about a minute
    PYTHONPATH=. python benchmarks/scale_trend.py               # 20x20 up to 100,000, 3 seeds
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import (
    FIGURES,
    band,
    make_world,
    matplotlib_pyplot,
    mode_with,
    print_table,
    reward_correlation,
    run_and_report,
    run_seeds,
    save_figure,
)

from feedback_irl_ros.core import SolverSettings, solve
from feedback_irl_ros.core.metrics import misprediction_error

FULL = {"grid": 20, "sizes": [1000, 3000, 10000, 30000, 100000], "seeds": [0, 1, 2]}
QUICK = {"grid": 12, "sizes": [300, 1000, 3000, 10000], "seeds": [0, 1]}
DEMONSTRATIONS = 20
MODELS = {
    "likelihood": SolverSettings(model="likelihood"),
    "constraints": SolverSettings(model="constraints", multiplier_cap=10.0),
}


def run_seed(
    seed: int, grid: int, sizes: list, models: list, progress: Callable[[str], None] | None = None
) -> dict:
    world = make_world(grid, seed, n_demonstrations=DEMONSTRATIONS)
    op = world.operator("preference")
    fb = world.feedback()
    rec: dict = {
        m: {"error": [], "corr": [], "spread": [], "seconds": [], "evaluations": [], "status": []}
        for m in models
    }
    states = {m: None for m in models}
    for size in sizes:
        fb.extend(op.preferences(size - fb.preferences.n_rows))
        for m in models:
            r = solve(world.mdp, fb, MODELS[m], state=states[m])
            states[m] = r.state
            row = rec[m]
            row["error"].append(misprediction_error(world.mdp, r.theta, world.true_theta))
            row["corr"].append(reward_correlation(r.theta, world.true_theta))
            row["spread"].append(float(np.std(r.theta)))
            row["seconds"].append(r.seconds)
            row["evaluations"].append(r.n_evaluations)
            row["status"].append(r.status.name)
            if progress:
                progress(
                    f"scale {grid}x{grid} seed {seed} {m:11s} {size:7d} preferences: error {row['error'][-1]:.3f} "
                    f"corr {row['corr'][-1]:.4f} spread {row['spread'][-1]:.1f} ({r.status.name}, "
                    f"{r.seconds:.1f}s, {r.n_evaluations} evaluations)"
                )
    rec["true_spread"] = float(np.std(world.true_theta))
    return rec


def summarize(runs: dict, sizes: list, models: list) -> dict:
    recs = [runs[s] for s in sorted(runs, key=int)]
    out: dict = {"sizes": sizes, "models": {}}
    for m in models:
        cell: dict = {}
        for key in ("error", "corr", "spread", "seconds", "evaluations"):
            cell[key] = band(np.array([r[m][key] for r in recs], dtype=float))
        errs = np.array([r[m]["error"] for r in recs], dtype=float)
        cell["largest_rise"] = (
            float(np.max(np.diff(errs, axis=1), initial=0.0)) if errs.shape[1] > 1 else 0.0
        )
        cell["statuses"] = sorted({s for r in recs for s in r[m]["status"]})
        out["models"][m] = cell
    out["true_spread"] = float(np.mean([r["true_spread"] for r in recs])) if recs else None
    return out


def run(
    quick: bool = False,
    seeds: list | None = None,
    models: list | None = None,
    out: Path | None = None,
    resume: bool = False,
    progress: Callable[[str], None] | None = None,
) -> dict:
    mode = mode_with(quick, QUICK, FULL, seeds=seeds)
    models = list(models or MODELS)
    config = {
        "experiment": "scale_trend",
        "horizon": 20,
        "demonstrations": DEMONSTRATIONS,
        "models": models,
        **mode,
    }
    return run_seeds(
        config,
        mode["seeds"],
        lambda seed, _: run_seed(seed, mode["grid"], mode["sizes"], models, progress),
        lambda runs: summarize(runs, mode["sizes"], models),
        out,
        resume,
    )


def table(result: dict) -> str:
    s = result["summary"]
    rows = []
    for m, cell in s["models"].items():
        for i, size in enumerate(s["sizes"]):
            rows.append(
                [
                    m,
                    size,
                    f"{np.ravel(cell['error']['mean'])[i]:.3f} ± {2 * np.ravel(cell['error']['std'])[i]:.3f}",
                    f"{np.ravel(cell['corr']['mean'])[i]:.4f}",
                    f"{np.ravel(cell['spread']['mean'])[i]:.1f}",
                    f"{np.ravel(cell['seconds']['mean'])[i]:.2f}",
                    f"{np.ravel(cell['evaluations']['mean'])[i]:.0f}",
                ]
            )
    text = print_table(
        [
            "model",
            "preferences",
            "error (±2σ)",
            "corr(θ, θ*)",
            "spread of θ",
            "s/solve (warm)",
            "evaluations",
        ],
        rows,
    )
    for m, cell in s["models"].items():
        print(
            f"{m}: largest rise of the error between consecutive sizes (any seed) {cell['largest_rise']:+.3f}; "
            f"statuses {cell['statuses']}"
        )
    print(f"spread of the true reward: {s['true_spread']:.1f}")
    return text


def plot(result: dict, figdir: Path, prefix: str = "scale_trend") -> Path:
    plt = matplotlib_pyplot()
    figdir.mkdir(parents=True, exist_ok=True)
    s, cfg = result["summary"], result["config"]
    x = np.array(s["sizes"], dtype=float)
    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(9, 3.4), dpi=90)
    colors = {"likelihood": "tab:blue", "constraints": "k"}
    for m, cell in s["models"].items():
        e = cell["error"]
        ax.plot(x, np.ravel(e["mean"]), "-o", ms=4, color=colors.get(m), label=m)
        ax.fill_between(x, np.ravel(e["lo"]), np.ravel(e["hi"]), alpha=0.15, color=colors.get(m))
        ax2.plot(
            x, np.ravel(cell["spread"]["mean"]), "-o", ms=4, color=colors.get(m), label=f"{m}"
        )
    ax2.axhline(s["true_spread"], color="grey", ls="--", lw=1, label="true reward")
    for a in (ax, ax2):
        a.set_xscale("log")
        a.set_xlabel("consistent preferences")
        a.legend(fontsize=8)
    ax.set_ylabel("misprediction error (mean ±2σ)")
    ax.set_title(
        f"{cfg['grid']}x{cfg['grid']}, {cfg['demonstrations']} demonstrations, warm solves",
        fontsize=9,
    )
    ax2.set_ylabel("standard deviation of θ")
    ax2.set_yscale("log")
    ax2.set_title("scale of the learned reward (its temperature)", fontsize=9)
    return save_figure(fig, figdir, prefix)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="12x12 up to 10,000 preferences, 2 seeds")
    ap.add_argument("--seeds", default=None, help="comma-separated seeds")
    ap.add_argument("--models", default=None, help=f"comma-separated of {','.join(MODELS)}")
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--figures", type=Path, default=FIGURES)
    ap.add_argument("--resume", action="store_true")
    args = ap.parse_args(argv)
    name = "scale_trend_quick" if args.quick else "scale_trend"
    options = {
        "seeds": [int(x) for x in args.seeds.split(",")] if args.seeds else None,
        "models": args.models.split(",") if args.models else None,
    }
    return run_and_report(run, table, plot, args, name, options)


if __name__ == "__main__":
    raise SystemExit(main())
