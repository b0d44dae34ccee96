"""``perceptcore align`` on rendered footage whose joint log lags by a known amount (a benchmark).

Renders smooth trajectories of the simulated arm (``data generate --mode smooth``), then writes a
copy of the store whose joint log runs ahead of the frames by ``--lag`` frames (each frame of
time t paired with the true state at t + lag, interpolated within its trajectory; frames whose
t + lag leaves the trajectory dropped), as a camera with that latency records it. An inverse
CNN trained for ``--minutes`` on the copy is exported and ``perceptcore align`` estimates the
lag on the copy's test split; then the copy is re-paired with the estimate (``--time-offset``'s
pairing), a fresh CNN is trained on it as before, and align runs again, which shows what the
lag the first CNN learnt itself leaves over. Prints a table of the true lag, each estimate and
its bootstrap std, in frames.
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import numpy as np

from perceptcore.cli import main
from perceptcore.data import open as open_dataset
from perceptcore.data import sim
from perceptcore.data.pairing import pair_with_joints
from perceptcore.data.store import StoreWriter


def delayed_copy(source: Path, out: Path, shift: float) -> Path:
    """The store at ``source`` with each frame of time t paired with its state at t + shift."""
    store = open_dataset(source)
    times, states, trajectory = store.time.numpy(), store.states.double().numpy(), store.trajectory.numpy()
    keep_rows, new_states = [], []
    for ident in np.unique(trajectory):
        rows = np.flatnonzero(trajectory == ident)
        pairing = pair_with_joints(times[rows] + shift, times[rows], states[rows], 1.5 / store.fps)
        keep_rows.append(rows[pairing.keep])
        new_states.append(pairing.states)
    rows = np.concatenate(keep_rows)
    position = {int(r): i for i, r in enumerate(rows)}
    with StoreWriter(
        out,
        joint_names=store.joint_names,
        image_size=store.image_size,
        robot=store.attrs["robot"],
        source={},
        fps=store.fps,
    ) as writer:
        writer.append(
            images=store.images(rows).numpy(),
            states=np.concatenate(new_states).astype(np.float32),
            trajectory=trajectory[rows],
            time=times[rows],
        )
        splits = {}
        for name in store.splits:
            members = open_dataset(source, split=name).indices.numpy()
            splits[name] = [position[int(r)] for r in members if int(r) in position]
        return writer.close(splits)


def train_and_align(store: Path, folder: Path, minutes: float) -> dict:
    assert (
        main(
            ["--quiet", "train", "inverse", "--data", str(store), "--minutes", str(minutes), "-o", str(folder / "inv")]
        )
        == 0
    )
    assert main(["--quiet", "export", "--inverse", str(folder / "inv"), "-o", str(folder / "inv.pcm")]) == 0
    assert main(["--quiet", "align", str(folder / "inv.pcm"), "--data", str(store), "-o", str(folder / "align")]) == 0
    return json.loads((folder / "align" / "align.json").read_text())


def run() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--lag", type=float, default=2.5, help="frames by which the log runs ahead (default 2.5)")
    p.add_argument("--trajectories", type=int, default=40)
    p.add_argument("--frames", type=int, default=150, help="frames per trajectory")
    p.add_argument("--size", type=int, default=64)
    p.add_argument("--max-speed", type=float, default=60.0, help="deg/s")
    p.add_argument("--minutes", type=float, default=5.0, help="inverse CNN training budget, each of two")
    p.add_argument("--work", type=Path, default=None, help="keep the stores and runs here")
    args = p.parse_args()
    work = args.work or Path(tempfile.mkdtemp(prefix="align_offset_"))
    work.mkdir(parents=True, exist_ok=True)
    rendered = work / "smooth.h5"
    if not rendered.exists():
        sim.generate(
            rendered,
            scene="arm4",
            mode="smooth",
            trajectories=args.trajectories,
            frames=args.frames,
            image_size=args.size,
            max_speed=args.max_speed,
            seed=23,
            workers=2,
        )
    fps = open_dataset(rendered).fps
    lagged = delayed_copy(rendered, work / "lagged.h5", args.lag / fps)
    first = train_and_align(lagged, work / "first", args.minutes)
    corrected = delayed_copy(lagged, work / "corrected.h5", -first["offset_s"])
    second = train_and_align(corrected, work / "second", args.minutes)
    print(f"arm4, {args.trajectories} x {args.frames} frames at {args.size} px, {fps:g} fps, {args.max_speed:g} deg/s;")
    print(f"inverse CNN {args.minutes:g} minutes per training; align --using inverse on the test split")
    print("| store | true lag (frames) | estimate (frames) | std (frames) |")
    print("|---|---:|---:|---:|")
    print(
        f"| log ahead by {args.lag:g} frames | {args.lag:.2f} | {first['offset_frames']:+.2f} | {first['std_frames']:.2f} |"
    )
    left = args.lag - first["offset_frames"]
    print(f"| re-paired with the estimate | {left:.2f} | {second['offset_frames']:+.2f} | {second['std_frames']:.2f} |")


if __name__ == "__main__":
    run()
