"""Measurement noise fitted from a model's residuals on held-out frames.

Pixel noise for the forward-model EKF is low-rank plus isotropic, :math:`R = U \\operatorname{diag}(s)
U^\\top + \\sigma^2 I`, the probabilistic-PCA fit of the residuals' second moment: ``U`` holds the
top ``rank`` right singular vectors of the residual matrix, ``sigma2`` the mean variance left in
the other directions, ``s`` what each top direction has above it. The second moment, not the
covariance, because a model's bias is error the filter must allow for too.

Residuals of neighbouring pixels are far more alike than a rank-r fit can say, so such an R
counts one edge's error many times over and the filter trusts images too much. :func:`image_steps`
measures that on held-out frames at their true states: were R right, the image-only Gauss-Newton
step δ from the truth would have E[δᵀ Jᵀ R⁻¹ J δ] = n; the mean over frames, divided by n, is the
factor R is short by (:meth:`PixelNoise.scaled`).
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

    def scaled(self, alpha: float) -> PixelNoise:
        """alpha R."""
        if not alpha > 0:
            raise ValueError(f"a noise scale must be > 0, got {alpha}")
        return PixelNoise(self.U, self.s * alpha, self.sigma2 * alpha)

    def solve(self, v: Tensor) -> Tensor:
        """R^-1 v for v [m] or [m, k], by Woodbury: (v - U diag(s / (s + sigma2)) U^T v) / sigma2."""
        c = (self.s / (self.s + self.sigma2)).to(v.dtype)
        Utv = self.U.T @ v
        return (v - self.U @ (c.unsqueeze(-1) * Utv if v.dim() == 2 else c * Utv)) / self.sigma2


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


def image_steps(jacobians, residuals, noise: PixelNoise) -> tuple[Tensor, Tensor]:
    """For frames at their true states, Jacobians J [m, n] and residuals r [m] (observed minus
    predicted image), the image-only Gauss-Newton steps δ = F⁻¹ Jᵀ R⁻¹ r [N, n], F = Jᵀ R⁻¹ J,
    and their sizes δᵀ F δ [N]. δ is where one image alone would move an estimate that starts at
    the truth; its root mean square per joint is the floor a filter on this model sits on."""
    noise = noise.to(torch.float64)
    steps, sizes = [], []
    for J, r in zip(jacobians, residuals, strict=True):
        J, r = J.double(), r.double().flatten()
        RiJ = noise.solve(J)
        F, b = J.T @ RiJ, RiJ.T @ r
        step = torch.linalg.pinv(F, hermitian=True) @ b  # pinv: a joint the image does not see gets no step
        steps.append(step)
        sizes.append(b @ step)
    if not steps:
        raise ValueError("image_steps needs at least one frame")
    return torch.stack(steps), torch.stack(sizes)


def fit_state_noise(errors: Tensor) -> Tensor:
    """The n x n second moment of state errors [N, n] (an inverse model's estimate minus truth),
    its measurement noise covariance in the hybrid tracker."""
    if errors.dim() != 2 or len(errors) < 2:
        raise ValueError(f"errors must be [N >= 2, n], got {list(errors.shape)}")
    E = errors.double()
    return E.T @ E / len(E) + 1e-10 * torch.eye(E.shape[1], dtype=E.dtype)
