"""The paper's real-robot experiment (its Table II) on a real LeRobot recording (a benchmark).

``python bench/real_robot.py DATASET --joints J1,J2,... -o results/real_robot`` imports the
dataset's camera (``data import-lerobot``: whole episodes dealt into the reference, train, val
and test splits), trains each of ``--models`` for at most ``--minutes`` (one after another on every core, or
``--jobs`` at a time with the cores shared out), evaluates them with 1-NN on the test episodes
(mean L1 and RMS, ``eval forward``'s grid of held-out frames against each model's prediction)
and prints the table beside the paper's real-WAM figures, each model's ratios to 1-NN and
DECONV, and the epochs each got. The forward models learn from the reference and train
episodes' frames (``--train-splits``), as in the paper, whose references are a subset of the
training set. With ``--track N`` it also trains the inverse CNN (``--inverse-minutes``), exports it with the 2-NN-FLOW into one model file and runs
``perceptcore track`` on the videos of the first N test episodes (``--track-split val``: of the
val episodes) with each method of ``--track-methods``, the truth from their Parquet rows, beside two baselines that use
no model: the mean state of the reference and train episodes, and the state of the reference or
train frame nearest in pixels. ``--gamma`` sets the filters' process noise (track's ``--gamma``).
Every stage is kept in the output folder and reused when the script runs again.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import torch

from perceptcore.cli import main as cli
from perceptcore.commands.eval_forward import evaluate_forward, table_markdown
from perceptcore.data import info
from perceptcore.data import open as open_dataset
from perceptcore.data.lerobot import LeRobotDataset, LeRobotSettings, import_lerobot
from perceptcore.experiments.reproduce import PAPER_TABLE2
from perceptcore.models import read_config
from perceptcore.settings import image_size, names

MODELS = ("knnflow1", "knnflow2", "knnflow5", "deconv1", "gan1", "nn1")
GOALS = {"mean_l1": 0.6, "rms": 0.45}  # 2-NN-FLOW against 1-NN: the paper's margins (0.61x, 0.44x)


def store(args: argparse.Namespace) -> Path:
    """The imported store, made unless one with these settings is there."""
    path = args.output / "store.h5"
    settings = LeRobotSettings(
        camera=args.camera, joints=args.joints, image_size=args.size, splits=args.splits, time_offset=args.time_offset
    )
    if path.is_file():
        source = info(path)["source"]
        if source.get("size") == list(args.size) and source.get("time_offset") == args.time_offset:
            return path
    return import_lerobot(args.dataset, path, settings)


def training_command(args: argparse.Namespace, data: Path, name: str) -> list[str]:
    """The ``perceptcore train`` arguments for run ``name`` (a forward model, or ``inverse``)."""
    common = ["--data", str(data), "-o", str(args.output / name)]
    if name == "inverse":
        return ["train", "inverse", "--minutes", str(args.inverse_minutes), *common]
    model, k = name.rstrip("0123456789"), name[len(name.rstrip("0123456789")) :]
    paint = ["--paint" if args.paint else "--no-paint"] if model == "knnflow" else []
    return [
        "train",
        "forward",
        "--model",
        model,
        "--k",
        k,
        *paint,
        "--train-splits",
        args.train_splits,
        "--minutes",
        str(args.minutes),
        *common,
    ]


def train_runs(args: argparse.Namespace, data: Path, names: list[str]) -> None:
    """Trains the runs of ``names`` that are not there yet: one after another on every core, or
    ``--jobs`` at a time, each a process with the cores shared out."""
    missing = [name for name in names if not (args.output / name / "config.json").is_file()]
    if args.jobs == 1:
        for name in missing:
            assert cli(training_command(args, data, name)) == 0
        return
    threads = max(1, (os.cpu_count() or 1) // args.jobs)
    environment = {**os.environ, "OMP_NUM_THREADS": str(threads)}
    command = Path(sys.executable).with_name("perceptcore")

    def train(name: str) -> None:
        with open(args.output / f"{name}.log", "w") as log:
            subprocess.run(
                [str(command), *training_command(args, data, name)], env=environment, stdout=log, stderr=log, check=True
            )

    with ThreadPoolExecutor(args.jobs) as pool:
        list(pool.map(train, missing))


def baselines(data: Path, split: str, episodes: list[int]) -> dict[str, np.ndarray]:
    """Per-joint RMSE (degrees) of the two model-free baselines on the frames of ``episodes`` in ``split``."""
    seen = [open_dataset(data, split=name) for name in ("reference", "train")]
    states = torch.cat([s.states for s in seen]).double()
    images = torch.cat([s.images(range(len(s))) for s in seen]).flatten(1).float()
    test = open_dataset(data, split=split)
    chosen = torch.from_numpy(np.isin(test.trajectory.numpy(), episodes))
    truth = test.states[chosen].double()
    nearest = []
    for rows in torch.nonzero(chosen)[:, 0].split(256):
        query = test.images(rows).flatten(1).float()
        nearest.append(torch.cdist(query, images).argmin(1))
    guesses = {"mean state": states.mean(0).expand_as(truth), "nearest frame in pixels": states[torch.cat(nearest)]}
    return {name: np.degrees(((g - truth) ** 2).mean(0).sqrt().numpy()) for name, g in guesses.items()}


def track_episodes(args: argparse.Namespace, model: Path, episodes: list[int], joints: list[str]) -> dict:
    """Per-method RMSE per joint (degrees), share of frames within 2 sigma and frames/s over the
    episodes' videos, each tracked by ``perceptcore track``."""
    dataset = LeRobotDataset(args.dataset)
    columns = [dataset.joint_names("observation.state").index(j) for j in joints]
    videos = {}  # episode -> (its video, its truth CSV), each written once for every method
    for index in episodes:
        episode = dataset.episode(index, args.camera, "observation.state")
        folder = args.output / "track" / f"episode_{index}"
        folder.mkdir(parents=True, exist_ok=True)
        truth = folder / "truth_rows.csv"
        with open(truth, "w", newline="") as f:  # the state logged at s is what the frame at s + d shows
            rows = csv.writer(f)
            rows.writerow(["time", *joints])
            for t, state in zip(episode.timestamps, episode.states[:, columns]):
                rows.writerow([t + args.time_offset, *state])
        videos[index] = (episode.video, truth)
    results = {}
    for method in args.track_methods:
        squares, inside, frames, seconds = 0.0, 0.0, 0, 0.0
        gamma = [] if args.gamma is None or method == "inverse" else ["--gamma", str(args.gamma)]
        for video, truth in videos.values():
            out = truth.parent / (method if not gamma else f"{method}_gamma{args.gamma:g}")
            if not (out / "summary.json").is_file():
                argv = ["--quiet", "track", str(model), str(video), "--method", method, "--truth", str(truth)]
                assert cli([*argv, *gamma, "--no-video", "-o", str(out)]) == 0
            summary = json.loads((out / "summary.json").read_text())
            n = summary["truth_frames"]
            squares = squares + n * np.square(list(summary["rmse_deg"].values()))
            inside = inside + n * np.array(list(summary["within_2_std"].values()))
            frames += n
            seconds += summary["frames"] / summary["fps"]
        results[method] = {"rmse": np.sqrt(squares / frames), "within_2_std": inside / frames, "fps": frames / seconds}
    return results


