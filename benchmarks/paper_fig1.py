#!/usr/bin/env python3
"""Paper experiment 1 (section IV, Fig. 1): each feedback kind improves on MaxEnt IRL.

Setup per seed: 8x8 gridworld, T = 20, true reward per state uniform in
[0, 100], two expert demonstrations sampled from the true max-ent policy.
Iteration 0 solves from the demonstrations only (plain regularised MaxEnt IRL);
every further iteration adds, in separate runs per kind,

* ``oracle``: 5 oracle evaluations (true returns) of sampled trajectories,
* ``preference``: 100 preferences, pairs of sampled trajectories ordered by true return,
* ``star_rating``: 20 sampled trajectories rated 1..10 stars on a scale fixed
  once per seed from 20,000 uniform-policy returns (about equal counts per rating),

all trajectories sampled from a uniform policy.  At each iteration the problem is
solved twice: **cold** (from scratch, as in the paper) and **warm** (from the
previous iteration's warm :class:`SolverState`, as the ROS node does).  Reported:
misprediction error (mean and 2-sigma band over seeds, sigma = standard deviation
over seeds) for both, their largest difference, solve times, MaxEnt dual
evaluations, and the number of non-zero multipliers at the end (the paper saw
about 60 of 10,000 preference multipliers non-zero).  Diagnostics: the
correlation of learned and true reward, and the error after rescaling the
learned reward to the true reward's spread (preferences and ratings carry no
scale, and the scale is the max-ent policy's temperature).

Usage::

    PYTHONPATH=. python benchmarks/paper_fig1.py --quick          # < 1 minute
    PYTHONPATH=. python benchmarks/paper_fig1.py --resume         # full: 10 seeds (resumable)
    PYTHONPATH=. python benchmarks/paper_fig1.py --seeds 3 --iterations oracle=10,preference=20
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import (
    FIGURES,
    RESULTS,
    ResultFile,
    band,
    count_nonzero,
    make_world,
    matplotlib_pyplot,
    multipliers_of,
    paper_settings,
    print_table,
    save_figure,
    solver_config,
    star_edges,
)
from _common import rescaled_error as _rescaled_error
from _common import reward_correlation as _corr

from feedback_irl_ros.core import SolverSettings, solve
from feedback_irl_ros.core.metrics import misprediction_error

KINDS: tuple[str, ...] = ("oracle", "preference", "star_rating")
#: Items added per iteration (paper section IV).
PER_ITERATION = {"oracle": 5, "preference": 100, "star_rating": 20}
#: Full mode: 100 preference iterations reach the paper's 10,000 preferences.
FULL_ITERATIONS = {"oracle": 20, "preference": 100, "star_rating": 50}
FULL_SEEDS = 10
#: Quick mode: oracle needs ~13 iterations (65 > 64 states) to pin the reward down.
QUICK_ITERATIONS = {"oracle": 13, "preference": 4, "star_rating": 4}
QUICK_SEEDS = 3
#: Uniform-policy returns sampled to fix the star scale (quick / full).
EDGE_SAMPLES = {True: 5000, False: 20000}
GRID = 8
LABEL = {
    "oracle": "oracle evaluations",
    "preference": "preferences",
    "star_rating": "star ratings",
}


#: The learning model of the run (``--model``); the paper's is the constraints model.
MODEL = "constraints"
#: Under the likelihood model a cold solve every this many iterations (warm ones every iteration):
#: its cold solves take seconds each, and the node only ever runs warm ones.
LIKELIHOOD_COLD_EVERY = 10


def settings() -> SolverSettings:
    return paper_settings(MODEL)


def _add(world, kind: str, op, edges, n: int, fb) -> None:
    if kind == "oracle":
        fb.extend(op.oracle(n))
    elif kind == "preference":
        fb.extend(op.preferences(n))
    else:
        items, _ = op.star_ratings(n, max_stars=10, bin_edges=edges)
        fb.extend(items)


def run_one(
    kind: str,
    seed: int,
    iterations: int,
    progress: Callable[[str], None] | None = None,
    edge_samples: int = 20000,
) -> dict:
    """One seed of one feedback kind: per-iteration errors, times and multiplier counts."""
    world = make_world(GRID, seed)
    op = world.operator(kind)
    edges = star_edges(world, edge_samples) if kind == "star_rating" else None
    fb = world.feedback()
    cfg = settings()
    base = solve(world.mdp, fb, cfg)
    err0 = misprediction_error(world.mdp, base.theta, world.true_theta)
    rec = {
        "n_items": [0],
        "error_cold": [err0],
        "error_warm": [err0],
        "seconds_cold": [base.seconds],
        "seconds_warm": [base.seconds],
        "iterations_cold": [base.iterations],
        "iterations_warm": [base.iterations],
        "evaluations_cold": [base.n_evaluations],
        "evaluations_warm": [base.n_evaluations],
        "status_cold": [base.status.name],
        "status_warm": [base.status.name],
        "theta_diff": [0.0],
        "nonzero_cold": [0],
        "nonzero_warm": [0],
        "corr_cold": [_corr(base.theta, world.true_theta)],
        "error_rescaled_cold": [_rescaled_error(world, base.theta)],
    }
    if edges is not None:
        rec["star_edges"] = edges.tolist()
    prev = base
    cold_every = 1 if MODEL == "constraints" else LIKELIHOOD_COLD_EVERY
    rc = None
    for it in range(1, iterations + 1):
        _add(world, kind, op, edges, PER_ITERATION[kind], fb)

        def cold():
            return solve(world.mdp, fb, cfg)

        def warm():
            return solve(world.mdp, fb, cfg, state=prev.state)  # noqa: B023 (called in this iteration)

        with_cold = it % cold_every == 0 or it == iterations or it == 1
        # alternate the order so neither variant systematically runs on a warmer cache
        if not with_cold:
            rc, rw = None, warm()
        elif it % 2:
            rc, rw = cold(), warm()
        else:
            rw, rc = warm(), cold()
        ew = misprediction_error(world.mdp, rw.theta, world.true_theta)
        ec = misprediction_error(world.mdp, rc.theta, world.true_theta) if rc is not None else None
        rec["n_items"].append(it * PER_ITERATION[kind])
        for tag, r, e in (("cold", rc, ec), ("warm", rw, ew)):
            rec[f"error_{tag}"].append(e)
            rec[f"seconds_{tag}"].append(None if r is None else r.seconds)
            rec[f"iterations_{tag}"].append(None if r is None else r.iterations)
            rec[f"evaluations_{tag}"].append(None if r is None else r.n_evaluations)
            rec[f"status_{tag}"].append(None if r is None else r.status.name)
            rec[f"nonzero_{tag}"].append(
                None if r is None else count_nonzero(multipliers_of(r))["total"]
            )
        rec["theta_diff"].append(None if rc is None else float(np.abs(rc.theta - rw.theta).max()))
        rec["corr_cold"].append(_corr((rc or rw).theta, world.true_theta))
        rec["error_rescaled_cold"].append(_rescaled_error(world, (rc or rw).theta))
        prev = rw
    rec["final_nonzero_cold"] = (
        count_nonzero(multipliers_of(rc)) if iterations and rc is not None else {}
    )
    rec["final_nonzero_warm"] = count_nonzero(multipliers_of(rw)) if iterations else {}
    rec["final_rows"] = int(fb.n_constraint_rows)
    rec["theta_finite"] = bool(np.all(np.isfinite(prev.theta)))
    if progress:
        cold_s = sum(t for t in rec["seconds_cold"][1:] if t is not None)
        progress(
            f"fig1 {MODEL} {kind:11s} seed {seed:2d}: error {rec['error_cold'][0]:.3f} -> "
            f"{rec['error_cold'][-1]:.3f} (warm {rec['error_warm'][-1]:.3f}), cold {cold_s:.1f}s "
            f"warm {sum(rec['seconds_warm'][1:]):.1f}s, non-zero multipliers {rec['nonzero_cold'][-1]}"
        )
    return rec


def summarize(runs: dict) -> dict:
    """Per kind: bands over seeds and end-of-run figures."""
    out = {}
    for kind, by_seed in runs.items():
        recs = [by_seed[s] for s in sorted(by_seed, key=int)]
        if not recs:
            continue

        def arr(
            key: str,
        ) -> np.ndarray:  # iterations without a cold solve (likelihood model) are NaN
            return np.array(
                [[np.nan if v is None else v for v in r[key]] for r in recs],  # noqa: B023
                dtype=float,
            )

        ec = arr("error_cold")
        ew = np.array([r["error_warm"] for r in recs])
        sc = arr("seconds_cold")
        sw = np.array([r["seconds_warm"] for r in recs])
        evc = arr("evaluations_cold")
        evw = np.array([r["evaluations_warm"] for r in recs])
        corr = np.array([r["corr_cold"] for r in recs])
        resc = np.array([r["error_rescaled_cold"] for r in recs])
        nz = np.array([r["nonzero_cold"][-1] or 0 for r in recs])
        statuses = [
            s for r in recs for s in r["status_cold"][1:] + r["status_warm"][1:] if s is not None
        ]
        out[kind] = {
            "seeds": [int(s) for s in sorted(by_seed, key=int)],
            "per_iteration": PER_ITERATION[kind],
            "n_items": recs[0]["n_items"],
            "error_cold": band(ec),
            "error_warm": band(ew),
            "seconds_cold": band(sc),
            "seconds_warm": band(sw),
            "evaluations_cold": band(evc),
            "evaluations_warm": band(evw),
            "corr_cold": band(corr),
            "error_rescaled_cold": band(resc),
            "last_corr_mean": float(corr[:, -1].mean()),
            "last_error_rescaled_mean": float(resc[:, -1].mean()),
            "total_seconds_cold": float(np.nansum(sc[:, 1:])),
            "total_seconds_warm": float(sw[:, 1:].sum()),
            "total_evaluations_cold": int(np.nansum(evc[:, 1:])),
            "total_evaluations_warm": int(evw[:, 1:].sum()),
            "max_error_diff_cold_warm": float(np.nanmax(np.abs(ec - ew))),
            "max_theta_diff_cold_warm": float(
                max(max(t for t in r["theta_diff"] if t is not None) for r in recs)
            ),
            "model": MODEL,
            "final_nonzero": {
                "mean": float(nz.mean()),
                "min": int(nz.min()),
                "max": int(nz.max()),
                "of_rows": int(recs[0]["final_rows"]),
            },
            "not_converged": int(sum(s != "CONVERGED" for s in statuses)),
            "solves": len(statuses),
            "first_error_mean": float(ec[:, 1].mean())
            if ec.shape[1] > 1
            else float(ec[:, 0].mean()),
            "baseline_error_mean": float(ec[:, 0].mean()),
            "last_error_mean": float(ec[:, -1].mean()),
        }
    return out


def run(
    quick: bool = False,
    seeds: int | None = None,
    iterations: dict | None = None,
    out: Path | None = None,
    resume: bool = False,
    kinds: tuple[str, ...] = KINDS,
    progress: Callable[[str], None] | None = None,
) -> dict:
    """Run experiment 1 and return ``{"config", "summary", "runs"}``.

    Parameters
    ----------
    quick : bool
        3 seeds and a few iterations (under a minute).
    seeds : int, optional
        Number of seeds (0..seeds-1).
    iterations : dict, optional
        Iterations per kind (overrides the mode's defaults for the kinds given).
    out : Path, optional
        JSON results file, rewritten after every (kind, seed); None writes nothing.
    resume : bool
        Reuse finished (kind, seed) runs from ``out`` if its config matches.
    """
    n_seeds = seeds if seeds is not None else (QUICK_SEEDS if quick else FULL_SEEDS)
    iters = dict(QUICK_ITERATIONS if quick else FULL_ITERATIONS)
    iters.update(iterations or {})
    config = {
        "experiment": "paper_fig1",
        "grid": GRID,
        "horizon": 20,
        "demonstrations": 2,
        "seeds": n_seeds,
        "iterations": {k: iters[k] for k in kinds},
        "per_iteration": PER_ITERATION,
        "solver": solver_config(MODEL),
        "star_edges_samples": EDGE_SAMPLES[quick],
    }
    store = ResultFile(out, config, resume=resume)
    runs: dict = {k: {} for k in kinds}
    for kind in kinds:
        for seed in range(n_seeds):
            key = f"{kind}/{seed}"
            if store.has(key):
                runs[kind][str(seed)] = store.get(key)
                continue
            runs[kind][str(seed)] = run_one(kind, seed, iters[kind], progress, EDGE_SAMPLES[quick])
            store.put(key, runs[kind][str(seed)], summarize(runs))
    summary = summarize(runs)
    store.write(summary)
    return {"config": config, "summary": summary, "runs": runs}


# ------------------------------------------------------------------ reporting
def table(result: dict) -> str:
    rows = []
    for kind, s in result["summary"].items():
        rows.append(
            [
                kind,
                s["n_items"][-1],
                len(s["seeds"]),
                s["baseline_error_mean"],
                s["first_error_mean"],
                s["last_error_mean"],
                s["error_cold"]["std"][-1],
                s["last_corr_mean"],
                s["last_error_rescaled_mean"],
                s["max_error_diff_cold_warm"],
                s["total_seconds_cold"],
                s["total_seconds_warm"],
                f"{s['total_evaluations_cold']}/{s['total_evaluations_warm']}",
                f"{s['final_nonzero']['mean']:.1f} ({s['final_nonzero']['min']}-{s['final_nonzero']['max']})"
                f" of {s['final_nonzero']['of_rows']}",
                f"{s['not_converged']}/{s['solves']}",
            ]
        )
    return print_table(
        [
            "kind",
            "items",
            "seeds",
            "err demo-only",
            "err it 1",
            "err last",
            "sd last",
            "corr(θ, θ*) last",
            "err last, θ rescaled",
            "max |cold-warm| err",
            "cold s",
            "warm s",
            "evals cold/warm",
            "non-zero mult. (end)",
            "not converged",
        ],
        rows,
    )


def plot(result: dict, figdir: Path, prefix: str = "fig1") -> list[Path]:
    plt = matplotlib_pyplot()
    figdir.mkdir(parents=True, exist_ok=True)
    paths = []
    colors = {"oracle": "tab:green", "preference": "tab:blue", "star_rating": "tab:orange"}
    summary = result["summary"]
    for kind, s in summary.items():
        x = np.array(s["n_items"])
        fig, (ax, ax2) = plt.subplots(1, 2, figsize=(9, 3.4), dpi=90)
        e = s["error_cold"]
        ax.fill_between(x, e["lo"], e["hi"], color=colors[kind], alpha=0.25, label="cold ±2σ")
        ax.plot(x, e["mean"], color=colors[kind], lw=2, label="cold (from scratch)")
        ax.plot(x, s["error_warm"]["mean"], "k--", lw=1, label="warm-started")
        ax.plot(
            x,
            s["error_rescaled_cold"]["mean"],
            ":",
            color="grey",
            lw=1.5,
            label="cold, θ rescaled to true spread",
        )
        ax.axhline(0.0, color="grey", lw=0.5)
        ax.set_xlabel(f"number of {LABEL[kind]}")
        ax.set_ylabel("misprediction error")
        ax.set_title(f"{LABEL[kind]}: {len(s['seeds'])} seeds, 8x8")
        ax.legend(fontsize=8)
        for tag, style in (("cold", "-"), ("warm", "--")):
            t = s[f"seconds_{tag}"]
            ax2.plot(
                x[1:],
                t["mean"][1:],
                style,
                color=colors[kind] if tag == "cold" else "k",
                label=tag,
            )
        ax2.set_xlabel(f"number of {LABEL[kind]}")
        ax2.set_ylabel("solve time per iteration [s]")
        ax2.set_title("solve time (mean over seeds)")
        ax2.legend(fontsize=8)
        paths.append(save_figure(fig, figdir, f"{prefix}_{kind}"))
    fig, axes = plt.subplots(
        1, len(summary), figsize=(3.6 * len(summary), 3.2), dpi=90, sharey=True
    )
    axes = np.atleast_1d(axes)
    for ax, (kind, s) in zip(axes, summary.items()):
        x = np.array(s["n_items"])
        e = s["error_cold"]
        ax.fill_between(x, e["lo"], e["hi"], color=colors[kind], alpha=0.25)
        ax.plot(x, e["mean"], color=colors[kind], lw=2)
        ax.axhline(0.0, color="grey", lw=0.5)
        ax.set_xlabel(f"number of {LABEL[kind]}")
        ax.set_title(LABEL[kind])
    axes[0].set_ylabel("misprediction error (mean ±2σ)")
    fig.suptitle("Fig. 1 reproduction: 8x8 gridworld, 2 demonstrations + feedback", fontsize=10)
    paths.append(save_figure(fig, figdir, f"{prefix}_combined"))
    return paths


def plot_models(results: dict, figdir: Path, prefix: str = "fig1") -> Path:
    """Both models' error curves per kind (``results``: model name -> result of :func:`run`)."""
    plt = matplotlib_pyplot()
    figdir.mkdir(parents=True, exist_ok=True)
    kinds = [k for k in KINDS if all(k in r["summary"] for r in results.values())]
    fig, axes = plt.subplots(
        1, len(kinds), figsize=(3.8 * len(kinds), 3.3), dpi=90, sharey=True, squeeze=False
    )
    styles = {
        "constraints": ("k", "constraints (the paper's), cold"),
        "likelihood": ("tab:blue", "likelihood, warm"),
    }
    for ax, kind in zip(axes[0], kinds):
        for model, result in results.items():
            s = result["summary"][kind]
            x = np.array(s["n_items"])
            e = s["error_cold"] if model == "constraints" else s["error_warm"]
            color, label = styles.get(model, ("tab:red", model))
            ax.fill_between(x, e["lo"], e["hi"], color=color, alpha=0.15)
            ax.plot(x, e["mean"], color=color, lw=2, label=label)
            if model != "constraints":
                c = np.array(s["error_cold"]["mean"], dtype=float)
                ax.plot(x, c, "o", color=color, ms=3, label="likelihood, cold")
        ax.axhline(0.0, color="grey", lw=0.5)
        ax.set_xlabel(f"number of {LABEL[kind]}")
        ax.set_title(LABEL[kind])
    axes[0][0].set_ylabel("misprediction error (mean ±2σ)")
    axes[0][0].legend(fontsize=7)
    fig.suptitle(
        "Fig. 1, both models: 8x8 gridworld, 2 demonstrations + clean feedback", fontsize=10
    )
    return save_figure(fig, figdir, f"{prefix}_models")


def _parse_iterations(text: str | None) -> dict | None:
    if not text:
        return None
    if text.isdigit():
        return {k: int(text) for k in KINDS}
    out = {}
    for part in text.split(","):
        k, _, v = part.partition("=")
        if k not in KINDS or not v.isdigit():
            raise SystemExit(
                f"--iterations: expected N or kind=N[,kind=N] with kind in {KINDS}, got {part!r}"
            )
        out[k] = int(v)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument(
        "--quick", action="store_true", help="3 seeds, few iterations (under a minute)"
    )
    ap.add_argument("--seeds", type=int, default=None, help="number of seeds (full: 10)")
    ap.add_argument(
        "--iterations",
        default=None,
        help="N for every kind, or kind=N,... (full: oracle=20,preference=100,star_rating=50)",
    )
    ap.add_argument(
        "--kinds", default=",".join(KINDS), help="comma-separated subset of " + ",".join(KINDS)
    )
    ap.add_argument(
        "--out",
        type=Path,
        default=None,
        help="results JSON (default benchmarks/results/fig1[_quick].json); figures go to "
        "benchmarks/figures/",
    )
    ap.add_argument("--figures", type=Path, default=FIGURES, help="directory for the PNGs")
    ap.add_argument("--resume", action="store_true", help="reuse finished runs from --out")
    ap.add_argument(
        "--model",
        choices=("constraints", "likelihood"),
        default="constraints",
        help="learning model (default: the paper's constraints); the likelihood run also draws "
        "<figures>/fig1_models.png against the constraints results, when they exist",
    )
    args = ap.parse_args(argv)
    global MODEL
    MODEL = args.model
    kinds = tuple(k for k in args.kinds.split(",") if k)
    for k in kinds:
        if k not in KINDS:
            raise SystemExit(f"--kinds: unknown kind {k!r}")
    name = ("fig1_quick" if args.quick else "fig1") + (
        "" if MODEL == "constraints" else f"_{MODEL}"
    )
    out = args.out or RESULTS / f"{name}.json"
    t0 = time.perf_counter()
    result = run(
        quick=args.quick,
        seeds=args.seeds,
        iterations=_parse_iterations(args.iterations),
        out=out,
        resume=args.resume,
        kinds=kinds,
        progress=lambda m: print(m, flush=True),
    )
    table(result)
    paths = plot(result, args.figures, prefix=name)
    other = RESULTS / ("fig1_quick.json" if args.quick else "fig1.json")
    if MODEL != "constraints" and other.exists() and not args.out:
        import json

        paths.append(
            plot_models(
                {"constraints": json.loads(other.read_text()), MODEL: result},
                args.figures,
                prefix="fig1_quick" if args.quick else "fig1",
            )
        )
    print(f"wrote {out} and {', '.join(str(p) for p in paths)} in {time.perf_counter() - t0:.1f}s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
