"""A new user's path from nothing to tracked footage, as commands, and the tracking error it ends
with: generate an arm4 store, train a 2-NN-FLOW forward model and an inverse CNN for a time
budget each, export one model file, delete the store and both run folders, move the file, and
track an unseen smooth trajectory, rendered at 256 px and letterboxed into 640x480, as

  (a) an H.264 MP4, (b) a folder of PNGs, (c) an image-only ROS 2 bag (MCAP),

each with ``perceptcore track`` (hybrid; the MP4 also with ekf and inverse) and ``--truth``. The
table: RMSE per joint and averaged over joints (degrees), the share of frames whose error is within
2 std (averaged over joints), frames/s (with the overlay video), re-initialisations, and whether
the CSV's times are the container's time stamps or the bag's header stamps.
"""

from __future__ import annotations

import argparse
import csv
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2 import Writer as Writer2
from rosbags.typesys import Stores, get_typestore

import perceptcore
from perceptcore.cli import main as cli
from perceptcore.commands.figures import H264Writer
from perceptcore.data import open as open_store
from perceptcore.data import sim

BAG_START = 1_700_000_000.0  # header stamp of the bag's first image


def run(*args: str) -> None:
    print("$ perceptcore " + " ".join(args), flush=True)
    if cli(list(args)) != 0:
        sys.exit(f"perceptcore {args[0]} failed")


def letterboxed(images: np.ndarray) -> np.ndarray:
    frames = np.zeros((len(images), 480, 640, 3), np.uint8)
    for canvas, image in zip(frames, images):
        canvas[:, 80:560] = cv2.resize(image, (480, 480), interpolation=cv2.INTER_LINEAR)
    return frames


