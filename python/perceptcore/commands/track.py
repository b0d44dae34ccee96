"""``perceptcore track MODEL SOURCE -o OUT``: joint estimates with their uncertainty for any
footage (:mod:`perceptcore.data.footage`), from a model file alone.

OUT is written as a temporary folder beside it and renamed into place at the end, so a failed
or interrupted run leaves no OUT (a live camera's Ctrl-C is its normal end: its outputs are
finished and put in place). It holds:

- ``estimates.csv``: ``frame,time,<joint>...,<joint>_std...``, a row per frame, radians; std
  is the square root of the posterior variance;
- ``summary.json``: model, source, method, frames, crop, frames per second and where the time
  went, re-initialisations, and where the truth is known the RMSE per joint and the share of
  frames whose error is within 2 std (about 0.95 where the std is honest);
- ``overlay.mp4`` (H.264): each frame as the model sees it, the forward model's image at the
  estimate, and the residual (grey where they agree);
- ``tracking.png``: each joint over time with a +-2 sigma band, the truth where known;
- ``outliers.mp4`` (H.264, with ``robust``): each frame, the same tinted red where the robust
  update gave its pixels little weight, and the weights (black 0 to white 1);
- ``truth.csv``: where the truth is known, ``frame,time,<joint>...`` at each frame (``nan``
  where there is none), radians.

Several cameras: a model file of several tracks a store of those cameras (every camera's frame
of each row), or one source per camera (``sources``: ``--source NAME=PATH``, a video, an image
folder or a bag's ``BAG:/topic``), matched by time (:class:`~perceptcore.data.footage.SyncedFootage`);
a camera without a frame at a step is skipped for it. ``overlay.mp4`` and ``outliers.mp4`` then
have a row per camera (black where it had no frame), and ``summary.json`` a ``cameras`` entry:
per camera, its source, the steps it had a frame at, the steps the tracker left it out of, its
crop and, where the truth is known, the RMSE of its own inverse estimates.

Where a camera's store was imported, the model file knows the size of the frames it was cut
from, and footage of another size is refused unless ``crop`` says what to cut from it.

The truth is known for a store, or given by the ``truth`` setting: a CSV with a ``frame`` column (the
frame index) or a ``time`` column (seconds, on the frames' clock; interpolated to each frame
within ``TRUTH_MAX_GAP``), and a column per joint, radians.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .._io import atomic_folder, progress_bar
from ..data.csvfile import read_columns
from ..data.footage import Footage, StoreFootage, SyncedFootage, open_footage
from ..data.framing import parse_crop
from ..data.pairing import pair_with_joints
from ..modelfile import load
from ..settings import (
    OnDevice,
    SettingError,
    check_at_least,
    check_positive,
    named_path,
    positive,
    setting,
    to_dict,
)
from ..tracker import METHODS, Tracker
from ..tracking.filters import ROBUST_PIXEL_DOF
from .figures import plot_tracking
from .track_videos import Outliers, Overlay

TRUTH_MAX_GAP = 0.1  # seconds between a frame and the truth samples it is interpolated from
OUTPUTS = ("estimates.csv", "summary.json", "overlay.mp4", "tracking.png", "truth.csv", "outliers.mp4")


def read_truth(path: str | os.PathLike, joint_names: list[str]) -> tuple[str, np.ndarray, np.ndarray]:
    """(key column, keys [r], states [r, n]) of a truth CSV (see the module docstring)."""
    name = str(path)
    if not Path(path).is_file():
        raise FileNotFoundError(f"truth CSV {name!r} does not exist")
    try:
        with open(path, newline="", encoding="utf-8-sig") as f:
            header = [h.strip() for h in next(csv.reader(f), [])]
    except UnicodeDecodeError:
        raise ValueError(f"truth CSV {name!r} is not UTF-8 text") from None
    key = "frame" if "frame" in header else "time" if "time" in header else None
    if key is None:
        raise ValueError(f"truth CSV {name!r} needs a 'frame' or a 'time' column; its columns: {', '.join(header)}")
    table = read_columns(path, [key, *joint_names], "truth CSV")
    return key, table[:, 0], table[:, 1:]


def truth_at(key: str, keys: np.ndarray, states: np.ndarray, times: np.ndarray) -> np.ndarray:
    """The truth [T, n] at each frame (NaN where there is none)."""
    out = np.full((len(times), states.shape[1]), np.nan)
    if key == "frame":
        frames = keys.round().astype(np.int64)
        inside = (frames >= 0) & (frames < len(times))
        out[frames[inside]] = states[inside]
        return out
    if len(times) and np.all(np.diff(times) >= 0):
        pairing = pair_with_joints(times, keys, states, TRUTH_MAX_GAP)
        out[pairing.keep] = pairing.states
    return out


def _check_output(output: Path) -> bool:
    """Whether OUT exists and may be replaced: only a folder an earlier ``track`` wrote (its
    files alone) or an empty one."""
    if not output.exists():
        return False
    if not output.is_dir():
        raise FileExistsError(f"output {str(output)!r} exists and is not a folder")
    names = {p.name for p in output.iterdir()}
    if names and not (names <= set(OUTPUTS) and "summary.json" in names):
        raise FileExistsError(
            f"output {str(output)!r} exists and holds files that perceptcore track did not write; choose another -o"
        )
    return True


def _crop(text: str) -> tuple[int, int, int, int]:
    try:
        return parse_crop(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from None


@dataclass(frozen=True)
class TrackSettings(OnDevice):
    """What ``perceptcore track`` does: which footage (a bag's image topic, a store's split or
    trajectory, a folder's frame rate, or a live camera), the tracking method and its process
    noise, the crop, the truth to score against, and the outputs."""

    camera: int | None = setting(
        None, "track live camera N (OpenCV index) until Ctrl-C instead of a SOURCE", metavar="N"
    )
    method: str = setting(
        "hybrid",
        "hybrid: the EKF with the inverse model as a second measurement; inverse: the inverse CNN per "
        "frame; ekf: the forward-model EKF started by the inverse model",
        choices=METHODS,
    )
    crop: tuple[int, int, int, int] | None = setting(
        None,
        "the part of each frame the model sees (default: the largest centred box of the model's aspect ratio)",
        parse=_crop,
        metavar="X,Y,W,H",
    )
    image_topic: str | None = setting(None, "the image topic of a bag", metavar="TOPIC")
    split: str | None = setting(None, "a store's split (default: all frames)")
    trajectory: int | None = setting(None, "one trajectory of a store", metavar="ID")
    fps: float = setting(30.0, "frame rate of an image folder", parse=positive)
    truth: str | None = setting(
        None, "true joint states: a 'frame' or 'time' column and a column per joint (radians)", metavar="CSV"
    )
    gamma: float | None = setting(
        None,
        "process noise per frame, radians² (default: the model file's; at least 1e-3 for hybrid)",
        parse=positive,
    )
    max_frames: int | None = setting(None, "stop after N frames", metavar="N")
    robust: bool = setting(
        False,
        "weigh each pixel of the image update by how well the prediction explains it (a Student-t with "
        f"{ROBUST_PIXEL_DOF:g} degrees of freedom), for footage with things in front of the robot; writes outliers.mp4",
    )
    video: bool = setting(True, "write overlay.mp4")
    sources: dict[str, str] = setting(
        {},
        "a camera's footage for a model file of several cameras (a video, an image folder, or a bag as BAG:/TOPIC), "
        "matched by time; repeat per camera",
        flag="--source",
        parse=named_path,
        repeat=True,
        metavar="NAME=PATH",
    )

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.method not in METHODS:
            raise SettingError(f"unknown `method` {self.method!r}; choose one of {', '.join(METHODS)}")
        if self.max_frames is not None:
            check_at_least(self, 1, "max_frames")
        check_positive(self, "fps", "gamma")
        if self.robust and self.method == "inverse":
            raise SettingError("`robust` weighs the pixels of the image update: use `method` hybrid or ekf")


@dataclass
class _Frames:
    """What the frame loop gathered: each frame's time, estimate, std and truth (None where the
    footage has none), the crop box and frame size, the seconds spent decoding, and whether
    Ctrl-C ended a live camera's run."""

    times: list[float] = dataclasses.field(default_factory=list)
    means: list[np.ndarray] = dataclasses.field(default_factory=list)
    stds: list[np.ndarray] = dataclasses.field(default_factory=list)
    truths: list[np.ndarray | None] = dataclasses.field(default_factory=list)
    box: tuple[int, int, int, int] | None = None
    frame_size: tuple[int, int] | None = None
    decode: float = 0.0
    stopped: bool = False
    cameras: dict = dataclasses.field(default_factory=dict)  # per camera: box, frame size, steps, estimates


