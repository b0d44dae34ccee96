"""Prediction videos (``perceptcore predict``): what the camera will see along a trajectory.

States come from a CSV (a header row naming the run's joints, radians; other columns such as a
time column are ignored) or from one trajectory of a dataset, whose recorded images are then
shown beside the prediction.
"""

from __future__ import annotations

import csv
import math
import os
import time
from pathlib import Path

import numpy as np
import torch

from ..data import open as open_dataset
from ..models.checkpoint import load_model
from .figures import to_uint8, write_gif, write_mp4
from .training import resolve_device


def read_states_csv(path: str | os.PathLike, joints: list[str]) -> torch.Tensor:
    """[T, n] joint states from a CSV with a header naming (at least) the given joints."""
    name = str(path)
    if not Path(path).is_file():
        raise FileNotFoundError(f"states CSV {name!r} does not exist")
    with open(path, newline="") as f:
        reader = csv.reader(f)
        header = [h.strip() for h in next(reader, [])]
        missing = [j for j in joints if j not in header]
        if missing:
            raise ValueError(f"states CSV {name!r} has no column {', '.join(map(repr, missing))}; its columns: {', '.join(header) or 'none'}")  # fmt: skip
        columns = [header.index(j) for j in joints]
        rows = []
        for line, row in enumerate(reader, start=2):
            if not any(v.strip() for v in row):
                continue
            try:
                values = [float(row[c]) for c in columns]
            except (ValueError, IndexError):
                raise ValueError(f"states CSV {name!r}, line {line}: not a number in a joint column") from None
            if not all(math.isfinite(v) for v in values):
                raise ValueError(f"states CSV {name!r}, line {line}: a joint is NaN or infinite")
            rows.append(values)
    if not rows:
        raise ValueError(f"states CSV {name!r} has no rows")
    return torch.tensor(rows, dtype=torch.float32)


def predict_video(run: str | os.PathLike, out: str | os.PathLike, *, states_csv: str | os.PathLike | None = None,
                  data: str | os.PathLike | None = None, trajectory: int | None = None, fps: float | None = None,
                  references: str | os.PathLike | None = None, batch_size: int = 64,
                  device: str = "auto") -> dict:  # fmt: skip
    """Writes ``out`` (MP4) and the same video as a GIF beside it; returns what it did."""
    if (states_csv is None) == (data is None):
        raise ValueError("give either --states STATES.csv or --data DATA.h5 --trajectory ID")
    out = Path(out)
    if out.suffix.lower() != ".mp4":
        raise ValueError(f"-o {str(out)!r}: the video is written as MP4; name it .mp4")
    model, config = load_model(run, data=references, device=resolve_device(device))
    truth = None
    if states_csv is not None:
        states = read_states_csv(states_csv, config["joint_names"])
        rate = fps or 30.0
    else:
        if trajectory is None:
            raise ValueError("--data needs --trajectory ID")
        ds = open_dataset(data)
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
    return {"video": str(out), "gif": str(gif), "frames": len(states), "predict_fps": len(states) / seconds,
            "side_by_side": truth is not None, "model": config["name"]}  # fmt: skip
