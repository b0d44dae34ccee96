"""Shared pieces of the micro-benchmarks: median timing, the printed table and --json output."""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time
from collections.abc import Callable
from pathlib import Path

import torch

SETTLE_SECONDS = 0.15
POOLS_IDLE_SECONDS = 0.3  # longer than any pool's busy-wait
WARM_UP_SECONDS = 0.3
_settle = SETTLE_SECONDS


def parser(description: str) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=description)
    p.add_argument("--repeats", type=int, default=7, help="timed repeats per case (median reported)")
    p.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's choice)")
    p.add_argument("--json", type=Path, default=None, help="write the results here as JSON")
    p.add_argument(
        "--settle", type=float, default=SETTLE_SECONDS, help="seconds of idle before each side's turn (0: back to back)"
    )
    return p


def setup(args: argparse.Namespace) -> int:
    global _settle
    _settle = args.settle
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    return torch.get_num_threads()


def compare(ours: Callable[[], object], anchor: Callable[[], object], repeats: int) -> tuple[float, float]:
    """Median wall times of ours() and anchor(), measured in alternation so that both see the
    same machine (a shared machine's speed drifts from second to second). Thread pools keep
    busy-waiting after their work (torch's OpenMP workers for milliseconds, NumPy's OpenBLAS
    workers for up to about 0.1 s) and would slow down whichever side runs next on a machine
    with few cores; so before each side's turn the pools are left --settle seconds to go idle,
    and each timed call follows an untimed call of the same function. On a shared virtual machine
    the idle itself can cost: a core may come back from it slowly for a while, which weighs most on
    short multi-threaded calls; --settle 0 times the two back to back instead."""
    times_ours, times_anchor = [], []
    for _ in range(repeats):
        for fn, times in ((ours, times_ours), (anchor, times_anchor)):
            time.sleep(_settle)
            fn()
            start = time.perf_counter()
            fn()
            times.append(time.perf_counter() - start)
    return statistics.median(times_ours), statistics.median(times_anchor)


def row(name: str, ours: Callable[[], object], anchor_name: str, anchor: Callable[[], object], repeats: int) -> dict:
    """One table row: ours against its anchor, timed by compare() once the previous row's thread
    pools have gone idle and both sides have then run for WARM_UP_SECONDS. The pause: with
    --settle 0, NumPy's OpenBLAS workers, still spinning after a row whose anchor used them, took
    a core from the next row's first calls of ours (8 ms instead of 1.7 for the Kalman update).
    The warm-up: on a shared virtual machine a core left idle for a while can come back slowly,
    and the first two-thread calls after it take up to twice their time (the warp's first five
    to eight calls after a 2 s pause)."""
    time.sleep(POOLS_IDLE_SECONDS)
    start = time.perf_counter()
    while time.perf_counter() - start < WARM_UP_SECONDS:
        ours()
        anchor()
    seconds, anchor_seconds = compare(ours, anchor, repeats)
    return {"name": name, "seconds": seconds, "anchor": anchor_name, "anchor_seconds": anchor_seconds}


def report(title: str, rows: list[dict], args: argparse.Namespace, extra: dict | None = None) -> None:
    """Prints rows (each with name, seconds, anchor, and optionally note) as a table with the
    ratio anchor/ours (> 1: ours is faster) and writes them to --json."""
    print(f"\n## {title}\n")
    print("| case | ours (ms) | anchor | anchor (ms) | speed-up |")
    print("|---|---:|---|---:|---:|")
    for row in rows:
        ratio = row["anchor_seconds"] / row["seconds"]
        row["speedup"] = ratio
        print(
            f"| {row['name']} | {row['seconds'] * 1e3:.3f} | {row['anchor']} | "
            f"{row['anchor_seconds'] * 1e3:.3f} | {ratio:.2f}x |"
        )
    if args.json is not None:
        payload = {
            "title": title,
            "threads": torch.get_num_threads(),
            "torch": torch.__version__,
            "machine": platform.machine(),
            "processor": platform.processor(),
            "repeats": args.repeats,
            "settle": _settle,
            "rows": rows,
            **(extra or {}),
        }
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(payload, indent=2))
