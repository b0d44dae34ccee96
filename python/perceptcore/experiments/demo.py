"""``perceptcore demo``: the paper's Fig. 1 loop on a laptop, from nothing, in minutes.

It renders a small arm4 dataset, trains a 1-NN-FLOW forward model and an inverse CNN briefly,
then: takes a camera image of the arm in a state it has never seen, estimates that state with
the inverse model, plans a joint-space path from the estimate to a goal, and predicts the video
the camera will see along the path, beside what the simulator renders there; it tracks an
unseen trajectory with the inverse model; and it writes a short report.

The demo owns its outputs in the output folder (``data/demo_*.h5``, ``runs/demo_*``, ``demo_*``
files and ``report.md``) and replaces them when run again.
"""

from __future__ import annotations

import math
import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from .._io import atomic_output, write_png
from ..data import open as open_dataset
from ..data import sim
from ..data.scenes import Renderer, make_scene
from ..models.checkpoint import load_model
from .eval_forward import evaluate_forward, image_errors
from .figures import labelled_grid, plot_tracking, to_uint8, write_gif, write_mp4
from .train_forward import train_forward
from .train_inverse import evaluate_inverse, train_inverse
from .training import TrainOptions


@dataclass
class DemoOptions:
    frames: int = 6000  # rendered for training: 40% reference, 50% train, 5% val, 5% test
    size: int = 64
    forward_minutes: float = 2.5
    inverse_minutes: float = 2.5
    track_frames: int = 150
    max_speed_deg: float = 30.0  # of the planned path, degrees per second
    fps: float = 30.0
    seed: int = 0
    workers: int = 2
    progress: bool = True


def plan_path(renderer: Renderer, start: np.ndarray, goal: np.ndarray, fps: float, max_speed: float) -> np.ndarray:
    """A straight joint-space path [T, n] from start to goal, no joint faster than ``max_speed``
    (rad/s); None where a state on it is in collision."""
    frames = max(2, int(math.ceil(np.abs(goal - start).max() / max_speed * fps)) + 1)
    path = start + np.linspace(0.0, 1.0, frames)[:, None] * (goal - start)
    path = np.clip(path, renderer.low, renderer.high)
    return None if any(renderer.in_collision(state) for state in path) else path


def _clear(out: Path) -> None:
    """Removes what an earlier demo wrote into ``out`` (only the demo's own names)."""
    for path in [*out.glob("data/demo_*.h5"), *out.glob("runs/demo_*"), *out.glob("demo_*"), out / "report.md"]:
        if path.is_dir():
            shutil.rmtree(path)
        elif path.exists():
            path.unlink()


def run_demo(output: str | os.PathLike, options: DemoOptions | None = None) -> dict:
    """Runs the demo into ``output``; returns what it measured and where it wrote it."""
    opts = options or DemoOptions()
    out = Path(output)
    out.mkdir(parents=True, exist_ok=True)
    _clear(out)
    (out / "data").mkdir(exist_ok=True)
    (out / "runs").mkdir(exist_ok=True)
    seconds: dict[str, float] = {}

    def stage(name: str, started: float) -> None:
        seconds[name] = time.monotonic() - started

    t = time.monotonic()
    data = sim.generate(out / "data" / "demo_arm4.h5", scene="arm4", mode="uniform", n=opts.frames, size=opts.size,
                        seed=opts.seed, workers=opts.workers, progress=opts.progress,
                        splits="reference=0.4,train=0.5,val=0.05,test=0.05")  # fmt: skip
    unseen = sim.generate(out / "data" / "demo_unseen.h5", scene="arm4", mode="smooth", trajectories=1,
                          frames=opts.track_frames, size=opts.size, seed=opts.seed + 1, workers=1,
                          progress=opts.progress, splits="test=1.0", max_speed_deg=opts.max_speed_deg,
                          fps=opts.fps)  # fmt: skip
    stage("render datasets", t)

    t = time.monotonic()
    train = TrainOptions(minutes=opts.forward_minutes, seed=opts.seed, device="cpu", progress=opts.progress)
    forward_run = out / "runs" / "demo_1nnflow"
    train_forward(forward_run, data=data, model="knnflow", k=1, options=train)
    stage("train 1-NN-FLOW", t)
    t = time.monotonic()
    inverse_run = out / "runs" / "demo_inverse"
    train = TrainOptions(minutes=opts.inverse_minutes, batch_size=64, seed=opts.seed, device="cpu",
                         progress=opts.progress)  # fmt: skip
    train_inverse(inverse_run, data=data, options=train)
    stage("train inverse CNN", t)

    t = time.monotonic()
    forward_table = evaluate_forward([forward_run], data, out / "demo_eval", progress=opts.progress, device="cpu")
    inverse_table = evaluate_inverse(inverse_run, data, out / "demo_eval_inverse", device="cpu")
    stage("evaluate", t)

    t = time.monotonic()
    forward, _ = load_model(forward_run)
    inverse, config = load_model(inverse_run, kind="inverse")
    loop = _figure1_loop(out, forward, inverse, opts)
    stage("Fig. 1 loop: estimate, plan, predict", t)

    t = time.monotonic()
    track = open_dataset(unseen)
    truth = track.states.double().numpy()
    estimates = inverse.predict(track.images(range(len(track)))).double().numpy()
    rmse = [math.degrees(v) for v in np.sqrt(((estimates - truth) ** 2).mean(0))]
    plot_tracking(out / "demo_tracking.png", truth, estimates, config["joint_names"],
                  "inverse model on an unseen trajectory", rmse)  # fmt: skip
    stage("track an unseen trajectory", t)

    results = {"seconds": seconds, "forward": forward_table["rows"][0], "inverse_rmse_deg": inverse_table["rmse_deg"],
               "joint_names": config["joint_names"], "loop": loop, "tracking_rmse_deg": rmse, "output": str(out)}  # fmt: skip
    with atomic_output(out / "report.md") as tmp:
        tmp.write_text(report_markdown(results))
    return results


