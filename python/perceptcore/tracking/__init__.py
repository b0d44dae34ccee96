"""Tracking joint state from images: the inverse model, a forward-model EKF, and both, and the
pixel noise they weigh the image by; :class:`perceptcore.Tracker` runs them from a model file."""

from .filters import (
    ForwardEKF,
    HybridTracker,
    InverseTracker,
    fuse_estimates,
    gaussian_blur,
    linearize,
    lowrank_log_likelihood,
)
from .noise import PixelNoise, fit_pixel_noise, fit_state_noise, image_steps

__all__ = [
    "ForwardEKF",
    "HybridTracker",
    "InverseTracker",
    "PixelNoise",
    "fit_pixel_noise",
    "fit_state_noise",
    "fuse_estimates",
    "gaussian_blur",
    "image_steps",
    "linearize",
    "lowrank_log_likelihood",
]
