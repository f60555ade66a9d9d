#!/usr/bin/env python3
"""Benchmark of signature verification on the learner's ingest path (:mod:`feedback_irl_ros.io.signing`).

A burst of ``--messages`` feedback messages (default 5,000, the four kinds mixed as
the operator sim makes them on the learner's default ``gridworld:8``) is ingested
by :meth:`LearnerCore.ingest` into a durable :class:`FeedbackStore`, as the node
drains it: per kind, in batches of at most ``MAX_BATCH``. Three modes, in the same
process and interleaved (``--repeats`` rounds, one message seed per round):

``unsigned``
    unsigned messages, no keyring: the ingest path as it was before signing;
``signed, not checked``
    the same messages signed, no keyring (signatures are carried but not verified);
``verified``
    the signed messages with the station's keyring and ``require_signed`` on.

Reported: messages per second of each mode (the median over the rounds, and each
round), by the wall clock and per second of this process's CPU time (on a machine
shared with other work, the second is what one free core would do; it leaves out
the waits for the store's fsync), the load average, and the per-message cost of
the verification alone (canonical encoding, Ed25519 verify) on the same messages.
Also the CPU time of the ingesting thread (``time.thread_time``) and of the
verification threads (the rest of the process's): with a free core for each, the
longer of the two sets the rate (``free_core_rate``), which a loaded machine cannot
show by the wall clock.  Exit status 1 if any message of a burst was not accepted.

Usage::

    python benchmarks/bench_signing.py                # 5,000 messages, 3 rounds
    python benchmarks/bench_signing.py --quick        # 1,000 messages, 1 round
    python benchmarks/bench_signing.py --json out/bench_signing.json
"""

from __future__ import annotations

import argparse
import base64
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

from feedback_irl_ros.core import gridworld
from feedback_irl_ros.io.messages import parse_message
from feedback_irl_ros.io.signing import (
    Keyring,
    SignaturePolicy,
    StationKey,
    signing_input,
)
from feedback_irl_ros.io.store import FeedbackStore, MDPSignature
from feedback_irl_ros.learner import LearnerCore
from feedback_irl_ros.learner.core import MAX_BATCH
from feedback_irl_ros.learner.intake import _verify_workers
from feedback_irl_ros.sim.operator import FeedbackGenerator, true_reward

KINDS = ("demonstration", "preference", "star_rating", "oracle")
MODES = ("unsigned", "signed, not checked", "verified")


