"""How the cost of making data and of training grows: ``data generate`` frames/s against the
image size and the rendering workers, and training samples/s against the batch size and torch's
threads.

``perceptcore data generate`` of the arm4 scene (``uniform``, ``--frames`` frames) per image
size and number of workers, timed whole (the store written). Then, on a 64 px store of
``--train-frames`` frames, one epoch of ``train forward`` (2-NN-FLOW, small preset) and of
``train inverse`` (small preset) per batch size and thread count; samples/s is the training
loop's own (its optimiser steps over the epoch, validation excluded), from the run's history.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import torch

from perceptcore.data import sim
from perceptcore.models.config import TrainOptions
from perceptcore.training.forward import ForwardSettings, train_forward
from perceptcore.training.inverse import InverseSettings, train_inverse
from perceptcore.training.loop import cpu_name

SPLITS = "reference=0.3,train=0.6,val=0.1"


def generate_fps(out: Path, size: int, workers: int, frames: int) -> float:
    started = time.perf_counter()
    sim.generate(out, scene="arm4", mode="uniform", n=frames, image_size=size, workers=workers, progress=False)
    return frames / (time.perf_counter() - started)


def train_samples_per_s(run: Path, store: Path, model: str, batch: int, threads: int) -> float:
    torch.set_num_threads(threads)
    options = TrainOptions(epochs=1, batch_size=batch, device="cpu", progress=False)
    if model == "forward":
        config = train_forward(run, ForwardSettings("knnflow", k=2), data=store, options=options)
    else:
        config = train_inverse(run, InverseSettings(), data=store, options=options)
    return config.history[-1]["samples_per_s"]


def ints(text: str) -> list[int]:
    return [int(v) for v in text.split(",") if v]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sizes", default="32,64,128,256", help="image sizes of data generate (default 32,64,128,256)")
    p.add_argument("--workers", default="1,2", help="its rendering workers (default 1,2)")
    p.add_argument("--frames", type=int, default=200, help="frames per data generate run (default 200)")
    p.add_argument("--batches", default="16,32,64,128", help="training batch sizes (default 16,32,64,128)")
    p.add_argument("--threads", default="1,2", help="torch threads for training (default 1,2)")
    p.add_argument("--train-frames", type=int, default=1000, help="frames of the training store (default 1000)")
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args()
    threads = torch.get_num_threads()
    generate, training = [], []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for size in ints(args.sizes):
            for workers in ints(args.workers):
                fps = generate_fps(tmp / f"g{size}x{workers}.h5", size, workers, args.frames)
                generate.append({"size": size, "workers": workers, "fps": fps})
                print(f"  generate {size} px, {workers} workers: {fps:.1f} frames/s", flush=True)
        store = sim.generate(
            tmp / "train.h5",
            scene="arm4",
            mode="uniform",
            n=args.train_frames,
            image_size=64,
            splits=SPLITS,
            progress=False,
        )
        for model in ("forward", "inverse"):
            for count in ints(args.threads):
                for batch in ints(args.batches):
                    rate = train_samples_per_s(tmp / f"{model}{batch}x{count}", store, model, batch, count)
                    training.append({"model": model, "batch": batch, "threads": count, "samples_per_s": rate})
                    print(f"  train {model}, batch {batch}, {count} threads: {rate:.0f} samples/s", flush=True)
        torch.set_num_threads(threads)
    print(f"\n## perceptcore data generate, arm4, {args.frames} frames ({cpu_name()})\n")
    print("| image size | workers | frames/s |")
    print("|---:|---:|---:|")
    for r in generate:
        print(f"| {r['size']} px | {r['workers']} | {r['fps']:.1f} |")
    print(f"\n## Training samples/s, one epoch, 64 px arm4 store of {args.train_frames} frames ({cpu_name()})\n")
    print("| model | threads | batch | samples/s |")
    print("|---|---:|---:|---:|")
    for r in training:
        print(f"| {r['model']} | {r['threads']} | {r['batch']} | {r['samples_per_s']:.0f} |")
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"cpu": cpu_name(), "generate": generate, "training": training}, indent=2))


if __name__ == "__main__":
    main()
