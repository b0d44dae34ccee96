"""``perceptcore demo``: the paper's Fig. 1 loop on a laptop, from nothing, in minutes.

It renders a small arm4 dataset (camera-like: 4 x 4 samples per pixel), trains a 1-NN-FLOW
forward model and an inverse CNN briefly and exports both into one model file, then, with that
file alone: takes a camera image of the arm in a state it has never seen, estimates that state
with the inverse model, plans a joint-space path from the estimate to a goal, and predicts the
video the camera will see along the path, beside what the simulator renders there; it renders
a video of an unseen trajectory at four times the model's size and tracks it with
``perceptcore track`` (hybrid), with the uncertainty of each joint; and it writes a short report.

The demo owns its outputs in the output folder (``OUTPUTS``, listed in the folder's
``.perceptcore.json``) and replaces them when run again; it leaves everything else alone, and
refuses a folder with other files in it unless ``force``.
"""

from __future__ import annotations

import dataclasses
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from .._io import OwnedFolder, atomic_output, write_png
from ..commands.eval_forward import evaluate_forward, image_errors
from ..commands.export import export_model
from ..commands.figures import labelled_grid, to_uint8, write_gif, write_mp4
from ..commands.track import track
from ..data import open as open_dataset
from ..data import sim
from ..data.scenes import Renderer, make_scene
from ..modelfile import load
from ..models.config import TrainOptions
from ..settings import SettingError, check_at_least, check_positive, check_within, seed_setting, setting
from ..training.forward import ForwardSettings, train_forward
from ..training.inverse import evaluate_inverse, train_inverse


@dataclass(frozen=True)
class DemoSettings:
    """What ``perceptcore demo`` renders and trains: the frames (40% reference, 50% train, 5% val,
    5% test), their size, each model's training budget and the unseen trajectory's length."""

    frames: int = setting(6000, "frames rendered for training")
    image_size: int = setting(64, "image side in pixels, a power of two", flag="--size", metavar="SIDE")
    minutes: float = setting(2.5, "training budget of each model")
    track_frames: int = setting(150, "frames of the unseen trajectory")
    seed: int = seed_setting("the states and the weights")
    workers: int = setting(2, "rendering processes")
    force: bool = setting(False, "write into a folder that holds other files (the demo's own files only)")
    supersample: int = setting(4, "colour samples per pixel side, as a camera's pixels average the scene", cli=False)
    max_speed_deg: float = setting(30.0, "the planned path's joint speed bound, degrees per second", cli=False)
    fps: float = setting(30.0, "frame rate of the unseen video", cli=False)
    progress: bool = setting(True, "progress bars", cli=False)

    def __post_init__(self) -> None:
        size = self.image_size
        if not (isinstance(size, int) and size >= 16 and size & (size - 1) == 0):
            raise SettingError(f"`image_size` must be a power of two >= 16, got {size}")
        if self.frames < 100:
            raise SettingError(f"`frames` must be >= 100 (the splits need frames of each kind), got {self.frames}")
        check_at_least(self, 2, "track_frames")
        check_at_least(self, 1, "workers")
        check_positive(self, "minutes", "max_speed_deg", "fps")
        check_within(self, "supersample", 1, 8)


def plan_path(renderer: Renderer, start: np.ndarray, goal: np.ndarray, fps: float, max_speed: float) -> np.ndarray:
    """A straight joint-space path [T, n] from start to goal, no joint faster than ``max_speed``
    (rad/s); None where a state on it is in collision."""
    frames = max(2, int(math.ceil(np.abs(goal - start).max() / max_speed * fps)) + 1)
    path = start + np.linspace(0.0, 1.0, frames)[:, None] * (goal - start)
    path = np.clip(path, renderer.low, renderer.high)
    return None if any(renderer.in_collision(state) for state in path) else path


OUTPUTS = [
    "data/demo_arm4.h5",
    "data/demo_unseen.h5",
    "runs/demo_1nnflow",
    "runs/demo_inverse",
    "demo_eval",
    "demo_eval_inverse",
    "demo_robot.pcm",
    "demo_unseen.mp4",
    "demo_unseen_truth.csv",
    "demo_track",
    "demo_prediction.mp4",
    "demo_prediction.gif",
    "demo_prediction_strip.png",
    "demo_camera_image.png",
    "report.md",
]


