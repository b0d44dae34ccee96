"""Forward perceptual models (state -> image): k-NN-FLOW and its baselines; the inverse model
(image -> state); run folders."""

from .checkpoint import FORWARD_MODELS, build_forward, build_inverse, load_model, model_name, save_run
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
    "InverseCNN",
    "InverseConfig",
    "KNNFlow",
    "NearestNeighbor",
    "ReferenceSet",
    "TrunkConfig",
    "build_forward",
    "build_inverse",
    "inverse_preset",
    "load_model",
    "model_name",
    "save_run",
    "trunk_preset",
]
