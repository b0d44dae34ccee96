"""perceptcore: forward and inverse perceptual models of robots (Lambert et al., ICRA 2018).

``perceptcore.load("robot.pcm")`` reads a model file (:mod:`perceptcore.modelfile`);
``perceptcore.Tracker(model)`` tracks joint state through camera frames with it. The C++ core
(``perceptcore._core``) provides trajectory-distinct kNN search, the bilinear flow warp and the
low-rank Kalman update; :mod:`perceptcore.ops` exposes them as torch operators.
"""

from importlib.metadata import version as _version

from .modelfile import PerceptModel, load
from .ops import NeighborIndex, kalman_update, warp, warp_jvp
from .tracker import Estimate, Tracker

__all__ = [
    "Estimate",
    "NeighborIndex",
    "PerceptModel",
    "Tracker",
    "__version__",
    "kalman_update",
    "load",
    "warp",
    "warp_jvp",
]

__version__ = _version("perceptcore")
