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
from pathlib import Path

import torch

from .._io import atomic_output
from .forward import CGAN, Deconv, ForwardModel, KNNFlow, NearestNeighbor, ReferenceSet
from .inverse import InverseCNN, InverseConfig
from .presets import TrunkConfig

FORWARD_MODELS = ("knnflow", "deconv", "gan", "nn")
CHECKPOINT = "checkpoint.pt"
# Convolution weights in channels-last layout: the small preset trains faster on CPU in it than in
# the default layout, with the same outputs to float rounding (docs/design.md).
CONV_LAYOUT = torch.channels_last


def build_forward(config: dict) -> ForwardModel:
    """A fresh forward model from a run config's ``model`` section."""
    kind, dof = config["model"], int(config["dof"])
    if kind == "nn":
        return NearestNeighbor(dof, int(config["image_size"]))
    trunk = TrunkConfig.from_dict(config["trunk"])
    if kind == "knnflow":
        return KNNFlow(dof, int(config["k"]), trunk, config.get("flow_scale"), bool(config.get("paint", False)))
    if kind == "deconv":
        return Deconv(dof, trunk)
    if kind == "gan":
        return CGAN(
            dof,
            trunk,
            int(config.get("latent", 8)),
            float(config.get("condition_noise", 0.05)),
            float(config.get("l2", 0.0)),
        )  # runs from before the L2 term had none
    raise ValueError(f"unknown forward model {kind!r}; choose one of {', '.join(FORWARD_MODELS)}")


def build_inverse(config: dict) -> InverseCNN:
    """A fresh inverse model from a run config's ``model`` section."""
    return InverseCNN(int(config["dof"]), InverseConfig.from_dict(config["cnn"]))


def model_name(config: dict) -> str:
    """The paper's name for a model: 2-NN-FLOW, DECONV, GAN, 1-NN, INVERSE; a k-NN-FLOW that
    paints is 2-NN-FLOW+paint."""
    kind = config["model"]
    names = {"deconv": "DECONV", "gan": "GAN", "nn": "1-NN", "inverse": "INVERSE"}
    if kind == "knnflow":
        return f"{config.get('k', 1)}-NN-FLOW" + ("+paint" if config.get("paint") else "")
    return names[kind]


def _write_json(path: Path, payload: dict) -> None:
    with atomic_output(path) as tmp:
        tmp.write_text(json.dumps(payload, indent=2, sort_keys=True))


def save_run(
    run_dir: str | os.PathLike,
    model: torch.nn.Module,
    config: dict,
    optimizers: dict[str, torch.optim.Optimizer] | None = None,
) -> None:
    """Writes the checkpoint, then its exports (each file replaced atomically)."""
    run = Path(run_dir)
    run.mkdir(parents=True, exist_ok=True)
    weights = model.state_dict()
    plain = json.loads(json.dumps(config))  # tuples as lists, as config.json has them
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
    """The run's checkpoint: {"weights", "optimizers", "config"}."""
    checkpoint = load_weights(run_dir, CHECKPOINT)
    if not isinstance(checkpoint, dict) or set(checkpoint) != {"weights", "optimizers", "config"}:
        raise ValueError(f"{str(Path(run_dir) / CHECKPOINT)!r} is not a perceptcore checkpoint")
    return checkpoint


def read_config(run_dir: str | os.PathLike) -> dict:
    path = Path(run_dir) / "config.json"
    if not path.is_file():
        raise FileNotFoundError(f"{str(run_dir)!r} is not a run folder: it has no config.json")
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"{str(path)!r} is not valid JSON ({err})") from None


def load_weights(run_dir: str | os.PathLike, name: str = "weights.pt") -> dict:
    path = Path(run_dir) / name
    if not path.is_file():
        raise FileNotFoundError(f"run folder {str(run_dir)!r} has no {name}")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # a truncated or foreign file: torch raises several kinds
        raise ValueError(f"{str(path)!r} cannot be loaded ({type(err).__name__}: {err})") from None


def load_model(
    run_dir: str | os.PathLike,
    *,
    kind: str | None = "forward",
    data: str | os.PathLike | None = None,
    device: str | torch.device = "cpu",
) -> tuple[ForwardModel | InverseCNN, dict]:
    """A trained model and its run config. ``kind`` (forward, inverse, or None for either) is
    what the caller needs; k-NN models get their reference set from ``data`` (default: the
    dataset the run was trained on)."""
    from ..data import open as open_dataset

    config = read_config(run_dir)
    if config.get("kind") not in ("forward", "inverse") or (kind is not None and config["kind"] != kind):
        raise ValueError(
            f"run {str(run_dir)!r} is a {config.get('kind')!r} run, not a{'n' if kind == 'inverse' else ''} "
            f"{kind or 'forward or inverse'} model"
        )
    if config["kind"] == "inverse":
        model = build_inverse(config["model"])
        model.load_state_dict(load_weights(run_dir))
        return model.to(device, memory_format=CONV_LAYOUT).eval(), config
    model = build_forward(config["model"])
    if isinstance(model, KNNFlow | NearestNeighbor):
        references = open_dataset(data or config["data"], split=config["model"].get("reference_split", "reference"))
        model.set_references(ReferenceSet.from_dataset(references))
    model.load_state_dict(load_weights(run_dir))
    return model.to(device, memory_format=CONV_LAYOUT).eval(), config
