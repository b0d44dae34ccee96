"""Tracking joint state from images: the inverse model, a forward-model EKF, and both; the
streaming :class:`Tracker` runs them from a model file."""

from .filters import ForwardEKF, HybridTracker, InverseTracker, gaussian_blur, linearize, lowrank_log_likelihood
from .noise import PixelNoise, fit_pixel_noise, fit_state_noise, image_steps
from .tracker import METHODS, Estimate, Tracker

__all__ = [
    "METHODS",
    "Estimate",
    "ForwardEKF",
    "HybridTracker",
    "InverseTracker",
    "PixelNoise",
    "Tracker",
    "fit_pixel_noise",
    "fit_state_noise",
    "gaussian_blur",
    "image_steps",
    "linearize",
    "lowrank_log_likelihood",
]
