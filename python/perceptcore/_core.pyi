"""perceptcore's C++ core (pybind11). Arrays are C-contiguous and of the exact dtype; outputs are
allocated by the caller and written in place. Use perceptcore.ops, not this module, directly."""

import numpy as np
import numpy.typing as npt

class NeighborIndex:
    def __init__(self, states: npt.NDArray[np.float64], trajectory: npt.NDArray[np.int64], search: int = 0) -> None: ...
    @property
    def searches_by_trajectories(self) -> bool: ...
    @property
    def size(self) -> int: ...
    @property
    def dim(self) -> int: ...
    @property
    def num_trajectories(self) -> int: ...
    def knn_distinct(
        self,
        queries: npt.NDArray[np.float64],
        k: int,
        exclude: npt.NDArray[np.int64] | None,
        indices: npt.NDArray[np.int64],
        dist2: npt.NDArray[np.float64],
        num_threads: int,
    ) -> None: ...

def warp_bilinear(image: np.ndarray, flow: np.ndarray, out: np.ndarray, padding: int, num_threads: int) -> None: ...
def warp_bilinear_backward(
    grad_out: np.ndarray,
    image: np.ndarray,
    flow: np.ndarray,
    grad_image: np.ndarray,
    grad_flow: np.ndarray,
    padding: int,
    num_threads: int,
) -> None: ...
def warp_bilinear_jvp(
    image: np.ndarray,
    flow: np.ndarray,
    image_tangent: np.ndarray | None,
    flow_tangent: np.ndarray | None,
    out: np.ndarray,
    padding: int,
    num_threads: int,
) -> None: ...
def warp_kernel() -> str: ...
def kalman_update_lowrank(
    mean: np.ndarray,
    cov: np.ndarray,
    jacobian: np.ndarray,
    residual: np.ndarray,
    U: np.ndarray,
    s: np.ndarray,
    sigma2: float,
    mean_out: np.ndarray,
    cov_out: np.ndarray,
    num_threads: int,
) -> None: ...
