"""Training augmentation for the inverse model: synthetic distractors pasted onto image batches.

Footage of a real robot has hands, tools and boxes in front of it; an inverse CNN that never saw
one reads them as links. ``distractors`` paints, on a share of each batch's images, one to a few
random shapes — rotated boxes, ellipses and hands (a palm and four fingers) — in random colours
with a striped or plain texture and anti-aliased edges, anywhere in the image. It needs nothing
but the images, so it serves any robot and any store (a simulated one can also be rendered with
``data generate --distractors``). The shapes are drawn on the device, a few per image, as signed
distances over the pixel grid.
"""

from __future__ import annotations

import math

import torch

AUGMENTATIONS = ("distractors",)

SHAPES = 3  # 0 box, 1 ellipse, 2 hand


class DistractorPaster:
    """Pastes distractors onto float image batches [B, 3, H, W] in [0, 1].

    Each image gets, with ``probability``, between one and ``max_count`` shapes whose half-size
    is ``sizes`` (a fraction of the image side, drawn uniformly); the shapes' parameters come from
    ``generator`` (a seeded CPU generator, so a run's augmentation is reproducible)."""

    def __init__(
        self,
        generator: torch.Generator,
        *,
        probability: float = 0.5,
        max_count: int = 3,
        sizes: tuple[float, float] = (0.06, 0.25),
    ) -> None:
        if not 0 <= probability <= 1:
            raise ValueError(f"probability must be in [0, 1], got {probability}")
        if max_count < 1:
            raise ValueError(f"max_count must be >= 1, got {max_count}")
        if not 0 < sizes[0] <= sizes[1]:
            raise ValueError(f"sizes must be 0 < low <= high, got {sizes}")
        self.generator, self.probability, self.max_count, self.sizes = generator, probability, max_count, sizes

    def _uniform(self, shape: tuple[int, ...], low: float = 0.0, high: float = 1.0) -> torch.Tensor:
        return low + (high - low) * torch.rand(shape, generator=self.generator)

    def __call__(self, images: torch.Tensor) -> torch.Tensor:
        """A copy of ``images`` with the distractors drawn; ``images`` itself is not changed."""
        if images.dim() != 4 or images.shape[1] != 3:
            raise ValueError(f"images must be [B, 3, H, W], got {list(images.shape)}")
        B, _, H, W = images.shape
        K, side = self.max_count, float(min(H, W))
        count = torch.randint(1, K + 1, (B,), generator=self.generator)
        count[self._uniform((B,)) >= self.probability] = 0
        present = torch.arange(K)[None] < count[:, None]  # [B, K]
        params = {
            "kind": torch.randint(0, SHAPES, (B, K), generator=self.generator),
            "cx": self._uniform((B, K), 0, W),
            "cy": self._uniform((B, K), 0, H),
            "angle": self._uniform((B, K), 0, 2 * math.pi),
            "half": self._uniform((B, K), *self.sizes) * side,
            "aspect": self._uniform((B, K), 0.3, 1.0),
            "colours": self._uniform((B, K, 2, 3)),
            "stripes": self._uniform((B, K)) < 0.5,
            "frequency": self._uniform((B, K), 0.3, 1.5),
            "stripe_angle": self._uniform((B, K), 0, math.pi),
        }
        p = {key: value.to(images.device) for key, value in params.items()}
        present = present.to(images.device)
        ys = torch.arange(H, device=images.device, dtype=images.dtype)[:, None] + 0.5
        xs = torch.arange(W, device=images.device, dtype=images.dtype)[None, :] + 0.5
        dx = xs[None, None] - p["cx"][..., None, None]  # [B, K, H, W]
        dy = ys[None, None] - p["cy"][..., None, None]
        cos, sin = p["angle"].cos()[..., None, None], p["angle"].sin()[..., None, None]
        u, v = dx * cos + dy * sin, -dx * sin + dy * cos
        a = p["half"][..., None, None]
        b = a * p["aspect"][..., None, None]
        distance = torch.where(
            p["kind"][..., None, None] == 0,
            _box(u, v, a, b),
            torch.where(p["kind"][..., None, None] == 1, _ellipse(u, v, a, b), _hand(u, v, a)),
        )
        alpha = (0.5 - distance).clamp(0, 1) * present[..., None, None]  # a pixel-wide soft edge
        across = u * p["stripe_angle"].cos()[..., None, None] + v * p["stripe_angle"].sin()[..., None, None]
        stripes = p["stripes"][..., None, None]  # plain shapes keep their first colour
        texture = (0.5 + 0.5 * torch.sin(p["frequency"][..., None, None] * across)) * stripes
        first, second = p["colours"][:, :, 0, :, None, None], p["colours"][:, :, 1, :, None, None]
        colour = first + (second - first) * texture[:, :, None]  # [B, K, 3, H, W]
        out = images.clone()
        for k in range(K):  # later shapes in front of earlier ones
            weight = alpha[:, k, None]
            out = out * (1 - weight) + colour[:, k] * weight
        return out


def _box(u: torch.Tensor, v: torch.Tensor, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Signed distance (px, negative inside) to a box of half-sizes a x b."""
    qx, qy = u.abs() - a, v.abs() - b
    outside = torch.sqrt(qx.clamp(min=0) ** 2 + qy.clamp(min=0) ** 2)
    return outside + torch.minimum(torch.maximum(qx, qy), torch.zeros_like(qx))


def _ellipse(u: torch.Tensor, v: torch.Tensor, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Approximate signed distance to an ellipse of half-axes a, b (exact on its axes)."""
    radius = torch.sqrt((u / a) ** 2 + (v / b) ** 2)
    return (radius - 1) * torch.minimum(a, b)


def _hand(u: torch.Tensor, v: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
    """Signed distance to a hand of size a: a palm (an ellipse a x 0.8a) and four fingers
    (capsules 0.28a thick, 0.8a to 1.1a long) above it."""
    distance = _ellipse(u, v, 0.8 * a, a)
    for i, length in enumerate((0.85, 1.1, 1.0, 0.8)):
        centre = (-0.6 + 0.4 * i) * a
        top, bottom = -(0.6 + length) * a, -0.6 * a
        along = torch.minimum(torch.maximum(v, top), bottom)
        finger = torch.sqrt((u - centre) ** 2 + (v - along) ** 2) - 0.14 * a
        distance = torch.minimum(distance, finger)
    return distance
