"""``perceptcore track`` end to end, video file to CSV with the overlay video written, per
method, model size and number of joints.

A 640x480 H.264 video of a smooth arm4 trajectory (rendered at 256 px, letterboxed) is tracked
by :func:`perceptcore.commands.track.track_footage` with model files of small-preset networks
with random weights (speed does not depend on what they learnt): a 2-NN-FLOW over
``--references`` reference frames (the video's own frames at random states, so that the
overlay's predicted tiles look like a robot, not noise, to the H.264 encoder), the inverse CNN,
rank-16 pixel noise. A model of n joints tracks the same video (its estimates are meaningless,
its cost is that of n joints). Each method's frames/s is the tracking loop's (decode, crop and
resize, networks, filter, CSV rows, the overlay's renders and encoding); its time is split into
decode (PyAV decoding and RGB conversion), inverse CNN, forward model (render and Jacobian),
filter (the Kalman updates and gating) and the rest (crop and resize, CSV rows, and the waits
for the overlay's worker thread). The anchor is decoding alone (PyAV, the same frames, cropped
and resized): the ratio is the share of the decoder's speed the tracker keeps. A new tracker's
first two frames run before the timing, so that the process's one-time set-up is not counted.
Goals, 2 cores: the hybrid >= 60 frames/s at 64 px and >= 30 at 128 px for 4 joints, >= 30 at
64 px for 14 joints; the last column is frames/s over the goal (>= 1 meets it). The sweeps time
the hybrid against the number of joints (at 64 px) and the image size (4 joints).
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import torch

import perceptcore
from perceptcore.commands.figures import H264Writer
from perceptcore.commands.track import track_footage
from perceptcore.data import open as open_store
from perceptcore.data import sim
from perceptcore.data.footage import VideoFile
from perceptcore.data.framing import fit_resize
from perceptcore.modelfile import PerceptModel
from perceptcore.models import (
    ForwardModelConfig,
    InverseCNN,
    InverseModelConfig,
    KNNFlow,
    ReferenceSet,
    inverse_preset,
    trunk_preset,
)
from perceptcore.tracking import fit_pixel_noise
from perceptcore.training.loop import cpu_name

METHODS = ("inverse", "ekf", "hybrid")
GOALS = {(64, 4): 60.0, (128, 4): 30.0, (64, 14): 30.0}  # (size, joints): the hybrid's frames/s


def model_file(path: Path, size: int, references: int, images: np.ndarray, joints: int = 4) -> Path:
    """A model file of ``joints`` joints at ``size`` px whose references are ``images`` (uint8
    [T, h, w, 3], resized) drawn at random, at random states."""
    torch.manual_seed(0)
    n = joints
    trunk = trunk_preset("small", size)
    forward = KNNFlow(n, 2, trunk)
    frames = np.stack([cv2.resize(image, (size, size), interpolation=cv2.INTER_AREA) for image in images])
    forward.set_references(
        ReferenceSet(
            torch.rand(references, n) * 2 - 1,
            torch.from_numpy(frames[torch.randint(0, len(frames), (references,)).numpy()]),
            torch.arange(references),
        )
    )
    cnn = inverse_preset("small", size)
    inverse = InverseCNN(n, cnn)
    forward_config = ForwardModelConfig("knnflow", n, size, k=2, trunk=trunk, flow_scale=forward.flow_scale)
    inverse_config = InverseModelConfig(n, size, cnn)
    noise = fit_pixel_noise(torch.randn(64, 3 * size * size) * 0.05, 16)
    PerceptModel(
        [f"joint{j}" for j in range(n)],
        size,
        -np.ones(n),
        np.ones(n),
        forward=forward.eval(),
        forward_config=forward_config,
        inverse=inverse.eval(),
        inverse_config=inverse_config,
        pixel_noise=noise,
        inverse_covariance=torch.eye(n, dtype=torch.float64) * np.radians(3) ** 2,
        robot="random weights",
    ).save(path)
    return path


def scene(path: Path, frames: int) -> np.ndarray:
    """The arm4 trajectory's frames, uint8 [frames, 256, 256, 3]."""
    store = sim.generate(
        path,
        scene="arm4",
        mode="smooth",
        trajectories=1,
        frames=frames,
        image_size=256,
        seed=1,
        progress=False,
        splits="test=1.0",
    )
    return open_store(store).images(range(frames)).numpy()


def footage(path: Path, images: np.ndarray) -> Path:
    """``images`` letterboxed into a 640x480 H.264 video."""
    with H264Writer(path, 30.0) as writer:
        for image in images:
            canvas = np.zeros((480, 640, 3), np.uint8)
            canvas[:, 80:560] = cv2.resize(image, (480, 480), interpolation=cv2.INTER_LINEAR)
            writer.write(canvas)
    return path


def decode_only(video: Path, size: int) -> float:
    """Frames/s of decoding the video and cropping and resizing each frame, nothing else."""
    start = time.perf_counter()
    count = sum(1 for frame in VideoFile(video) if fit_resize(frame.image, (size, size)) is not None)
    return count / (time.perf_counter() - start)


def first_step(model: Path, video: VideoFile) -> float:
    """Seconds of a new EKF's first two frames, untimed otherwise: in a fresh process they pay its
    one-time set-up (oneDNN prepares each convolution at its first call), which would otherwise
    fall on the first method timed."""
    tracker = perceptcore.Tracker(perceptcore.load(model), "ekf")
    frames = iter(video)
    started = time.perf_counter()
    for _ in range(2):
        tracker.update(next(frames).image)
    return time.perf_counter() - started


