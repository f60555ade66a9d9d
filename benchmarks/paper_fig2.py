#!/usr/bin/env python3
"""Paper experiment 2 (section IV, Fig. 2): solve time with large amounts of feedback.

Setup per seed: 32x32 gridworld (``--quick``: 12x12), T = 20, true reward per
state uniform in [0, 100], two expert demonstrations from the true max-ent
policy.  Iteration 0 solves from the demonstrations only; every further
iteration appends 10,000 preferences and 10,000 star ratings (``--quick``:
1,000 + 1,000) from uniform-policy trajectories (star scale fixed once per seed
from uniform-policy returns), then solves

* **cold**: from scratch, as in the paper, and
* **warm**: from the previous iteration's warm :class:`SolverState`, as the node does,

in alternating order.  The isolated MaxEnt IRL problem (demonstrations only,
:func:`solve_isolated`) is timed in the same process (median of 3-15 repeats) right after
each iteration's solves, and each solve time is reported as a ratio to it (the
paper: 40-60x); the load of the shared machine thus affects both alike.  The
number of MaxEnt dual evaluations is reported as a load-independent measure.
Results are written to JSON after every iteration.

Usage::

    PYTHONPATH=. python benchmarks/paper_fig2.py --quick               # 12x12, ~30 s
    PYTHONPATH=. python benchmarks/paper_fig2.py --iterations 3        # 32x32 (many minutes)
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import (
    FIGURES,
    band,
    count_nonzero,
    make_world,
    matplotlib_pyplot,
    mode_with,
    multipliers_of,
    paper_settings,
    print_table,
    rescaled_error,
    reward_correlation,
    run_and_report,
    run_seeds,
    save_figure,
    solver_config,
    star_edges,
)

from feedback_irl_ros.core import SolverSettings, solve, solve_isolated
from feedback_irl_ros.core.metrics import misprediction_error
from feedback_irl_ros.learner.status import residuals_json

FULL = {"grid": 32, "per_iteration": 10000, "iterations": 3, "edge_samples": 20000}
QUICK = {"grid": 12, "per_iteration": 1000, "iterations": 3, "edge_samples": 5000}


#: The learning model of the run (``--model``); the paper's is the constraints model.
MODEL = "constraints"


def settings() -> SolverSettings:
    return paper_settings(MODEL)


def isolated_seconds(
    world, min_repeats: int = 3, max_repeats: int = 15, min_total: float = 1.0
) -> dict:
    """Median wall time of the isolated MaxEnt IRL solve (demonstrations only).

    Repeated at least ``min_repeats`` times and until ``min_total`` seconds were
    spent (at most ``max_repeats``), so that small grids are not timed by noise;
    with single-threaded BLAS like :func:`solve` (``solve_isolated`` itself does not
    limit threads, and on a loaded 2-core machine the spinning pools made it 2-7x slower).
    """
    phi_hat = world.feedback().phi_hat
    times, nits = [], []
    # single-threaded BLAS, as solve() runs: otherwise OpenBLAS thread pools spin against each other
    with threadpool_limits(limits=1, user_api="blas"):
        while len(times) < min_repeats or (sum(times) < min_total and len(times) < max_repeats):
            _, nit, sec = solve_isolated(
                world.mdp, phi_hat, l2=0.01
            )  # the same baseline for every model
            times.append(sec)
            nits.append(nit)
    return {"median": float(np.median(times)), "all": times, "lbfgs_iterations": int(nits[0])}


def run_seed(
    seed: int,
    grid: int,
    per_iteration: int,
    iterations: int,
    edge_samples: int,
    on_iteration: Callable[[dict], None] | None = None,
    progress: Callable[[str], None] | None = None,
) -> dict:
    world = make_world(grid, seed)
    cfg = settings()
    iso_before = isolated_seconds(world)
    op_p, op_s = world.operator("preference"), world.operator("star_rating")
    t = time.perf_counter()
    edges = star_edges(world, edge_samples)
    edge_seconds = time.perf_counter() - t
    fb = world.feedback()
    base = solve(world.mdp, fb, cfg)
    rec = {
        "grid": grid,
        "isolated_before": iso_before,
        "edge_seconds": edge_seconds,
        "baseline": {
            "seconds": base.seconds,
            "iterations": base.iterations,
            "status": base.status.name,
            "error": misprediction_error(world.mdp, base.theta, world.true_theta),
            "corr": reward_correlation(base.theta, world.true_theta),
        },
        "iterations": [],
    }
    prev = base
    for it in range(1, iterations + 1):
        t = time.perf_counter()
        fb.extend(op_p.preferences(per_iteration))
        items, _ = op_s.star_ratings(per_iteration, max_stars=10, bin_edges=edges)
        fb.extend(items)
        sample_seconds = time.perf_counter() - t

        def cold():
            return solve(world.mdp, fb, cfg)

        def warm():
            return solve(world.mdp, fb, cfg, state=prev.state)  # noqa: B023 (called in this iteration)

        if it % 2:
            rc, rw = cold(), warm()
        else:
            rw, rc = warm(), cold()
        iso = isolated_seconds(world)  # right after the solves: the same machine load
        row = {
            "iteration": it,
            "preferences": fb.preferences.n_rows,
            "star_ratings": fb.star_ratings.n_rows,
            "isolated": iso,
            "constraint_rows": fb.n_constraint_rows,
            "sample_seconds": sample_seconds,
            "theta_diff": float(np.abs(rc.theta - rw.theta).max()),
        }
        for tag, r in (("cold", rc), ("warm", rw)):
            row[tag] = {
                "seconds": r.seconds,
                "iterations": r.iterations,
                "evaluations": r.n_evaluations,
                "status": r.status.name,
                **residuals_json(r),
                "error": misprediction_error(world.mdp, r.theta, world.true_theta),
                "corr": reward_correlation(r.theta, world.true_theta),
                "error_rescaled": rescaled_error(world, r.theta),
                "nonzero": count_nonzero(multipliers_of(r)),
                "ratio": r.seconds / iso["median"],
            }
        rec["iterations"].append(row)
        if progress:
            progress(
                f"fig2 {grid}x{grid} seed {seed} it {it}: {row['preferences']}+{row['star_ratings']} items, "
                f"cold {rc.seconds:.1f}s ({rc.n_evaluations} evals, {rc.status.name}) "
                f"warm {rw.seconds:.1f}s ({rw.n_evaluations} evals, {rw.status.name}), "
                f"ratio {row['cold']['ratio']:.1f}/{row['warm']['ratio']:.1f}, "
                f"error {row['cold']['error']:.3f}/{row['warm']['error']:.3f}"
            )
        if on_iteration:
            on_iteration(rec)
        prev = rw
    rec["isolated_after"] = isolated_seconds(world)
    rec["done"] = True
    return rec


def summarize(runs: dict) -> dict:
    recs = [runs[s] for s in sorted(runs, key=int) if runs[s].get("iterations")]
    if not recs:
        return {}
    n_it = min(len(r["iterations"]) for r in recs)
    out = {"seeds": len(recs), "iterations": n_it, "per_iteration": []}
    for i in range(n_it):
        rows = [r["iterations"][i] for r in recs]
        entry = {
            "iteration": i + 1,
            "preferences": rows[0]["preferences"],
            "star_ratings": rows[0]["star_ratings"],
            "isolated_seconds": float(np.mean([x["isolated"]["median"] for x in rows])),
        }
        for tag in ("cold", "warm"):
            entry[f"{tag}_seconds"] = band([x[tag]["seconds"] for x in rows])["mean"]
            entry[f"{tag}_ratio"] = band([x[tag]["ratio"] for x in rows])["mean"]
            entry[f"{tag}_evaluations"] = float(np.mean([x[tag]["evaluations"] for x in rows]))
            entry[f"{tag}_error"] = float(np.mean([x[tag]["error"] for x in rows]))
            entry[f"{tag}_corr"] = float(np.mean([x[tag].get("corr", np.nan) for x in rows]))
            entry[f"{tag}_error_rescaled"] = float(
                np.mean([x[tag].get("error_rescaled", np.nan) for x in rows])
            )
            entry[f"{tag}_status"] = [x[tag]["status"] for x in rows]
            entry[f"{tag}_nonzero"] = float(np.mean([x[tag]["nonzero"]["total"] for x in rows]))
        entry["theta_diff"] = float(max(x["theta_diff"] for x in rows))
        out["per_iteration"].append(entry)
    after_first = out["per_iteration"][1:]
    out["cold_seconds_after_first"] = float(sum(e["cold_seconds"] for e in after_first))
    out["warm_seconds_after_first"] = float(sum(e["warm_seconds"] for e in after_first))
    out["cold_evaluations_after_first"] = float(sum(e["cold_evaluations"] for e in after_first))
    out["warm_evaluations_after_first"] = float(sum(e["warm_evaluations"] for e in after_first))
    out["isolated_seconds"] = float(np.mean([r["isolated_before"]["median"] for r in recs]))
    out["isolated_seconds_after"] = (
        float(np.mean([r["isolated_after"]["median"] for r in recs if "isolated_after" in r]))
        if all("isolated_after" in r for r in recs)
        else None
    )
    out["all_converged"] = all(
        s == "CONVERGED"
        for e in out["per_iteration"]
        for t in ("cold", "warm")
        for s in e[f"{t}_status"]
    )
    return out


def run(
    quick: bool = False,
    seeds: int | None = None,
    iterations: int | None = None,
    grid: int | None = None,
    per_iteration: int | None = None,
    out: Path | None = None,
    resume: bool = False,
    progress: Callable[[str], None] | None = None,
) -> dict:
    """Run experiment 2 and return ``{"config", "summary", "runs"}``.

    ``quick``: 12x12 grid, 1,000 + 1,000 items per iteration, 3 iterations.
    ``out``: JSON rewritten after every iteration; ``resume`` reuses finished seeds.
    """
    mode = mode_with(
        quick, QUICK, FULL, grid=grid, per_iteration=per_iteration, iterations=iterations
    )
    n_seeds = 1 if seeds is None else seeds
    config = {
        "experiment": "paper_fig2",
        "horizon": 20,
        "demonstrations": 2,
        "seeds": n_seeds,
        **mode,
        "solver": solver_config(MODEL),
    }
    return run_seeds(
        config,
        list(range(n_seeds)),
        lambda seed, on_partial: run_seed(
            seed,
            mode["grid"],
            mode["per_iteration"],
            mode["iterations"],
            mode["edge_samples"],
            on_iteration=on_partial,
            progress=progress,
        ),
        summarize,
        out,
        resume,
        is_done=lambda rec: bool(rec.get("done")),
    )


def table(result: dict) -> str:
    s = result["summary"]
    rows = [
        [
            e["iteration"],
            f"{e['preferences']}+{e['star_ratings']}",
            e["isolated_seconds"],
            e["cold_seconds"],
            e["warm_seconds"],
            e["cold_ratio"],
            e["warm_ratio"],
            f"{e['cold_evaluations']:.0f}/{e['warm_evaluations']:.0f}",
            f"{e['cold_error']:.4f}/{e['warm_error']:.4f}",
            e["cold_corr"],
            e["cold_error_rescaled"],
            f"{e['cold_nonzero']:.0f}",
            ",".join(sorted(set(e["cold_status"] + e["warm_status"]))),
        ]
        for e in s["per_iteration"]
    ]
    text = print_table(
        [
            "iteration",
            "prefs+stars",
            "isolated s",
            "cold s",
            "warm s",
            "cold/isolated",
            "warm/isolated",
            "evals cold/warm",
            "error cold/warm",
            "corr(θ, θ*)",
            "error θ rescaled",
            "non-zero mult.",
            "status",
        ],
        rows,
    )
    after = s["isolated_seconds_after"]
    line = (
        f"isolated IRL {s['isolated_seconds']:.3f}s before, "
        f"{'-' if after is None else format(after, '.3f')}s after; "
        f"iterations after the first: cold {s['cold_seconds_after_first']:.2f}s, "
        f"warm {s['warm_seconds_after_first']:.2f}s "
        f"(evaluations {s['cold_evaluations_after_first']:.0f} / {s['warm_evaluations_after_first']:.0f})"
    )
    print(line)
    return text + "\n" + line


def plot(result: dict, figdir: Path, prefix: str = "fig2") -> Path:
    plt = matplotlib_pyplot()
    figdir.mkdir(parents=True, exist_ok=True)
    s, cfg = result["summary"], result["config"]
    x = np.array([e["preferences"] + e["star_ratings"] for e in s["per_iteration"]])
    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(9, 3.4), dpi=90)
    w = 0.35 * (x[1] - x[0] if x.size > 1 else x[0])
    ax.bar(
        x - w / 2,
        [e["cold_ratio"] for e in s["per_iteration"]],
        width=w,
        label="cold (from scratch)",
        color="tab:blue",
    )
    ax.bar(
        x + w / 2,
        [e["warm_ratio"] for e in s["per_iteration"]],
        width=w,
        label="warm-started",
        color="tab:orange",
    )
    ax.axhspan(40, 60, color="grey", alpha=0.15, label="paper: 40-60x")
    ax.set_xlabel("total preferences + star ratings")
    ax.set_ylabel("solve time / isolated IRL time")
    ax.set_title(
        f"{cfg['grid']}x{cfg['grid']}, +{cfg['per_iteration']}+{cfg['per_iteration']} per iteration, "
        f"{cfg['solver'].get('model', 'constraints')} model",
        fontsize=9,
    )
    ax.set_xticks(x)
    ax.legend(fontsize=8)
    ax2.plot(
        x,
        [e["cold_seconds"] for e in s["per_iteration"]],
        "o-",
        label="cold [s]",
        color="tab:blue",
    )
    ax2.plot(
        x,
        [e["warm_seconds"] for e in s["per_iteration"]],
        "s--",
        label="warm [s]",
        color="tab:orange",
    )
    ax2.set_xlabel("total preferences + star ratings")
    ax2.set_ylabel("seconds per iteration")
    ax2.plot(
        x, [e["isolated_seconds"] for e in s["per_iteration"]], "k:", label="isolated IRL [s]"
    )
    ax2.set_yscale("log")
    ax2.set_title("wall time per iteration")
    ax2.set_xticks(x)
    ax2.legend(fontsize=8)
    return save_figure(fig, figdir, prefix)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="12x12 grid, 1,000 + 1,000 per iteration")
    ap.add_argument("--seeds", type=int, default=None, help="number of seeds (default 1)")
    ap.add_argument("--iterations", type=int, default=None, help="iterations (default 3)")
    ap.add_argument("--grid", type=int, default=None, help="grid side (full 32, quick 12)")
    ap.add_argument(
        "--per-iteration",
        type=int,
        default=None,
        help="preferences and star ratings added per iteration (full 10000, quick 1000)",
    )
    ap.add_argument(
        "--out",
        type=Path,
        default=None,
        help="results JSON (default benchmarks/results/fig2[_quick].json)",
    )
    ap.add_argument("--figures", type=Path, default=FIGURES, help="directory for the PNG")
    ap.add_argument("--resume", action="store_true", help="reuse finished seeds from --out")
    ap.add_argument(
        "--model",
        choices=("constraints", "likelihood"),
        default="constraints",
        help="learning model (default: the paper's constraints)",
    )
    args = ap.parse_args(argv)
    global MODEL
    MODEL = args.model
    name = ("fig2_quick" if args.quick else "fig2") + (
        "" if MODEL == "constraints" else f"_{MODEL}"
    )
    options = {
        "seeds": args.seeds,
        "iterations": args.iterations,
        "grid": args.grid,
        "per_iteration": args.per_iteration,
    }
    return run_and_report(run, table, plot, args, name, options)


if __name__ == "__main__":
    raise SystemExit(main())
