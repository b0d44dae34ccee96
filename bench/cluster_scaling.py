"""Stores made in shards on a local Dask cluster: ``data generate`` frames/s through the cluster
with 1 and 2 workers against one process and against ``--workers 2`` on one machine, the same
frames each time, with the merged stores checked equal to the one-process store.

Each run is timed whole, as ``perceptcore data generate`` runs it: the cluster started and
stopped, every shard rendered into its own file, the shards merged. The cluster's overhead per
shard is (cluster time - the one-machine time with as many rendering processes) / shards; its
fixed cost is the time of a cluster run of two one-frame shards.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import tempfile
import time
from functools import partial
from pathlib import Path

import h5py
import numpy as np

from perceptcore.cluster import make_in_shards, run_shard
from perceptcore.data import sim
from perceptcore.training.loop import cpu_name

GOAL = 1.8  # 2 workers' frames/s over 1 worker's, at least


def same_frames(a: Path, b: Path) -> bool:
    with h5py.File(a) as f, h5py.File(b) as g:
        return all(np.array_equal(f[k][()], g[k][()]) for k in ("images", "masks", "states", "trajectory", "time"))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--trajectories", type=int, default=32, help="linear trajectories (default 32)")
    p.add_argument("--frames", type=int, default=60, help="frames per trajectory (default 60)")
    p.add_argument("--size", type=int, default=64, help="image side (default 64)")
    p.add_argument("--shards", type=int, default=8, help="shards of each cluster run (default 8)")
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args()
    settings = sim.GenerateSettings(
        mode="linear", trajectories=args.trajectories, frames=args.frames, image_size=args.size
    )
    frames = args.trajectories * args.frames
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)

        def timed(name: str, workers: int, make) -> None:
            out = folder / f"{len(rows)}.h5"
            started = time.perf_counter()
            make(out)
            seconds = time.perf_counter() - started
            same = same_frames(folder / "0.h5", out) if rows else True
            rows.append({"run": name, "workers": workers, "seconds": seconds, "fps": frames / seconds, "same": same})
            print(f"  {name}: {seconds:.1f} s", flush=True)

        timed("one process", 1, lambda out: sim.generate(out, settings, progress=False))
        timed("--workers 2", 2, lambda out: sim.generate(out, settings, workers=2, progress=False))
        make = partial(run_shard, sim.generate, (), settings)
        for workers in (1, 2):
            timed(
                f"--cluster local, {workers} worker{'s' * (workers > 1)}, {args.shards} shards",
                workers,
                lambda out, w=workers: make_in_shards(
                    make, out, address="local", workers=w, shards=args.shards, progress=False
                ),
            )
        tiny = partial(run_shard, sim.generate, (), dataclasses.replace(settings, trajectories=2, frames=1))
        started = time.perf_counter()
        make_in_shards(tiny, folder / "tiny.h5", address="local", workers=2, shards=2, progress=False)
        fixed = time.perf_counter() - started
    print(
        f"\n`python bench/cluster_scaling.py`: {frames} frames ({args.trajectories} linear trajectories) at "
        f"{args.size} px, {cpu_name()}\n"
    )
    print("| run | frames/s | seconds | same frames as one process |\n|---|---:|---:|---|")
    for r in rows:
        print(f"| {r['run']} | {r['fps']:.1f} | {r['seconds']:.1f} | {'yes' if r['same'] else 'NO'} |")
    one, two = rows[2], rows[3]
    ratio = two["fps"] / one["fps"]
    rendering = (one["seconds"] - fixed) / (two["seconds"] - fixed)
    print("\n| goal | measured | wanted | met |\n|---|---:|---:|---|")
    print(
        f"| cluster: 2 workers' frames/s / 1 worker's | {ratio:.3f}x | >= {GOAL:.1f}x | {'yes' if ratio >= GOAL else 'no'} |"
    )
    print(
        f"\nA cluster run's fixed cost (start, each worker's first import, stop, merge), from a run of "
        f"two one-frame shards on 2 workers: {fixed:.1f} s; without it, 2 workers render {rendering:.2f}x "
        "as fast as 1"
    )
    for cluster_row, local_row in ((one, rows[0]), (two, rows[1])):
        overhead = (cluster_row["seconds"] - local_row["seconds"]) / args.shards
        print(f"\n{cluster_row['run']}: {overhead:.2f} s a shard over `{local_row['run']}`")
    if args.json is not None:
        args.json.write_text(
            json.dumps({"frames": frames, "shards": args.shards, "fixed_seconds": fixed, "rows": rows}, indent=2)
        )


if __name__ == "__main__":
    main()
