"""Several cameras against one, for the same training time: a simulated robot rendered by a ring of
cameras ``--step`` degrees apart (``--frames`` independent frames to train on, and 6 smooth
trajectories of 200 frames: 3 to calibrate, 3 to track), a 2-NN-FLOW forward model and an inverse
CNN per camera, exported as

- one model file per camera alone, its two models trained ``--minutes`` each (on the train and
  reference splits);
- one model file of the first 2 cameras (and of the first 3, with ``--cameras 3``), each camera's
  models trained ``--minutes`` / cameras each, so that every file had the same training time;
- and one of the first 2 cameras whose models were trained ``--minutes`` each, as one alone;

each tracked over the test trajectories by the hybrid, the EKF and the inverse CNN
(``perceptcore.Tracker``, the calibrated std). The table: RMSE per joint over every frame
(degrees), the share of frames within 2 std (averaged over joints), frames/s of
``Tracker.update`` alone. Then each file of several cameras again, with its second camera's
frames black for the middle third of each trajectory: the RMSE over every frame, and its ratio
to the clean track's.

Every step's output is kept in ``--workdir`` and reused when the script runs again.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

import perceptcore
from perceptcore.cli import main as cli
from perceptcore.data import open as open_store

METHODS = ("hybrid", "ekf", "inverse")


def run(*args: str) -> None:
    print("$ perceptcore " + " ".join(args), flush=True)
    if cli(list(args)) != 0:
        sys.exit(f"perceptcore {args[0]} failed")


def stores(work: Path, a: argparse.Namespace) -> tuple[Path, Path]:
    """(the training store: independent frames, the tracking store: smooth trajectories, its
    val split calibrating the model files and its test split tracked), both seen by one ring."""
    ring = ["--scene", a.scene, "--size", str(a.size), "--cameras", str(a.cameras), "--camera-step", str(a.step)]
    ring += ["--workers", "2"]
    paths = work / "train.h5", work / "tracks.h5"
    if not paths[0].exists():
        splits = "reference=0.3,train=0.6,val=0.1"
        run("data", "generate", *ring, "--n", str(a.frames), "--splits", splits, "--seed", "1", "-o", str(paths[0]))
    if not paths[1].exists():
        smooth = ["--mode", "smooth", "--trajectories", "6", "--frames", "200", "--splits", "val=3,test=3"]
        run("data", "generate", *ring, *smooth, "--seed", "2", "-o", str(paths[1]))
    return paths


def trained(work: Path, data: Path, camera: str, minutes: float) -> tuple[Path, Path]:
    """The (forward, inverse) runs of one camera for a budget of ``minutes`` each."""
    runs = []
    for kind, extra in (("forward", ["--model", "knnflow", "--k", "2"]), ("inverse", [])):
        out = work / "runs" / f"{camera}-{kind}-{minutes:g}min"
        if not (out / "config.json").exists():
            budget = ["--minutes", f"{minutes:g}", "--train-splits", "train,reference"]
            run("train", kind, "--data", str(data), "--camera", camera, *budget, *extra, "-o", str(out))
        runs.append(out)
    return runs[0], runs[1]


def exported(work: Path, data: Path, tracks: Path, cameras: list[str], minutes: float, share: bool = True) -> Path:
    """The model file of ``cameras``, their models sharing ``minutes`` per kind (``share``) or
    each trained for ``minutes``, calibrated on the val trajectories of ``tracks``."""
    each = minutes / len(cameras) if share else minutes
    path = work / "models" / f"{'+'.join(cameras)}{'' if share else f'-{minutes:g}min-each'}.pcm"
    if not path.exists():
        path.parent.mkdir(exist_ok=True)
        runs = [trained(work, data, camera, each) for camera in cameras]
        args = [arg for forward, _ in runs for arg in ("--forward", str(forward))]
        args += [arg for _, inverse in runs for arg in ("--inverse", str(inverse))]
        run("export", *args, "--calibration", str(tracks), "-o", str(path))
    return path


def tracked(model_path: Path, data: Path, method: str, robust: bool = False, black: str | None = None) -> dict:
    """RMSE per joint (degrees), the share within 2 std, frames/s over the test trajectories, and
    the steps each camera was left out of; ``black``: that camera's frames are black for the
    middle third of each trajectory."""
    model = perceptcore.load(model_path)
    cameras = list(model.views)
    splits = {name: open_store(data, split="test", camera=name) for name in cameras}
    test = next(iter(splits.values()))
    errors, within, seconds, left_out = [], [], 0.0, dict.fromkeys(cameras, 0)
    for trajectory in np.unique(test.trajectory.numpy()):
        rows = np.nonzero(test.trajectory.numpy() == trajectory)[0]
        rows = rows[np.argsort(test.time.numpy()[rows])]
        frames = {name: split.images(rows).numpy() for name, split in splits.items()}
        tracker = perceptcore.Tracker(model, method, robust=robust)
        for i, row in enumerate(rows):
            step = {name: frames[name][i] for name in cameras}
            if black is not None and len(rows) / 3 <= i < 2 * len(rows) / 3:
                step[black] = np.zeros_like(step[black])
            started = time.perf_counter()
            estimate = tracker.update(step if model.others else step[cameras[0]], float(test.time[row]))
            seconds += time.perf_counter() - started
            for name in tracker.left_out:
                left_out[name] += 1
            error = estimate.x - test.states[row].double().numpy()
            errors.append(error)
            within.append(np.abs(error) <= 2 * estimate.std)
    errors = np.stack(errors)
    return {
        "rmse_deg": np.degrees(np.sqrt(np.mean(errors**2, axis=0))).tolist(),
        "within_2_std": float(np.mean(within)),
        "fps": len(errors) / seconds,
        "frames": len(errors),
        "left_out": left_out,
    }


def conditions(label: str, black: str) -> list[tuple[str, bool, str | None]]:
    """(method, robust, black camera) of each track of a file: every method clean; for a file of
    several cameras also the robust EKFs, and the EKFs with ``black`` blacked out."""
    clean = [(method, False, None) for method in METHODS]
    if "+" not in label:
        return clean
    robust = [(method, True, None) for method in METHODS[:2]]
    return clean + robust + [(method, r, black) for method, r, _ in [*clean[:2], *robust]]


def table(results: dict, joints: list[str], black: str) -> None:
    print(f"\n| cameras | method | {' | '.join(f'joint {j + 1}' for j in range(len(joints)))} | within 2σ | frames/s |")
    print("|---|---|" + "---:|" * (len(joints) + 2))
    for key, r in results.items():
        label, method, _, dark = key.split("|")
        if dark == "-":
            row = " | ".join(f"{v:.2f}" for v in r["rmse_deg"])
            print(f"| {label} | {method} | {row} | {r['within_2_std']:.2f} | {r['fps']:.1f} |")
    print(
        f"\n| cameras | method | {black} black: RMSE per joint | ratio to clean | steps {black} left out, clean / black |"
    )
    print("|---|---|---|---|---:|")
    for key, r in results.items():
        label, method, robust, dark = key.split("|")
        if dark != "-":
            clean = np.array(results[f"{label}|{method}|{robust}|-"]["rmse_deg"])
            rmse = ", ".join(f"{v:.2f}" for v in r["rmse_deg"])
            ratio = ", ".join(f"{v:.2f}" for v in np.array(r["rmse_deg"]) / clean)
            left = results[f"{label}|{method}|{robust}|-"]["left_out"][dark]
            print(f"| {label} | {method} | {rmse} | {ratio} | {left} / {r['left_out'][dark]} of {r['frames']} |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workdir", required=True, type=Path)
    parser.add_argument("--scene", default="arm4")
    parser.add_argument("--size", type=int, default=64)
    parser.add_argument("--cameras", type=int, default=3, choices=(2, 3))
    parser.add_argument("--step", type=float, default=90.0, help="degrees between neighbouring cameras")
    parser.add_argument("--frames", type=int, default=4800, help="independent frames to train on")
    parser.add_argument("--minutes", type=float, default=4.0, help="training budget per model kind of a file")
    a = parser.parse_args()
    work = a.workdir
    work.mkdir(parents=True, exist_ok=True)
    data, tracks = stores(work, a)
    names = open_store(data).cameras[: a.cameras]
    files = {name: exported(work, data, tracks, [name], a.minutes) for name in names}
    for count in range(2, a.cameras + 1):
        files["+".join(names[:count])] = exported(work, data, tracks, names[:count], a.minutes)
    # Two cameras, each trained as long as one alone: what fusing gives for twice the training.
    files[f"{names[0]}+{names[1]}, {a.minutes:g} min each"] = exported(
        work, data, tracks, names[:2], a.minutes, share=False
    )
    results_path = work / "results.json"
    results = json.loads(results_path.read_text()) if results_path.exists() else {}
    for label, path in files.items():
        for method, robust, black in conditions(label, names[1]):
            name = f"{method} robust" if robust else method
            key = f"{label}|{name}|{robust}|{black or '-'}"
            if key not in results:
                results[key] = tracked(path, tracks, method, robust, black)
                results_path.write_text(json.dumps(results, indent=1))
    table(results, open_store(tracks).joint_names, names[1])


if __name__ == "__main__":
    main()
