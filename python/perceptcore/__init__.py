"""perceptcore: forward and inverse perceptual models of robots (Lambert et al., ICRA 2018).

The C++ core (``perceptcore._core``) provides trajectory-distinct kNN search, the bilinear flow
warp and the low-rank Kalman update; :mod:`perceptcore.ops` exposes them as torch operators.
"""

from importlib.metadata import version as _version

from .ops import NeighborIndex, kalman_update, warp, warp_jvp

__all__ = ["NeighborIndex", "__version__", "kalman_update", "warp", "warp_jvp"]

__version__ = _version("perceptcore")
