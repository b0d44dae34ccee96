"""Training and evaluating the inverse model (``perceptcore train inverse``, ``eval inverse``).

L2 loss on the normalised joints, AdamW, the same epoch loop, checkpoints, budget, seeds and DDP
as the forward models. The inverse model needs no reference set, so by default it learns from
the reference split as well as the train split (both are training data); validation reports
the loss and the RMSE of each joint in degrees.
"""

from __future__ import annotations

import dataclasses
import math
import os
from pathlib import Path

import torch
import torch.nn.functional as F
from torch.nn.parallel import DistributedDataParallel

from .._io import results_folder, write_results
from ..models.checkpoint import CONV_LAYOUT, build_inverse, load_model
from ..models.inverse import InverseCNN, InverseConfig, inverse_preset
from .training import (
    Baseline,
    Budget,
    Split,
    TrainOptions,
    autocast,
    distributed,
    fit,
    prepare_run,
    resolve_device,
    run_lock,
    seed_everything,
)


def inverse_section(
    preset: str, dof: int, image_size: int, dropout: float | None = None, head: str | None = None
) -> dict:
    """The run config's ``model`` section of an inverse model."""
    cnn = inverse_preset(preset, image_size)
    if dropout is not None:
        cnn = dataclasses.replace(cnn, dropout=dropout)
    if head is not None:
        cnn = dataclasses.replace(cnn, head=head)
    return {
        "model": "inverse",
        "dof": dof,
        "image_size": image_size,
        "preset": preset,
        "cnn": InverseConfig.from_dict(cnn.to_dict()).to_dict(),
    }


def train_inverse(
    run_dir: str | os.PathLike,
    *,
    data: str | os.PathLike,
    preset: str = "small",
    train_splits: str = "train,reference",
    dropout: float | None = None,
    head: str | None = None,
    options: TrainOptions | None = None,
    resume: bool = False,
) -> dict:
    """Trains (or resumes) an inverse CNN into ``run_dir``; returns the run config."""
    opts = options or TrainOptions()
    opts.check()
    run = Path(run_dir)
    data = str(Path(data).resolve())
    budget = Budget(opts.epochs, opts.minutes)
    device = resolve_device(opts.device)
    with distributed(device) as (dd, device), run_lock(run, dd):
        seed_everything(opts.seed)
        train = Split(data, train_splits)
        val = Split(data, "val", opts.max_val)
        dof, image_size = train.states.shape[1], train.images.shape[1]
        section = inverse_section(preset, dof, image_size, dropout, head)
        config = {
            "kind": "inverse",
            "name": "INVERSE",
            "model": section,
            "data": data,
            "train_splits": train_splits,
            "joint_names": train.dataset.joint_names,
            "train": dataclasses.asdict(opts),
            "epoch": 0,
            "step": 0,
            "history": [],
            "seconds": 0.0,
        }
        net = build_inverse(section)
        net.normalizer.fit(train.states)
        net.to(device, memory_format=CONV_LAYOUT)
        optimizers = {"model": torch.optim.AdamW(net.parameters(), lr=opts.lr, weight_decay=opts.weight_decay)}
        config = prepare_run(run, config, net, optimizers, resume)
        module = DistributedDataParallel(net) if dd.world > 1 else net
        opt = optimizers["model"]

        def step(rows: torch.Tensor) -> float:
            images = train.targets(rows, device).contiguous(memory_format=CONV_LAYOUT)
            target = net.normalizer(train.states[rows].to(device))
            with autocast(opts, device):
                estimate = module(images)
            loss = F.mse_loss(net.normalizer(estimate), target)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            return float(loss.detach())

        def validate() -> dict:
            errors = joint_errors(net, val, device)
            return {
                "val_loss": float((errors / net.normalizer.scale.cpu()).pow(2).mean()),
                "val_rmse_deg": rmse_degrees(errors),
            }

        constant = ((val.states - net.normalizer.mean.cpu()) / net.normalizer.scale.cpu()).pow(2).mean()
        baseline = Baseline(float(constant), "the mean training state")
        return fit(run, net, optimizers, config, opts, budget, dd, len(train), step, validate, baseline)


@torch.no_grad()
def joint_errors(net: InverseCNN, split: Split, device: torch.device, batch_size: int = 128) -> torch.Tensor:
    """Estimate minus truth [N, n] in radians over a split, in eval mode."""
    out = []
    for rows in torch.arange(len(split)).split(batch_size):
        out.append(net(split.targets(rows, device).contiguous(memory_format=CONV_LAYOUT)).cpu() - split.states[rows])
    return torch.cat(out)


def rmse_degrees(errors: torch.Tensor) -> list[float]:
    """RMSE of each joint in degrees from errors [N, n] in radians."""
    return [math.degrees(v) for v in errors.pow(2).mean(0).sqrt().tolist()]


def evaluate_inverse(
    run_dir: str | os.PathLike,
    data: str | os.PathLike,
    output: str | os.PathLike,
    *,
    split: str = "test",
    device: str = "auto",
) -> dict:
    """RMSE per joint in degrees on ``split``; writes ``table.md`` and ``table.json``."""
    dev = resolve_device(device)
    net, config = load_model(run_dir, kind="inverse", device=dev)
    frames = Split(data, split)
    if frames.states.shape[1] != net.dof or frames.images.shape[1] != net.image_size:
        raise ValueError(
            f"{str(data)!r} has {frames.states.shape[1]} joints and {frames.images.shape[1]}px images; "
            f"the model in {str(run_dir)!r} takes {net.image_size}px images of {net.dof} joints"
        )
    rmse = rmse_degrees(joint_errors(net, frames, dev))
    names = config["joint_names"]
    table = {
        "run": str(run_dir),
        "data": str(data),
        "split": split,
        "frames": len(frames),
        "joint_names": names,
        "rmse_deg": rmse,
    }
    with results_folder(output) as folder:
        write_results(folder, "table", table, inverse_table_markdown(table))
    return table


def inverse_table_markdown(table: dict) -> str:
    head = "| Model | " + " | ".join(table["joint_names"]) + " |\n|---|" + "---:|" * len(table["joint_names"])
    row = "| INVERSE | " + " | ".join(f"{v:.2f}°" for v in table["rmse_deg"]) + " |"
    return f"RMSE per joint, {table['split']} split ({table['frames']} frames)\n\n{head}\n{row}\n"