def run_demo(output: str | os.PathLike, settings: DemoSettings | None = None, **fields) -> dict:
    """The paper's Fig. 1 loop from nothing: renders an arm, trains a 1-NN-FLOW and an inverse
    CNN, exports them, estimates a state from one image, plans and predicts a path, and tracks an
    unseen video.

    Args:
        output: the demo's folder (its own files only, unless ``force``).
        settings: what to render and train; ``fields`` (``minutes=1``) set or override them.

    Returns:
        What it measured (each stage's seconds, the models' errors, the loop and the tracking)
        and where it wrote it; ``report.md`` in ``output`` says the same.
    """
    opts = dataclasses.replace(settings, **fields) if settings else DemoSettings(**fields)
    out = Path(output)
    OwnedFolder(out, "demo", OUTPUTS, opts.force).clear()
    (out / "data").mkdir(exist_ok=True)
    (out / "runs").mkdir(exist_ok=True)
    seconds: dict[str, float] = {}
    state: dict = {}
    for name, step in _STAGES:
        started = time.monotonic()
        state.update(step(out, opts, state))
        seconds[name] = time.monotonic() - started
    results = {
        "seconds": seconds,
        "forward": state["forward_table"]["rows"][0],
        "inverse_rmse_deg": state["inverse_table"]["rmse_deg"],
        "joint_names": state["model"].joint_names,
        "image_size": opts.image_size,
        "loop": state["loop"],
        "tracking": state["tracking"],
        "estimates": _estimate_rows(out / "demo_track" / "estimates.csv"),
        "output": str(out),
    }
    with atomic_output(out / "report.md") as tmp:
        tmp.write_text(report_markdown(results))
    return results


def _render(out: Path, opts: DemoSettings, state: dict) -> dict:
    common = {"scene": "arm4", "workers": opts.workers, "progress": opts.progress}
    data = sim.generate(
        out / "data" / "demo_arm4.h5",
        mode="uniform",
        n=opts.frames,
        image_size=opts.image_size,
        seed=opts.seed,
        supersample=opts.supersample,
        splits="reference=0.4,train=0.5,val=0.05,test=0.05",
        **common,
    )
    unseen = sim.generate(
        out / "data" / "demo_unseen.h5",
        mode="smooth",
        trajectories=1,
        frames=opts.track_frames,
        image_size=4 * opts.image_size,
        seed=opts.seed + 1,
        splits="test=1.0",
        max_speed=opts.max_speed_deg,
        fps=opts.fps,
        **common,
    )
    video, truth_csv = _unseen_video(out, unseen, opts.fps)
    return {"data": data, "video": video, "truth_csv": truth_csv}


def _train_forward(out: Path, opts: DemoSettings, state: dict) -> dict:
    train = TrainOptions(minutes=opts.minutes, seed=opts.seed, device="cpu", progress=opts.progress)
    run = out / "runs" / "demo_1nnflow"
    train_forward(run, ForwardSettings("knnflow", 1, paint=False), data=state["data"], options=train)
    return {"forward_run": run}


def _train_inverse(out: Path, opts: DemoSettings, state: dict) -> dict:
    train = TrainOptions(minutes=opts.minutes, batch_size=64, seed=opts.seed, device="cpu", progress=opts.progress)
    run = out / "runs" / "demo_inverse"
    train_inverse(run, data=state["data"], options=train)
    return {"inverse_run": run}


def _evaluate(out: Path, opts: DemoSettings, state: dict) -> dict:
    data = state["data"]
    return {
        "forward_table": evaluate_forward(
            [state["forward_run"]], data, out / "demo_eval", progress=opts.progress, device="cpu"
        ),
        "inverse_table": evaluate_inverse(state["inverse_run"], data, out / "demo_eval_inverse", device="cpu"),
    }


def _export(out: Path, opts: DemoSettings, state: dict) -> dict:
    path = out / "demo_robot.pcm"
    export_model(path, forward_run=state["forward_run"], inverse_run=state["inverse_run"], progress=opts.progress)
    return {"model": load(path)}


def _loop(out: Path, opts: DemoSettings, state: dict) -> dict:
    return {"loop": _figure1_loop(out, state["model"].forward, state["model"].inverse, opts)}


def _track(out: Path, opts: DemoSettings, state: dict) -> dict:
    truth = str(state["truth_csv"])
    return {
        "tracking": track(
            out / "demo_robot.pcm", state["video"], out / "demo_track", truth=truth, progress=opts.progress
        )
    }


_STAGES = [  # (what the report calls it, what it does); each adds to the state the later ones read
    ("render datasets", _render),
    ("train 1-NN-FLOW", _train_forward),
    ("train inverse CNN", _train_inverse),
    ("evaluate", _evaluate),
    ("export the model file", _export),
    ("Fig. 1 loop: estimate, plan, predict", _loop),
    ("track an unseen video (hybrid)", _track),
]


def _unseen_video(out: Path, unseen: Path, fps: float) -> tuple[Path, Path]:
    """The unseen trajectory as an H.264 video and its true states as a CSV (frame, joints)."""
    store = open_dataset(unseen)
    write_mp4(out / "demo_unseen.mp4", store.images(range(len(store))).numpy(), fps)
    truth = out / "demo_unseen_truth.csv"
    with atomic_output(truth) as tmp:
        lines = [",".join(["frame", *store.joint_names])]
        lines += [",".join([str(i), *map(repr, state)]) for i, state in enumerate(store.states.double().tolist())]
        tmp.write_text("\n".join(lines) + "\n")
    return out / "demo_unseen.mp4", truth


def _estimate_rows(path: Path, count: int = 5) -> list[list[float]]:
    """``count`` evenly spaced rows of an estimates CSV (frame, time, means, stds)."""
    rows = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
    return rows[np.unique(np.linspace(0, len(rows) - 1, count).round().astype(int))].tolist()


