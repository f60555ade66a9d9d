#!/usr/bin/env python3
"""Noisy-operator study: the paper's constraints against the probabilistic (likelihood) model.

Setup per seed: 8x8 gridworld, T = 20, true reward uniform in [0, 100] per state,
two expert demonstrations from the true max-ent policy, then one of three feedback
sets of uniform-policy segments (20 steps):

``preference``   2,000 preferences;
``star_rating``  500 star ratings (1..10, scale fixed from 5,000 uniform-policy returns);
``mixed``        1,000 preferences + 250 star ratings + 50 oracle values.

At noise level ``f`` exactly ``round(f * n)`` items of each kind are corrupted:

* preferences: the pair is flipped (pairs of equal true return are never chosen);
* star ratings: the rating moves by a uniformly drawn offset in {-2, -1, +1, +2},
  clipped to 1..10 (if clipping undoes the change the opposite offset is used);
* oracle values (mixed only) are measured with Gaussian noise of standard deviation
  ``f`` times the spread (standard deviation) of uniform-policy returns.

Each set is solved by every model setting (default: the likelihood model, the paper's
hard constraints as ``learn`` uses them, and the constraints with the multiplier cap
0.1 that the earlier study recommended).  Reported per cell: the misprediction error
and the argmax disagreement (mean and 2-sigma band over seeds), the status, the
conflict list against the injected items (precision, recall and the base rate a random
list would reach), and for the likelihood model the learned noise against the true
one, both as the probability of a wrong answer:

* preferences: ``eps / 2`` against ``f``;
* star ratings: ``eps (L - 1) / L`` against ``f`` (the offsets are not uniform lapses,
  so this compares the rates only);
* oracle values: ``sigma`` against the true standard deviation.

Seeds 100-104 are the tuning seeds (``--tune``); the figures in benchmarks/README.md
come from seeds 0-4, which no setting was tuned on.

Usage::

    PYTHONPATH=. python benchmarks/noisy_operator.py --quick     # ~1 minute
    PYTHONPATH=. python benchmarks/noisy_operator.py             # 5 seeds, 6 noise levels, 3 sets, 3 settings
    PYTHONPATH=. python benchmarks/noisy_operator.py --tune --settings likelihood --noise 0,0.2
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
    run_and_report,
    run_seeds,
    save_figure,
    star_edges,
    stream_rng,
)

from feedback_irl_ros.core import FeedbackItem, SolverSettings, solve
from feedback_irl_ros.core.metrics import argmax_disagreement, misprediction_error
from feedback_irl_ros.core.sampling import sample_trajectories, uniform_policy

GRID = 8
MAX_STARS = 10
#: Items of each kind in each feedback set.
SETS = {
    "preference": {"preference": 2000},
    "star_rating": {"star_rating": 500},
    "mixed": {"preference": 1000, "star_rating": 250, "oracle": 50},
}
QUICK_SETS = {
    "preference": {"preference": 500},
    "star_rating": {"star_rating": 150},
    "mixed": {"preference": 250, "star_rating": 75, "oracle": 20},
}
#: Model settings by name.
SETTINGS = {
    "likelihood": SolverSettings(model="likelihood"),
    "hard": SolverSettings(model="constraints"),
    "C=0.1": SolverSettings(model="constraints", multiplier_cap=0.1),
}
FULL = {
    "seeds": [0, 1, 2, 3, 4],
    "noise": [0.0, 0.1, 0.2, 0.25, 0.3, 0.4],
    "settings": list(SETTINGS),
}
QUICK = {"seeds": [0, 1], "noise": [0.0, 0.2], "settings": ["likelihood", "hard"]}
TUNE_SEEDS = [100, 101, 102, 103, 104]
#: Bound on one solve: hard constraints on contradictory data can take long to be declared infeasible.
MAX_SECONDS = 60.0


def make_set(world, name: str, f: float, counts: dict, edges: np.ndarray, spread: float):
    """One noisy feedback set; returns it, the injected ``(kind, index)`` and the true noise."""
    fb = world.feedback()
    rng = np.random.default_rng([int(world.seed), 99, round(1000 * f), len(name)])
    theta = world.true_theta
    injected: set = set()
    op = world.operator("noise")  # the same clean items at every noise level of a seed
    if counts.get("preference"):
        n = counts["preference"]
        prefs = op.preferences(n)
        distinct = np.flatnonzero(
            [abs(p.counts[0].dot(theta) - p.counts[1].dot(theta)) > 1e-9 for p in prefs]
        )
        n_flip = min(round(f * n), distinct.size)
        flip = set(rng.choice(distinct, size=n_flip, replace=False).tolist()) if n_flip else set()
        for i, p in enumerate(prefs):
            pair = (p.counts[1], p.counts[0]) if i in flip else p.counts
            fb.add(FeedbackItem("preference", pair, item_id=f"p{i}", source="station"))
        injected |= {("preference", int(i)) for i in flip}
    if counts.get("star_rating"):
        n = counts["star_rating"]
        stars, _ = op.star_ratings(n, max_stars=MAX_STARS, bin_edges=edges)
        n_mis = round(f * n)
        mis = set(rng.choice(n, size=n_mis, replace=False).tolist()) if n_mis else set()
        for i, s in enumerate(stars):
            v = int(s.value)
            if i in mis:
                off = int(rng.choice([-2, -1, 1, 2]))
                nv = int(np.clip(v + off, 1, MAX_STARS))
                v = nv if nv != v else int(np.clip(v - off, 1, MAX_STARS))
            fb.add(
                FeedbackItem("star_rating", s.counts, float(v), item_id=f"s{i}", source="station")
            )
        injected |= {("star_rating", int(i)) for i in mis}
    sigma = f * spread
    if counts.get("oracle"):
        for i, o in enumerate(op.oracle(counts["oracle"])):
            fb.add(
                FeedbackItem(
                    "oracle",
                    o.counts,
                    float(o.value + rng.normal(0.0, sigma) if sigma else o.value),
                    item_id=f"o{i}",
                    source="meter",
                )
            )
    return fb, injected, {"wrong_answer": f, "oracle_sigma": sigma}


def score(conflicts, injected: set, n_items: dict) -> dict:
    """Precision and recall of the conflict list against the injected items, per kind and overall."""
    found = {(c.kind, int(c.index)) for c in conflicts}
    out = {}
    kinds = [k for k in ("preference", "star_rating") if n_items.get(k)]
    for kind in kinds + ["all"]:
        f = (
            {x for x in found if x[0] in kinds}
            if kind == "all"
            else {x for x in found if x[0] == kind}
        )
        inj = injected if kind == "all" else {x for x in injected if x[0] == kind}
        tp = len(f & inj)
        total = sum(n_items[k] for k in kinds) if kind == "all" else n_items[kind]
        out[kind] = {
            "found": len(f),
            "injected": len(inj),
            "true_positives": tp,
            "precision": tp / len(f) if f else None,
            "recall": tp / len(inj) if inj else None,
            "base_rate": len(inj) / total if total else None,
        }
    return out


def learned_noise(result) -> dict:
    """The likelihood model's learned noise as wrong-answer probabilities (see the module docstring)."""
    out: dict = {}
    for est in result.noise:
        if est.kind == "preference":
            out["preference"] = {
                "wrong_answer": est.error_rate / 2,
                "rationality": est.rationality,
                "rationality_interval": est.rationality_interval,
            }
        elif est.kind == "star_rating":
            n_levels = max(int(np.asarray(result.levels).size), 2)
            out["star_rating"] = {
                "wrong_answer": est.error_rate * (n_levels - 1) / n_levels,
                "rationality": est.rationality,
                "rationality_interval": est.rationality_interval,
            }
        elif est.kind == "oracle":
            out["oracle"] = {"sigma": est.noise_scale, "sigma_interval": est.noise_scale_interval}
    return out


