"""``perceptcore export``: run folders into one portable model file (:mod:`perceptcore.modelfile`).

The file takes each network with its config, a k-NN model's reference set (read from the
store it was trained on, or ``data``), and the noise models, fitted on that store's val split
(or on the val split of the ``calibration`` store, one of trajectories where the models learnt
independent frames; :mod:`perceptcore.commands.calibration`): the forward model's pixel noise, scaled to be
consistent on held-out val frames, and the inverse model's error covariance (and, for a CNN that
estimates its error variance, the covariance of its errors over its own std). The joint range of
the training splits bounds the estimates. Where the val split has trajectories, each tracking
method runs over them and the file keeps, per method and joint, the factor that makes its std
honest there (:func:`perceptcore.commands.calibration.track_std_scales`). The per-frame process noise ``gamma`` is, unless
given, the second moment of the constant-velocity residual x[t+1] - 2 x[t] + x[t-1] over the val
split's trajectories, and at least ``MIN_GAMMA``: the trackers' dynamics are not the robot's, and
a filter that is told they are lags behind a robot that changes speed.

Several cameras: runs of several cameras of one store (``--forward RUN --forward RUN2 --inverse
RUN --inverse RUN2``, each run the camera it learnt) make a model file of every camera, each
with the same kinds of network and its own references, pixel noise and inverse covariance;
the std scales are then those of the trackers fusing every camera on the store's val split.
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
from ..models.checkpoint import load_model, read_config
from ..models.forward import NearestNeighbor
from ..settings import OnDevice, SettingError, check_at_least, check_positive, setting, size_text
from ..tracking import fit_state_noise
from ..tracking.filters import MIN_GAMMA
from ..training.frames import Split
from ..training.inverse import joint_errors
from ..training.loop import resolve_device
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
    calibration: str | None = setting(
        None,
        "the store whose val split calibrates the noise models, gamma and the std (default: the references' "
        "store); one of trajectories, for models that learnt independent frames",
        metavar="STORE.h5",
    )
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
    val_store: str  # the store whose val split calibrated it


def _forward_part(run, data, s: ExportSettings, device: torch.device, progress: bool) -> _Part:
    loaded = load_model(run, kind="forward", data=data, device=device)
    forward, config = loaded.model, loaded.config
    if isinstance(forward, NearestNeighbor):
        raise ValueError(
            f"forward run {str(run)!r} is 1-NN, which is piecewise constant in the state: "
            "a tracker cannot use it; export a k-NN-FLOW, DECONV or GAN run"
        )
    store = str(data or config.data)
    val_store = str(s.calibration or store)
    val = Split(val_store, "val", NOISE_FRAMES, config.camera)
    noise, fit = pixel_noise(forward, val, s.rank, progress=progress)[0]
    return _Part(
        {"forward": forward, "forward_config": config.model, "pixel_noise": noise},
        {"run": str(Path(run).resolve()), "name": config.name, "data": store}
        | {"epochs": config.epoch, "seconds": config.seconds}
        | ({"calibration": val_store} if s.calibration else {}),
        {"pixel_noise": {"rank": noise.rank, "sigma2": noise.sigma2, **fit}},
        config.joint_names,
        store,
        training_range(store, ("train", "reference")),
        config.camera,
        val_store,
    )


def _inverse_part(run, data, s: ExportSettings, device: torch.device) -> _Part:
    loaded = load_model(run, kind="inverse", device=device)
    inverse, config = loaded.model, loaded.config
    store = str(data or config.data)
    val_store = str(s.calibration or store)
    val = Split(val_store, "val", NOISE_FRAMES, config.camera)
    errors = joint_errors(inverse, val, device)  # one pass: the measurement noise and the RMSE
    modules = {"inverse": inverse, "inverse_config": config.model, "inverse_covariance": fit_state_noise(errors)}
    calibration = {"inverse_val_rmse_deg": rmse_deg(errors.numpy(), 0.0)}
    if inverse.config.variance:
        standardised = inverse_standardised_covariance(inverse, val, device)
        modules["inverse_standardised_covariance"] = standardised
        calibration["inverse_standardised_std"] = standardised.diagonal().sqrt().tolist()
    return _Part(
        modules,
        {"run": str(Path(run).resolve()), "data": store, "epochs": config.epoch, "seconds": config.seconds}
        | ({"calibration": val_store} if s.calibration else {}),
        calibration,
        config.joint_names,
        store,
        training_range(store, tuple((config.train_splits or "train").split(","))),
        config.camera,
        val_store,
    )


Runs = str | os.PathLike | list | tuple | None


def export_model(
    output: str | os.PathLike,
    settings: ExportSettings | None = None,
    *,
    forward_run: Runs = None,
    inverse_run: Runs = None,
    data: str | os.PathLike | None = None,
    progress: bool = True,
    **fields,
) -> PerceptModel:
    """Writes the model file ``output`` from a forward run, an inverse run or both, or from
    such runs of several cameras of one store.

    Args:
        output: the model file to write (``.pcm``).
        settings: how to calibrate; ``fields`` (``rank=8``) set or override its fields.
        forward_run: a k-NN-FLOW, DECONV or GAN run folder, or a list of them, one per camera.
        inverse_run: an inverse-CNN run folder, or a list of them, one per camera.
        data: the store to take references and calibration from (default: each run's own).
        progress: show progress bars.

    Returns:
        The model as written.
    """
    s = dataclasses.replace(settings, **fields) if settings else ExportSettings(**fields)
    forward_runs, inverse_runs = _run_list(forward_run), _run_list(inverse_run)
    if not forward_runs and not inverse_runs:
        raise SettingError("give `forward_run` RUN, `inverse_run` RUN or both")
    temporary_beside(output)  # the output can be written there, before any work
    device = resolve_device(s.device)
    cameras = {}
    for name, runs in _by_camera(forward_runs, inverse_runs, data).items():  # checked before any work
        parts = {"inverse_run": runs.get("inverse")}
        if "forward" in runs:
            parts["forward"] = _forward_part(runs["forward"], data, s, device, progress)
        if "inverse" in runs:
            parts["inverse"] = _inverse_part(runs["inverse"], data, s, device)
        cameras[name] = {**parts, "first": parts.get("forward", parts.get("inverse"))}
    views = []
    for name, parts in cameras.items():
        if "forward" in parts and "inverse" in parts:
            _check_match(parts["forward"], parts["inverse"], parts["inverse_run"])
        views.append(_view(parts, name if len(cameras) > 1 else parts["first"].camera))
    first = cameras[next(iter(cameras))]["first"]
    gamma, how = process_noise(first.val_store) if s.gamma is None else (s.gamma, "given")
    views[0].info["calibration"]["gamma_source"] = how
    robot = str(open_dataset(first.store).attrs.get("robot", "unknown"))
    # The further cameras take the first's bounds, gamma and robot.
    model = dataclasses.replace(views[0], others=views[1:], gamma=gamma, robot=robot)
    scales = track_std_scales(model, first.val_store, progress)
    if scales is not None:
        model.info["calibration"]["std_scale"] = scales
    model.save(output)
    return model


def _run_list(runs: Runs) -> list:
    if runs is None:
        return []
    return [runs] if isinstance(runs, str | os.PathLike) else list(runs)


def _by_camera(forward_runs: list, inverse_runs: list, data) -> dict[str, dict]:
    """The runs by the camera they learnt (in the order given), each camera's ``forward`` and
    ``inverse`` run, from their configs alone: several cameras must share a store and joints,
    and each camera have one run of each kind that any camera has."""
    cameras: dict[str, dict] = {}
    configs = {}
    for kind, runs in (("forward", forward_runs), ("inverse", inverse_runs)):
        for run in runs:
            config = configs[str(run)] = read_config(run)
            name = config.camera or open_dataset(data or config.data).cameras[0]
            entry = cameras.setdefault(name, {})
            if kind in entry:
                raise ValueError(f"two {kind} runs learnt camera {name}: {str(entry[kind])!r} and {str(run)!r}")
            entry[kind] = run
    if len(cameras) > 1:
        firsts = [configs[str(next(iter(entry.values())))] for entry in cameras.values()]
        stores = {str(Path(data or config.data).resolve()) for config in firsts}
        if len(stores) > 1:
            raise ValueError(
                f"the runs of several cameras must learn one store's cameras; they learnt {sorted(stores)}"
            )
        kinds = {name: [k for k in ("forward", "inverse") if k in entry] for name, entry in cameras.items()}
        if len({tuple(k) for k in kinds.values()}) > 1:
            listing = ", ".join(f"camera {name} {' and '.join(k)}" for name, k in kinds.items())
            raise ValueError(f"each camera of a model file needs the same kinds of run; the runs learnt {listing}")
        names = {tuple(config.joint_names) for config in configs.values()}
        if len(names) > 1:
            raise ValueError(f"the runs of several cameras must learn the same joints, got {sorted(names)}")
    return cameras


def _view(parts: dict, camera: str | None) -> PerceptModel:
    """One camera's model from its runs' parts."""
    chosen = [parts[kind] for kind in ("forward", "inverse") if kind in parts]
    first = parts["first"]
    frame_size = open_dataset(first.store, camera=first.camera).camera_attrs.get("source_frame_size")
    return PerceptModel(
        list(first.joint_names),
        first.modules.get("forward", first.modules.get("inverse")).image_size,
        *first.state_range,
        info={
            "provenance": {kind: parts[kind].provenance for kind in ("forward", "inverse") if kind in parts},
            "calibration": {k: v for part in chosen for k, v in part.calibration.items()},
            **({"frame_size": [int(v) for v in frame_size]} if frame_size is not None else {}),
        },
        camera=camera,
        **{k: (v.cpu() if isinstance(v, torch.nn.Module) else v) for part in chosen for k, v in part.modules.items()},
    )


def _check_match(forward: _Part, inverse: _Part, inverse_run) -> None:
    f, i = forward.modules["forward"], inverse.modules["inverse"]
    if inverse.joint_names != forward.joint_names or i.image_size != f.image_size:
        raise ValueError(
            f"the inverse run {str(inverse_run)!r} ({', '.join(inverse.joint_names)}; "
            f"{size_text(i.image_size)}) does not match the forward run ({', '.join(forward.joint_names)}; "
            f"{size_text(f.image_size)})"
        )
