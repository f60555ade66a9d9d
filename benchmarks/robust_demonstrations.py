#!/usr/bin/env python3
"""Robust demonstrations: the default (likelihood) model with bad demonstrations among good ones.

Setup per seed: an ``n x n`` gridworld (T = 2n + 4, true reward uniform in [0, 100] per state, as
:func:`_common.make_world`), demonstrations sampled from the max-ent policy of the true reward
("clean"), and one of these cases:

``walks``     6 clean demonstrations and 2 uniform-policy walks, all from one station, plus clean
              preferences;
``novice``    4 clean demonstrations from an ``expert`` station and 8 from a ``novice`` station whose
              policy is the max-ent policy of ``NOVICE_SCALE`` times the true reward, plus clean
              preferences;
``operator``  4 clean demonstrations from ``ours`` and 4 from ``other``, an operator whose reward is
              drawn independently (uniform in [0, 100]), plus our clean preferences;
``stations``  the control of ``operator``: 4 clean demonstrations from ``ours`` and 4 from a
              ``second`` station of the same operator, plus clean preferences (the "bad" ones are
              clean here: every flag is a false one);
``few-N``     N = 1, 2, 3 clean demonstrations alone;
``few-N+o``   the same with 20 exact oracle values.

Each case is solved by the default model (``SolverSettings(model="likelihood")``, as ``learn``) with
the bad demonstrations (the walks, the novice's, the other operator's) and without them.  Reported per
case: the misprediction error with and without them, the lapse flags (conflicts of kind
``demonstration``) against the bad ones (recall, precision), the clean demonstrations flagged, and the
learned rationality of the bad source (``--json`` keeps every source's rationality and lapse rate).

Seeds 100-102 are the tuning seeds (``--tune``); the figures in benchmarks/README.md come from seeds
3-7, which nothing was tuned on.

``--bag DIR --bag-seed S`` instead replays a bag that ``scripts/demo.sh --seed S`` recorded: cold solves
of its first 25, 50, ... items in the order they were recorded, their error against the simulated
operator's hidden reward, the demonstrations flagged and the oracle noise scale, and the largest rise of
the error above its running minimum after 200 items.

Usage::

    PYTHONPATH=. python benchmarks/robust_demonstrations.py --quick         # 8x8, 3 seeds
    PYTHONPATH=. python benchmarks/robust_demonstrations.py --bag out/demo/bag --bag-seed 0
    PYTHONPATH=. python benchmarks/robust_demonstrations.py                 # 8x8 and 16x16, 5 seeds
    PYTHONPATH=. python benchmarks/robust_demonstrations.py --tune --grids 8
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import make_world, print_table

from feedback_irl_ros.core import FeedbackItem, FeedbackSet, SolverSettings, solve
from feedback_irl_ros.core.maxent import policy_for_reward
from feedback_irl_ros.core.metrics import misprediction_error
from feedback_irl_ros.core.sampling import trajectory_steps, uniform_policy
from feedback_irl_ros.sim.feedback_items import SyntheticOperator

#: The novice station's policy: the max-ent policy of this multiple of the true reward.
NOVICE_SCALE = 0.02
#: Clean preferences in the walks, novice and operator cases.
PREFERENCES = 100
#: Exact oracle values in the ``few-N+o`` cases.
ORACLE = 20
#: The cases; each one's random stream is its position here (``stations`` last, added after the others).
CASES = (
    "walks",
    "novice",
    "operator",
    "few-1",
    "few-2",
    "few-3",
    "few-1+o",
    "few-2+o",
    "few-3+o",
    "stations",
)


def _rng(seed: int, stream: int) -> np.random.Generator:
    """An independent generator per seed and purpose (0: the other operator's reward; 1+: a case)."""
    return np.random.default_rng([int(seed), 20, stream])


def _demos(op: SyntheticOperator, n: int, policy: np.ndarray, source: str, tag: str) -> list:
    trajs = op.labeller.segments(n, op.rng, policy=policy)
    return [
        FeedbackItem(
            "demonstration",
            (op.counts(t),),
            steps=trajectory_steps(t),
            item_id=f"{tag}{i}",
            source=source,
        )
        for i, t in enumerate(trajs)
    ]


def make_case(n: int, seed: int, case: str) -> tuple[object, list, list, list]:
    """``(mdp and true theta, clean demonstrations, bad demonstrations, answers)`` of one case."""
    world = make_world(n, seed, n_demonstrations=0)
    mdp, theta = world.mdp, world.true_theta
    op = SyntheticOperator(mdp, theta, _rng(seed, 1 + CASES.index(case)))
    expert = policy_for_reward(mdp, theta)
    answers: list = []
    if case == "walks":
        clean = _demos(op, 6, expert, "station", "d")
        bad = _demos(op, 2, uniform_policy(mdp), "station", "w")
    elif case == "novice":
        clean = _demos(op, 4, expert, "expert", "d")
        bad = _demos(op, 8, policy_for_reward(mdp, NOVICE_SCALE * theta), "novice", "n")
    elif case == "operator":
        clean = _demos(op, 4, expert, "ours", "d")
        other = _rng(seed, 0).uniform(0.0, 100.0, size=mdp.n_states)
        bad = _demos(op, 4, policy_for_reward(mdp, other), "other", "x")
    elif case == "stations":  # the control of ``operator``: the second station is clean too
        clean = _demos(op, 4, expert, "ours", "d")
        bad = _demos(op, 4, expert, "second", "s")
    else:
        k = int(case[4])
        clean = _demos(op, k, expert, "station", "d")
        bad = []
        if case.endswith("+o"):
            answers = [
                FeedbackItem("oracle", o.counts, o.value, item_id=f"o{i}", source="meter")
                for i, o in enumerate(op.oracle(ORACLE))
            ]
    if case in ("walks", "novice", "operator", "stations"):
        answers = [
            FeedbackItem("preference", p.counts, item_id=f"p{i}", source="prefs")
            for i, p in enumerate(op.preferences(PREFERENCES))
        ]
    return (mdp, theta), clean, bad, answers


def run_case(n: int, seed: int, case: str) -> dict:
    """Solve one case with and without its bad demonstrations."""
    (mdp, theta), clean, bad, answers = make_case(n, seed, case)
    settings = SolverSettings(model="likelihood")
    out: dict = {"case": case, "grid": n, "seed": seed}
    for label, demos in (("all", clean + bad), ("clean", clean)):
        if label == "clean" and not bad:
            out["clean"] = out["all"]
            break
        fb = FeedbackSet(mdp.n_features)
        fb.extend(demos)
        fb.extend(answers)
        t0 = time.perf_counter()
        result = solve(mdp, fb, settings)
        flagged = {c.index for c in result.conflicts if c.kind == "demonstration"}
        bad_rows = set(range(len(clean), len(clean) + len(bad))) if label == "all" else set()
        hits = len(flagged & bad_rows)
        out[label] = {
            "error": float(misprediction_error(mdp, result.theta, theta)),
            "status": result.status.value,
            "seconds": time.perf_counter() - t0,
            "flagged": len(flagged),
            "flagged_bad": hits,
            "flagged_clean": len(flagged - bad_rows),
            "bad": len(bad_rows),
            "noise": [
                {
                    "source": e.source,
                    "rationality": e.rationality,
                    "rationality_interval": e.rationality_interval,
                    "lapse": e.error_rate,
                    "interval": e.error_rate_interval,
                }
                for e in result.noise
                if e.kind == "demonstration"
            ],
        }
    return out


def summarise(records: list[dict]) -> list[list]:
    """One row per (grid, case): means over seeds."""
    rows = []
    keys = sorted(
        {(r["grid"], r["case"]) for r in records}, key=lambda k: (k[0], CASES.index(k[1]))
    )
    for grid, case in keys:
        rs = [r for r in records if r["grid"] == grid and r["case"] == case]
        err = np.array([r["all"]["error"] for r in rs])
        base = np.array([r["clean"]["error"] for r in rs])
        flagged = sum(r["all"]["flagged"] for r in rs)
        hits = sum(r["all"]["flagged_bad"] for r in rs)
        bad = sum(r["all"]["bad"] for r in rs)
        clean_flagged = sum(r["all"]["flagged_clean"] for r in rs)
        bad_source = {"novice": "novice", "operator": "other", "stations": "second"}.get(case)
        betas = [
            n["rationality"]
            for r in rs
            for n in r["all"]["noise"]
            if bad_source is not None and n["source"] == bad_source
        ]
        rows.append(
            [
                grid,
                case,
                len(rs),
                f"{err.mean():.3f}",
                f"{base.mean():.3f}",
                f"{(err - base).mean():+.3f}",
                f"{hits}/{bad}" if bad else "-",
                f"{hits / flagged:.2f}" if flagged and bad else "-",
                clean_flagged,
                f"{np.exp(np.mean(np.log(betas))):.2f}" if betas else "-",
            ]
        )
    return rows


def bag_curve(bag: Path, seed: int, step: int = 25) -> dict:
    """Cold solves of the growing prefixes of a demo bag (see the module docstring)."""
    from feedback_irl_ros.core import gridworld
    from feedback_irl_ros.offline import load_feedback
    from feedback_irl_ros.sim.operator import true_reward

    mdp = gridworld(8)
    theta = true_reward(mdp, seed)
    items = [m.item for m in load_feedback(bag, mdp).items]
    settings = SolverSettings(model="likelihood")
    rows = []
    for n in [*range(step, len(items), step), len(items)]:
        fb = FeedbackSet(mdp.n_features)
        fb.extend(items[:n])
        result = solve(mdp, fb, settings)
        sigma = [e.noise_scale for e in result.noise if e.kind == "oracle"]
        rows.append(
            {
                "items": n,
                "error": float(misprediction_error(mdp, result.theta, theta)),
                "demonstrations": fb.n_demonstrations,
                "flagged": sum(c.kind == "demonstration" for c in result.conflicts),
                "oracle_sigma": sigma[0] if sigma else None,
            }
        )
    errors = np.array([r["error"] for r in rows])
    after = np.array([r["items"] for r in rows]) > 200
    running = np.minimum.accumulate(errors)
    rise = float((errors - running)[after].max(initial=0.0))
    return {"seed": seed, "rows": rows, "largest_rise_after_200": rise}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawTextHelpFormatter
    )
    parser.add_argument("--quick", action="store_true", help="8x8 only, 3 seeds")
    parser.add_argument("--tune", action="store_true", help="the tuning seeds 100-102")
    parser.add_argument("--seeds", type=str, default=None, help="comma-separated seeds")
    parser.add_argument("--grids", type=str, default=None, help="comma-separated grid sizes")
    parser.add_argument("--cases", type=str, default=None, help="comma-separated cases")
    parser.add_argument("--json", type=Path, default=None, help="write every record here")
    parser.add_argument("--bag", type=Path, default=None, help="replay a demo bag instead")
    parser.add_argument("--bag-seed", type=int, default=0, help="the demo's --seed")
    args = parser.parse_args(argv)
    if args.bag is not None:
        curve = bag_curve(args.bag, args.bag_seed)
        print_table(
            ["items", "demonstrations", "error", "flagged", "oracle sigma"],
            [
                [
                    r["items"],
                    r["demonstrations"],
                    f"{r['error']:.4f}",
                    r["flagged"],
                    r["oracle_sigma"],
                ]
                for r in curve["rows"]
            ],
        )
        print(
            f"largest rise above the running minimum after 200 items: {curve['largest_rise_after_200']:.4f}"
        )
        if args.json:
            args.json.write_text(json.dumps(curve, indent=1, default=str))
        return 0
    if args.seeds:
        seeds = [int(s) for s in args.seeds.split(",")]
    elif args.tune:
        seeds = [100, 101, 102]
    else:
        seeds = [3, 4, 5] if args.quick else [3, 4, 5, 6, 7]
    grids = (
        [int(g) for g in args.grids.split(",")] if args.grids else [8] if args.quick else [8, 16]
    )
    cases = args.cases.split(",") if args.cases else list(CASES)
    records = []
    for grid in grids:
        for case in cases:
            for seed in seeds:
                rec = run_case(grid, seed, case)
                records.append(rec)
                print(
                    f"{grid}x{grid} {case:9s} seed {seed}: error {rec['all']['error']:.3f}"
                    f" (clean only {rec['clean']['error']:.3f}), flagged"
                    f" {rec['all']['flagged_bad']}/{rec['all']['bad']} bad,"
                    f" {rec['all']['flagged_clean']} clean, {rec['all']['seconds']:.1f} s",
                    flush=True,
                )
    print_table(
        [
            "grid",
            "case",
            "seeds",
            "error",
            "without bad",
            "difference",
            "bad flagged",
            "precision",
            "clean flagged",
            "bad source's β (geometric mean)",
        ],
        summarise(records),
    )
    if args.json:
        args.json.write_text(json.dumps(records, indent=1, default=str))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
