"""The noise models a tracker needs, fitted on a store's val split: a forward model's pixel noise
R (low rank plus isotropic, scaled to be consistent on held-out val frames) and an inverse
model's error covariance. ``eval tracking`` and ``export`` share them.

Every fourth of the ``NOISE_FRAMES`` val frames is left out of the residual fit and calibrates
R's scale by :func:`perceptcore.tracking.image_steps`: the residual fit alone is hundreds of
times too sure of each image.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from .._io import progress_bar
from ..data import open as open_dataset
from ..tracker import METHODS, Tracker
from ..tracking import PixelNoise, fit_pixel_noise, fit_state_noise, gaussian_blur, image_steps, linearize
from ..training.frames import Split
from ..training.inverse import joint_errors

NOISE_FRAMES = 512  # val frames the noise models are fitted on
CALIBRATION_EVERY = 4  # every fourth of them calibrates the pixel noise's scale instead
TRACK_FRAMES = 1024  # val frames each tracking method runs on to calibrate its std
MIN_TRACK_FRAMES = 30  # the shortest val trajectory that counts
TWO_STD_SHARE = 0.9545  # the share of a normal distribution within ±2 std


def rmse_deg(estimates: np.ndarray, truth: np.ndarray) -> list[float]:
    return [math.degrees(v) for v in np.sqrt(np.mean((estimates - truth) ** 2, axis=0))]


def forward_residuals(model, split: Split, batch_size: int = 64) -> torch.Tensor:
    """Observed minus predicted images [N, 3, H, W] over a split."""
    out = []
    for rows in torch.arange(len(split)).split(batch_size):
        out.append(split.targets(rows, torch.device("cpu")) - model.predict(split.states[rows]))
    return torch.cat(out)


def calibrate_pixel_noise(
    model, noise: PixelNoise, split: Split, rows: torch.Tensor, blur: float, progress: bool = True
) -> dict:
    """The scale ``alpha`` that makes ``noise`` consistent on ``rows`` of a split (see
    :func:`perceptcore.tracking.image_steps`) and the image-only steps' RMS per joint, degrees."""
    observed = gaussian_blur(split.targets(rows, torch.device("cpu")), blur).flatten(1)
    linear = [
        linearize(model, split.states[i].double(), blur)
        for i in progress_bar(rows.tolist(), desc="calibrate pixel noise", unit="frame", leave=False, enabled=progress)
    ]
    steps, sizes = image_steps([J for _, J in linear], [z - g for z, (g, _) in zip(observed, linear)], noise)
    return {"alpha": float(sizes.mean()) / model.dof, "truth_step_rms_deg": rmse_deg(steps.numpy(), 0.0)}


def held_out(val: Split) -> torch.Tensor:
    """The val rows that calibrate the pixel noise's scale (bool [N])."""
    return torch.arange(len(val)) % CALIBRATION_EVERY == CALIBRATION_EVERY - 1


def pixel_noise(
    model, val: Split, rank: int, blurs: tuple[float, ...] = (0.0,), calibrate: bool = True, progress: bool = True
) -> list[tuple[PixelNoise, dict]]:
    """For each blur (pixels), the pixel noise fitted on val residuals (scaled by its ``alpha``
    where ``calibrate``) and the calibration's figures."""
    calibration_rows = held_out(val)
    residuals = forward_residuals(model, val)[~calibration_rows]
    out = []
    for blur in blurs:
        noise = fit_pixel_noise(gaussian_blur(residuals, blur).flatten(1), rank)
        fit = calibrate_pixel_noise(model, noise, val, torch.nonzero(calibration_rows).flatten(), blur, progress)
        out.append((noise.scaled(fit["alpha"]) if calibrate else noise, fit))
    return out


def inverse_covariance(inverse, val: Split, device: torch.device) -> torch.Tensor:
    """The inverse model's error second moment [n, n] on val, its measurement noise."""
    return fit_state_noise(joint_errors(inverse, val, device))


def inverse_standardised_covariance(inverse, val: Split, device: torch.device, batch_size: int = 128) -> torch.Tensor:
    """For an inverse CNN that estimates its error variance: the second moment [n, n] on val of
    its errors divided by its own std, which scales (and correlates) that std into each frame's
    measurement noise (:meth:`perceptcore.modelfile.PerceptModel.inverse_estimates`)."""
    out = []
    for rows in torch.arange(len(val)).split(batch_size):
        images = val.targets(rows, device)
        z, variance = inverse.predict_with_variance(images)
        out.append((z - val.states[rows]) / variance.sqrt())
    return fit_state_noise(torch.cat(out))


def track_std_scales(model, store: str, progress: bool = True) -> dict[str, list[float]] | None:
    """Per tracking method, the factor per joint that makes its std honest on the val split's
    trajectories (None where it has none of ``MIN_TRACK_FRAMES`` frames or more). Each method
    tracks up to ``TRACK_FRAMES`` frames, their first frames in time order, with the model file
    as it stands; the factor is the 95.4% quantile of |error| / std over them, halved, so that
    the truth is within ±2 std on 95.4% of those frames. A tracker's measurements repeat their
    errors from one frame to the next (a pose the models misjudge, they misjudge the same way a
    frame later), which a Kalman filter counts as new evidence each frame. A model of several
    cameras is calibrated as its trackers fuse them, on every camera's frames."""
    if model.inverse is None:  # every tracker starts from the inverse model
        return None
    views = {name: open_dataset(store, split="val", camera=name) for name in model.views}
    val = views[model.camera]
    runs = []
    for trajectory in torch.unique(val.trajectory).tolist():
        rows = torch.nonzero(val.trajectory == trajectory).flatten()
        if len(rows) >= MIN_TRACK_FRAMES:
            runs.append(rows[torch.argsort(val.time[rows])])
    if not runs:
        return None
    per_run = max(MIN_TRACK_FRAMES, TRACK_FRAMES // len(runs))
    runs = [rows[:per_run] for rows in runs]

    # Each run's frames are read once, for every method: by camera, where the model has several.
    def images(rows: torch.Tensor) -> list:
        frames = {name: split.images(rows).numpy() for name, split in views.items()}
        return [dict(zip(frames, step)) for step in zip(*frames.values())] if model.others else frames[model.camera]

    frames = [(images(rows), val.states[rows].double().numpy(), val.time[rows].tolist()) for rows in runs]
    methods = [m for m in METHODS if m == "inverse" or model.forward is not None]
    scales = {}
    total = sum(len(rows) for rows in runs) * len(methods)
    with progress_bar(total=total, desc="calibrate the trackers' std", unit="frame", enabled=progress) as bar:
        for method in methods:
            ratios = []
            for images, states, times in frames:
                tracker = Tracker(model, method)
                for image, state, t in zip(images, states, times):
                    estimate = tracker.update(image, t)
                    ratios.append(np.abs(estimate.x - state) / np.maximum(estimate.std, 1e-12))
                    bar.update(1)
            scales[method] = (np.quantile(np.stack(ratios), TWO_STD_SHARE, axis=0) / 2).tolist()
    return scales