def _figure1_loop(out: Path, forward, inverse, opts: DemoOptions) -> dict:
    """Estimate the state from one camera image, plan to a goal from there, predict the video."""
    renderer = Renderer(make_scene("arm4"), opts.size)
    try:
        rng = np.random.default_rng(opts.seed + 2)
        current = sim.free_state(renderer, rng)
        image, _, _ = renderer.render(current)
        estimate = inverse.predict(torch.from_numpy(image[None]))[0].double().numpy()
        estimate = np.clip(estimate, renderer.low, renderer.high)
        path = None
        while path is None:
            path = plan_path(renderer, estimate, sim.free_state(renderer, rng), opts.fps, math.radians(opts.max_speed_deg))
        truth = np.stack([renderer.render(state)[0] for state in path])
    finally:
        renderer.close()
    start = time.perf_counter()
    predicted = forward.predict(torch.from_numpy(path).float())
    predict_fps = len(path) / (time.perf_counter() - start)
    target = torch.from_numpy(truth).permute(0, 3, 1, 2).float() / 255
    l1, rms = image_errors(predicted, target)
    frames = np.concatenate([truth, to_uint8(predicted)], axis=2)  # simulator | prediction
    write_mp4(out / "demo_prediction.mp4", frames, opts.fps)
    write_gif(out / "demo_prediction.gif", frames, opts.fps)
    shown = np.unique(np.linspace(0, len(path) - 1, 8).round().astype(np.int64))
    strip = labelled_grid([("simulator", truth[shown]), ("1-NN-FLOW", to_uint8(predicted[shown]))],
                          scale=max(1, 128 // opts.size))  # fmt: skip
    write_png(out / "demo_prediction_strip.png", strip)
    write_png(out / "demo_camera_image.png", image)
    return {"true_state_deg": np.degrees(current).tolist(), "estimate_deg": np.degrees(estimate).tolist(),
            "estimate_error_deg": np.degrees(np.abs(estimate - current)).tolist(), "path_frames": len(path),
            "goal_deg": np.degrees(path[-1]).tolist(), "prediction_mean_l1": float(l1.mean()),
            "prediction_rms": float(rms.mean()), "predict_fps": predict_fps}  # fmt: skip


def report_markdown(r: dict) -> str:
    names, loop = r["joint_names"], r["loop"]

    def degrees(values):
        return ", ".join(f"{v:.1f}°" for v in values)

    lines = [
        "# perceptcore demo", "",
        "The paper's Fig. 1 loop: the camera image of an unseen state, the inverse model's estimate of it, a "
        "joint-space path planned from the estimate to a goal, and the video the 1-NN-FLOW forward model predicts "
        "along it, beside what the simulator renders there (left: simulator, right: prediction).", "",
        "![prediction](demo_prediction_strip.png)", "",
        "Video: [demo_prediction.mp4](demo_prediction.mp4), [demo_prediction.gif](demo_prediction.gif).", "",
        f"- true state: {degrees(loop['true_state_deg'])}",
        f"- inverse-model estimate: {degrees(loop['estimate_deg'])} (error {degrees(loop['estimate_error_deg'])})",
        f"- planned path: {loop['path_frames']} frames to {degrees(loop['goal_deg'])}",
        f"- predicted video against the simulator: mean L1 {loop['prediction_mean_l1']:.4f}, RMS "
        f"{loop['prediction_rms']:.4f} (pixels in [0, 1]); {loop['predict_fps']:.0f} frames/s", "",
        "## Models on the test split", "",
        f"1-NN-FLOW: mean L1 {r['forward']['mean_l1']:.5f}, RMS {r['forward']['rms']:.4f} "
        f"({r['forward']['frames']} frames, {r['forward']['epochs']} epochs).", "",
        "![forward model](demo_eval/grid.png)", "",
        "| inverse RMSE | " + " | ".join(names) + " |", "|---|" + "---:|" * len(names),
        "| degrees | " + " | ".join(f"{v:.2f}" for v in r["inverse_rmse_deg"]) + " |", "",
        "## Tracking an unseen trajectory with the inverse model", "",
        "![tracking](demo_tracking.png)", "",
        f"RMSE per joint: {degrees(r['tracking_rmse_deg'])}.", "",
        "## Time per stage", "", "| stage | seconds |", "|---|---:|",
    ]  # fmt: skip
    lines += [f"| {name} | {s:.0f} |" for name, s in r["seconds"].items()]
    lines.append(f"| total | {sum(r['seconds'].values()):.0f} |")
    lines += ["", "These models trained for minutes on a laptop-sized budget; `bench/forward_quality.py` and the "
              "issues' benchmarks train them properly."]  # fmt: skip
    return "\n".join(lines) + "\n"
