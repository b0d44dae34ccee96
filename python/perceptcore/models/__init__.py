"""Forward perceptual models (state -> image): k-NN-FLOW and its baselines; the inverse model
(image -> state); run folders."""

from .checkpoint import Run, build_forward, build_inverse, load_model, read_config, save_run
from .config import FORWARD_MODELS, ForwardModelConfig, InverseModelConfig, RunConfig, TrainOptions
from .forward import CGAN, Deconv, ForwardModel, KNNFlow, NearestNeighbor, ReferenceSet
from .inverse import INVERSE_PRESETS, InverseCNN, InverseConfig, inverse_preset
from .presets import PRESETS, TrunkConfig, trunk_preset

__all__ = [
    "CGAN",
    "FORWARD_MODELS",
    "INVERSE_PRESETS",
    "PRESETS",
    "Deconv",
    "ForwardModel",
    "ForwardModelConfig",
    "InverseCNN",
    "InverseConfig",
    "InverseModelConfig",
    "KNNFlow",
    "NearestNeighbor",
    "ReferenceSet",
    "Run",
    "RunConfig",
    "TrainOptions",
    "TrunkConfig",
    "build_forward",
    "build_inverse",
    "inverse_preset",
    "load_model",
    "read_config",
    "save_run",
    "trunk_preset",
]
