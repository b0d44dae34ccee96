"""Training and evaluating the inverse model (``perceptcore train inverse``, ``eval inverse``).

L2 loss on the normalised joints, AdamW, the same epoch loop, checkpoints, budget, seeds and DDP
as the forward models. The inverse model needs no reference set, so by default it learns from
the reference split as well as the train split (both are training data); validation reports
the loss and the RMSE of each joint in degrees, on the val frames as they are. ``augment
distractors`` paints random shapes over half the training images (:mod:`.augment`), for footage
with things in front of the robot. ``uncertainty`` adds a log-variance per joint to the CNN's
output, learnt by a Gaussian likelihood of the detached error (:func:`gaussian_nll`).
"""

from __future__ import annotations

import dataclasses
import math
import os
from dataclasses import dataclass

import torch
from torch.nn.parallel import DistributedDataParallel

from .._io import results_folder, write_results
from ..models.checkpoint import CONV_LAYOUT, build_inverse, load_model
from ..models.config import Baseline, InverseModelConfig, RunConfig, TrainOptions
from ..models.inverse import HEADS, INVERSE_PRESETS, InverseCNN, inverse_preset
from ..settings import SettingError, as_image_size, camera_setting, memory_bytes, setting, size_text
from .augment import AUGMENTATIONS, DistractorPaster
from .loop import (
    EvalSettings,
    Split,
    autocast,
    begin_training,
    distributed,
    fit,
    new_run_config,
    prepare_run,
    resolve_device,
    run_lock,
    seed_everything,
)


@dataclass(frozen=True)
class InverseSettings:
    """What ``perceptcore train inverse`` builds: the preset, what overrides it, and the splits
    it learns from (:meth:`resolve` makes the run's :class:`InverseModelConfig`)."""

    preset: str = setting("small", "network widths", choices=tuple(INVERSE_PRESETS))
    train_splits: str = setting("train,reference", "splits to learn from")
    dropout: float | None = setting(None, "override the preset's dropout")
    head: str | None = setting(
        None,
        "override how the FC layers read the last convolution: every activation (flatten, the paper's "
        "and the paper preset's) or each map's soft-argmax position (keypoints, the small preset's)",
        choices=HEADS,
    )
    augment: str | None = setting(
        None,
        "distractors: paint random boxes, ellipses and hands over half the training images, so "
        "the CNN learns to look past things in front of the robot",
        choices=AUGMENTATIONS,
    )
    uncertainty: bool = setting(
        False,
        "also estimate each joint's error variance per image (a Gaussian likelihood of the detached "
        "error), so a tracker trusts the CNN less where it sees less; best with --augment distractors",
    )
    camera: str | None = camera_setting()

    def __post_init__(self) -> None:
        if self.preset not in INVERSE_PRESETS:
            raise ValueError(f"unknown preset {self.preset!r}; choose one of {', '.join(INVERSE_PRESETS)}")
        if not [s for s in self.train_splits.split(",") if s.strip()]:
            raise SettingError("`train_splits` names no split")
        if self.augment is not None and self.augment not in AUGMENTATIONS:
            raise SettingError(f"unknown `augment` {self.augment!r}; choose one of {', '.join(AUGMENTATIONS)}")

    def resolve(self, dof: int, image_size: int | tuple[int, int]) -> InverseModelConfig:
        """The model section for ``dof`` joints and images of ``image_size`` (height, width, or a square's side)."""
        image_size = as_image_size(image_size)
        cnn = inverse_preset(self.preset, image_size)
        overrides = {"dropout": self.dropout, "head": self.head, "variance": self.uncertainty or None}
        cnn = dataclasses.replace(cnn, **{key: v for key, v in overrides.items() if v is not None})
        return InverseModelConfig(dof=dof, image_size=image_size, cnn=cnn, preset=self.preset)