def write_bag(path: Path, frames: np.ndarray, fps: float) -> np.ndarray:
    ts = get_typestore(Stores.ROS2_HUMBLE)
    T = ts.types
    stamps = BAG_START + np.arange(len(frames)) / fps
    with Writer2(path, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        connection = writer.add_connection("/camera/image_raw", "sensor_msgs/msg/Image", typestore=ts)
        for t, rgb in zip(stamps, frames):
            sec = int(t)
            stamp = T["builtin_interfaces/msg/Time"](sec=sec, nanosec=int(round((t - sec) * 1e9)))
            msg = T["sensor_msgs/msg/Image"](
                header=T["std_msgs/msg/Header"](stamp=stamp, frame_id="camera"),
                height=480,
                width=640,
                encoding="rgb8",
                is_bigendian=0,
                step=1920,
                data=np.ascontiguousarray(rgb).ravel(),
            )
            writer.write(connection, int(t * 1e9), ts.serialize_cdr(msg, msg.__msgtype__))
    return stamps


def write_truth(path: Path, key: str, keys, states: np.ndarray, names: list[str]) -> Path:
    with open(path, "w", newline="") as f:
        rows = csv.writer(f)
        rows.writerow([key, *names])
        rows.writerows([[k, *map(repr, s)] for k, s in zip(keys, states.tolist())])
    return path


def make_model(args: argparse.Namespace, train_dir: Path, models: Path) -> tuple[str, dict]:
    """Store, training and export as a user runs them; the store and the runs are then deleted
    and the model file moved. Returns its path and the training's epochs and seconds."""
    store = str(train_dir / "arm4.h5")
    run(
        "data",
        "generate",
        "--scene",
        "arm4",
        "--n",
        str(args.frames),
        "--size",
        str(args.size),
        "--supersample",
        str(args.supersample),
        "--workers",
        "2",
        "--seed",
        str(args.seed),
        "-o",
        store,
    )
    common = ["--data", store, "--device", "cpu", "--seed", str(args.seed)]
    run(
        "train",
        "forward",
        "--model",
        "knnflow",
        "--k",
        "2",
        "--minutes",
        str(args.forward_minutes),
        *common,
        "-o",
        str(train_dir / "knn2"),
    )
    run(
        "train",
        "inverse",
        "--minutes",
        str(args.inverse_minutes),
        "--batch-size",
        "64",
        *common,
        "-o",
        str(train_dir / "inverse"),
    )
    configs = {
        name: json.loads((train_dir / run_name / "config.json").read_text())
        for name, run_name in (("forward", "knn2"), ("inverse", "inverse"))
    }
    run(
        "export",
        "--forward",
        str(train_dir / "knn2"),
        "--inverse",
        str(train_dir / "inverse"),
        "-o",
        str(train_dir / "robot.pcm"),
    )
    shutil.move(train_dir / "robot.pcm", models / "robot.pcm")
    shutil.rmtree(train_dir)
    return str(models / "robot.pcm"), {k: {"epochs": c["epoch"], "seconds": c["seconds"]} for k, c in configs.items()}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=8000, help="frames of the training store (default 8000)")
    p.add_argument("--size", type=int, default=64)
    p.add_argument("--supersample", type=int, default=4, help="of the training store (default 4: camera-like)")
    p.add_argument("--forward-minutes", type=float, default=3.0)
    p.add_argument("--inverse-minutes", type=float, default=6.0)
    p.add_argument("--track-frames", type=int, default=300, help="frames of the unseen trajectory (default 300)")
    p.add_argument("--max-speed", type=float, default=10.0, help="of the unseen trajectory, deg/s (default 10)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--model",
        type=Path,
        default=None,
        help="track with this model file instead of making one (no store, no training)",
    )
    p.add_argument("--workdir", type=Path, default=None, help="keep everything here (default: a temporary folder)")
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args()
    work = args.workdir or Path(tempfile.mkdtemp(prefix="track_footage_"))
    work.mkdir(parents=True, exist_ok=True)
    train_dir, models, footage = work / "training", work / "models", work / "footage"
    shutil.rmtree(footage, ignore_errors=True)
    for folder in (train_dir, models, footage):
        folder.mkdir(exist_ok=True)
    started = time.monotonic()
    if args.model is None:
        model, training = make_model(args, train_dir, models)
    else:
        model = str(args.model)
        provenance = perceptcore.load(model).info["provenance"]
        training = {
            k: {"epochs": provenance[k]["epochs"], "seconds": provenance[k]["seconds"]} for k in ("forward", "inverse")
        }

    unseen = sim.generate(
        footage / "unseen.h5",
        scene="arm4",
        mode="smooth",
        trajectories=1,
        frames=args.track_frames,
        image_size=256,
        seed=args.seed + 1000,
        splits="test=1.0",
        max_speed=args.max_speed,
        workers=2,
    )
    store_unseen = open_store(unseen)
    names, truth = store_unseen.joint_names, store_unseen.states.double().numpy()
    frames = letterboxed(store_unseen.images(range(len(store_unseen))).numpy())
    Path(unseen).unlink()
    with H264Writer(footage / "unseen.mp4", 30.0) as writer:
        for frame in frames:
            writer.write(frame)
    (footage / "pngs").mkdir()
    for k, frame in enumerate(frames):
        cv2.imwrite(str(footage / "pngs" / f"frame{k}.png"), cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
    stamps = write_bag(footage / "unseen_bag", frames, 30.0)
    by_frame = write_truth(footage / "truth_frames.csv", "frame", range(len(truth)), truth, names)
    by_time = write_truth(footage / "truth_times.csv", "time", stamps, truth, names)

    cases = [
        ("MP4", "hybrid", [str(footage / "unseen.mp4"), "--truth", str(by_frame)]),
        ("MP4", "ekf", [str(footage / "unseen.mp4"), "--truth", str(by_frame)]),
        ("MP4", "inverse", [str(footage / "unseen.mp4"), "--truth", str(by_frame)]),
        ("PNG folder", "hybrid", [str(footage / "pngs"), "--truth", str(by_frame)]),
        (
            "ROS 2 bag (MCAP)",
            "hybrid",
            [str(footage / "unseen_bag"), "--image-topic", "/camera/image_raw", "--truth", str(by_time)],
        ),
    ]
    rows = []
    for i, (source, method, extra) in enumerate(cases):
        out = work / f"track{i}"
        shutil.rmtree(out, ignore_errors=True)
        run("track", model, *extra, "--method", method, "-o", str(out))
        summary = json.loads((out / "summary.json").read_text())
        times = np.loadtxt(out / "estimates.csv", delimiter=",", skiprows=1, ndmin=2)[:, 1]
        expected = stamps if source.startswith("ROS") else np.arange(len(truth)) / 30.0
        rows.append(
            {
                "source": source,
                "method": method,
                "frames": summary["frames"],
                "fps": summary["fps"],
                "rmse_deg": list(summary["rmse_deg"].values()),
                "rmse_mean_deg": summary["rmse_mean_deg"],
                "reinitialisations": summary["reinitialisations"]["count"],
                "within_2_std": float(np.mean(list(summary["within_2_std"].values()))),
                "times_match": bool(np.allclose(times, expected, atol=1e-6)),
            }
        )
    made = "" if args.model else f" from {args.frames} frames at {args.size} px, supersample {args.supersample}"
    print(
        f"\n## Tracking unseen footage ({args.track_frames} frames at 256 px, letterboxed 640x480) with a model "
        f"file{made}: 2-NN-FLOW {training['forward']['epochs']} epochs in {training['forward']['seconds'] / 60:.1f} "
        f"min, inverse CNN {training['inverse']['epochs']} epochs in {training['inverse']['seconds'] / 60:.1f} min; "
        f"{(time.monotonic() - started) / 60:.0f} min in all\n"
    )
    print("| source | method | frames | " + " | ".join(names) + " | mean | within 2σ | frames/s | re-inits | times |")
    print("|---|---|---:|" + "---:|" * len(names) + "---:|---:|---:|---:|---|")
    for r in rows:
        print(
            f"| {r['source']} | {r['method']} | {r['frames']} | "
            + " | ".join(f"{v:.2f}" for v in r["rmse_deg"])
            + f" | {r['rmse_mean_deg']:.2f} | {r['within_2_std']:.2f} | {r['fps']:.1f} | {r['reinitialisations']} | "
            f"{'as stamped' if r['times_match'] else 'differ'} |"
        )
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        settings = {k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items()} | {"workdir": str(work)}
        args.json.write_text(json.dumps({"settings": settings, "training": training, "rows": rows}, indent=2))
    if args.workdir is None:
        shutil.rmtree(work)


if __name__ == "__main__":
    main()