def _figure1_loop(out: Path, forward, inverse, opts: DemoSettings) -> dict:
    """Estimate the state from one camera image, plan to a goal from there, predict the video."""
    renderer = Renderer(make_scene("arm4"), opts.image_size, opts.supersample)
    try:
        rng = np.random.default_rng(opts.seed + 2)
        current = sim.free_state(renderer, rng)
        image, _, _ = renderer.render(current)
        estimate = inverse.predict(torch.from_numpy(image[None]))[0].double().numpy()
        estimate = np.clip(estimate, renderer.low, renderer.high)
        path = None
        while path is None:
            path = plan_path(
                renderer, estimate, sim.free_state(renderer, rng), opts.fps, math.radians(opts.max_speed_deg)
            )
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
    strip = labelled_grid(
        [("simulator", truth[shown]), ("1-NN-FLOW", to_uint8(predicted[shown]))], scale=max(1, 128 // opts.image_size)
    )
    write_png(out / "demo_prediction_strip.png", strip)
    write_png(out / "demo_camera_image.png", image)
    return {
        "true_state_deg": np.degrees(current).tolist(),
        "estimate_deg": np.degrees(estimate).tolist(),
        "estimate_error_deg": np.degrees(np.abs(estimate - current)).tolist(),
        "path_frames": len(path),
        "goal_deg": np.degrees(path[-1]).tolist(),
        "prediction_mean_l1": float(l1.mean()),
        "prediction_rms": float(rms.mean()),
        "predict_fps": predict_fps,
    }


def report_markdown(r: dict) -> str:
    names, loop, tr = r["joint_names"], r["loop"], r["tracking"]

    def degrees(values):
        return ", ".join(f"{v:.1f}°" for v in values)

    lines = [
        "# perceptcore demo",
        "",
        "The paper's Fig. 1 loop: the camera image of an unseen state, the inverse model's estimate of it, a "
        "joint-space path planned from the estimate to a goal, and the video the 1-NN-FLOW forward model predicts "
        "along it, beside what the simulator renders there (left: simulator, right: prediction).",
        "",
        "![prediction](demo_prediction_strip.png)",
        "",
        "Video: [demo_prediction.mp4](demo_prediction.mp4), [demo_prediction.gif](demo_prediction.gif).",
        "",
        f"- true state: {degrees(loop['true_state_deg'])}",
        f"- inverse-model estimate: {degrees(loop['estimate_deg'])} (error {degrees(loop['estimate_error_deg'])})",
        f"- planned path: {loop['path_frames']} frames to {degrees(loop['goal_deg'])}",
        f"- predicted video against the simulator: mean L1 {loop['prediction_mean_l1']:.4f}, RMS "
        f"{loop['prediction_rms']:.4f} (pixels in [0, 1]); {loop['predict_fps']:.0f} frames/s",
        "",
        "## Models on the test split",
        "",
        f"1-NN-FLOW: mean L1 {r['forward']['mean_l1']:.5f}, RMS {r['forward']['rms']:.4f} "
        f"({r['forward']['frames']} frames, {r['forward']['epochs']} epochs).",
        "",
        "![forward model](demo_eval/grid.png)",
        "",
        "| inverse RMSE | " + " | ".join(names) + " |",
        "|---|" + "---:|" * len(names),
        "| degrees | " + " | ".join(f"{v:.2f}" for v in r["inverse_rmse_deg"]) + " |",
        "",
        "## Tracking an unseen video",
        "",
        f"`perceptcore track demo_robot.pcm demo_unseen.mp4 --truth demo_unseen_truth.csv -o demo_track`: the "
        f"hybrid tracker on a {tr['frames']}-frame video rendered at {4 * r['image_size']} px, each frame cropped "
        f"and resized to the model's {r['image_size']} px. Shaded: ±2σ of the posterior; red: the truth.",
        "",
        "![tracking](demo_track/tracking.png)",
        "",
        f"RMSE per joint: {degrees(tr['rmse_deg'].values())} (mean {tr['rmse_mean_deg']:.2f}°), "
        f"{tr['fps']:.0f} frames/s, {tr['reinitialisations']['count']} re-initialisations. "
        "Video: [demo_track/overlay.mp4](demo_track/overlay.mp4) (frame, the forward model's image at the "
        "estimate, the residual).",
        "",
        "| frame | time (s) | " + " | ".join(names) + " |",
        "|---:|---:|" + "---:|" * len(names),
    ]
    n = len(names)
    for row in r["estimates"]:
        cells = [f"{math.degrees(m):.1f}° ± {math.degrees(s):.1f}°" for m, s in zip(row[2 : 2 + n], row[2 + n :])]
        lines.append(f"| {int(row[0])} | {row[1]:.2f} | " + " | ".join(cells) + " |")
    lines += ["", "## Time per stage", "", "| stage | seconds |", "|---|---:|"]
    lines += [f"| {name} | {s:.0f} |" for name, s in r["seconds"].items()]
    lines.append(f"| total | {sum(r['seconds'].values()):.0f} |")
    lines += [
        "",
        "These models trained for minutes; `bench/forward_quality.py` trains each for 30 minutes (docs/results.md).",
    ]
    return "\n".join(lines) + "\n"
