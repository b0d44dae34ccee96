"""``perceptcore export``: run folders into one portable model file (:mod:`perceptcore.modelfile`).

The file takes each network with its config, a k-NN model's reference set (read from the
store it was trained on, or ``data``), and the noise models, fitted on that store's val split
(:mod:`perceptcore.commands.calibration`): the forward model's pixel noise, scaled to be
consistent on held-out val frames, and the inverse model's error covariance (and, for a CNN that
estimates its error variance, the covariance of its errors over its own std). The joint range of
the training splits bounds the estimates. Where the val split has trajectories, each tracking
method runs over them and the file keeps, per method and joint, the factor that makes its std
honest there (:func:`perceptcore.commands.calibration.track_std_scales`). The per-frame process noise ``gamma`` is, unless
given, the second moment of the constant-velocity residual x[t+1] - 2 x[t] + x[t-1] over the val
split's trajectories, and at least ``MIN_GAMMA``: the trackers' dynamics are not the robot's, and
a filter that is told they are lags behind a robot that changes speed.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np
import torch

from .._io import temporary_beside
from ..data import open as open_dataset
from ..modelfile import PerceptModel
from ..models.checkpoint import load_model
from ..models.forward import NearestNeighbor
from ..settings import size_text
from ..tracking import fit_state_noise
from ..tracking.filters import MIN_GAMMA
from ..training.inverse import joint_errors
from ..training.loop import Split, resolve_device
from .calibration import NOISE_FRAMES, inverse_standardised_covariance, pixel_noise, rmse_deg, track_std_scales


def process_noise(data: str | os.PathLike) -> tuple[float, str]:
    """(gamma, how it was found) from the val split's trajectories of ``data``."""
    val = open_dataset(data, split="val")
    residuals = []
    for traj in torch.unique(val.trajectory).tolist():
        rows = torch.nonzero(val.trajectory == traj).flatten()
        states = val.states[rows[torch.argsort(val.time[rows])]].double()
        if len(states) >= 3:
            residuals.append(states[2:] - 2 * states[1:-1] + states[:-2])
    frames = sum(len(r) for r in residuals)
    if frames < 10:
        return MIN_GAMMA, f"the minimum {MIN_GAMMA:g}: the val split has no trajectories of 3 frames or more"
    measured = float(torch.cat(residuals).pow(2).mean())
    if measured < MIN_GAMMA:
        return (
            MIN_GAMMA,
            f"the minimum {MIN_GAMMA:g} (the val trajectories' constant-velocity residual: {measured:.3g})",
        )
    return measured, f"the val trajectories' constant-velocity residual ({frames} frames)"


def training_range(data: str, splits: tuple[str, ...]) -> tuple[np.ndarray, np.ndarray]:
    """The lowest and highest state [n] of each joint over the ``splits`` a store has."""
    available = open_dataset(data).splits
    states = torch.cat([open_dataset(data, split=s).states for s in splits if s in available]).double()
    return states.min(0).values.numpy(), states.max(0).values.numpy()


def export_model(
    output: str | os.PathLike,
    *,
    forward_run: str | os.PathLike | None = None,
    inverse_run: str | os.PathLike | None = None,
    data: str | os.PathLike | None = None,
    rank: int = 16,
    gamma: float | None = None,
    device: str = "cpu",
    progress: bool = True,
) -> PerceptModel:
    """Writes the model file ``output`` from a forward run, an inverse run or both; returns it."""
    if forward_run is None and inverse_run is None:
        raise ValueError("give --forward RUN, --inverse RUN or both")
    if rank < 0:
        raise ValueError(f"--rank must be >= 0, got {rank}")
    if gamma is not None and not (math.isfinite(gamma) and gamma > 0):
        raise ValueError(f"--gamma must be a finite number > 0, got {gamma}")
    temporary_beside(output)  # the output can be written there, before any work
    dev = resolve_device(device)
    parts: dict = {}
    info: dict = {"provenance": {}, "calibration": {}}
    stores: list[str] = []
    if forward_run is not None:
        loaded = load_model(forward_run, kind="forward", data=data, device=dev)
        forward, config = loaded.model, loaded.config
        if isinstance(forward, NearestNeighbor):
            raise ValueError(
                f"forward run {str(forward_run)!r} is 1-NN, which is piecewise constant in the state: "
                "a tracker cannot use it; export a k-NN-FLOW, DECONV or GAN run"
            )
        store = str(data or config.data)
        noise, fit = pixel_noise(forward, Split(store, "val", NOISE_FRAMES), rank, progress=progress)[0]
        parts.update(forward=forward, forward_config=config.model, pixel_noise=noise)
        info["provenance"]["forward"] = {
            "run": str(Path(forward_run).resolve()),
            "name": config.name,
            "data": store,
            "epochs": config.epoch,
            "seconds": config.seconds,
        }
        info["calibration"]["pixel_noise"] = {"rank": noise.rank, "sigma2": noise.sigma2, **fit}
        names, stores = config.joint_names, [store]
        low, high = training_range(store, ("train", "reference"))
    if inverse_run is not None:
        loaded = load_model(inverse_run, kind="inverse", device=dev)
        inverse, config = loaded.model, loaded.config
        if forward_run is not None and (config.joint_names != names or inverse.image_size != forward.image_size):
            raise ValueError(
                f"the inverse run {str(inverse_run)!r} ({', '.join(config.joint_names)}; "
                f"{size_text(inverse.image_size)}) does not match the forward run ({', '.join(names)}; "
                f"{size_text(forward.image_size)})"
            )
        store = str(data or config.data)
        val = Split(store, "val", NOISE_FRAMES)
        errors = joint_errors(inverse, val, dev)  # one pass: the measurement noise and the RMSE
        covariance = fit_state_noise(errors)
        parts.update(inverse=inverse, inverse_config=config.model, inverse_covariance=covariance)
        if inverse.config.variance:
            standardised = inverse_standardised_covariance(inverse, val, dev)
            parts["inverse_standardised_covariance"] = standardised
            info["calibration"]["inverse_standardised_std"] = standardised.diagonal().sqrt().tolist()
        info["provenance"]["inverse"] = {
            "run": str(Path(inverse_run).resolve()),
            "data": store,
            "epochs": config.epoch,
            "seconds": config.seconds,
        }
        info["calibration"]["inverse_val_rmse_deg"] = rmse_deg(errors.numpy(), 0.0)
        if forward_run is None:
            names, stores = config.joint_names, [store]
            low, high = training_range(store, tuple((config.train_splits or "train").split(",")))
    if gamma is None:
        gamma, how = process_noise(stores[0])
    else:
        how = "given"
    info["calibration"]["gamma_source"] = how
    robot = open_dataset(stores[0]).attrs.get("robot", "unknown")
    image_size = (parts.get("forward") or parts.get("inverse")).image_size
    model = PerceptModel(
        list(names),
        image_size,
        low,
        high,
        gamma=gamma,
        robot=str(robot),
        info=info,
        **{k: (v.cpu() if isinstance(v, torch.nn.Module) else v) for k, v in parts.items()},
    )
    scales = track_std_scales(model, stores[0], progress)
    if scales is not None:
        model.info["calibration"]["std_scale"] = scales
    model.save(output)
    return model