def run_seed(
    seed: int,
    noise: list,
    settings: list,
    sets: dict,
    progress: Callable[[str], None] | None = None,
) -> dict:
    world = make_world(GRID, seed)
    edges = star_edges(world, 5000)
    rng = stream_rng(seed, "edges")
    returns = np.array(
        [
            world.operator("edges").value(t)
            for t in sample_trajectories(world.mdp, uniform_policy(world.mdp), 2000, rng)
        ]
    )
    spread = float(np.std(returns))
    base = solve(world.mdp, world.feedback(), SolverSettings(model="likelihood"))
    base_c = solve(world.mdp, world.feedback(), SolverSettings(model="constraints"))
    rec: dict = {
        "cases": [],
        "spread": spread,
        "baseline_error": misprediction_error(world.mdp, base.theta, world.true_theta),
        "baseline_error_constraints": misprediction_error(
            world.mdp, base_c.theta, world.true_theta
        ),
    }
    for f in noise:
        for set_name, counts in sets.items():
            fb, injected, truth = make_set(world, set_name, f, counts, edges, spread)
            n_items = {k: counts.get(k, 0) for k in ("preference", "star_rating", "oracle")}
            for name in settings:
                r = solve(world.mdp, fb, SETTINGS[name], max_seconds=MAX_SECONDS)
                finite = bool(np.all(np.isfinite(r.theta)))
                err = misprediction_error(world.mdp, r.theta, world.true_theta) if finite else None
                dis = argmax_disagreement(world.mdp, r.theta, world.true_theta) if finite else None
                case = {
                    "noise": f,
                    "set": set_name,
                    "setting": name,
                    "status": r.status.name,
                    "converged": r.status.name == "CONVERGED",
                    "error": err,
                    "disagreement": dis,
                    "seconds": r.seconds,
                    "evaluations": r.n_evaluations,
                    "iterations": r.iterations,
                    "theta_norm": float(np.linalg.norm(r.theta - r.theta.mean())),
                    "conflicts": score(r.conflicts, injected, n_items),
                    "truth": truth,
                    "learned": learned_noise(r) if r.model == "likelihood" else None,
                }
                rec["cases"].append(case)
                if progress:
                    a = case["conflicts"]["all"]
                    prec = "-" if a["precision"] is None else f"{a['precision']:.2f}"
                    reca = "-" if a["recall"] is None else f"{a['recall']:.2f}"
                    progress(
                        f"seed {seed} noise {f:.2f} {set_name:11s} {name:10s}: {r.status.name} error "
                        f"{'-' if err is None else round(err, 3)} conflicts {a['found']} (injected "
                        f"{a['injected']}) P {prec} R {reca} {r.seconds:.1f}s"
                    )
    return rec