def takes_any_name(model, sources: int) -> bool:
    """Whether a model takes its sources whatever their names: one source, for a model of one
    camera that its store did not name."""
    return sources == 1 and not model.others and model.camera is None


def step_frames(image, model) -> dict:
    """A footage frame's image(s) by the model's camera names: an image alone is the first
    camera's, and so is one source of any name where :func:`takes_any_name`."""
    if not isinstance(image, dict):
        return {model.camera: image}
    if takes_any_name(model, len(image)):
        return {model.camera: next(iter(image.values()))}
    return image


def track_footage(
    model_path: str | os.PathLike,
    footage: Footage,
    output: str | os.PathLike,
    settings: TrackSettings | None = None,
    *,
    progress: bool = True,
    **fields,
) -> dict:
    """Tracks ``footage`` with a model file into a folder (see the module docstring).

    Args:
        model_path: a model file (``perceptcore export``).
        footage: what :func:`perceptcore.data.footage.open_footage` opened.
        output: the folder to write; it is written beside and renamed into place at the end.
        settings: the method, crop, truth and outputs; ``fields`` (``max_frames=5``) set or
            override its fields.
        progress: show a progress bar.

    Returns:
        The summary, as ``summary.json`` holds it.
    """
    s = dataclasses.replace(settings or TrackSettings(), **fields)
    out = Path(output)
    replace = _check_output(out)
    model = load(model_path, device=s.device)
    if isinstance(footage, StoreFootage):  # a store's frames as the model's cameras saw them
        footage.see_through(list(model.views))
    _check_sources(footage, model)
    tracker = Tracker(model, s.method, crop=s.crop, gamma=s.gamma, robust=s.robust, device=s.device)
    names = model.joint_names
    if footage.joint_names is not None and footage.joint_names != names:
        raise ValueError(
            f"{footage.name!r} records joints {', '.join(footage.joint_names)}; the model tracks {', '.join(names)}"
        )
    truth_table = read_truth(s.truth, names) if s.truth is not None else None
    overlay_note = None if s.video else "not written (--no-video)"
    if s.video and model.forward is None:
        overlay_note = "not written: the model file has no forward model to render the estimate"
    started = time.perf_counter()
    with atomic_folder(out, replace=replace) as tmp:
        overlay = Overlay(tmp / "overlay.mp4", model) if overlay_note is None else None
        outliers = Outliers(tmp / "outliers.mp4", model) if s.robust else None
        videos = [video for video in (overlay, outliers) if video is not None]
        try:
            run = _frame_loop(footage, tracker, s, tmp / "estimates.csv", overlay, outliers, progress)
            tracked = time.perf_counter() - started
            t_out = time.perf_counter()
            for video in videos:
                video.close()
        except BaseException:
            for video in videos:  # their workers stop before the folder goes
                video.abandon()
            raise
        truth, rmse, coverage = _score(run, truth_table)
        if truth is not None:
            _write_truth(tmp / "truth.csv", names, run.times, truth)
        plot_tracking(
            tmp / "tracking.png",
            np.stack(run.means),
            names,
            f"{s.method} tracking of {Path(footage.name).name}",
            truth=truth,
            rmse_deg=rmse,
            std=np.stack(run.stds),
            times=np.array(run.times),
            marks=[run.times[i] for i in tracker.reinitialisations],
        )
        seconds = {"decode": run.decode, **tracker.seconds, "total": tracked, "outputs": time.perf_counter() - t_out}
        overlay_written = "overlay.mp4" if overlay_note is None else overlay_note
        summary = _summary(
            model_path, model, footage, tracker, run, s, seconds, truth, truth_table, rmse, coverage, overlay_written
        )
        (tmp / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary


def _check_sources(footage: Footage, model) -> None:
    """A SettingError where footage of several sources names a camera the model file lacks."""
    if isinstance(footage, SyncedFootage) and not takes_any_name(model, len(footage.sources)):
        unknown = [name for name in footage.sources if name not in model.views]
        if unknown:
            cameras = ", ".join(str(name) for name in model.views)
            raise SettingError(
                f"`sources` names camera {', '.join(unknown)}, which the model file lacks; its cameras: {cameras}"
            )


def _summary(
    model_path,
    model,
    footage: Footage,
    tracker: Tracker,
    run: _Frames,
    s: TrackSettings,
    seconds: dict,
    truth,
    truth_table,
    rmse,
    coverage,
    overlay: str,
) -> dict:
    """``summary.json``: what was tracked with which model and settings, where the time went, and the scores."""
    names = model.joint_names
    return {
        "command": "perceptcore track",
        "model": str(Path(model_path).resolve()),
        "model_description": model.describe(),
        "source": footage.describe(),
        "method": s.method,
        "gamma": tracker.gamma,
        "frames": len(run.times),
        "joint_names": names,
        "crop": _crop_summary(run, s, model.image_size),
        "fps": len(run.times) / seconds["total"],
        "seconds": seconds,
        "reinitialisations": {"count": len(tracker.reinitialisations), "frames": tracker.reinitialisations},
        "gate": {"nis_bound": tracker.gate_bound, "frames": tracker.gate_frames},
        "truth": None if truth is None else ("store" if truth_table is None else str(s.truth)),
        "truth_frames": None if truth is None else int(np.isfinite(truth).all(1).sum()),
        "rmse_deg": None if rmse is None else dict(zip(names, rmse)),
        "rmse_mean_deg": None if rmse is None else float(np.mean(rmse)),
        "within_2_std": None if coverage is None else dict(zip(names, coverage)),
        "overlay": overlay,
        "outliers": "outliers.mp4" if s.robust else None,
        "stopped_by_ctrl_c": run.stopped,
        **({"cameras": _camera_summary(run, model, footage, truth)} if model.others else {}),
        "settings": to_dict(s),
    }


def _camera_summary(run: _Frames, model, footage: Footage, truth) -> dict:
    """Per camera: its source, the steps it had a frame at, those the tracker left it out of (its
    estimate beyond the gate, another's within), its crop, and (where the truth is known) the
    RMSE per joint of its own inverse estimates, degrees."""
    sources = footage.sources if isinstance(footage, SyncedFootage) else {}
    out = {}
    for name, seen in run.cameras.items():
        estimates = np.stack(seen["estimates"])
        entry = {
            "source": sources[name].describe() if name in sources else None,
            "frames": int(np.isfinite(estimates).all(1).sum()),
            "left_out": seen["left_out"],
            "crop": None if seen["box"] is None else dict(zip("xywh", seen["box"])),
            "frame_size": seen["frame_size"],
            "model_size": list(model.view(name).image_size),
            "inverse_rmse_deg": None,
        }
        if truth is not None:
            known = np.isfinite(truth).all(1) & np.isfinite(estimates).all(1)
            if known.any():
                errors = estimates[known] - truth[known]
                entry["inverse_rmse_deg"] = np.degrees(np.sqrt(np.mean(errors**2, axis=0))).tolist()
        if seen["weights"]:
            entry["mean_pixel_weight"] = float(np.mean(seen["weights"]))
        out[name] = entry
    return out


def _frame_loop(
    footage: Footage, tracker: Tracker, s: TrackSettings, csv_path: Path, overlay, outliers, progress
) -> _Frames:
    """Tracks each frame, writing its row of ``estimates.csv`` (flushed per frame for a live
    camera) and its overlay frames, until the footage ends, ``max_frames``, or a live camera's Ctrl-C."""
    run, live = _Frames(), footage.kind == "camera"
    model = tracker.model
    unchecked = set() if s.crop is not None or isinstance(footage, StoreFootage) else set(model.views)
    names = model.joint_names
    total = footage.count if s.max_frames is None else min(footage.count or s.max_frames, s.max_frames)
    with (
        open(csv_path, "w", newline="") as f,
        progress_bar(total=total, unit="frame", desc="track", enabled=progress) as bar,
    ):
        rows = csv.writer(f)
        rows.writerow(["frame", "time", *names, *(f"{n}_std" for n in names)])
        frames = iter(footage)
        try:
            while s.max_frames is None or len(run.times) < s.max_frames:
                t0 = time.perf_counter()
                frame = next(frames, None)
                run.decode += time.perf_counter() - t0
                if frame is None:
                    break
                images = step_frames(frame.image, model)
                _check_frame_sizes(images, model, unchecked)
                if frame.new_track:
                    tracker.reset()
                estimate = tracker.update(images, frame.time)
                _note_cameras(run, tracker, images)
                rows.writerow(
                    [
                        len(run.times),
                        repr(estimate.time),
                        *map(repr, estimate.x.tolist()),
                        *map(repr, estimate.std.tolist()),
                    ]
                )
                if live:
                    f.flush()
                run.times.append(estimate.time)
                run.means.append(estimate.x)
                run.stds.append(estimate.std)
                run.truths.append(frame.truth)
                if overlay is not None:
                    overlay.add(tracker.images, estimate.x, estimate.time)
                if outliers is not None:
                    outliers.add(tracker.images, tracker.camera_weights, estimate.time)
                bar.update()
        except KeyboardInterrupt:
            if not live or not run.times:
                raise
            run.stopped = True
    if not run.times:
        raise ValueError(f"{footage.name!r} gave no frame")
    return run


def _check_frame_sizes(images: dict, model, unchecked: set) -> None:
    """A SettingError where a camera's first frame is not of the size its model learnt from
    (the model file's ``frame_size``, where its store was imported); each camera is checked once."""
    for name in unchecked & set(images):
        unchecked.discard(name)
        learnt = model.view(name).info.get("frame_size")
        if learnt is not None and list(images[name].shape[:2]) != list(learnt):
            (H, W), (h, w) = learnt, images[name].shape[:2]
            camera = f"camera {name}'s" if name is not None else "the"
            raise SettingError(
                f"the footage of {camera} model gives {w}x{h} frames, but the model learnt from {W}x{H} frames; "
                "give `crop` X,Y,W,H to say what of each frame to track"
            )


def _note_cameras(run: _Frames, tracker: Tracker, images: dict) -> None:
    """A step's share of what :class:`_Frames` keeps per camera: the crop box and frame size
    where the camera is first seen (the first seen's, the first camera's at the first step, also
    as the run's), its own inverse
    estimate (NaN where it had no frame) and its mean pixel weight."""
    n = tracker.model.dof
    for name in tracker.model.views:
        seen = run.cameras.setdefault(
            name, {"box": None, "frame_size": None, "estimates": [], "weights": [], "left_out": 0}
        )
        seen["left_out"] += name in tracker.left_out
        if name in images and seen["box"] is None:
            seen["box"], seen["frame_size"] = tracker.box(images[name], name), list(images[name].shape[1::-1])
        z = tracker.camera_estimates.get(name)
        seen["estimates"].append(np.full(n, np.nan) if z is None else z[0].numpy())
        weights = tracker.camera_weights.get(name)
        if weights is not None:
            seen["weights"].append(float(weights.mean()))
    first = next((seen for seen in run.cameras.values() if seen["box"] is not None), None)
    if run.box is None and first is not None:
        run.box, run.frame_size = first["box"], first["frame_size"]


def _score(run: _Frames, truth_table) -> tuple[np.ndarray | None, list[float] | None, list[float] | None]:
    """(the truth at each frame [T, n] or None, the RMSE per joint in degrees and the share of
    frames within 2 std, over the frames where the truth is known)."""
    truth = None
    if truth_table is not None:
        truth = truth_at(*truth_table, np.array(run.times))
    elif run.truths[0] is not None:
        truth = np.stack(run.truths)
    if truth is None:
        return None, None, None
    known = np.isfinite(truth).all(1)
    if not known.any():
        return truth, None, None
    errors = np.stack(run.means)[known] - truth[known]
    rmse = np.degrees(np.sqrt(np.mean(errors**2, axis=0))).tolist()
    coverage = (np.abs(errors) <= 2 * np.stack(run.stds)[known]).mean(0).tolist()
    return truth, rmse, coverage


def _write_truth(path: Path, names: list[str], times: list[float], truth: np.ndarray) -> None:
    with open(path, "w", newline="") as f:
        rows = csv.writer(f)
        rows.writerow(["frame", "time", *names])
        for i, (t, row) in enumerate(zip(times, truth, strict=True)):
            rows.writerow([i, repr(t), *map(repr, row.tolist())])


def _crop_summary(run: _Frames, s: TrackSettings, image_size: tuple[int, int]) -> dict:
    x, y, w, h = run.box
    return {
        "x": x,
        "y": y,
        "w": w,
        "h": h,
        "frame_width": int(run.frame_size[0]),
        "frame_height": int(run.frame_size[1]),
        "given": s.crop is not None,
        "model_size": list(image_size),
    }


def track(
    model_path: str | os.PathLike,
    source: str | os.PathLike | None,
    output: str | os.PathLike,
    settings: TrackSettings | None = None,
    *,
    progress: bool = True,
    **fields,
) -> dict:
    """:func:`track_footage` of the footage at ``source``.

    Args:
        source: a video, a folder of images, a ROS bag or a store; None for the settings'
            live ``camera``. The other arguments are :func:`track_footage`'s.

    Returns:
        The summary, as ``summary.json`` holds it.
    """
    s = dataclasses.replace(settings or TrackSettings(), **fields)
    if s.sources:
        if source is not None or s.camera is not None:
            raise SettingError("give SOURCE, `camera` or `sources`, not two of them")
        footage = SyncedFootage({name: _open_source(path, s) for name, path in s.sources.items()})
    else:
        footage = open_footage(
            source, camera=s.camera, image_topic=s.image_topic, split=s.split, trajectory=s.trajectory, fps=s.fps
        )
    return track_footage(model_path, footage, output, s, progress=progress)


def _open_source(path: str, s: TrackSettings) -> Footage:
    """One camera's footage of ``sources``: ``BAG:/TOPIC`` names a bag's image topic."""
    bag, colon, topic = path.partition(":/")
    if colon and Path(bag).exists():
        path, image_topic = bag, "/" + topic
    else:
        image_topic = s.image_topic
    return open_footage(path, image_topic=image_topic, split=s.split, trajectory=s.trajectory, fps=s.fps)
