"""The tracking experiment (``perceptcore eval tracking``), the paper's Fig. 7 protocol and more.

For each trajectory of the test data it runs the inverse tracker, a forward-model EKF per
forward model and prior offset, and a hybrid per forward model; it reports the RMSE of each
joint in degrees (over all frames, and over the second half, where a filter that converges has
converged), the frames per second of each tracker, and plots each estimate against the truth.

Decisions where the paper is silent: an EKF's prior mean is the true first state plus the
offset on every joint, its prior covariance (offset)² I (the prior is honest about its error);
the pixel noise of a forward model and the error covariance of the inverse model are fitted on
the val split of the data each was trained on (every fourth val frame left out, to measure the
pixel noise's consistency and the image-only step from the truth with
:func:`perceptcore.tracking.image_steps`; ``calibrate``, the default, scales R by what it finds:
the residual fit alone is hundreds of times too sure of each image); a filter whose state stops being finite is
recorded as diverged and stopped. EKF estimates are kept within the joint range of the forward
model's training split (``bounded``), where its images mean something.
"""

from __future__ import annotations

import dataclasses
import math
import os
import re
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from .._io import progress_bar, results_folder, write_results
from ..commands.calibration import NOISE_FRAMES, inverse_covariance, pixel_noise, rmse_deg
from ..commands.figures import plot_tracking
from ..data import open as open_dataset
from ..models.checkpoint import load_model
from ..settings import OnDevice, SettingError, check_at_least, check_positive, numbers, setting, size_text
from ..tracking import ForwardEKF, HybridTracker, InverseTracker
from ..tracking.filters import MIN_GAMMA
from ..training.frames import Split
from ..training.loop import resolve_device


def run_tracker(tracker, images: torch.Tensor, dof: int, desc: str, progress: bool) -> tuple[np.ndarray, float, bool]:
    """Runs a tracker over frames uint8 [T, S, S, 3]: (estimates [T, n], NaN from a divergence
    on, frames per second, whether it diverged)."""
    estimates, diverged = [], False
    start = time.perf_counter()
    for t, frame in enumerate(progress_bar(images, desc=desc, unit="frame", leave=False, enabled=progress)):
        if t:
            tracker.predict()
        tracker.update(frame)
        if not bool(torch.isfinite(tracker.x).all()):
            diverged = True
            break
        estimates.append(tracker.x.numpy().copy())
    seconds = time.perf_counter() - start
    out = np.full((len(images), dof), np.nan)
    if estimates:
        out[: len(estimates)] = np.stack(estimates)
    return out, len(estimates) / max(seconds, 1e-9), diverged


@dataclass(frozen=True)
class TrackingSettings(OnDevice):
    """What ``perceptcore eval tracking`` runs: the trajectories, the EKFs' prior offsets, the
    filters' noise, transition and linearisations, the image blurs, and the device."""

    trajectories: list[int] | None = setting(
        None, "a trajectory to track (repeat for several; default: all)", flag="--trajectory", repeat=True, metavar="ID"
    )
    offsets: tuple[float, ...] = setting((10.0, 20.0), "EKF prior offsets in degrees", parse=numbers("degrees"))
    rank: int = setting(16, "rank of the fitted pixel noise")
    gamma: float = setting(MIN_GAMMA, "process noise Q = gamma I")
    dt: float = setting(1.0, "transition time step (1: constant velocity)")
    iterations: int = setting(1, "linearisations per update (1: EKF, more: iterated EKF)")
    blurs: tuple[float, ...] = setting(
        (0.0,),
        "EKFs compare images blurred by a Gaussian of this sigma; a list runs each (0: none)",
        flag="--blur",
        parse=numbers("pixels"),
        metavar="PIXELS",
    )
    unbounded: bool = setting(
        False, "let EKF estimates leave the joint range the forward model was trained on (the paper's EKF)"
    )
    calibrate: bool = setting(
        True,
        "scale the pixel noise fitted to val residuals until it is consistent on held-out val frames "
        "(--no-calibrate: the residual fit as is)",
    )

    def __post_init__(self) -> None:
        super().__post_init__()
        check_at_least(self, 1, "iterations")
        check_at_least(self, 0, "rank")
        check_positive(self, "gamma", "dt")
        if not self.blurs or not all(b >= 0 for b in self.blurs):
            raise SettingError(f"`blurs` must be >= 0 pixels, got {list(self.blurs)}")


