"""Pure-torch versions of the core kernels, for tensors on devices other than the CPU.

They follow the C++ core's semantics exactly (same padding rules, NaN for non-finite sample
positions, one neighbour per trajectory) and are built from differentiable torch operations, so
reverse mode, forward mode, vmap and torch.compile work on them without further registration.
"""

from __future__ import annotations

import torch
from torch import Tensor


def warp_bilinear(image: Tensor, flow: Tensor, padding: str) -> Tensor:
    """Bilinear warp, ``image [B, C, H, W]`` by ``flow [B, 2, H, W]`` (pixels, x then y)."""
    B, C, H, W = image.shape
    ys = torch.arange(H, dtype=image.dtype, device=image.device).view(1, H, 1)
    xs = torch.arange(W, dtype=image.dtype, device=image.device).view(1, 1, W)
    sx = xs + flow[:, 0]
    sy = ys + flow[:, 1]
    finite = torch.isfinite(sx) & torch.isfinite(sy)
    sx = torch.where(finite, sx, torch.zeros_like(sx))
    sy = torch.where(finite, sy, torch.zeros_like(sy))
    if padding == "border":
        # As the C++ core and grid_sample: the clamp's gradient is zero on the edge as beyond it
        # (autograd's clamp passes it on the edge).
        sx = torch.where((sx > 0) & (sx < W - 1), sx, sx.detach().clamp(0, W - 1))
        sy = torch.where((sy > 0) & (sy < H - 1), sy, sy.detach().clamp(0, H - 1))
    else:
        sx = sx.clamp(-2, W + 1)
        sy = sy.clamp(-2, H + 1)
    x0 = sx.detach().floor()
    y0 = sy.detach().floor()
    tx = sx - x0
    ty = sy - y0
    x0 = x0.long()
    y0 = y0.long()
    flat = image.reshape(B, C, H * W)
    out = torch.zeros_like(image)
    for dx, dy, weight in (
        (0, 0, (1 - tx) * (1 - ty)),
        (1, 0, tx * (1 - ty)),
        (0, 1, (1 - tx) * ty),
        (1, 1, tx * ty),
    ):
        xi = x0 + dx
        yi = y0 + dy
        inside = (xi >= 0) & (xi < W) & (yi >= 0) & (yi < H)
        offset = (yi.clamp(0, H - 1) * W + xi.clamp(0, W - 1)).view(B, 1, H * W)
        values = flat.gather(2, offset.expand(B, C, H * W)).view(B, C, H, W)
        out = out + values * (weight * inside).unsqueeze(1)
    return torch.where(finite.unsqueeze(1), out, torch.full_like(out, float("nan")))


def knn_distinct(
    states: Tensor,
    trajectory: Tensor,
    queries: Tensor,
    k: int,
    exclude: Tensor | None,
    chunk_elements: int = 1 << 24,
) -> tuple[Tensor, Tensor]:
    """Brute-force trajectory-distinct kNN: ``states [N, n]``, dense ``trajectory [N]`` in
    ``[0, T)``, ``queries [M, n]`` -> ``(indices [M, k], dist2 [M, k])`` (float64 distances)."""
    N, n = states.shape
    M = queries.shape[0]
    T = int(trajectory.max()) + 1
    indices = torch.full((M, k), -1, dtype=torch.int64, device=queries.device)
    dist2 = torch.full((M, k), float("inf"), dtype=torch.float64, device=queries.device)
    step = max(1, chunk_elements // max(1, N * n))
    kk = min(k, T)
    for start in range(0, M, step):
        q = queries[start : start + step].to(torch.float64)
        d = ((q[:, None, :] - states[None, :, :]) ** 2).sum(-1)  # [m, N]
        if exclude is not None:
            d = d.masked_fill(trajectory[None, :] == exclude[start : start + step, None], float("inf"))
        best = torch.full((q.shape[0], T), float("inf"), dtype=d.dtype, device=d.device)
        best = best.scatter_reduce(1, trajectory.expand(q.shape[0], N), d, "amin")
        values, chosen = best.topk(kk, dim=1, largest=False)
        for j in range(kk):
            own = trajectory[None, :] == chosen[:, j : j + 1]
            nearest = torch.where(own, d, torch.full_like(d, float("inf"))).argmin(dim=1)
            ok = torch.isfinite(values[:, j])
            indices[start : start + step, j] = torch.where(ok, nearest, torch.full_like(nearest, -1))
            dist2[start : start + step, j] = values[:, j]
    return indices, dist2


def kalman_update_lowrank(
    mean: Tensor, cov: Tensor, jacobian: Tensor, residual: Tensor, U: Tensor, s: Tensor, sigma2: float
) -> tuple[Tensor, Tensor]:
    """The low-rank-noise EKF update by the same sufficient statistics as the C++ core."""
    d = s / (s + sigma2)
    utj = U.T @ jacobian
    utr = U.T @ residual
    c = ((jacobian.T @ jacobian - utj.T @ (d[:, None] * utj)) / sigma2).double()
    b = ((jacobian.T @ residual - utj.T @ (d * utr)) / sigma2).double()
    p = cov.double()
    system = torch.eye(p.shape[0], dtype=p.dtype, device=p.device) + c @ p
    delta = p @ torch.linalg.solve(system, b)
    updated = p - p @ torch.linalg.solve(system, c @ p)
    updated = 0.5 * (updated + updated.T)
    return (mean.double() + delta).to(mean.dtype), updated.to(cov.dtype)
