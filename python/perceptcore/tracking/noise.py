"""Measurement noise fitted from a model's residuals on held-out frames.

Pixel noise for the forward-model EKF is low-rank plus isotropic, :math:`R = U \\operatorname{diag}(s)
U^\\top + \\sigma^2 I`, the probabilistic-PCA fit of the residuals' second moment: ``U`` holds the
top ``rank`` right singular vectors of the residual matrix, ``sigma2`` the mean variance left in
the other directions, ``s`` what each top direction has above it. The second moment, not the
covariance, because a model's bias is error the filter must allow for too.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor


@dataclass
class PixelNoise:
    """R = U diag(s) U^T + sigma2 I over flattened images of m = 3 H W values."""

    U: Tensor  # [m, r], orthonormal columns
    s: Tensor  # [r], >= 0
    sigma2: float

    @property
    def rank(self) -> int:
        return self.U.shape[1]

    def to(self, dtype: torch.dtype) -> PixelNoise:
        return PixelNoise(self.U.to(dtype), self.s.to(dtype), self.sigma2)


def fit_pixel_noise(residuals: Tensor, rank: int = 16) -> PixelNoise:
    """Fits :class:`PixelNoise` to residuals [N, m] (observed minus predicted images, flattened)."""
    if residuals.dim() != 2 or len(residuals) < 2:
        raise ValueError(f"residuals must be [N >= 2, m], got {list(residuals.shape)}")
    if rank < 0:
        raise ValueError(f"rank must be >= 0, got {rank}")
    E = residuals.double()
    N, m = E.shape
    r = min(rank, N - 1, m - 1)
    _, S, Vh = torch.linalg.svd(E, full_matrices=False)
    eigen = S.pow(2) / N  # the eigenvalues of E^T E / N that are not zero, descending
    sigma2 = float((eigen.sum() - eigen[:r].sum()) / (m - r))
    sigma2 = max(sigma2, 1e-8)
    return PixelNoise(Vh[:r].T.contiguous(), (eigen[:r] - sigma2).clamp_min(0), sigma2)


def fit_state_noise(errors: Tensor) -> Tensor:
    """The n x n second moment of state errors [N, n] (an inverse model's estimate minus truth),
    its measurement noise covariance in the hybrid tracker."""
    if errors.dim() != 2 or len(errors) < 2:
        raise ValueError(f"errors must be [N >= 2, n], got {list(errors.shape)}")
    E = errors.double()
    return E.T @ E / len(E) + 1e-10 * torch.eye(E.shape[1], dtype=E.dtype)