def track_experiment(
    inverse_run: str | os.PathLike,
    forward_runs: list[str | os.PathLike],
    data: str | os.PathLike,
    output: str | os.PathLike,
    settings: TrackingSettings | None = None,
    *,
    progress: bool = True,
    **fields,
) -> dict:
    """Runs every tracker on every chosen trajectory of ``data``.

    Each forward model's EKFs and hybrid run once per image blur; ``calibrate`` scales each
    pixel noise to its held-out frames.

    Args:
        inverse_run: an inverse-CNN run folder.
        forward_runs: forward-model run folders (k-NN-FLOW, DECONV or GAN).
        data: a store of test trajectories.
        output: the folder for ``results.md``, ``results.json`` and one Fig. 7-style PNG per
            trajectory, tracker and offset.
        settings: what to run; ``fields`` (``offsets=(10.0,)``) set or override its fields.
        progress: show progress bars.

    Returns:
        The results: every run's RMSE per joint and frames/s, and their summary per tracker.
    """
    s = dataclasses.replace(settings, **fields) if settings else TrackingSettings(**fields)
    dev = resolve_device(s.device)
    loaded = load_model(inverse_run, kind="inverse", device=dev)
    inverse, inv_config = loaded.model, loaded.config
    inverse_noise = inverse_covariance(inverse, Split(inv_config.data, "val", NOISE_FRAMES, inv_config.camera), dev)
    forwards, calibration = [], []
    for run in forward_runs:
        made, fits = _forward_filters(run, inverse, inv_config.camera, s, dev, progress)
        forwards += made
        calibration += fits
    store = open_dataset(data, camera=inv_config.camera)
    if store.states.shape[1] != inverse.dof or store.image_size != inverse.image_size:
        raise ValueError(
            f"{str(data)!r} has {store.states.shape[1]} joints and {size_text(store.image_size)} images; the "
            f"models take {inverse.dof} joints and {size_text(inverse.image_size)}"
        )
    available = sorted(set(store.trajectory.tolist()))
    chosen = s.trajectories or available
    missing = sorted(set(chosen) - set(available))
    if missing:
        raise ValueError(f"{str(data)!r} has no trajectory {missing[0]}; it has {available[0]}..{available[-1]}")
    with results_folder(output) as out:
        runs: list[dict] = []
        for traj in chosen:
            rows = torch.nonzero(store.trajectory == traj).flatten()
            rows = rows[torch.argsort(store.time[rows])]
            truth = store.states[rows].double().numpy()
            images = store.images(rows)
            for name, offset, tracker in _trackers(truth[0], inverse, inverse_noise, forwards, s):
                runs.append(_track_one(out, tracker, images, truth, store.joint_names, traj, name, offset, progress))
        results = {
            "data": str(data),
            "inverse": str(inverse_run),
            "forward": [str(r) for r in forward_runs],
            "offsets_deg": list(s.offsets),
            "noise_rank": s.rank,
            "gamma": s.gamma,
            "dt": s.dt,
            "iterations": s.iterations,
            "blur_px": list(s.blurs),
            "bounded": not s.unbounded,
            "noise_calibration": calibration,
            "joint_names": store.joint_names,
            "runs": runs,
            "summary": summarize(runs),
        }
        write_results(out, "results", results, results_markdown(results))
    return results


def _forward_filters(
    run, inverse, camera, s: TrackingSettings, device: torch.device, progress: bool
) -> tuple[list, list]:
    """A forward run's (name, model, pixel noise, blur, bounds) for each blur, and their noise fits."""
    loaded = load_model(run, device=device)
    model, config = loaded.model, loaded.config
    if model.dof != inverse.dof or model.image_size != inverse.image_size:
        raise ValueError(
            f"forward run {str(run)!r} ({model.dof} joints, {size_text(model.image_size)}) does not match the "
            f"inverse model ({inverse.dof} joints, {size_text(inverse.image_size)})"
        )
    if config.camera != camera:
        raise ValueError(
            f"forward run {str(run)!r} learnt another camera than the inverse run ({config.camera} against {camera})"
        )
    model.measurement_function(torch.zeros(model.dof, device=device))  # 1-NN fails here, before any work
    val = Split(config.data, "val", NOISE_FRAMES, config.camera)
    seen = open_dataset(config.data, split="train").states.double()
    bounds = None if s.unbounded else (seen.min(0).values, seen.max(0).values)
    made, fits = [], []
    for blur, (noise, fit) in zip(s.blurs, pixel_noise(model, val, s.rank, s.blurs, s.calibrate, progress)):
        name = config.name + (f", blur {blur:g}px" if blur else "")
        fits.append({"forward": name, "calibrated": s.calibrate, **fit})
        made.append((name, model, noise, blur, bounds))
    return made, fits


