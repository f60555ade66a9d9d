#!/usr/bin/env python3
"""Benchmark of the durable feedback store (:mod:`feedback_irl_ros.io.store`).

Measures, on the local disk:

* single :meth:`FeedbackStore.append` rate with ``synchronous=FULL`` (one
  fsync per item: the default, durable against power loss) and ``NORMAL``;
* :meth:`FeedbackStore.append_many` rate in batches of 100 and 1000 (FULL);
* the time to reopen a store of ``--items`` items (default 1,000,000) and
  stream every item back, with and without ``PRAGMA quick_check``;
* the file size per item.

Payloads are 20-step preference messages (~400 bytes of JSON each).

Usage::

    python benchmarks/bench_store.py            # full run, 1,000,000 items
    python benchmarks/bench_store.py --quick    # 20,000 items, a few seconds
"""

from __future__ import annotations

import argparse
import os
import random
import shutil
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from _common import preference_payload

from feedback_irl_ros.io.store import FeedbackStore, MDPSignature

SIGNATURE = MDPSignature(
    n_states=400, n_actions=5, n_features=400, horizon=20, digest="bench0000000000"
)


def payloads(n: int, start: int = 0, seed: int = 0) -> list[tuple[str, str, str, int]]:
    rng = random.Random(seed + start)
    now = time.time_ns()
    return [
        ("preference", preference_payload(i, rng), f"pref-{i:09d}", now + i)
        for i in range(start, start + n)
    ]


def file_bytes(path: Path) -> int:
    return sum(
        p.stat().st_size for p in (path, Path(f"{path}-wal"), Path(f"{path}-shm")) if p.exists()
    )


def bench_single(dirpath: Path, n: int, synchronous: str) -> tuple[int, float]:
    rows = payloads(n)
    with FeedbackStore(
        dirpath / f"single_{synchronous}.sqlite3", SIGNATURE, synchronous=synchronous
    ) as st:
        t0 = time.perf_counter()
        for kind, payload, item_id, ns in rows:
            st.append(kind, payload, item_id, ns)
        dt = time.perf_counter() - t0
    return n, dt


def bench_many(dirpath: Path, n: int, batch: int) -> tuple[int, float]:
    rows = payloads(n)
    with FeedbackStore(dirpath / f"many_{batch}.sqlite3", SIGNATURE) as st:
        t0 = time.perf_counter()
        for k in range(0, n, batch):
            st.append_many(rows[k : k + batch])
        dt = time.perf_counter() - t0
    return n, dt


def bench_reload(dirpath: Path, n: int) -> dict[str, float]:
    path = dirpath / "reload.sqlite3"
    fill_batch = 10_000
    fill = 0.0  # time inside append_many only (payload generation excluded)
    with FeedbackStore(path, SIGNATURE) as st:
        for k in range(0, n, fill_batch):
            rows = payloads(min(fill_batch, n - k), start=k)
            t0 = time.perf_counter()
            st.append_many(rows)
            fill += time.perf_counter() - t0
    size = file_bytes(path)

    out = {"fill_s": fill, "size": float(size)}
    for verify in (True, False):
        t0 = time.perf_counter()
        st = FeedbackStore(path, SIGNATURE, verify=verify)
        t_open = time.perf_counter() - t0
        t0 = time.perf_counter()
        seen = 0
        nbytes = 0
        for item in st.iter_items():
            seen += 1
            nbytes += len(item.payload)
        t_iter = time.perf_counter() - t0
        st.close()
        if seen != n:
            raise SystemExit(f"reload returned {seen} items, expected {n}")
        key = "verify" if verify else "noverify"
        out[f"open_{key}_s"] = t_open
        out[f"iter_{key}_s"] = t_iter
        out["payload_bytes"] = float(nbytes)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--items", type=int, default=1_000_000, help="items in the reload test")
    ap.add_argument("--quick", action="store_true", help="small sizes (20,000 items) for tests")
    ap.add_argument(
        "--dir", type=Path, default=None, help="directory for the stores (default: a temp dir)"
    )
    args = ap.parse_args(argv)

    n_items = 20_000 if args.quick else args.items
    n_full = 300 if args.quick else 3_000
    n_normal = 2_000 if args.quick else 30_000
    n_many100 = 5_000 if args.quick else 100_000
    n_many1000 = 10_000 if args.quick else 300_000

    tmp = Path(tempfile.mkdtemp(prefix="bench_store_", dir=args.dir))
    try:
        rows: list[tuple[str, str, str, str]] = []
        n, dt = bench_single(tmp, n_full, "FULL")
        rows.append(
            (
                "append (FULL, 1 fsync/item)",
                f"{n:,}",
                f"{dt:.3f}",
                f"{n / dt:,.0f}/s  ({1e3 * dt / n:.2f} ms/item)",
            )
        )
        n, dt = bench_single(tmp, n_normal, "NORMAL")
        rows.append(
            (
                "append (NORMAL)",
                f"{n:,}",
                f"{dt:.3f}",
                f"{n / dt:,.0f}/s  ({1e6 * dt / n:.0f} us/item)",
            )
        )
        n, dt = bench_many(tmp, n_many100, 100)
        rows.append(("append_many batch=100 (FULL)", f"{n:,}", f"{dt:.3f}", f"{n / dt:,.0f}/s"))
        n, dt = bench_many(tmp, n_many1000, 1000)
        rows.append(("append_many batch=1000 (FULL)", f"{n:,}", f"{dt:.3f}", f"{n / dt:,.0f}/s"))
        r = bench_reload(tmp, n_items)
        rows.append(
            (
                "fill (append_many batch=10000)",
                f"{n_items:,}",
                f"{r['fill_s']:.3f}",
                f"{n_items / r['fill_s']:,.0f}/s",
            )
        )
        rows.append(("reopen + quick_check", f"{n_items:,}", f"{r['open_verify_s']:.3f}", ""))
        rows.append(
            ("reopen without quick_check", f"{n_items:,}", f"{r['open_noverify_s']:.3f}", "")
        )
        rows.append(
            (
                "stream all items (iter_items)",
                f"{n_items:,}",
                f"{r['iter_verify_s']:.3f}",
                f"{n_items / r['iter_verify_s']:,.0f}/s",
            )
        )
        total = r["open_verify_s"] + r["iter_verify_s"]
        rows.append(("reload total (open+check+stream)", f"{n_items:,}", f"{total:.3f}", ""))
        size = r["size"]
        rows.append(
            (
                "file size (db+wal)",
                f"{n_items:,}",
                "",
                f"{size / 2**20:,.1f} MiB  ({size / n_items:.0f} B/item, "
                f"payload {r['payload_bytes'] / n_items:.0f} B)",
            )
        )
    finally:
        shutil.rmtree(tmp, ignore_errors=True)

    widths = [
        max(len(r[i]) for r in rows + [("measurement", "items", "seconds", "rate")])
        for i in range(4)
    ]
    header = ("measurement", "items", "seconds", "rate")
    print("  ".join(h.ljust(w) for h, w in zip(header, widths)))
    print("  ".join("-" * w for w in widths))
    for r in rows:
        print(
            "  ".join([r[0].ljust(widths[0]), r[1].rjust(widths[1]), r[2].rjust(widths[2]), r[3]])
        )
    print(f"\nfile system of the stores: {os.path.realpath(args.dir or tempfile.gettempdir())}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
