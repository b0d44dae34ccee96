"""Run folders: ``checkpoint.pt``, one file with the weights, the optimiser states and the config
(what ``--resume`` reads: it is replaced atomically, so a kill at any moment leaves the previous
checkpoint or the new one, never a mix), and two exports of it written after it: ``weights.pt``
(tensors only) and ``config.json`` (what the model is, which data it learned from, how it was
trained, how far it got). Every file loads with ``torch.load(weights_only=True)`` or as JSON.

A k-NN model's reference images are not copied into the run: ``config.json`` names the dataset
and split they come from, and :func:`load_model` reopens them (``data=`` points elsewhere when the
file has moved).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import torch

from .._io import atomic_output
from ..settings import memory_bytes
from .config import ForwardModelConfig, InverseModelConfig, RunConfig
from .forward import CGAN, Deconv, ForwardModel, KNNFlow, NearestNeighbor, ReferenceSet
from .inverse import InverseCNN

CHECKPOINT = "checkpoint.pt"
# Convolution weights in channels-last layout: the small preset trains faster on CPU in it than in
# the default layout, with the same outputs to float rounding (docs/design.md).
CONV_LAYOUT = torch.channels_last


def build_forward(config: ForwardModelConfig) -> ForwardModel:
    """A fresh forward model from a run config's model section."""
    if config.model == "nn":
        return NearestNeighbor(config.dof, config.image_size)
    if config.model == "knnflow":
        return KNNFlow(config.dof, config.k, config.trunk, config.flow_scale, config.paint)
    if config.model == "deconv":
        return Deconv(config.dof, config.trunk)
    return CGAN(config.dof, config.trunk, config.latent, config.condition_noise, config.l2)


def build_inverse(config: InverseModelConfig) -> InverseCNN:
    """A fresh inverse model from a run config's model section."""
    return InverseCNN(config.dof, config.cnn)


def _write_json(path: Path, payload: dict) -> None:
    with atomic_output(path) as tmp:
        tmp.write_text(json.dumps(payload, indent=2, sort_keys=True))


def save_run(
    run_dir: str | os.PathLike,
    model: torch.nn.Module,
    config: RunConfig,
    optimizers: dict[str, torch.optim.Optimizer] | None = None,
) -> None:
    """Writes the checkpoint, then its exports (each file replaced atomically)."""
    run = Path(run_dir)
    run.mkdir(parents=True, exist_ok=True)
    weights = model.state_dict()
    plain = config.to_dict()
    with atomic_output(run / CHECKPOINT) as tmp:
        torch.save(
            {
                "weights": weights,
                "optimizers": {name: opt.state_dict() for name, opt in (optimizers or {}).items()},
                "config": plain,
            },
            tmp,
        )
    with atomic_output(run / "weights.pt") as tmp:
        torch.save(weights, tmp)
    _write_json(run / "config.json", plain)


def read_checkpoint(run_dir: str | os.PathLike) -> dict:
    """The run's checkpoint: {"weights", "optimizers", "config"} (the config as a RunConfig)."""
    checkpoint = load_weights(run_dir, CHECKPOINT)
    if not isinstance(checkpoint, dict) or set(checkpoint) != {"weights", "optimizers", "config"}:
        raise ValueError(f"{str(Path(run_dir) / CHECKPOINT)!r} is not a perceptcore checkpoint")
    checkpoint["config"] = RunConfig.from_dict(checkpoint["config"], str(Path(run_dir) / CHECKPOINT))
    return checkpoint


def read_config(run_dir: str | os.PathLike) -> RunConfig:
    """The run folder's ``config.json``, validated."""
    path = Path(run_dir) / "config.json"
    if not path.is_file():
        raise FileNotFoundError(f"{str(run_dir)!r} is not a run folder: it has no config.json")
    try:
        payload = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise ValueError(f"{str(path)!r} is not valid JSON ({err})") from None
    return RunConfig.from_dict(payload, repr(str(path)))


def load_weights(run_dir: str | os.PathLike, name: str = "weights.pt") -> dict:
    path = Path(run_dir) / name
    if not path.is_file():
        raise FileNotFoundError(f"run folder {str(run_dir)!r} has no {name}")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # a truncated or foreign file: torch raises several kinds
        raise ValueError(f"{str(path)!r} cannot be loaded ({type(err).__name__}: {err})") from None


@dataclass
class Run:
    """A trained model (eval mode) with its run folder's config."""

    model: ForwardModel | InverseCNN
    config: RunConfig
    path: Path

    @property
    def name(self) -> str:
        return self.config.name


def load_model(
    run_dir: str | os.PathLike,
    *,
    kind: str | None = "forward",
    data: str | os.PathLike | None = None,
    device: str | torch.device = "cpu",
) -> Run:
    """A trained model and its run config. ``kind`` (forward, inverse, or None for either) is
    what the caller needs; k-NN models get their reference set from ``data`` (default: the
    dataset the run was trained on)."""
    from ..data import open as open_dataset

    config = read_config(run_dir)
    if kind is not None and config.kind != kind:
        raise ValueError(
            f"run {str(run_dir)!r} is a {config.kind!r} run, not a{'n' if kind == 'inverse' else ''} {kind} model"
        )
    if isinstance(config.model, InverseModelConfig):
        model = build_inverse(config.model)
    else:
        model = build_forward(config.model)
        if isinstance(model, KNNFlow | NearestNeighbor):
            model.set_references(
                ReferenceSet.from_dataset(
                    open_dataset(data or config.data, split=config.model.reference_split, camera=config.camera),
                    memory_bytes("auto"),
                )
            )
    model.load_state_dict(load_weights(run_dir))
    return Run(model.to(device, memory_format=CONV_LAYOUT).eval(), config, Path(run_dir))