def summarize(runs: dict, noise: list, settings: list, sets: dict) -> dict:
    recs = [runs[s] for s in sorted(runs, key=int)]
    out: dict = {
        "settings": settings,
        "noise": noise,
        "sets": list(sets),
        "cells": [],
        "baseline_error": float(np.mean([r["baseline_error"] for r in recs])) if recs else None,
        "baseline_error_constraints": float(
            np.mean([r["baseline_error_constraints"] for r in recs])
        )
        if recs
        else None,
    }
    for set_name in sets:
        for f in noise:
            for name in settings:
                cases = [
                    c
                    for r in recs
                    for c in r["cases"]
                    if c["noise"] == f and c["setting"] == name and c["set"] == set_name
                ]
                if not cases:
                    continue
                errs = [c["error"] for c in cases if c["error"] is not None]
                dis = [c["disagreement"] for c in cases if c["disagreement"] is not None]
                cell: dict = {
                    "set": set_name,
                    "noise": f,
                    "setting": name,
                    "n": len(cases),
                    "error": band(errs) if errs else None,
                    "disagreement": band(dis) if dis else None,
                    "converged": sum(c["converged"] for c in cases),
                    "statuses": sorted({c["status"] for c in cases}),
                    "seconds": float(np.mean([c["seconds"] for c in cases])),
                }
                for kind in cases[0]["conflicts"]:
                    tp = sum(c["conflicts"][kind]["true_positives"] for c in cases)
                    found = sum(c["conflicts"][kind]["found"] for c in cases)
                    inj = sum(c["conflicts"][kind]["injected"] for c in cases)
                    cell[kind] = {
                        "found": found,
                        "injected": inj,
                        "true_positives": tp,
                        "precision": tp / found if found else None,
                        "recall": tp / inj if inj else None,
                        "base_rate": float(
                            np.mean([c["conflicts"][kind]["base_rate"] for c in cases])
                        ),
                    }
                learned = [c["learned"] for c in cases if c["learned"]]
                if learned:
                    est: dict = {}
                    for kind in ("preference", "star_rating"):
                        vals = [lv[kind]["wrong_answer"] for lv in learned if kind in lv]
                        if vals:
                            est[kind] = {
                                "learned": float(np.mean(vals)),
                                "true": f,
                                "rationality": float(
                                    np.median(
                                        [lv[kind]["rationality"] for lv in learned if kind in lv]
                                    )
                                ),
                            }
                    vals = [lv["oracle"]["sigma"] for lv in learned if "oracle" in lv]
                    if vals:
                        est["oracle"] = {
                            "learned": float(np.mean(vals)),
                            "true": float(np.mean([c["truth"]["oracle_sigma"] for c in cases])),
                        }
                    cell["noise_estimates"] = est
                out["cells"].append(cell)
    return out


