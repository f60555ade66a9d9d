#!/usr/bin/env python3
"""Benchmark of a learner restart: rebuilding the feedback set from a store of many items.

Builds a store of ``--items`` 20-step preferences (default 1,000,000) for a
20x20 gridworld, as the node writes it (payload and constraint row per item),
then times :meth:`LearnerCore.reload` twice on it:

* **rows**: every item carries its stored constraint row (this version): the
  rows are decoded and appended in bulk;
* **payloads**: the same store with the rows removed (a store written by the
  first version): every payload is parsed and counted again, and the rows are
  stored for the next restart (the one-time cost after an upgrade).

Usage::

    python benchmarks/bench_restart.py            # 1,000,000 items, about 4 minutes
    python benchmarks/bench_restart.py --quick    # 50,000 items, a few seconds
"""

from __future__ import annotations

import argparse
import json
import random
import sqlite3
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from feedback_irl_ros.core import gridworld
from feedback_irl_ros.io.messages import parse_stored_message
from feedback_irl_ros.io.reduced import encode_item
from feedback_irl_ros.io.store import FeedbackStore, MDPSignature
from feedback_irl_ros.learner import LearnerCore


def preference_text(i: int, rng: random.Random, n_states: int, steps: int = 20) -> str:
    """A 20-step preference message as an operator station sends it."""

    def segment() -> dict:
        return {
            "states": [rng.randrange(n_states) for _ in range(steps)],
            "actions": [rng.randrange(5) for _ in range(steps)],
        }

    return json.dumps(
        {"id": f"pref-{i:09d}", "preferred": segment(), "rejected": segment()},
        separators=(",", ":"),
    )


def build_store(path: Path, mdp, n: int, batch: int = 10_000) -> float:
    rng = random.Random(0)
    t0 = time.perf_counter()
    with FeedbackStore(path, MDPSignature.from_mdp(mdp), synchronous="OFF") as store:
        for start in range(0, n, batch):
            rows = []
            for i in range(start, min(start + batch, n)):
                text = preference_text(i, rng, mdp.n_states)
                item = parse_stored_message("preference", text, mdp).item
                rows.append(("preference", text, item.item_id, i, encode_item(item)))
            store.append_many(rows)
    return time.perf_counter() - t0


def timed_reload(path: Path, mdp) -> tuple[float, int]:
    core = LearnerCore(mdp, store=FeedbackStore(path, MDPSignature.from_mdp(mdp)))
    try:
        report = core.reload()
        assert report.skipped == 0
        return report.seconds, report.items
    finally:
        core.close()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument(
        "--items", type=int, default=None, help="stored items (default 1,000,000; --quick 50,000)"
    )
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--json", type=Path, default=None, help="also write the figures as JSON")
    args = ap.parse_args(argv)
    n = args.items or (50_000 if args.quick else 1_000_000)
    mdp = gridworld(20)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "restart.sqlite3"
        build = build_store(path, mdp, n)
        rows_s, rows_n = timed_reload(path, mdp)
        with sqlite3.connect(path) as conn:
            conn.execute("UPDATE items SET reduced = NULL")
        payload_s, payload_n = timed_reload(path, mdp)
    assert rows_n == payload_n == n
    table = [
        ("items (20-step preferences, 20x20 grid)", f"{n:,}"),
        ("building the store", f"{build:.1f} s"),
        ("restart with stored rows", f"{rows_s:.2f} s ({rows_s / n * 1e6:.1f} us per item)"),
        (
            "restart parsing the payloads (and storing their rows)",
            f"{payload_s:.2f} s ({payload_s / n * 1e6:.1f} us per item)",
        ),
        ("speed-up", f"{payload_s / rows_s:.1f}x"),
    ]
    for name, value in table:
        print(f"| {name} | {value} |")
    if args.json:
        args.json.write_text(
            json.dumps(
                {
                    "items": n,
                    "rows_seconds": rows_s,
                    "payload_seconds": payload_s,
                    "build_seconds": build,
                },
                indent=2,
            )
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