def train_inverse(
    run_dir: str | os.PathLike,
    settings: InverseSettings | None = None,
    *,
    data: str | os.PathLike,
    options: TrainOptions | None = None,
    resume: bool = False,
) -> RunConfig:
    """Trains (or resumes) an inverse CNN into ``run_dir``; returns the run config."""
    settings = settings or InverseSettings()
    opts, run, data, budget, device = begin_training(run_dir, data, options)
    with distributed(device) as (ranks, device), run_lock(run, ranks):
        seed_everything(opts.seed)
        train = Split(data, settings.train_splits, camera=settings.camera, memory=memory_bytes(opts.frame_memory))
        val = Split(data, "val", opts.max_val, settings.camera)
        section = settings.resolve(train.states.shape[1], tuple(train.images.shape[1:3]))
        config = new_run_config(
            "inverse",
            section,
            data,
            settings.train_splits,
            train,
            opts,
            augment=settings.augment,
            camera=settings.camera,
        )
        net = build_inverse(section)
        net.normalizer.fit(train.states)
        net.to(device, memory_format=CONV_LAYOUT)
        optimizers = {"model": torch.optim.AdamW(net.parameters(), lr=opts.lr, weight_decay=opts.weight_decay)}
        config = prepare_run(run, config, net, optimizers, resume)
        module = DistributedDataParallel(net) if ranks.world > 1 else net
        opt = optimizers["model"]
        paste = None
        if config.augment == "distractors":  # a resumed run keeps its own
            paste = DistractorPaster(torch.Generator().manual_seed(opts.seed * 1000 + ranks.rank + config.step))

        def step(rows: torch.Tensor) -> float:
            images = train.targets(rows, device)
            if paste is not None:
                images = paste(images)
            images = images.contiguous(memory_format=CONV_LAYOUT)
            target = net.normalizer(train.states[rows].to(device))
            with autocast(opts, device):
                estimate, log_variance = module(images, log_variance=True)
            error = net.normalizer(estimate) - target
            loss = error.pow(2).mean()
            if log_variance is not None:
                # The variance head learns from the detached error and features: the estimate
                # learns by L2 alone and cannot buy a smaller loss by claiming a larger variance.
                loss = loss + gaussian_nll(error.detach(), log_variance)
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
        return fit(
            run, net, optimizers, config, opts, budget, ranks, len(train), step, validate, baseline, train.prefetch
        )


def gaussian_nll(error: torch.Tensor, log_variance: torch.Tensor) -> torch.Tensor:
    """The mean negative log-likelihood (less its constant) of errors under N(0, exp(log_variance))."""
    return 0.5 * (log_variance + error.pow(2) * torch.exp(-log_variance)).mean()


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
    settings: EvalSettings | None = None,
    **fields,
) -> dict:
    """RMSE per joint in degrees on a split; writes ``table.md`` and ``table.json``.

    Args:
        run_dir: an inverse-CNN run folder.
        data: a store of the model's joints and image size.
        output: the folder to write.
        settings: the split and device; ``fields`` (``split="val"``) set or override them.

    Returns:
        The table: ``rmse_deg`` per joint and its mean.
    """
    s = dataclasses.replace(settings, **fields) if settings else EvalSettings(**fields)
    split = s.split
    dev = resolve_device(s.device)
    loaded = load_model(run_dir, kind="inverse", device=dev)
    net, config = loaded.model, loaded.config
    frames = Split(data, split, camera=config.camera, memory=memory_bytes("auto"))
    size = tuple(frames.images.shape[1:3])
    if frames.states.shape[1] != net.dof or size != net.image_size:
        raise ValueError(
            f"{str(data)!r} has {frames.states.shape[1]} joints and {size_text(size)} images; "
            f"the model in {str(run_dir)!r} takes {size_text(net.image_size)} images of {net.dof} joints"
        )
    rmse = rmse_degrees(joint_errors(net, frames, dev))
    names = config.joint_names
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