def _trackers(first: np.ndarray, inverse, inverse_noise, forwards: list, s: TrackingSettings) -> list[tuple]:
    """(name, offset, tracker) of the inverse tracker, each forward model's EKF from each prior
    offset of the true first state, and each forward model's hybrid."""
    trackers = [("INVERSE", None, InverseTracker(inverse, inverse_noise))]
    filter_name = "EKF" if s.iterations == 1 else f"IEKF{s.iterations}"
    common = {"dt": s.dt, "gamma": s.gamma, "iterations": s.iterations}
    for name, model, noise, blur, bounds in forwards:
        for offset in s.offsets:
            x0 = torch.as_tensor(first) + math.radians(offset)
            P0 = math.radians(offset) ** 2 * torch.eye(len(x0), dtype=torch.float64)
            ekf = ForwardEKF(model, noise, x0, P0, blur=blur, bounds=bounds, **common)
            trackers.append((f"{filter_name}({name})", offset, ekf))
        hybrid = HybridTracker(inverse, model, noise, inverse_noise, blur=blur, bounds=bounds, **common)
        trackers.append((f"HYBRID{'' if s.iterations == 1 else s.iterations}({name})", None, hybrid))
    return trackers


def _track_one(
    out: Path, tracker, images, truth: np.ndarray, names: list[str], traj: int, name: str, offset, progress
) -> dict:
    """Runs one tracker over one trajectory, plots it and returns its scores."""
    label = name + (f" +{offset:g}°" if offset is not None else "")
    estimates, fps, diverged = run_tracker(tracker, images, len(names), f"trajectory {traj} {label}", progress)
    half = len(truth) // 2
    result = {
        "trajectory": int(traj),
        "tracker": name,
        "offset_deg": offset,
        "label": label,
        "frames": len(truth),
        "fps": fps,
        "diverged": diverged,
        "rmse_deg": rmse_deg(estimates, truth),
        "second_half_rmse_deg": rmse_deg(estimates[half:], truth[half:]),
    }
    slug = label.replace(", blur ", "_blur").replace("(", "_").replace(")", "").replace(" +", "_")
    # The label holds a run config's model name: only these characters may reach a file name.
    slug = re.sub(r"[^a-z0-9_.]+", "", slug.replace("°", "deg").lower())
    plot_tracking(
        out / f"trajectory{traj}_{slug}.png",
        estimates,
        names,
        f"{label}, trajectory {traj}",
        truth=truth,
        rmse_deg=result["rmse_deg"],
    )
    return result


def summarize(runs: list[dict]) -> list[dict]:
    """Per tracker label, over trajectories: mean RMSE per joint, mean second-half RMSE, mean fps."""
    summary = []
    for label in dict.fromkeys(r["label"] for r in runs):
        mine = [r for r in runs if r["label"] == label]
        summary.append(
            {
                "label": label,
                "trajectories": len(mine),
                "diverged": sum(r["diverged"] for r in mine),
                "rmse_deg": np.mean([r["rmse_deg"] for r in mine], axis=0).tolist(),
                "second_half_rmse_deg": np.mean([r["second_half_rmse_deg"] for r in mine], axis=0).tolist(),
                "fps": float(np.mean([r["fps"] for r in mine])),
            }
        )
    return summary


def results_markdown(results: dict) -> str:
    names = results["joint_names"]
    n = len(names)

    def fmt(values):
        return " | ".join("diverged" if not np.isfinite(v) else f"{v:.2f}" for v in values)

    lines = [
        f"Tracking RMSE per joint (degrees) on {Path(results['data']).name}, mean over "
        f"{results['summary'][0]['trajectories']} trajectories: all frames, then the second half",
        "",
        "| Tracker | " + " | ".join(names) + " | " + " | ".join(f"{j} (2nd half)" for j in names) + " | frames/s |",
        "|---|" + "---:|" * (2 * n + 1),
    ]
    for s in results["summary"]:
        lines.append(f"| {s['label']} | {fmt(s['rmse_deg'])} | {fmt(s['second_half_rmse_deg'])} | {s['fps']:.1f} |")
    lines += [
        "",
        "Pixel noise on held-out val frames at their true states: alpha, the factor the residual fit "
        "under-states R by (applied where calibrated), and the RMS of the image-only Gauss-Newton step from "
        "the truth per joint (degrees): how far one image alone moves an estimate that starts at the truth",
        "",
        "| Forward model | alpha | calibrated | " + " | ".join(names) + " |",
        "|---|---:|---|" + "---:|" * n,
    ]
    for c in results["noise_calibration"]:
        lines.append(
            f"| {c['forward']} | {c['alpha']:.1f} | {'yes' if c['calibrated'] else 'no'} | "
            f"{fmt(c['truth_step_rms_deg'])} |"
        )
    return "\n".join(lines) + "\n"
