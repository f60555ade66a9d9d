#!/usr/bin/env python3
"""Benchmark of the learner node over real DDS (separate processes, private domain, localhost).

Two measurements:

ingestion while solving
    The learner runs on a larger gridworld with unreachable tolerances and a
    long ``solve_time_budget``, so a solver slice is running practically all
    the time, and writes every item to a durable store (``synchronous=FULL``).
    Two sender processes ("stations") publish a mix of the four feedback kinds
    at a fixed total rate for a fixed time.  Reported: the rate at which the
    learner acknowledged items (from ``learner_status``), the fraction of
    status samples taken while a solve was running, the backlog, and whether
    every message sent was accepted (none lost).
latency
    On an idle, converged learner (default ``solve_period``/``solve_time_budget``),
    one new preference is published at a random moment; the latency is the
    time until the ``reward_weights`` message that includes it arrives
    (identified by the next ``learner_status`` with ``published.feedback_items``
    covering it).  Compared with the bound ``solve_period + solve seconds``.

Usage::

    python benchmarks/bench_node.py             # ~2 minutes
    python benchmarks/bench_node.py --quick     # ~1 minute
    python benchmarks/bench_node.py --rate 3000 --seconds 20 --json out/bench_node.json
"""

from __future__ import annotations

import argparse
import json
import os
import random
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

# the session's own test domain when it has one, else a random one
DOMAIN = int(
    os.environ.get("FEEDBACK_IRL_TEST_DOMAIN_ID") or random.SystemRandom().randint(100, 200)
)
os.environ.update(
    {
        "ROS_DOMAIN_ID": str(DOMAIN),
        "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST",
        "RMW_IMPLEMENTATION": os.environ.get("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp"),
    }
)
os.environ.pop("ROS_LOCALHOST_ONLY", None)

import numpy as np  # noqa: E402
from _common import Watcher  # noqa: E402

from feedback_irl_ros.core import gridworld  # noqa: E402
from feedback_irl_ros.io.signing import StationKey, keygen  # noqa: E402
from feedback_irl_ros.nodes.demo import _Child, _child_env  # noqa: E402
from feedback_irl_ros.sim.operator import FeedbackGenerator, true_reward  # noqa: E402

KINDS = ("demonstration", "preference", "star_rating", "oracle")

#: A station publishing a JSON Lines file at a fixed rate: argv = file, namespace, name, rate (msg/s).
RATE_SENDER = r"""
import json, sys, time
import rclpy
from rclpy.duration import Duration
from rclpy.node import Node
from std_msgs.msg import String
from feedback_irl_ros.nodes.ros_conversions import FEEDBACK_QOS
path, namespace, name, rate = sys.argv[1], sys.argv[2], sys.argv[3], float(sys.argv[4])
items = [json.loads(line) for line in open(path, encoding="utf-8")]
rclpy.init()
node = Node(name, namespace=namespace)
pubs = {t: node.create_publisher(String, t, FEEDBACK_QOS) for t in sorted({i["topic"] for i in items})}
deadline = time.monotonic() + 30
while any(p.get_subscription_count() == 0 for p in pubs.values()):
    if time.monotonic() > deadline:
        sys.exit(3)
    time.sleep(0.02)
msgs = [(pubs[i["topic"]], String(data=i["data"])) for i in items]
print("READY", flush=True)
start = time.monotonic()
for k, (pub, msg) in enumerate(msgs):
    due = start + k / rate
    delay = due - time.monotonic()
    if delay > 0:
        time.sleep(delay)
    pub.publish(msg)
print("SENT %d in %.3f s" % (len(msgs), time.monotonic() - start), flush=True)
ok = all(p.wait_for_all_acked(Duration(seconds=120)) for p in pubs.values())
node.destroy_node()
rclpy.try_shutdown()
sys.exit(0 if ok else 4)
"""


def learner(tmp: Path, namespace: str, params: dict[str, Any]) -> _Child:
    args = ["-m", "feedback_irl_ros.nodes.learner_node", "--ros-args", "-r", f"__ns:={namespace}"]
    for key, value in params.items():
        args += ["-p", f"{key}:={value}"]
    return _Child(
        "learner", args, _child_env(DOMAIN), tmp / f"learner{namespace.replace('/', '_')}.log"
    )