def print_tracking(joints: list[str], base: dict, tracked: dict) -> None:
    lead = "hybrid" if "hybrid" in tracked else "inverse"  # the method set against the goals
    print("\n| joint | " + " | ".join([*base, *tracked]) + f" | {lead} / mean state |")
    print("|---|" + "---:|" * (len(base) + len(tracked) + 1))
    mean_state = base["mean state"]
    for j, name in enumerate(joints):
        values = [b[j] for b in base.values()] + [t["rmse"][j] for t in tracked.values()]
        ratio = tracked[lead]["rmse"][j] / mean_state[j]
        print(f"| {name} | " + " | ".join(f"{v:.2f}" for v in values) + f" | {ratio:.2f} |")
    ratios = tracked[lead]["rmse"] / mean_state
    print(f"{lead} / mean state averaged over the joints: {ratios.mean():.3f}")
    moving = mean_state >= 5
    print(f"worst joint spreading >= 5 degrees: {ratios[moving].max():.3f}" if moving.any() else "")
    if lead == "hybrid":
        better = int((tracked["hybrid"]["rmse"] <= tracked["inverse"]["rmse"]).sum())
        print(f"hybrid <= inverse CNN on {better} of {len(joints)} joints")
    for method, t in tracked.items():
        print(
            f"{method}: truth within 2 sigma on {100 * t['within_2_std'].mean():.1f}% of joint-frames, {t['fps']:.1f} frames/s"
        )


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("dataset", type=Path, help="the LeRobot dataset's folder")
    p.add_argument("--joints", type=names, required=True, help="the joints to model, comma separated")
    p.add_argument("--camera", default="observation.images.cam_high")
    p.add_argument("--size", type=image_size, default=(48, 64), help="WxH or a side (default 64x48)")
    p.add_argument("--time-offset", type=float, default=0.0, help="seconds (see perceptcore align)")
    p.add_argument("--splits", default="reference=0.4,train=0.4,val=0.067,test=0.133")
    p.add_argument("--minutes", type=float, default=30.0, help="training budget per model (default 30)")
    p.add_argument("--models", default=",".join(MODELS))
    p.add_argument(
        "--train-splits",
        default="train,reference",
        help="the forward models' targets (train forward's --train-splits; default train,reference, the paper's)",
    )
    p.add_argument(
        "--paint",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="k-NN-FLOW blends in a painted image, train forward's default (--no-paint: the paper's model)",
    )
    p.add_argument("--track", type=int, default=0, metavar="N", help="track the first N test episodes' videos")
    p.add_argument("--track-split", choices=("test", "val"), default="test", help="the episodes --track takes")
    p.add_argument(
        "--track-methods",
        type=names,
        default=["inverse", "ekf", "hybrid"],
        help="the methods --track runs (default inverse,ekf,hybrid; inverse alone exports the inverse CNN alone)",
    )
    p.add_argument("--gamma", type=float, help="the trackers' process noise per frame (default: track's)")
    p.add_argument(
        "--jobs", type=int, default=1, help="models trained at a time, the cores shared out (default 1: all cores each)"
    )
    p.add_argument("--inverse-minutes", type=float, default=30.0, help="the inverse CNN's budget (default 30)")
    p.add_argument("-o", "--output", type=Path, default=Path("results/real_robot"))
    args = p.parse_args()
    if args.jobs < 1:
        p.error(f"--jobs must be >= 1, got {args.jobs}")
    if "inverse" not in args.track_methods or not set(args.track_methods) <= {"inverse", "ekf", "hybrid"}:
        p.error(f"--track-methods must name inverse and any of ekf, hybrid, got {','.join(args.track_methods)}")
    args.output.mkdir(parents=True, exist_ok=True)
    data = store(args)
    models = args.models.split(",")
    train_runs(args, data, models + (["inverse"] if args.track else []))
    runs = [args.output / name for name in models]
    table = evaluate_forward(runs, data, args.output / "eval")
    rows = {r["model"]: r for r in table["rows"]}
    nn, deconv = rows.get("1-NN"), rows.get("DECONV")
    print("\n" + table_markdown(table))
    print("| Model | mean L1 | RMS | / 1-NN (L1, RMS) | / DECONV (L1, RMS) | paper L1 | paper RMS | epochs | minutes |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    for run in runs:
        c = read_config(run)
        r = rows[c.name]
        base = c.name.replace("+paint", "")
        ratio = [f"{r[m] / o[m]:.2f}" if o else "-" for o in (nn, deconv) for m in ("mean_l1", "rms")]
        paper = PAPER_TABLE2.get(base, ("-", "-"))  # the paper's real 4-joint WAM
        print(
            f"| {c.name} | {r['mean_l1']:.5f} | {r['rms']:.4f} | {ratio[0]}, {ratio[1]} | {ratio[2]}, {ratio[3]} | "
            f"{paper[0]} | {paper[1]} | {c.epoch} | {c.seconds / 60:.1f} |"
        )
    flow = next((r for name, r in rows.items() if name.startswith("2-NN-FLOW")), None)
    if flow and nn:
        for metric, goal in GOALS.items():
            ratio = flow[metric] / nn[metric]
            print(f"2-NN-FLOW {metric} / 1-NN: {ratio:.3f} (goal <= {goal}): {'met' if ratio <= goal else 'NOT met'}")
    (args.output / "table2.json").write_text(json.dumps(table, indent=2))
    if args.track:
        model = args.output / "robot.pcm"
        if not model.is_file():
            forward = []
            if args.track_methods != ["inverse"]:
                flow = next(run for run in runs if read_config(run).name.startswith("2-NN-FLOW"))
                forward = ["--forward", str(flow)]
            inverse = ["--inverse", str(args.output / "inverse")]
            assert cli(["--quiet", "export", *forward, *inverse, "-o", str(model)]) == 0
        tracked_split = open_dataset(data, split=args.track_split)
        episodes = sorted({int(t) for t in tracked_split.trajectory.tolist()})[: args.track]
        tracked = track_episodes(args, model, episodes, tracked_split.joint_names)
        print(f"\n{args.track_split} episodes {', '.join(map(str, episodes))}: RMSE per joint, degrees")
        print_tracking(tracked_split.joint_names, baselines(data, args.track_split, episodes), tracked)


if __name__ == "__main__":
    main()