def run(
    quick: bool = False,
    seeds: list | None = None,
    noise: list | None = None,
    settings: list | None = None,
    out: Path | None = None,
    resume: bool = False,
    progress: Callable[[str], None] | None = None,
) -> dict:
    """Run the study and return ``{"config", "summary", "runs"}``.

    Precision and recall in the summary pool the true positives of all seeds of a cell.
    """
    mode = mode_with(quick, QUICK, FULL, seeds=seeds, noise=noise, settings=settings)
    sets = QUICK_SETS if quick else SETS
    config = {
        "experiment": "noisy_operator",
        "grid": GRID,
        "horizon": 20,
        "demonstrations": 2,
        "sets": sets,
        "max_seconds": MAX_SECONDS,
        **mode,
    }
    return run_seeds(
        config,
        mode["seeds"],
        lambda seed, _: run_seed(seed, mode["noise"], mode["settings"], sets, progress),
        lambda runs: summarize(runs, mode["noise"], mode["settings"], sets),
        out,
        resume,
    )


def _f(x, digits: int = 2) -> str:
    return "-" if x is None else f"{x:.{digits}f}"


def _band(b) -> str:
    if b is None:
        return "-"
    return f"{np.ravel(b['mean'])[0]:.3f} ± {2 * np.ravel(b['std'])[0]:.3f}"


def table(result: dict) -> str:
    rows = []
    for c in result["summary"]["cells"]:
        est = c.get("noise_estimates") or {}
        noise_txt = (
            "; ".join(f"{k[:4]} {v['learned']:.3g}/{v['true']:.3g}" for k, v in est.items()) or "-"
        )
        rows.append(
            [
                c["set"],
                f"{c['noise']:.2f}",
                c["setting"],
                _band(c["error"]),
                _band(c["disagreement"]),
                f"{c['converged']}/{c['n']}",
                f"{c['all']['found']}/{c['all']['injected']}",
                _f(c["all"]["precision"]),
                _f(c["all"]["recall"]),
                _f(c["all"]["base_rate"]),
                noise_txt,
                f"{c['seconds']:.2f}",
            ]
        )
    print(
        f"demonstrations only: mean error {result['summary']['baseline_error']:.3f} (likelihood model), "
        f"{result['summary']['baseline_error_constraints']:.3f} (constraints model)"
    )
    return print_table(
        [
            "set",
            "noise",
            "setting",
            "error (±2σ)",
            "argmax disagreement",
            "converged",
            "conflicts/injected",
            "precision",
            "recall",
            "base rate",
            "learned/true noise",
            "s/solve",
        ],
        rows,
    )


