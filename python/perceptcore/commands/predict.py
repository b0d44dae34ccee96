"""Prediction videos (``perceptcore predict``): what the camera will see along a trajectory.

States come from a CSV (a header row naming the run's joints, radians; other columns such as a
time column are ignored) or from one trajectory of a dataset, whose recorded images are then
shown beside the prediction.
"""

from __future__ import annotations

import dataclasses
import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from .._io import temporary_beside
from ..data import open as open_dataset
from ..data.csvfile import read_columns
from ..models.checkpoint import load_model
from ..settings import OnBatchDevice, SettingError, check_positive, setting
from ..training.loop import resolve_device
from .figures import to_uint8, write_gif, write_mp4


@dataclass(frozen=True)
class PredictSettings(OnBatchDevice):
    """What ``perceptcore predict`` renders: a store's trajectory (with ``data``), the frame rate,
    the k-NN models' references and the device."""

    trajectory: int | None = setting(None, "the store's trajectory to predict, shown beside its recorded images")
    fps: float | None = setting(None, "video frame rate (default: the data's, or 30)")
    references: str | None = setting(
        None, "reference images for k-NN models (default: the data the run was trained on)", metavar="REF.h5"
    )

    def __post_init__(self) -> None:
        super().__post_init__()
        check_positive(self, "fps")


def predict_video(
    run: str | os.PathLike,
    out: str | os.PathLike,
    settings: PredictSettings | None = None,
    *,
    states_csv: str | os.PathLike | None = None,
    data: str | os.PathLike | None = None,
    batch_size: int = 64,
    **fields,
) -> dict:
    """The video a forward model predicts along a trajectory of states.

    Args:
        run: a forward-model run folder.
        out: the MP4 to write; the same video is written as a GIF beside it.
        settings: the trajectory, frame rate, references and device; ``fields`` set or override them.
        states_csv: a CSV with a column per joint (radians), one row per frame; or
        data: a store, whose trajectory ``settings.trajectory`` is predicted.
        batch_size: frames predicted at once.

    Returns:
        What it wrote: the video and GIF paths, frames, model, and the prediction's frames/s.
    """
    s = dataclasses.replace(settings, **fields) if settings else PredictSettings(**fields)
    trajectory, fps = s.trajectory, s.fps
    if (states_csv is None) == (data is None):
        raise SettingError("give either `states_csv` STATES.csv or `data` DATA.h5 `trajectory` ID")
    out = Path(out)
    if out.suffix.lower() != ".mp4":
        raise ValueError(f"-o {str(out)!r}: the video is written as MP4; name it .mp4")
    temporary_beside(out)  # the video can be written there, before any work
    loaded = load_model(run, data=s.references, device=resolve_device(s.device))
    model, config = loaded.model, loaded.config
    truth = None
    if states_csv is not None:
        states = torch.from_numpy(read_columns(states_csv, config.joint_names, "states CSV")).float()
        rate = fps or 30.0
    else:
        if trajectory is None:
            raise SettingError("`data` needs `trajectory` ID")
        ds = open_dataset(data, camera=config.camera)
        rows = torch.nonzero(ds.trajectory == trajectory).flatten()
        if len(rows) == 0:
            raise ValueError(f"{str(data)!r} has no trajectory {trajectory}")
        rows = rows[torch.argsort(ds.time[rows], stable=True)]
        states = ds.states[rows]
        truth = ds.images(rows).numpy()
        rate = fps or (ds.fps if ds.fps > 0 else 30.0)
    if states.shape[1] != model.dof:
        raise ValueError(f"the run models {model.dof} joints but the states have {states.shape[1]}")
    start = time.perf_counter()
    predicted = to_uint8(model.predict(states, batch_size))
    seconds = time.perf_counter() - start
    frames = predicted if truth is None else np.concatenate([truth, predicted], axis=2)  # truth | prediction
    write_mp4(out, frames, rate)
    gif = write_gif(out.with_suffix(".gif"), frames, rate)
    return {
        "video": str(out),
        "gif": str(gif),
        "frames": len(states),
        "predict_fps": len(states) / seconds,
        "side_by_side": truth is not None,
        "model": config.name,
    }
