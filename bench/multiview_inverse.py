"""One inverse CNN reading every view against one per camera, fused, for the same training time.

Run after ``bench/cameras.py`` on the same ``--workdir``: it takes that script's stores and model
files. The views of the first ``--cameras`` cameras of each row are put side by side into one
image (H x cameras * W) in two stores of their own, and one inverse CNN, the same architecture
as each camera's, learns those for ``--minutes`` (the train and reference splits, as there):
the training time of a file of that many cameras, whose each camera's CNN learnt ``--minutes``
/ cameras. On the test trajectories the table compares, per joint, the RMSE (degrees) of that
CNN, of the per-camera CNNs of the file of those cameras fused (``fuse_estimates``, as the
tracker does), and of each camera's CNN alone (the single-camera files, ``--minutes`` each), and
the milliseconds per frame of each at batch size 1.

Every step's output is kept in ``--workdir`` and reused when the script runs again.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

import perceptcore
from perceptcore.cli import main as cli
from perceptcore.data import StoreWriter
from perceptcore.data import open as open_store
from perceptcore.models.checkpoint import load_model
from perceptcore.tracking import fuse_estimates

BATCH = 256


def side_by_side(source: Path, cameras: list[str], out: Path) -> Path:
    """A one-camera store of ``source``'s rows, each image the views of ``cameras`` side by side."""
    if out.exists():
        return out
    views = [open_store(source, camera=name) for name in cameras]
    first = views[0]
    H, W = first.image_size
    with StoreWriter(
        out,
        joint_names=first.joint_names,
        image_size=(H, W * len(cameras)),
        robot=str(first.attrs["robot"]),
        source={"side_by_side": str(source), "cameras": cameras},
        fps=first.fps,
    ) as writer:
        for start in tqdm(range(0, len(first), BATCH), desc=f"{out.name}", unit="batch"):
            rows = np.arange(start, min(start + BATCH, len(first)))
            writer.append(
                images=np.concatenate([view.images(rows).numpy() for view in views], axis=2),
                states=first.states[rows].numpy(),
                trajectory=first.trajectory[rows].numpy(),
                time=first.time[rows].numpy(),
            )
        writer.close({name: open_store(source, split=name).indices.numpy() for name in first.splits})
    return out


def per_frame_ms(predict, frames: list) -> float:
    """Milliseconds per frame of ``predict`` on each of ``frames`` alone."""
    started = time.perf_counter()
    for frame in frames:
        predict(frame)
    return 1000 * (time.perf_counter() - started) / len(frames)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workdir", required=True, type=Path)
    parser.add_argument("--cameras", type=int, default=2, choices=(2, 3))
    parser.add_argument("--minutes", type=float, default=4.0, help="as given to bench/cameras.py")
    a = parser.parse_args()
    work = a.workdir
    names = open_store(work / "train.h5").cameras[: a.cameras]
    label = "+".join(names)
    train = side_by_side(work / "train.h5", names, work / f"train-{label}-side-by-side.h5")
    tracks = side_by_side(work / "tracks.h5", names, work / f"tracks-{label}-side-by-side.h5")
    run = work / "runs" / f"{label}-side-by-side-inverse-{a.minutes:g}min"
    if not (run / "config.json").exists():
        args = ["train", "inverse", "--data", str(train), "--minutes", f"{a.minutes:g}"]
        args += ["--train-splits", "train,reference", "-o", str(run)]
        print("$ perceptcore " + " ".join(args), flush=True)
        if cli(args) != 0:
            sys.exit("perceptcore train inverse failed")
    torch.set_grad_enabled(False)
    test = open_store(tracks, split="test")
    truth = test.states.double()
    rows = np.arange(len(test))
    one = load_model(run, kind="inverse").model
    estimates = {f"{label} side by side, one CNN": one.predict(test.images(rows))}
    speed = {f"{label} side by side, one CNN": per_frame_ms(one.predict, [test.images([i]) for i in rows[:100]])}
    fused = perceptcore.load(work / "models" / f"{label}.pcm")
    views = {name: open_store(work / "tracks.h5", split="test", camera=name).images(rows) for name in names}
    each = {name: fused.view(name).inverse_estimates(views[name]) for name in names}
    estimates[f"{label}, a CNN per camera, fused"] = torch.stack(
        [fuse_estimates([(z[i], R[i]) for z, R in each.values()])[0] for i in rows]
    )
    speed[f"{label}, a CNN per camera, fused"] = sum(
        per_frame_ms(fused.view(name).inverse.predict, [views[name][i : i + 1] for i in rows[:100]]) for name in names
    )
    for name in names:
        alone = perceptcore.load(work / "models" / f"{name}.pcm").inverse
        estimates[f"{name} alone, {a.minutes:g} min"] = alone.predict(views[name])
        speed[f"{name} alone, {a.minutes:g} min"] = per_frame_ms(
            alone.predict, [views[name][i : i + 1] for i in rows[:100]]
        )
    joints = range(1, truth.shape[1] + 1)
    print(f"\n| inverse CNNs | {' | '.join(f'joint {j}' for j in joints)} | ms per frame |")
    print("|---|" + "---:|" * (len(joints) + 1))
    for key, estimate in estimates.items():
        rmse = np.degrees(torch.sqrt(((estimate.double() - truth) ** 2).mean(0)).numpy())
        print(f"| {key} | {' | '.join(f'{v:.2f}' for v in rmse)} | {speed[key]:.2f} |")


if __name__ == "__main__":
    main()