def plot(result: dict, figdir: Path, prefix: str = "noisy_operator") -> Path:
    """Error per set and setting against the noise level, conflict precision/recall and learned noise."""
    plt = matplotlib_pyplot()
    figdir.mkdir(parents=True, exist_ok=True)
    s = result["summary"]
    sets = s["sets"]
    fig, axes = plt.subplots(2, len(sets), figsize=(4.2 * len(sets), 7.0), dpi=90, squeeze=False)
    colors = {"likelihood": "C0", "hard": "k", "C=0.1": "C1"}
    for j, set_name in enumerate(sets):
        ax, ax2 = axes[0][j], axes[1][j]
        for name in s["settings"]:
            cells = [
                c
                for c in s["cells"]
                if c["set"] == set_name and c["setting"] == name and c["error"]
            ]
            if not cells:
                continue
            x = np.array([c["noise"] for c in cells])
            m = np.array([np.ravel(c["error"]["mean"])[0] for c in cells])
            sd = np.array([np.ravel(c["error"]["std"])[0] for c in cells])
            color = colors.get(name)
            ax.plot(x, m, "-o", ms=4, label=name, color=color)
            ax.fill_between(x, m - 2 * sd, m + 2 * sd, alpha=0.12, color=color)
            noisy = [c for c in cells if c["noise"] > 0]
            if name == "likelihood" and noisy:
                xs = [c["noise"] for c in noisy]
                ax2.plot(
                    xs,
                    [
                        np.nan if c["all"]["precision"] is None else c["all"]["precision"]
                        for c in noisy
                    ],
                    "-o",
                    color="C0",
                    ms=4,
                    label="conflict precision",
                )
                ax2.plot(
                    xs,
                    [np.nan if c["all"]["recall"] is None else c["all"]["recall"] for c in noisy],
                    ":s",
                    color="C0",
                    ms=4,
                    label="conflict recall",
                )
                ax2.plot(
                    xs, [c["all"]["base_rate"] for c in noisy], "k--", lw=1, label="base rate"
                )
                for kind, style in (("preference", "^"), ("star_rating", "v")):
                    est = [
                        (c["noise"], c["noise_estimates"][kind]["learned"])
                        for c in noisy
                        if kind in c.get("noise_estimates", {})
                    ]
                    if est:
                        ax2.plot(
                            *zip(*est),
                            style,
                            color="C2",
                            ms=6,
                            ls="-",
                            lw=0.8,
                            label=f"learned wrong-answer rate ({kind})",
                        )
                ax2.plot([0, max(xs)], [0, max(xs)], color="C2", lw=0.6, ls=":", label="true rate")
        if s.get("baseline_error") is not None:
            ax.axhline(
                s["baseline_error"], color="grey", ls="--", lw=1, label="demonstrations only"
            )
        ax.set_title(
            f"{set_name} ({', '.join(f'{v} {k}' for k, v in result['config']['sets'][set_name].items())})",
            fontsize=8,
        )
        ax.set_xlabel("fraction of corrupted answers")
        ax.set_ylabel("misprediction error (mean ±2σ)")
        ax.legend(fontsize=6)
        ax2.set_xlabel("fraction of corrupted answers")
        ax2.set_ylim(0, 1.05)
        ax2.set_title("likelihood model: conflicts and learned noise", fontsize=8)
        ax2.legend(fontsize=6)
    fig.suptitle(f"8x8, 2 demonstrations, seeds {result['config']['seeds']}", fontsize=9)
    return save_figure(fig, figdir, prefix)


def _floats(text: str | None) -> list | None:
    return None if text is None else [float(t) for t in text.split(",")]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument(
        "--quick", action="store_true", help="2 seeds, noise 0 and 0.2, smaller sets, 2 settings"
    )
    ap.add_argument("--tune", action="store_true", help=f"the tuning seeds {TUNE_SEEDS}")
    ap.add_argument("--seeds", default=None, help="comma-separated seeds, e.g. 0,1,2")
    ap.add_argument("--noise", default=None, help="comma-separated fractions, e.g. 0,0.1,0.2")
    ap.add_argument("--settings", default=None, help=f"comma-separated of {','.join(SETTINGS)}")
    ap.add_argument(
        "--out",
        type=Path,
        default=None,
        help="results JSON (default benchmarks/results/noisy_operator[_quick|_tune].json)",
    )
    ap.add_argument("--figures", type=Path, default=FIGURES)
    ap.add_argument("--resume", action="store_true", help="reuse finished seeds from --out")
    args = ap.parse_args(argv)
    seeds = TUNE_SEEDS if args.tune else None
    if args.seeds:
        seeds = [int(x) for x in args.seeds.split(",")]
    settings = args.settings.split(",") if args.settings else None
    name = "noisy_operator" + ("_quick" if args.quick else "") + ("_tune" if args.tune else "")
    options = {"seeds": seeds, "noise": _floats(args.noise), "settings": settings}
    return run_and_report(run, table, plot, args, name, options)


if __name__ == "__main__":
    raise SystemExit(main())