def timed(model: Path, video: Path, out: Path, method: str, frames: int | None = None) -> dict:
    """One run of ``perceptcore track`` with the overlay written: frames/s and ms per frame by stage."""
    summary = track_footage(model, VideoFile(video), out, method=method, progress=False, max_frames=frames)
    s, count = summary["seconds"], summary["frames"]
    stages = {f"{k}_ms": 1e3 * s[k] / count for k in ("decode", "inverse", "forward", "filter")}
    rest = s["total"] - s["decode"] - s["inverse"] - s["forward"] - s["filter"]
    return {"fps": summary["fps"], **stages, "rest_ms": 1e3 * rest / count}


def goal_text(size: int, joints: int, method: str, fps: float) -> str:
    goal = GOALS.get((size, joints)) if method == "hybrid" else None
    return f"{goal:.0f} | {fps / goal:.2f}" if goal else "| "


def print_tables(args, rows: list[dict], sweeps: dict[str, list[dict]]) -> None:
    print(
        f"\n## perceptcore track, 640x480 H.264 video -> CSV and overlay.mp4 ({args.frames} frames, "
        f"{torch.get_num_threads()} threads, {cpu_name()})\n"
    )
    print(
        "| model | joints | method | frames/s | decode (ms) | inverse CNN (ms) | forward model (ms) | filter (ms) | "
        "rest (ms) | decode alone (frames/s) | share of decode alone | goal (frames/s) | frames/s / goal |"
    )
    print("|---|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        print(
            f"| {r['size']} px | {r['joints']} | {r['method']} | {r['fps']:.1f} | {r['decode_ms']:.2f} | "
            f"{r['inverse_ms']:.2f} | {r['forward_ms']:.2f} | {r['filter_ms']:.2f} | {r['rest_ms']:.2f} | "
            f"{r['decode_fps']:.0f} | {r['fps'] / r['decode_fps']:.2f} | {goal_text(r['size'], r['joints'], r['method'], r['fps'])} |"
        )
    setups = {r["size"]: r["setup_s"] for r in rows}
    for size, setup in setups.items():
        print(f"\n{size} px: the first two frames of a new tracker took {setup:.2f} s, before the timing")
    for label, key in (("joints, at 64 px", "joints"), ("image size, 4 joints", "size")):
        if sweeps[key]:
            print(f"\n### The hybrid against the {label} ({args.sweep_frames} frames, overlay written)\n")
            print(f"| {key} | frames/s | inverse CNN (ms) | forward model (ms) | filter (ms) | rest (ms) |")
            print("|---:|---:|---:|---:|---:|---:|")
            for r in sweeps[key]:
                print(
                    f"| {r[key]}{' px' if key == 'size' else ''} | {r['fps']:.1f} | {r['inverse_ms']:.2f} | "
                    f"{r['forward_ms']:.2f} | {r['filter_ms']:.2f} | {r['rest_ms']:.2f} |"
                )


def ints(text: str) -> list[int]:
    return [int(v) for v in text.split(",") if v]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=300, help="frames of the video (default 300)")
    p.add_argument("--sizes", default="64,128", help="model sizes in pixels (default 64,128)")
    p.add_argument("--references", type=int, default=2000, help="k-NN reference frames (default 2000)")
    p.add_argument("--many-joints", type=int, default=14, help="joints of the many-joint row at 64 px (default 14)")
    p.add_argument("--sweep-joints", default="2,4,8,14,26", help="joints of the sweep at 64 px ('' for none)")
    p.add_argument("--sweep-sizes", default="32,64,128,256", help="sizes of the sweep at 4 joints ('' for none)")
    p.add_argument("--sweep-frames", type=int, default=100, help="frames tracked per sweep point (default 100)")
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args()
    rows, sweeps = [], {"joints": [], "size": []}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        images = scene(tmp / "scene.h5", args.frames)
        video = footage(tmp / "footage.mp4", images)
        runs = 0

        def model(size: int, joints: int) -> Path:
            return model_file(tmp / f"model{size}x{joints}.pcm", size, args.references, images, joints)

        def out() -> Path:
            nonlocal runs
            runs += 1
            return tmp / f"run{runs}"

        cases = [(size, 4, method) for size in ints(args.sizes) for method in METHODS]
        cases += [(64, args.many_joints, "hybrid")] if args.many_joints else []
        for size, joints, method in cases:
            path = model(size, joints)
            decode_only(video, size)  # warm the file cache and the decoder
            anchor = decode_only(video, size)
            setup = first_step(path, VideoFile(video))
            rows.append(
                {"size": size, "joints": joints, "method": method, **timed(path, video, out(), method)}
                | {"decode_fps": anchor, "setup_s": setup}
            )
        for key, values in (("joints", ints(args.sweep_joints)), ("size", ints(args.sweep_sizes))):
            for value in values:
                size, joints = (64, value) if key == "joints" else (value, 4)
                path = model(size, joints)
                first_step(path, VideoFile(video))
                sweeps[key].append({key: value, **timed(path, video, out(), "hybrid", args.sweep_frames)})
    print_tables(args, rows, sweeps)
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        record = {"frames": args.frames, "threads": torch.get_num_threads(), "cpu": cpu_name()}
        args.json.write_text(json.dumps(record | {"rows": rows, "sweeps": sweeps}, indent=2))


if __name__ == "__main__":
    main()
