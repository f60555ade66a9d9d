#!/usr/bin/env python3
"""Noisy-operator study: hard constraints versus a multiplier cap.

Setup per seed: 8x8 gridworld, T = 20, true reward uniform in [0, 100] per
state, two expert demonstrations from the true max-ent policy, then 300
preferences and 100 star ratings (1..10 stars, scale fixed from 5,000
uniform-policy returns) of uniform-policy trajectories.  At noise level ``f``
exactly ``round(f * n)`` items of each kind are corrupted:

* preferences: the pair is flipped (the worse trajectory is reported as preferred;
  pairs of equal true return are never chosen);
* star ratings: the rating is moved by a uniformly drawn offset in {-2, -1, +1, +2},
  clipped to 1..10 (if clipping undoes the change the opposite offset is used).

Each noisy feedback set is solved with hard constraints (``multiplier_cap=None``)
and with several caps ``C``.  Reported per setting: misprediction error, solver
status, whether theta is finite, ``|theta|``, and the conflict list
(:attr:`SolveResult.conflicts`, matched on ``(kind, Conflict.index)``) against the
injected items: precision, recall, and the base rate (injected / all items) that
a random list would reach as precision.

Usage::

    PYTHONPATH=. python benchmarks/noisy_operator.py --quick     # ~20 s
    PYTHONPATH=. python benchmarks/noisy_operator.py             # 5 seeds, 5 noise levels, 5 settings
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Callable, Optional

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import (FIGURES, RESULTS, ResultFile, band, make_world, matplotlib_pyplot, print_table,  # noqa: E402
                     star_edges)

from feedback_irl_ros.core import FeedbackItem, SolverSettings, solve  # noqa: E402
from feedback_irl_ros.core.metrics import misprediction_error  # noqa: E402

GRID = 8
N_PREFERENCES = 300
N_STARS = 100
MAX_STARS = 10
#: Solver settings by name: hard constraints and multiplier caps.
FULL = {"seeds": 5, "noise": [0.0, 0.1, 0.2, 0.3, 0.4], "caps": [None, 0.03, 0.1, 0.3, 1.0]}
QUICK = {"seeds": 2, "noise": [0.0, 0.2, 0.4], "caps": [None, 0.1]}
#: The cap recommended by this study (used by the test's precision check).
DEFAULT_CAP = 0.1
#: Bound on one solve: hard constraints on contradictory data may need many iterations.
MAX_SECONDS = 120.0


def cap_name(cap: Optional[float]) -> str:
    return "hard" if cap is None else f"C={cap:g}"


def noisy_feedback(world, fraction: float, edges: np.ndarray, rng_seed: int):
    """Clean items, then corrupt ``fraction`` of each kind; returns the set and the injected ``(kind, index)``."""
    op = world.operator("noise")  # the same clean items at every noise level of a seed
    prefs = op.preferences(N_PREFERENCES)
    stars, _ = op.star_ratings(N_STARS, max_stars=MAX_STARS, bin_edges=edges)
    rng = np.random.default_rng([int(world.seed), 99, int(rng_seed)])
    theta = world.true_theta
    # never "flip" a pair of equal true return: that would not be a wrong answer
    distinct = np.flatnonzero([abs(p.counts[0].dot(theta) - p.counts[1].dot(theta)) > 1e-9 for p in prefs])
    n_flip = min(int(round(fraction * N_PREFERENCES)), distinct.size)
    flip = set(rng.choice(distinct, size=n_flip, replace=False).tolist()) if n_flip else set()
    n_mis = int(round(fraction * N_STARS))
    mis = set(rng.choice(N_STARS, size=n_mis, replace=False).tolist()) if n_mis else set()
    items = []
    for i, p in enumerate(prefs):
        items.append(FeedbackItem("preference", (p.counts[1], p.counts[0]), item_id=f"p{i}") if i in flip
                     else FeedbackItem("preference", p.counts, item_id=f"p{i}"))
    for i, s in enumerate(stars):
        v = int(s.value)
        if i in mis:
            off = int(rng.choice([-2, -1, 1, 2]))
            nv = int(np.clip(v + off, 1, MAX_STARS))
            if nv == v:
                nv = int(np.clip(v - off, 1, MAX_STARS))
            v = nv
        items.append(FeedbackItem("star_rating", s.counts, float(v), item_id=f"s{i}"))
    fb = world.feedback()
    fb.extend(items)
    injected = {("preference", int(i)) for i in flip} | {("star_rating", int(i)) for i in mis}
    return fb, injected


def score(conflicts, injected: set, n_items: dict) -> dict:
    found = {(c.kind, int(c.index)) for c in conflicts}
    out = {}
    for kind in ("preference", "star_rating", "all"):
        f = found if kind == "all" else {x for x in found if x[0] == kind}
        inj = injected if kind == "all" else {x for x in injected if x[0] == kind}
        tp = len(f & inj)
        total = sum(n_items.values()) if kind == "all" else n_items[kind]
        out[kind] = {"found": len(f), "injected": len(inj), "true_positives": tp,
                     "precision": tp / len(f) if f else None, "recall": tp / len(inj) if inj else None,
                     "base_rate": len(inj) / total}
    return out


def run_seed(seed: int, noise: list, caps: list, progress: Optional[Callable[[str], None]] = None) -> dict:
    world = make_world(GRID, seed)
    edges = star_edges(world, 5000)
    base = solve(world.mdp, world.feedback(), SolverSettings(l2=0.01))
    rec = {"cases": [], "baseline_error": misprediction_error(world.mdp, base.theta, world.true_theta)}
    n_items = {"preference": N_PREFERENCES, "star_rating": N_STARS}
    for j, f in enumerate(noise):
        fb, injected = noisy_feedback(world, f, edges, j)
        for cap in caps:
            cfg = SolverSettings(l2=0.01, multiplier_cap=cap)
            r = solve(world.mdp, fb, cfg, max_seconds=MAX_SECONDS)
            finite = bool(np.all(np.isfinite(r.theta)))
            err = misprediction_error(world.mdp, r.theta, world.true_theta) if finite else None
            case = {"noise": f, "setting": cap_name(cap), "cap": cap, "status": r.status.name,
                    "converged": r.status.name == "CONVERGED", "theta_finite": finite,
                    "theta_max_abs": float(np.abs(r.theta).max()), "error": err, "seconds": r.seconds,
                    "iterations": r.iterations, "max_violation": r.max_violation, "penalty": r.penalty,
                    "conflicts": score(r.conflicts, injected, n_items)}
            rec["cases"].append(case)
            if progress:
                a = case["conflicts"]["all"]
                prec = "-" if a["precision"] is None else f"{a['precision']:.2f}"
                reca = "-" if a["recall"] is None else f"{a['recall']:.2f}"
                progress(f"noisy seed {seed} noise {f:.1f} {cap_name(cap):7s}: {r.status.name} "
                         f"error {err if err is None else round(err, 3)} |theta| {case['theta_max_abs']:.3g} "
                         f"conflicts {a['found']} (injected {a['injected']}) precision {prec} recall {reca} "
                         f"{r.seconds:.1f}s")
    return rec


def summarize(runs: dict, noise: list, caps: list) -> dict:
    recs = [runs[s] for s in sorted(runs, key=int)]
    out = {"settings": [cap_name(c) for c in caps], "noise": noise, "cells": [],
           "baseline_error": float(np.mean([r["baseline_error"] for r in recs])) if recs else None}
    for f in noise:
        for cap in caps:
            cases = [c for r in recs for c in r["cases"] if c["noise"] == f and c["setting"] == cap_name(cap)]
            if not cases:
                continue
            errs = [c["error"] for c in cases if c["error"] is not None]
            cell = {"noise": f, "setting": cap_name(cap), "n": len(cases),
                    "error": band(errs) if errs else None,
                    "converged": sum(c["converged"] for c in cases),
                    "theta_finite": sum(c["theta_finite"] for c in cases),
                    "statuses": sorted({c["status"] for c in cases}),
                    "theta_max_abs": float(np.mean([c["theta_max_abs"] for c in cases])),
                    "seconds": float(np.mean([c["seconds"] for c in cases]))}
            for kind in ("all", "preference", "star_rating"):
                tp = sum(c["conflicts"][kind]["true_positives"] for c in cases)
                found = sum(c["conflicts"][kind]["found"] for c in cases)
                inj = sum(c["conflicts"][kind]["injected"] for c in cases)
                cell[kind] = {"found": found, "injected": inj, "true_positives": tp,
                              "precision": tp / found if found else None, "recall": tp / inj if inj else None,
                              "base_rate": float(np.mean([c["conflicts"][kind]["base_rate"] for c in cases]))}
            out["cells"].append(cell)
    return out


def run(quick: bool = False, seeds: Optional[int] = None, noise: Optional[list] = None,
        caps: Optional[list] = None, out: Optional[Path] = None, resume: bool = False,
        progress: Optional[Callable[[str], None]] = None) -> dict:
    """Run the study and return ``{"config", "summary", "runs"}``.

    Precision/recall in the summary pool the true positives of all seeds of a cell.
    """
    mode = dict(QUICK if quick else FULL)
    if seeds is not None:
        mode["seeds"] = seeds
    if noise is not None:
        mode["noise"] = list(noise)
    if caps is not None:
        mode["caps"] = list(caps)
    config = {"experiment": "noisy_operator", "grid": GRID, "horizon": 20, "demonstrations": 2,
              "preferences": N_PREFERENCES, "star_ratings": N_STARS, "l2": 0.01, "max_seconds": MAX_SECONDS,
              **mode}
    store = ResultFile(out, config, resume=resume)
    runs: dict = {}
    for seed in range(mode["seeds"]):
        key = str(seed)
        if store.has(key):
            runs[key] = store.get(key)
            continue
        runs[key] = run_seed(seed, mode["noise"], mode["caps"], progress)
        store.put(key, runs[key], summarize(runs, mode["noise"], mode["caps"]))
    summary = summarize(runs, mode["noise"], mode["caps"])
    store.write(summary)
    return {"config": config, "summary": summary, "runs": runs}


def _f(x, digits: int = 3) -> str:
    return "-" if x is None else f"{x:.{digits}f}"


def table(result: dict) -> str:
    rows = []
    for c in result["summary"]["cells"]:
        e = c["error"]
        rows.append([f"{c['noise']:.1f}", c["setting"],
                     "-" if e is None else f"{e['mean'][0] if isinstance(e['mean'], list) else e['mean']:.3f}"
                     f" ± {2 * (e['std'][0] if isinstance(e['std'], list) else e['std']):.3f}",
                     f"{c['converged']}/{c['n']}", f"{c['theta_finite']}/{c['n']}", f"{c['theta_max_abs']:.3g}",
                     f"{c['all']['found']}/{c['all']['injected']}", _f(c["all"]["precision"], 2),
                     _f(c["all"]["recall"], 2), _f(c["all"]["base_rate"], 2),
                     f"{_f(c['preference']['precision'], 2)}/{_f(c['preference']['recall'], 2)}",
                     f"{_f(c['star_rating']['precision'], 2)}/{_f(c['star_rating']['recall'], 2)}",
                     f"{c['seconds']:.2f}"])
    print(f"demonstrations only (no feedback): mean error {result['summary']['baseline_error']:.3f}")
    return print_table(["noise", "setting", "error (±2σ)", "converged", "θ finite", "mean max|θ|",
                        "conflicts/injected", "precision", "recall", "base rate", "pref P/R", "star P/R",
                        "s/solve"], rows)


def plot(result: dict, figdir: Path, prefix: str = "noisy_operator") -> Path:
    plt = matplotlib_pyplot()
    figdir.mkdir(parents=True, exist_ok=True)
    s = result["summary"]
    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(10, 3.6), dpi=90)
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for k, name in enumerate(s["settings"]):
        cells = [c for c in s["cells"] if c["setting"] == name and c["error"] is not None]
        x = np.array([c["noise"] for c in cells])
        m = np.array([np.ravel(c["error"]["mean"])[0] for c in cells])
        sd = np.array([np.ravel(c["error"]["std"])[0] for c in cells])
        style = "k-o" if name == "hard" else "-o"
        kw = {} if name == "hard" else {"color": colors[k % len(colors)]}
        ax.plot(x, m, style, label=name, ms=4, **kw)
        ax.fill_between(x, m - 2 * sd, m + 2 * sd, alpha=0.12, color="k" if name == "hard" else colors[k % len(colors)])
        if name != "hard":
            c2 = [c for c in s["cells"] if c["setting"] == name and c["noise"] > 0]
            xs = [c["noise"] for c in c2]
            ax2.plot(xs, [np.nan if c["all"]["precision"] is None else c["all"]["precision"] for c in c2], "-o",
                     color=colors[k % len(colors)], ms=4, label=f"{name} precision")
            ax2.plot(xs, [np.nan if c["all"]["recall"] is None else c["all"]["recall"] for c in c2], ":s",
                     color=colors[k % len(colors)], ms=4, label=f"{name} recall")
    base = [c for c in s["cells"] if c["setting"] == s["settings"][0] and c["noise"] > 0]
    ax2.plot([c["noise"] for c in base], [c["all"]["base_rate"] for c in base], "k--", label="base rate")
    if s.get("baseline_error") is not None:
        ax.axhline(s["baseline_error"], color="grey", ls="--", lw=1, label="demonstrations only")
    ax.set_xlabel("fraction of corrupted items (flipped prefs, mis-rated stars)")
    ax.set_ylabel("misprediction error (mean ±2σ)")
    ax.set_title(f"8x8, {N_PREFERENCES} prefs + {N_STARS} stars, {result['config']['seeds']} seeds")
    ax.legend(fontsize=7)
    ax2.set_xlabel("fraction of corrupted items")
    ax2.set_ylabel("conflict list vs injected")
    ax2.set_ylim(0, 1.05)
    ax2.set_title("conflicts at the cap: precision / recall")
    ax2.legend(fontsize=6, ncol=2)
    fig.tight_layout()
    p = figdir / f"{prefix}.png"
    fig.savefig(p)
    plt.close(fig)
    return p


def _floats(text: Optional[str], allow_hard: bool = False):
    if text is None:
        return None
    out = []
    for t in text.split(","):
        out.append(None if allow_hard and t.strip() == "hard" else float(t))
    return out


def main(argv: Optional[list[str]] = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="2 seeds, noise 0/0.2/0.4, hard and C=0.1")
    ap.add_argument("--seeds", type=int, default=None)
    ap.add_argument("--noise", default=None, help="comma-separated fractions, e.g. 0,0.1,0.2")
    ap.add_argument("--caps", default=None, help="comma-separated caps, 'hard' for None, e.g. hard,0.1,1")
    ap.add_argument("--out", type=Path, default=None,
                    help="results JSON (default benchmarks/results/noisy_operator[_quick].json)")
    ap.add_argument("--figures", type=Path, default=FIGURES)
    ap.add_argument("--resume", action="store_true", help="reuse finished seeds from --out")
    args = ap.parse_args(argv)
    name = "noisy_operator_quick" if args.quick else "noisy_operator"
    out = args.out or RESULTS / f"{name}.json"
    t0 = time.perf_counter()
    result = run(quick=args.quick, seeds=args.seeds, noise=_floats(args.noise), caps=_floats(args.caps, True),
                 out=out, resume=args.resume, progress=lambda m: print(m, flush=True))
    table(result)
    p = plot(result, args.figures, prefix=name)
    print(f"wrote {out} and {p} in {time.perf_counter() - t0:.1f}s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
