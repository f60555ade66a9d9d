#!/usr/bin/env python3
"""Benchmark of rosbag2/MCAP recording (:mod:`feedback_irl_ros.io.bag`).

Records ``--messages`` 20-step preference JSON messages (~400 bytes) as
``std_msgs/msg/String`` and reports:

* write rate in messages/s and bytes/s (CDR payload and file bytes);
* the per-message cost split into CDR serialization and ``BagWriter.write``;
* the overhead of recording relative to not recording, i.e. to the
  per-message work the node does anyway: parsing the JSON, and parsing plus
  committing it to the durable store (:class:`FeedbackStore`, FULL).

Usage::

    python benchmarks/bench_bags.py            # 100,000 messages
    python benchmarks/bench_bags.py --quick    # 5,000 messages
"""

from __future__ import annotations

import argparse
import json
import random
import shutil
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from _common import preference_payload

from feedback_irl_ros.io.bag import BagReader, BagWriter, TopicInfo, serialize_string
from feedback_irl_ros.io.store import FeedbackStore, MDPSignature


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--messages", type=int, default=100_000)
    ap.add_argument("--quick", action="store_true", help="5,000 messages, for tests")
    ap.add_argument(
        "--dir", type=Path, default=None, help="where to write the bag (default: a temp dir)"
    )
    args = ap.parse_args(argv)
    n = 5_000 if args.quick else args.messages
    n_store = 200 if args.quick else 2_000

    rng = random.Random(0)
    payloads = [preference_payload(i, rng) for i in range(n)]
    payload_bytes = sum(len(p.encode()) for p in payloads)
    tmp = Path(tempfile.mkdtemp(prefix="bench_bags_", dir=args.dir))
    rows: list[tuple[str, str]] = []
    try:
        topic = TopicInfo("/feedback/preference", "std_msgs/msg/String")

        # baseline 1: what the node does per message anyway (parse the JSON)
        t0 = time.perf_counter()
        for p in payloads:
            json.loads(p)
        t_parse = (time.perf_counter() - t0) / n

        # baseline 2: parse + durable store append (FULL: one fsync per accepted item)
        with FeedbackStore(tmp / "store.sqlite3", MDPSignature(400, 5, 400, 20, "bench")) as st:
            t0 = time.perf_counter()
            for i, p in enumerate(payloads[:n_store]):
                json.loads(p)
                st.append("preference", p, f"id-{i}")
            t_store = (time.perf_counter() - t0) / n_store

        # serialization alone
        t0 = time.perf_counter()
        cdrs = [serialize_string(p) for p in payloads]
        t_ser = (time.perf_counter() - t0) / n
        cdr_bytes = sum(len(c) for c in cdrs)

        # rclpy serialization for comparison (not needed by the node's bag path)
        t_rcl = None
        try:
            from rclpy.serialization import serialize_message
            from std_msgs.msg import String

            t0 = time.perf_counter()
            for p in payloads:
                serialize_message(String(data=p))
            t_rcl = (time.perf_counter() - t0) / n
        except Exception:
            pass

        # recording: serialize + write (default 1 MiB chunks, 64 MiB files, 1 s flush+fsync)
        bag = tmp / "bench_bag"
        t0 = time.perf_counter()
        with BagWriter(bag) as w:
            w.add_topic(topic)
            t_open = time.perf_counter() - t0
            base = time.time_ns()
            t1 = time.perf_counter()
            for i, p in enumerate(payloads):
                w.write(topic.name, base + i, serialize_string(p))
            t_loop = time.perf_counter() - t1
            t2 = time.perf_counter()
        t_close = time.perf_counter() - t2
        t_total = time.perf_counter() - t0
        file_bytes = sum(f.stat().st_size for f in bag.glob("*.mcap"))

        # write only (pre-serialized), flushing every 100 messages (a 10 Hz flush at 1 kHz input)
        bag2 = tmp / "bench_bag_flush"
        with BagWriter(bag2, flush_interval_s=None) as w:
            w.add_topic(topic)
            t1 = time.perf_counter()
            for i, c in enumerate(cdrs):
                w.write(topic.name, base + i, c)
                if i % 100 == 99:
                    w.flush(fsync=False)
            t_flush_loop = time.perf_counter() - t1

        t0 = time.perf_counter()
        n_read = sum(1 for _ in BagReader(bag).messages())
        t_read = time.perf_counter() - t0
        assert n_read == n

        per_rec = t_loop / n
        rows += [
            ("messages", f"{n:,} x ~{payload_bytes / n:.0f} B JSON ({cdr_bytes / n:.0f} B CDR)"),
            ("write rate (serialize + write)", f"{n / t_loop:,.0f} msgs/s"),
            (
                "payload throughput",
                f"{cdr_bytes / t_loop / 2**20:,.1f} MiB/s CDR, "
                f"{file_bytes / t_total / 2**20:,.1f} MiB/s to file (incl. open/close)",
            ),
            ("per message: serialize_string", f"{1e6 * t_ser:.2f} us"),
            ("per message: serialize + write", f"{1e6 * per_rec:.2f} us"),
            (
                "per message: write, flush every 100",
                f"{1e6 * t_flush_loop / n:.2f} us (flush without fsync)",
            ),
            (
                "rclpy serialize_message (comparison)",
                "n/a" if t_rcl is None else f"{1e6 * t_rcl:.2f} us",
            ),
            ("open / close bag", f"{1e3 * t_open:.1f} ms / {1e3 * t_close:.1f} ms"),
            (
                "file size",
                f"{file_bytes / 2**20:,.2f} MiB ({file_bytes / n:.0f} B/msg, "
                f"{100 * (file_bytes / cdr_bytes - 1):.1f}% over CDR)",
            ),
            ("read back (BagReader)", f"{n_read / t_read:,.0f} msgs/s"),
            ("baseline: json.loads per message", f"{1e6 * t_parse:.2f} us"),
            ("baseline: json.loads + store append (FULL)", f"{1e6 * t_store:.1f} us"),
            (
                "overhead vs parse only",
                f"x{(t_parse + per_rec) / t_parse:.2f} (+{100 * per_rec / t_parse:.0f}%)",
            ),
            (
                "overhead vs parse + durable store",
                f"x{(t_store + per_rec) / t_store:.3f} (+{100 * per_rec / t_store:.2f}%)",
            ),
        ]
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    width = max(len(k) for k, _ in rows)
    print(f"{'measurement'.ljust(width)}  value")
    print(f"{'-' * width}  {'-' * 40}")
    for k, v in rows:
        print(f"{k.ljust(width)}  {v}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
