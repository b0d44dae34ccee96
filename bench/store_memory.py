"""Training from a store larger than a memory cap: one epoch of ``train inverse`` (small
preset) streamed from a store whose train and reference splits hold ``--scale`` times the cap
in frames (``--frame-memory CAP``), against the same training with a store of ``--frames``
frames that fits in memory (``--frame-memory auto``), each in a process of its own, with the
peak resident memory each reached.

The stores: 64 px frames, made from 512 rendered arm4 frames repeated at states moved a little
(training speed and memory do not depend on what the frames show). Peak RSS is the process's
``ru_maxrss``; the baseline is its RSS once torch, perceptcore and the store's metadata are
loaded, before any frame. Goals: the streamed run's peak RSS under the cap, and its samples/s
at least 0.8x the in-memory run's.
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
from perceptcore._io import progress_bar
from perceptcore.data import sim
from perceptcore.settings import memory_bytes
from perceptcore.training.loop import cpu_name

TRAIN = """
import json, resource, sys, torch
from perceptcore.models.config import TrainOptions
from perceptcore.training.inverse import InverseSettings, train_inverse
from perceptcore import data
from perceptcore._io import progress_bar
data.open(sys.argv[1], split="train")
baseline = int(open("/proc/self/statm").read().split()[1]) * 4096
options = TrainOptions(epochs=1, batch_size=64, device="cpu", progress=False, frame_memory=sys.argv[3])
config = train_inverse(sys.argv[2], InverseSettings(), data=sys.argv[1], options=options)
peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
print(json.dumps({"baseline": baseline, "peak": peak, "samples_per_s": config.history[-1]["samples_per_s"]}))
"""


def repeated_store(path: Path, frames: int, folder: Path) -> Path:
    """A 64 px store of ``frames`` frames from 512 rendered ones: 10 % reference, 80 % train,
    10 % val (the inverse CNN learns from the first two)."""
    rendered = folder / "rendered.h5"
    if not rendered.exists():
        sim.generate(rendered, n=512, image_size=64, workers=2, progress=False)
    seed = data.open(rendered)
    images = seed.images(range(len(seed))).numpy()
    rng = np.random.default_rng(0)
    with (
        data.StoreWriter(
            path, joint_names=seed.joint_names, image_size=64, robot="arm4, repeated", source={"bench": "store_memory"}
        ) as writer,
        progress_bar(total=frames, unit="frame", desc=f"write {path.name}") as bar,
    ):
        for start in range(0, frames, 512):
            b = min(512, frames - start)
            states = seed.states.numpy()[:b] + rng.normal(0, 0.01, (b, len(seed.joint_names))).astype(np.float32)
            writer.append(images=images[:b], states=states, trajectory=np.arange(start, start + b), time=np.zeros(b))
            bar.update(b)
        order = np.random.default_rng(1).permutation(frames)
        a, b = int(0.1 * frames), int(0.9 * frames)
        splits = {"reference": order[:a], "train": order[a:b], "val": order[b:]}
        return writer.close({name: np.sort(rows) for name, rows in splits.items()})


FRAME_BYTES = 64 * 64 * 3
TRAINED_SHARE = 0.9  # the train and reference splits of repeated_store


def split_bytes(store: Path) -> int:
    return sum(len(data.open(store, split=name)) for name in ("train", "reference")) * FRAME_BYTES


def train(store: Path, run: Path, memory: str) -> dict:
    done = subprocess.run([sys.executable, "-c", TRAIN, str(store), str(run), memory], capture_output=True, text=True)
    if done.returncode != 0:
        raise SystemExit(f"the run on {store.name} failed:\n{done.stderr[-3000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cap", default="700M", help="the memory cap and the streamed run's --frame-memory (700M)")
    p.add_argument("--scale", type=float, default=4.0, help="the streamed store's trained frames / the cap (4)")
    p.add_argument("--frames", type=int, default=18000, help="frames of the store that fits in memory (18000)")
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args()
    cap = memory_bytes(args.cap)
    big_frames = int(np.ceil(args.scale * cap / FRAME_BYTES / TRAINED_SHARE)) + 2  # + 2: the splits round down
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        small, big = (repeated_store(tmp / f"{n}.h5", n, tmp) for n in (args.frames, big_frames))
        runs = {}
        for name, store, memory in (
            ("in memory", small, "auto"),
            (f"streamed, --frame-memory {args.cap}", big, args.cap),
        ):
            runs[name] = {**train(store, tmp / name.split(",")[0], memory), "frames": len(data.open(store))}
            runs[name].update(split_bytes=split_bytes(store), file_bytes=store.stat().st_size)
            print(f"  {name}: {runs[name]['samples_per_s']:.1f} samples/s", flush=True)
    print(
        f"\n`python bench/store_memory.py --cap {args.cap}`: train inverse (small preset, batch 64, one epoch) "
        f"on 64 px stores, {cpu_name()}\n"
    )
    print("| run | frames | trained frames (MiB) | file (MiB) | samples/s | baseline RSS (MiB) | peak RSS (MiB) |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    for name, r in runs.items():
        print(
            f"| {name} | {r['frames']} | {r['split_bytes'] / 2**20:.0f} | {r['file_bytes'] / 2**20:.0f} | "
            f"{r['samples_per_s']:.1f} | {r['baseline'] / 2**20:.0f} | {r['peak'] / 2**20:.0f} |"
        )
    held, streamed = runs.values()
    ratio = streamed["samples_per_s"] / held["samples_per_s"]
    scale = streamed["split_bytes"] / cap
    print("\n| goal | measured | wanted | met |\n|---|---:|---:|---|")
    print(f"| streamed store's trained frames / the cap | {scale:.2f}x | >= 4x | {'yes' if scale >= 4 else 'no'} |")
    peak = streamed["peak"] / 2**20
    print(
        f"| streamed peak RSS | {peak:.0f} MiB | < {cap / 2**20:.0f} MiB | {'yes' if streamed['peak'] < cap else 'no'} |"
    )
    print(f"| streamed samples/s / in memory | {ratio:.2f}x | >= 0.8x | {'yes' if ratio >= 0.8 else 'no'} |")
    if args.json is not None:
        args.json.write_text(json.dumps({"cap": cap, "runs": runs}, indent=2))


if __name__ == "__main__":
    main()
