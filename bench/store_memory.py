"""Training from a store larger than the memory its frames may take: one epoch of ``train
inverse`` (small preset) with the train split held in memory against the same epoch with
``--frame-memory CAP``, which streams it from the store, each in a process of its own, with the
peak resident memory each reached.

The store: ``--frames`` 64 px frames, made from 512 rendered arm4 frames repeated at states
moved a little (training speed and memory do not depend on what the frames show), its train
split's images 4 times the cap. Peak RSS is the process's ``ru_maxrss``; the baseline is its
RSS once torch, perceptcore and the store's metadata are loaded, before any frame. Goal: the
streamed run's samples/s at least 0.8x the in-memory run's; the peak RSS of each is printed
with what streaming saved.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from perceptcore import data
from perceptcore.data import sim
from perceptcore.settings import memory_bytes
from perceptcore.training.loop import cpu_name

TRAIN = """
import json, resource, sys, torch
from perceptcore.models.config import TrainOptions
from perceptcore.training.inverse import InverseSettings, train_inverse
from perceptcore import data
data.open(sys.argv[1], split="train")
baseline = int(open("/proc/self/statm").read().split()[1]) * 4096
options = TrainOptions(epochs=1, batch_size=64, device="cpu", progress=False, frame_memory=sys.argv[3])
config = train_inverse(sys.argv[2], InverseSettings(), data=sys.argv[1], options=options)
peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
print(json.dumps({"baseline": baseline, "peak": peak, "samples_per_s": config.history[-1]["samples_per_s"]}))
"""


def big_store(path: Path, frames: int, folder: Path) -> Path:
    """A 64 px store of ``frames`` frames from 512 rendered ones: 10 % reference, 80 % train,
    10 % val (the inverse CNN learns from the first two)."""
    seed = data.open(sim.generate(folder / "seed.h5", n=512, image_size=64, workers=2, progress=False))
    images = seed.images(range(len(seed))).numpy()
    rng = np.random.default_rng(0)
    with data.StoreWriter(
        path, joint_names=seed.joint_names, image_size=64, robot="arm4, repeated", source={"bench": "store_memory"}
    ) as writer:
        for start in range(0, frames, 512):
            b = min(512, frames - start)
            states = seed.states.numpy()[:b] + rng.normal(0, 0.01, (b, len(seed.joint_names))).astype(np.float32)
            writer.append(images=images[:b], states=states, trajectory=np.arange(start, start + b), time=np.zeros(b))
        order = np.random.default_rng(1).permutation(frames)
        a, b = int(0.1 * frames), int(0.9 * frames)
        splits = {"reference": order[:a], "train": order[a:b], "val": order[b:]}
        return writer.close({name: np.sort(rows) for name, rows in splits.items()})


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cap", default="48M", help="the streamed run's --frame-memory (default 48M)")
    p.add_argument("--frames", type=int, default=18000, help="frames of the store (default 18000)")
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args()
    cap = memory_bytes(args.cap)
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        store = big_store(tmp / "big.h5", args.frames, tmp)
        split_bytes = sum(len(data.open(store, split=name)) for name in ("train", "reference")) * 64 * 64 * 3
        runs = {}
        for name, memory in (("in memory", "auto"), (f"streamed, --frame-memory {args.cap}", args.cap)):
            done = subprocess.run(
                [sys.executable, "-c", TRAIN, str(store), str(tmp / name.split(",")[0]), memory],
                capture_output=True,
                text=True,
            )
            if done.returncode != 0:
                raise SystemExit(f"the {name} run failed:\n{done.stderr[-3000:]}")
            runs[name] = json.loads(done.stdout.strip().splitlines()[-1])
            print(f"  {name}: {runs[name]['samples_per_s']:.1f} samples/s", flush=True)
    print(
        f"\n`python bench/store_memory.py`: train inverse (small preset, batch 64, one epoch) on a train split of "
        f"{split_bytes / 2**20:.0f} MiB of 64 px frames ({split_bytes / cap:.1f}x the cap of {args.cap}), {cpu_name()}\n"
    )
    print("| run | samples/s | baseline RSS (MiB) | peak RSS (MiB) |\n|---|---:|---:|---:|")
    for name, r in runs.items():
        print(f"| {name} | {r['samples_per_s']:.1f} | {r['baseline'] / 2**20:.0f} | {r['peak'] / 2**20:.0f} |")
    held, streamed = runs.values()
    ratio = streamed["samples_per_s"] / held["samples_per_s"]
    saved = held["peak"] - streamed["peak"]
    print("\n| goal | measured | wanted | met |\n|---|---:|---:|---|")
    print(f"| streamed samples/s / in memory | {ratio:.2f}x | >= 0.8x | {'yes' if ratio >= 0.8 else 'no'} |")
    print(
        f"\nThe streamed run's peak RSS is {saved / 2**20:.0f} MiB under the in-memory run's (the split's frames: "
        f"{split_bytes / 2**20:.0f} MiB); what it holds is training's own, {streamed['peak'] / 2**20:.0f} MiB, "
        "whatever the store's size."
    )
    if args.json is not None:
        args.json.write_text(json.dumps({"cap": cap, "split_bytes": split_bytes, "runs": runs}, indent=2))


if __name__ == "__main__":
    main()