def feedback(
    n_side: int, n: int, seed: int, source: str, keys: Path | None = None
) -> list[tuple[str, str]]:
    """``n`` messages of the four kinds; signed with ``keys/<source>.key`` when ``keys`` is given."""
    mdp = gridworld(n_side)
    key = StationKey.load(keys / f"{source}.key") if keys is not None else None
    gen = FeedbackGenerator(
        mdp, true_reward(mdp, seed), np.random.default_rng(seed), source=source, key=key
    )
    per = {k: gen.make(k, (n + 3) // 4) for k in KINDS}
    return [(f"feedback/{k}", per[k][i]) for i in range((n + 3) // 4) for k in KINDS][:n]


def sender(
    tmp: Path, name: str, namespace: str, items: list[tuple[str, str]], rate: float
) -> _Child:
    path = tmp / f"{name}.jsonl"
    with open(path, "w", encoding="utf-8") as fh:
        for topic, data in items:
            fh.write(json.dumps({"topic": topic, "data": data}) + "\n")
    return _Child(
        name,
        ["-c", RATE_SENDER, str(path), namespace, name, str(rate)],
        _child_env(DOMAIN),
        tmp / f"{name}.log",
    )


def bench_ingestion(
    tmp: Path, rate: float, seconds: float, n_side: int, backend: str, signed: bool = False
) -> dict[str, Any]:
    ns = "/bench_ingest"
    keys = tmp / "keys" if signed else None
    signing: dict[str, Any] = {}
    if keys is not None:
        for station in ("warm", "station_a", "station_b"):
            _, keyring = keygen(station, keys, force=True)
        signing = {"keyring": keyring, "require_signed": True}
    node = learner(
        tmp,
        ns,
        {
            **signing,
            "mdp": f"gridworld:{n_side}",
            "store_path": tmp / "ingest.sqlite3",
            "solve_period": 0.05,
            "solve_time_budget": 5.0,
            "eps_abs": 0.0,
            "eps_rel": 1e-300,
            "solver_process": backend == "process",
        },
    )
    watcher = Watcher(ns, "bench_watcher")
    senders: list[_Child] = []
    try:
        watcher.wait_latest(lambda s: True, 60, "the learner")
        warm = feedback(n_side, 200, 1, "warm", keys)
        senders.append(sender(tmp, "warmup", ns, warm, 2000.0))
        watcher.wait_latest(
            lambda s: s["accepted"] == 200 and s["solver"]["running"], 90, "a running solve"
        )
        senders[0].stop()
        total = int(rate * seconds)
        half = total // 2
        a = feedback(n_side, half, 2, "station_a", keys)
        b = feedback(n_side, total - half, 3, "station_b", keys)
        t_start = time.monotonic()
        senders.append(sender(tmp, "station_a", ns, a, rate / 2))
        senders.append(sender(tmp, "station_b", ns, b, rate / 2))
        final = watcher.wait_latest(
            lambda s: s["accepted"] >= 200 + total, seconds * 6 + 120, "every item accepted"
        )
        with watcher.lock:
            samples = [
                (t, s["accepted"], s["solver"]["running"], s["solver"]["solves"])
                for t, s in watcher.status
                if t >= t_start
            ]
        first = next((t for t, n, _, _ in samples if n > 200), None)
        last = next(t for t, n, _, _ in samples if n >= 200 + total)
        during = [r for t, n, r, _ in samples if first is not None and first <= t <= last]
        sent_codes = [s.stop(sigint_timeout=60)[0] for s in senders[1:]]
        result = {
            "offered_rate": rate,
            "messages": total,
            "accepted": final["accepted"] - 200,
            "duplicates": final["duplicates"],
            "rejected": final["rejected"],
            "lost": total - (final["accepted"] - 200),
            "ingest_seconds": round(last - (first or last), 3),
            "acknowledged_rate": round(total / max(1e-9, last - (first or last)), 1),
            "solver_running_fraction": round(sum(during) / max(1, len(during)), 3),
            "solver_slices_during": samples[-1][3] - samples[0][3] if samples else 0,
            "largest_batch": final["ingest"]["largest_batch"],
            "batches": final["ingest"]["batches"],
            "sender_exit": sent_codes,
            "mdp": f"gridworld:{n_side}",
            "solver_backend": backend,
            "signed": signed,
        }
        return result
    finally:
        for s in senders:
            s.stop()
        watcher.close()
        node.stop()


def bench_latency(tmp: Path, trials: int, period: float, budget: float) -> dict[str, Any]:

    ns = "/bench_latency"
    node = learner(
        tmp,
        ns,
        {
            "mdp": "gridworld:8",
            "store_path": tmp / "latency.sqlite3",
            "solve_period": period,
            "solve_time_budget": budget,
        },
    )
    watcher = Watcher(ns, "bench_watcher")
    senders: list[_Child] = []
    try:
        watcher.wait_latest(lambda s: True, 60, "the learner")
        senders.append(sender(tmp, "preload", ns, feedback(8, 200, 4, "preload"), 2000.0))
        watcher.wait_latest(
            lambda s: s["published"]["feedback_items"] == 200, 120, "a solve on the preload"
        )
        deadline = time.monotonic() + 20
        while watcher.pref_pub.get_subscription_count() == 0 and time.monotonic() < deadline:
            time.sleep(0.05)
        extra = [
            text
            for topic, text in feedback(8, 4 * trials, 5, "latency")
            if topic == "feedback/preference"
        ]
        rng = random.Random(0)
        latencies, solve_seconds = [], []
        n = 200
        for text in extra[:trials]:
            time.sleep(rng.uniform(0.3, 1.3) * period)  # a random phase of the solver timer
            with watcher.lock:
                n_weights = len(watcher.weights)
            t_pub = time.monotonic()
            watcher.publish_preference(text)
            n += 1
            st = watcher.wait_latest(
                lambda s, n=n: s["published"]["feedback_items"] >= n, 30, "the new weights"
            )
            with watcher.lock:
                arrivals = watcher.weights[n_weights:]
            t_weights = arrivals[-1] if arrivals else time.monotonic()
            latencies.append(t_weights - t_pub)
            solve_seconds.append(st["last_solve"]["seconds"])
        bound = period + max(solve_seconds)
        return {
            "trials": trials,
            "solve_period": period,
            "solve_time_budget": budget,
            "median_s": round(statistics.median(latencies), 3),
            "max_s": round(max(latencies), 3),
            "min_s": round(min(latencies), 3),
            "max_solve_seconds": round(max(solve_seconds), 3),
            "bound_period_plus_solve_s": round(bound, 3),
            "within_bound": max(latencies) <= bound + 0.05,
        }
    finally:
        for s in senders:
            s.stop()
        watcher.close()
        node.stop()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument(
        "--rate", type=float, default=2500.0, help="offered messages/s, both stations together"
    )
    p.add_argument("--seconds", type=float, default=12.0, help="seconds of sustained sending")
    p.add_argument(
        "--side",
        type=int,
        default=12,
        help="gridworld side for the ingestion run (bigger = slower solves)",
    )
    p.add_argument("--trials", type=int, default=10, help="latency trials")
    p.add_argument("--period", type=float, default=1.0, help="solve_period of the latency run")
    p.add_argument(
        "--budget", type=float, default=0.5, help="solve_time_budget of the latency run"
    )
    p.add_argument(
        "--backend",
        choices=("process", "thread"),
        default="process",
        help="learner solver_process:=true (process, the default) or false (thread)",
    )
    p.add_argument("--skip-latency", action="store_true", help="only measure ingestion")
    p.add_argument(
        "--signed",
        action="store_true",
        help="stations sign, the learner verifies (keyring, require_signed:=true)",
    )
    p.add_argument(
        "--quick", action="store_true", help="shorter run (6 s of sending, 5 latency trials)"
    )
    p.add_argument("--json", type=Path, help="also write the results here")
    args = p.parse_args(argv)
    if args.quick:
        args.seconds, args.trials = 6.0, 5
    with tempfile.TemporaryDirectory(prefix="bench_node_") as tmp_name:
        tmp = Path(tmp_name)
        print(f"ROS_DOMAIN_ID={DOMAIN}; logs in {tmp} (removed at the end)", flush=True)
        ingest = bench_ingestion(
            tmp, args.rate, args.seconds, args.side, args.backend, args.signed
        )
        print("ingestion while solving:", json.dumps(ingest, indent=2), flush=True)
        if args.skip_latency:
            return 0 if ingest["lost"] == 0 else 1
        latency = bench_latency(tmp, args.trials, args.period, args.budget)
        print("feedback -> weights latency:", json.dumps(latency, indent=2), flush=True)
    results = {"ingestion": ingest, "latency": latency, "cpu_count": os.cpu_count()}
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(results, indent=2) + "\n")
    ok = ingest["lost"] == 0 and ingest["acknowledged_rate"] >= 2000 and latency["within_bound"]
    print(
        f"targets: ingestion >= 2000 msg/s with none lost: "
        f"{'met' if ingest['lost'] == 0 and ingest['acknowledged_rate'] >= 2000 else 'NOT met'} "
        f"({ingest['acknowledged_rate']:.0f} msg/s, {ingest['lost']} lost); "
        f"latency <= solve_period + solve: {'met' if latency['within_bound'] else 'NOT met'} "
        f"(max {latency['max_s']:.3f} s, bound {latency['bound_period_plus_solve_s']:.3f} s)",
        flush=True,
    )
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
