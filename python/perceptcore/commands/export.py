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

import dataclasses
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from .._io import temporary_beside
from ..data import open as open_dataset
from ..modelfile import PerceptModel
from ..models.checkpoint import load_model
from ..models.forward import NearestNeighbor
from ..settings import OnDevice, SettingError, check_at_least, check_positive, setting, size_text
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


@dataclass(frozen=True)
class ExportSettings(OnDevice):
    """How ``perceptcore export`` calibrates: the pixel noise's rank, the process noise and the device."""

    rank: int = setting(16, "rank of the pixel noise")
    gamma: float | None = setting(
        None, f"process noise per frame (default: from the val trajectories, at least {MIN_GAMMA:g})"
    )

    def __post_init__(self) -> None:
        super().__post_init__()
        check_at_least(self, 0, "rank")
        check_positive(self, "gamma")


@dataclass
class _Part:
    """One run's share of a model file: its modules and matrices, provenance and calibration."""

    modules: dict
    provenance: dict
    calibration: dict
    joint_names: list[str]
    store: str
    state_range: tuple[np.ndarray, np.ndarray]
    camera: str | None  # the store's camera the run learnt


def _forward_part(run, data, rank: int, device: torch.device, progress: bool) -> _Part:
    loaded = load_model(run, kind="forward", data=data, device=device)
    forward, config = loaded.model, loaded.config
    if isinstance(forward, NearestNeighbor):
        raise ValueError(
            f"forward run {str(run)!r} is 1-NN, which is piecewise constant in the state: "
            "a tracker cannot use it; export a k-NN-FLOW, DECONV or GAN run"
        )
    store = str(data or config.data)
    noise, fit = pixel_noise(forward, Split(store, "val", NOISE_FRAMES, config.camera), rank, progress=progress)[0]
    return _Part(
        {"forward": forward, "forward_config": config.model, "pixel_noise": noise},
        {"run": str(Path(run).resolve()), "name": config.name, "data": store}
        | {"epochs": config.epoch, "seconds": config.seconds},
        {"pixel_noise": {"rank": noise.rank, "sigma2": noise.sigma2, **fit}},
        config.joint_names,
        store,
        training_range(store, ("train", "reference")),
        config.camera,
    )


def _inverse_part(run, data, device: torch.device) -> _Part:
    loaded = load_model(run, kind="inverse", device=device)
    inverse, config = loaded.model, loaded.config
    store = str(data or config.data)
    val = Split(store, "val", NOISE_FRAMES, config.camera)
    errors = joint_errors(inverse, val, device)  # one pass: the measurement noise and the RMSE
    modules = {"inverse": inverse, "inverse_config": config.model, "inverse_covariance": fit_state_noise(errors)}
    calibration = {"inverse_val_rmse_deg": rmse_deg(errors.numpy(), 0.0)}
    if inverse.config.variance:
        standardised = inverse_standardised_covariance(inverse, val, device)
        modules["inverse_standardised_covariance"] = standardised
        calibration["inverse_standardised_std"] = standardised.diagonal().sqrt().tolist()
    return _Part(
        modules,
        {"run": str(Path(run).resolve()), "data": store, "epochs": config.epoch, "seconds": config.seconds},
        calibration,
        config.joint_names,
        store,
        training_range(store, tuple((config.train_splits or "train").split(","))),
        config.camera,
    )


def export_model(
    output: str | os.PathLike,
    settings: ExportSettings | None = None,
    *,
    forward_run: str | os.PathLike | None = None,
    inverse_run: str | os.PathLike | None = None,
    data: str | os.PathLike | None = None,
    progress: bool = True,
    **fields,
) -> PerceptModel:
    """Writes the model file ``output`` from a forward run, an inverse run or both.

    Args:
        output: the model file to write (``.pcm``).
        settings: how to calibrate; ``fields`` (``rank=8``) set or override its fields.
        forward_run: a k-NN-FLOW, DECONV or GAN run folder.
        inverse_run: an inverse-CNN run folder.
        data: the store to take references and calibration from (default: each run's own).
        progress: show progress bars.

    Returns:
        The model as written.
    """
    s = dataclasses.replace(settings, **fields) if settings else ExportSettings(**fields)
    if forward_run is None and inverse_run is None:
        raise SettingError("give `forward_run` RUN, `inverse_run` RUN or both")
    temporary_beside(output)  # the output can be written there, before any work
    device = resolve_device(s.device)
    parts = {}
    if forward_run is not None:
        parts["forward"] = _forward_part(forward_run, data, s.rank, device, progress)
    if inverse_run is not None:
        parts["inverse"] = _inverse_part(inverse_run, data, device)
    if len(parts) == 2:
        _check_match(parts["forward"], parts["inverse"], inverse_run)
    first = next(iter(parts.values()))  # the forward run's names, store and range where there is one
    gamma, how = process_noise(first.store) if s.gamma is None else (s.gamma, "given")
    info = {
        "provenance": {name: part.provenance for name, part in parts.items()},
        "calibration": {k: v for part in parts.values() for k, v in part.calibration.items()},
    }
    info["calibration"]["gamma_source"] = how
    modules = {k: v for part in parts.values() for k, v in part.modules.items()}
    model = PerceptModel(
        list(first.joint_names),
        first.modules.get("forward", first.modules.get("inverse")).image_size,
        *first.state_range,
        gamma=gamma,
        robot=str(open_dataset(first.store).attrs.get("robot", "unknown")),
        info=info,
        camera=first.camera,
        **{k: (v.cpu() if isinstance(v, torch.nn.Module) else v) for k, v in modules.items()},
    )
    scales = track_std_scales(model, first.store, progress)
    if scales is not None:
        model.info["calibration"]["std_scale"] = scales
    model.save(output)
    return model


def _check_match(forward: _Part, inverse: _Part, inverse_run) -> None:
    f, i = forward.modules["forward"], inverse.modules["inverse"]
    if inverse.camera != forward.camera:
        raise ValueError(
            f"the inverse run {str(inverse_run)!r} learnt camera {inverse.camera or 'the first'}, the forward run "
            f"{forward.camera or 'the first'}: a model file's two models see through one camera"
        )
    if inverse.joint_names != forward.joint_names or i.image_size != f.image_size:
        raise ValueError(
            f"the inverse run {str(inverse_run)!r} ({', '.join(inverse.joint_names)}; "
            f"{size_text(i.image_size)}) does not match the forward run ({', '.join(forward.joint_names)}; "
            f"{size_text(f.image_size)})"
        )