def burst(n: int, seed: int, key: StationKey | None) -> list[tuple[str, str]]:
    """``n`` messages ``(kind, text)``, the kinds interleaved; signed with ``key`` if given."""
    mdp = gridworld(8)
    gen = FeedbackGenerator(
        mdp, true_reward(mdp, seed), np.random.default_rng(seed), source="station_a", key=key
    )
    per = {k: gen.make(k, (n + 3) // 4) for k in KINDS}
    return [(k, per[k][i]) for i in range((n + 3) // 4) for k in KINDS][:n]


def ingest_rate(messages: list[tuple[str, str]], policy: SignaturePolicy, tmp: Path) -> dict:
    """Ingest ``messages`` as the node drains a burst; messages per second and the accepted count."""
    mdp = gridworld(8)
    path = tmp / f"store-{time.monotonic_ns()}.sqlite3"
    core = LearnerCore(
        mdp, store=FeedbackStore(path, MDPSignature.from_mdp(mdp)), signatures=policy
    )
    try:
        by_kind = {k: [t for kk, t in messages if kk == k] for k in KINDS}
        batches = [
            (k, texts[i : i + MAX_BATCH])
            for i in range(0, max(len(v) for v in by_kind.values()), MAX_BATCH)
            for k, texts in by_kind.items()
            if texts[i : i + MAX_BATCH]
        ]
        now = time.time_ns()
        t0, c0, m0 = time.perf_counter(), time.process_time(), time.thread_time()
        accepted = 0
        for kind, texts in batches:
            accepted += core.ingest(kind, [(t, now) for t in texts]).accepted
        seconds, cpu = time.perf_counter() - t0, time.process_time() - c0
        main = time.thread_time() - m0
    finally:
        core.close()
    # the ingesting thread and the verification threads (the rest of the process's CPU time); with a
    # core free for each of them, the longer of the two paths is what sets the rate
    pool = max(cpu - main, 0.0)
    workers = _verify_workers() if policy.verifies else 1
    return {
        "rate": len(messages) / seconds,
        "cpu_rate": len(messages) / cpu,
        "main_cpu_us": main / len(messages) * 1e6,
        "pool_cpu_us": pool / len(messages) * 1e6,
        "free_core_rate": len(messages) / max(main, pool / workers),
        "seconds": seconds,
        "accepted": accepted,
    }


def verification_cost(messages: list[tuple[str, str]], policy: SignaturePolicy) -> dict:
    """Per-message microseconds of CPU time: parsing, the canonical encoding, the whole check (one thread)."""
    mdp = gridworld(8)
    parsed = [(k, parse_message(k, t, mdp)) for k, t in messages]
    t0 = time.process_time()
    for k, t in messages:
        parse_message(k, t, mdp)
    t1 = time.process_time()
    for k, p in parsed:
        signing_input(k, p.message)
    t2 = time.process_time()
    for k, p in parsed:
        policy.check(k, p)
    t3 = time.process_time()
    assert policy.keyring is not None
    signed = [
        (
            policy.keyring.keys[p.source][0],
            base64.b64decode(p.message["signature"]),
            signing_input(k, p.message),
        )
        for k, p in parsed
    ]
    t4 = time.process_time()
    for key, raw, data in signed:
        key.verify(raw, data)  # the part that runs without the GIL
    t5 = time.process_time()
    n = len(messages)
    return {
        "parse_cpu_us": round((t1 - t0) / n * 1e6, 1),
        "canonical_cpu_us": round((t2 - t1) / n * 1e6, 1),
        "check_cpu_us": round((t3 - t2) / n * 1e6, 1),
        "ed25519_cpu_us": round((t5 - t4) / n * 1e6, 1),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--messages", type=int, default=5000)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--quick", action="store_true", help="1,000 messages, 1 round")
    ap.add_argument("--json", type=Path, default=None, help="write the results here")
    args = ap.parse_args(argv)
    if args.quick:
        args.messages, args.repeats = 1000, 1
    key = StationKey("station_a", Ed25519PrivateKey.generate())
    policies = {
        "unsigned": SignaturePolicy(None, False),
        "signed, not checked": SignaturePolicy(None, False),
        "verified": SignaturePolicy(Keyring({"station_a": [key.public_key]}), True),
    }
    rounds: dict[str, list[dict]] = {m: [] for m in MODES}
    ok = True
    with tempfile.TemporaryDirectory(prefix="bench_signing_") as tmp:
        for r in range(args.repeats):
            seed = 3 + r  # seeds 3, 4, 5: nothing here was tuned on them
            unsigned = burst(args.messages, seed, None)
            signed = burst(args.messages, seed, key)
            for mode in MODES:
                msgs = unsigned if mode == "unsigned" else signed
                result = ingest_rate(msgs, policies[mode], Path(tmp))
                ok &= result["accepted"] == args.messages
                rounds[mode].append(result)
                print(
                    f"round {r + 1} (seed {seed}) {mode:>20}: {result['rate']:7.0f} msg/s "
                    f"({result['cpu_rate']:.0f} per CPU second, {result['free_core_rate']:.0f} with "
                    f"a free core per thread: main {result['main_cpu_us']:.0f} us, "
                    f"pool {result['pool_cpu_us']:.0f} us a message), "
                    f"{result['accepted']} of {args.messages} accepted",
                    flush=True,
                )
        cost = verification_cost(burst(min(args.messages, 2000), 3, key), policies["verified"])
    summary = {
        mode: {
            "median_rate": round(statistics.median(r["rate"] for r in rs), 1),
            "rates": [round(r["rate"], 1) for r in rs],
            "median_cpu_rate": round(statistics.median(r["cpu_rate"] for r in rs), 1),
            "median_free_core_rate": round(statistics.median(r["free_core_rate"] for r in rs), 1),
            "median_main_cpu_us": round(statistics.median(r["main_cpu_us"] for r in rs), 1),
            "median_pool_cpu_us": round(statistics.median(r["pool_cpu_us"] for r in rs), 1),
        }
        for mode, rs in rounds.items()
    }
    base, verified = summary["unsigned"]["median_rate"], summary["verified"]["median_rate"]
    result = {
        "load_average": [round(x, 2) for x in os.getloadavg()],
        "messages": args.messages,
        "repeats": args.repeats,
        "mdp": "gridworld:8",
        "modes": summary,
        "verified_over_unsigned": round(verified / base, 3),
        "verified_over_unsigned_cpu": round(
            summary["verified"]["median_cpu_rate"] / summary["unsigned"]["median_cpu_rate"], 3
        ),
        "verified_over_unsigned_free_core": round(
            summary["verified"]["median_free_core_rate"]
            / summary["unsigned"]["median_free_core_rate"],
            3,
        ),
        # with a free core for the pool, only the work under the GIL serialises: the ingesting
        # thread's and the verification threads' other than Ed25519 itself
        "verified_over_unsigned_gil_bound": round(
            summary["unsigned"]["median_main_cpu_us"]
            / (
                summary["verified"]["median_main_cpu_us"]
                + max(
                    summary["verified"]["median_pool_cpu_us"] - cost["ed25519_cpu_us"],
                    0.0,
                )
            ),
            3,
        ),
        "verify_workers": _verify_workers(),
        "per_message": cost,
        "all_accepted": ok,
    }
    print(json.dumps(result, indent=2))
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=2) + "\n")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
