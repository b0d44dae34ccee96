"""``perceptcore track`` end to end, video file to CSV, per method and model size.

A 640x480 H.264 video of a smooth arm4 trajectory (rendered at 256 px, letterboxed) is tracked
by :func:`perceptcore.commands.track.track_footage` without the overlay video, with model
files of small-preset networks with random weights (speed does not depend on what they learnt):
a 2-NN-FLOW over ``--references`` random reference frames, the inverse CNN, rank-16 pixel noise.
Each method's frames/s is the tracking loop's (decode, crop and resize, networks, filter, CSV
rows); its time is split into decode (PyAV decoding and RGB conversion), inverse CNN, forward
model (render and Jacobian), filter (the Kalman updates and gating) and the rest (crop and
resize, CSV rows). The anchor is decoding alone (PyAV, the same frames, cropped and resized): the ratio is the
share of the decoder's speed the tracker keeps. A new tracker's first two frames run before the
timing, so that the process's one-time set-up is not counted in a method's frames/s. Bars at 64 px: hybrid and EKF >= 30 frames/s,
inverse >= 100.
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


def model_file(path: Path, size: int, references: int) -> Path:
    torch.manual_seed(0)
    n = 4
    trunk = trunk_preset("small", size)
    forward = KNNFlow(n, 2, trunk)
    forward.set_references(
        ReferenceSet(
            torch.rand(references, n) * 2 - 1,
            torch.randint(0, 256, (references, size, size, 3), dtype=torch.uint8),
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


def footage(path: Path, frames: int) -> Path:
    store = sim.generate(
        path.with_suffix(".h5"),
        scene="arm4",
        mode="smooth",
        trajectories=1,
        frames=frames,
        image_size=256,
        seed=1,
        progress=False,
        splits="test=1.0",
    )
    images = open_store(store).images(range(frames)).numpy()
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
    one-time set-up (torch imports ``torch._dynamo`` at the first call of a
    ``torch.library.custom_op``), which would otherwise fall on the first method timed."""
    tracker = perceptcore.Tracker(perceptcore.load(model), "ekf")
    frames = iter(video)
    started = time.perf_counter()
    for _ in range(2):
        tracker.update(next(frames).image)
    return time.perf_counter() - started


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=300, help="frames of the video (default 300)")
    p.add_argument("--sizes", default="64,128", help="model sizes in pixels (default 64,128)")
    p.add_argument("--references", type=int, default=2000, help="k-NN reference frames (default 2000)")
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        video = footage(tmp / "footage.mp4", args.frames)
        for size in (int(s) for s in args.sizes.split(",")):
            model = model_file(tmp / f"model{size}.pcm", size, args.references)
            decode_only(video, size)  # warm the file cache and the decoder
            anchor = decode_only(video, size)
            setup = first_step(model, VideoFile(video))
            for method in METHODS:
                summary = track_footage(
                    model, VideoFile(video), tmp / f"{method}{size}", method=method, video=False, progress=False
                )
                s = summary["seconds"]
                rows.append(
                    {
                        "size": size,
                        "method": method,
                        "fps": summary["fps"],
                        "decode_fps": anchor,
                        **{
                            f"{k}_ms": 1e3 * s[k] / summary["frames"]
                            for k in ("decode", "inverse", "forward", "filter")
                        },
                        "rest_ms": 1e3
                        * (s["total"] - s["decode"] - s["inverse"] - s["forward"] - s["filter"])
                        / summary["frames"],
                        "reinitialisations": summary["reinitialisations"]["count"],
                        "setup_s": setup,
                    }
                )
    print(
        f"\n## perceptcore track, 640x480 H.264 video -> CSV ({args.frames} frames, {torch.get_num_threads()} threads, "
        f"{cpu_name()})\n"
    )
    print(
        "| model | method | frames/s | decode (ms) | inverse CNN (ms) | forward model (ms) | filter (ms) | "
        "rest (ms) | decode alone (frames/s) | share of decode alone |"
    )
    print("|---|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        print(
            f"| {r['size']} px | {r['method']} | {r['fps']:.1f} | {r['decode_ms']:.2f} | {r['inverse_ms']:.2f} | "
            f"{r['forward_ms']:.2f} | {r['filter_ms']:.2f} | {r['rest_ms']:.2f} | {r['decode_fps']:.0f} | "
            f"{r['fps'] / r['decode_fps']:.2f} |"
        )
    for r in rows[:: len(METHODS)]:
        print(f"\n{r['size']} px: the first two frames of a new tracker took {r['setup_s']:.2f} s, before the timing")
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(
            json.dumps(
                {"frames": args.frames, "threads": torch.get_num_threads(), "cpu": cpu_name(), "rows": rows}, indent=2
            )
        )


if __name__ == "__main__":
    main()
