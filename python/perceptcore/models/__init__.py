"""Forward perceptual models (state -> image): k-NN-FLOW and its baselines; run folders."""

from .checkpoint import FORWARD_MODELS, build_forward, load_model, model_name, save_run
from .forward import CGAN, Deconv, ForwardModel, KNNFlow, NearestNeighbor, ReferenceSet
from .presets import PRESETS, TrunkConfig, trunk_preset

__all__ = [
    "CGAN",
    "FORWARD_MODELS",
    "PRESETS",
    "Deconv",
    "ForwardModel",
    "KNNFlow",
    "NearestNeighbor",
    "ReferenceSet",
    "TrunkConfig",
    "build_forward",
    "load_model",
    "model_name",
    "save_run",
    "trunk_preset",
]
