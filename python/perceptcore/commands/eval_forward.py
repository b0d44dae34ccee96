"""Evaluating forward models (``perceptcore eval forward``): the paper's Tables I / II and Fig. 5.

Metrics, with pixels in [0, 1] and ``o``, ``ô`` the true and predicted images:

- **mean L1**: mean |o - ô| over every pixel and channel of every test image;
- **RMS**: sqrt(mean (o - ô)²) per image (over its pixels and channels), averaged over images.
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from .._io import progress_bar, results_folder, write_png, write_results
from ..data import open as open_dataset
from ..data.paging import frames_of
from ..models.checkpoint import load_model, read_config
from ..settings import memory_bytes, setting, size_text
from ..training.loop import EvalSettings, resolve_device
from .figures import grid_scale, labelled_grid, to_uint8


def image_errors(predicted: torch.Tensor, truth: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Per image: (mean |o - ô|, sqrt(mean (o - ô)²)) for [B, 3, H, W] batches."""
    diff = (predicted.double() - truth.double()).flatten(1)
    return diff.abs().mean(1), diff.pow(2).mean(1).sqrt()


def image_metrics(predicted: torch.Tensor, truth: torch.Tensor) -> dict[str, float]:
    """``mean_l1`` and ``rms``, the means over the images of :func:`image_errors`, as ``eval forward`` reports them."""
    l1, rms = image_errors(predicted, truth)
    return {"mean_l1": float(l1.mean()), "rms": float(rms.mean())}


@dataclass(frozen=True)
class EvalForwardSettings(EvalSettings):
    """What ``perceptcore eval forward`` scores, and the k-NN models' references."""

    references: str | None = setting(
        None, "reference images for k-NN models (default: the data each run was trained on)", metavar="REF.h5"
    )


def evaluate_forward(
    runs: list[str | os.PathLike],
    data: str | os.PathLike,
    out_dir: str | os.PathLike,
    settings: EvalForwardSettings | None = None,
    *,
    columns: int = 8,
    batch_size: int = 64,
    progress: bool = True,
    **fields,
) -> dict:
    """Scores each forward-model run on a split of ``data``.

    Args:
        runs: forward-model run folders.
        data: the store whose split is scored.
        out_dir: the folder for table.md, table.json and grid.png.
        settings: the split, device and references; ``fields`` (``split="val"``) set or override them.
        columns: frames shown in the grid.
        batch_size: frames predicted at once.
        progress: show progress bars.

    Returns:
        The table: each model's mean L1 and RMS pixel error.
    """
    s = dataclasses.replace(settings, **fields) if settings else EvalForwardSettings(**fields)
    split, references = s.split, s.references
    if not runs:
        raise ValueError("give at least one run folder")
    out = Path(out_dir)
    dev = resolve_device(s.device)
    cameras = {read_config(run).camera for run in runs}  # the truth is the frames of the camera they learnt
    if len(cameras) > 1:
        raise ValueError(
            f"the runs learnt different cameras ({', '.join(sorted(map(str, cameras)))}); evaluate each apart"
        )
    test = open_dataset(data, split=split, camera=cameras.pop())
    if len(test) == 0:
        raise ValueError(f"split {split!r} of {str(data)!r} is empty")
    truth = frames_of(test, memory_bytes("auto"))
    shown = np.unique(np.linspace(0, len(test) - 1, min(columns, len(test))).round().astype(np.int64))
    grid_rows = [("ground truth", truth[shown].numpy())]
    rows = []
    for run in runs:
        loaded = load_model(run, data=references, device=dev)
        model, config = loaded.model, loaded.config
        if model.dof != test.states.shape[1] or model.image_size != test.image_size:
            raise ValueError(
                f"run {str(run)!r} models {model.dof} joints at {size_text(model.image_size)}; "
                f"{str(data)!r} has {test.states.shape[1]} joints at {size_text(test.image_size)}"
            )
        l1, rms = [], []
        for items in progress_bar(
            torch.arange(len(test)).split(batch_size), desc=f"eval {config.name}", unit="batch", enabled=progress
        ):
            predicted = model.predict(test.states[items], batch_size)
            target = truth[items].permute(0, 3, 1, 2).float() / 255
            a, b = image_errors(predicted, target)
            l1.append(a)
            rms.append(b)
        l1, rms = torch.cat(l1), torch.cat(rms)
        rows.append(
            {
                "model": config.name,
                "run": str(run),
                "mean_l1": float(l1.mean()),
                "rms": float(rms.mean()),
                "frames": len(test),
                "epochs": config.epoch,
            }
        )
        grid_rows.append((config.name, to_uint8(model.predict(test.states[shown]))))
    table = {"data": str(data), "split": split, "metrics": __doc__.split("Metrics, ")[1].strip(), "rows": rows}
    with results_folder(out) as folder:
        write_results(folder, "table", table, table_markdown(table))
        write_png(folder / "grid.png", labelled_grid(grid_rows, scale=grid_scale(test.image_size)))
    return table


def table_markdown(table: dict) -> str:
    name = Path(table["data"]).stem
    lines = [
        f"RGB prediction error on {name} ({table['split']} split, {table['rows'][0]['frames']} frames; "
        "pixels in [0, 1])",
        "",
        f"| Model | {name} mean L1 | {name} RMS |",
        "|---|---:|---:|",
    ]
    lines += [f"| {r['model']} | {r['mean_l1']:.5f} | {r['rms']:.4f} |" for r in table["rows"]]
    return "\n".join(lines) + "\n"
