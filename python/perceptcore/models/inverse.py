"""The inverse perceptual model: camera image -> joint state.

:class:`InverseCNN` follows the paper's modified VGG CNN-S: five convolutional layers, then four
fully-connected layers with dropout, trained with an L2 loss on the joints. Batch norm after each
convolution replaces CNN-S's local response normalisation (it trains faster and better on CPU);
the network regresses joints normalised by the training set's mean and spread, so that every
joint weighs the same in the loss, and :meth:`InverseCNN.predict` returns radians.

Two heads read the convolutions. ``flatten`` (the paper's) feeds every activation of the last
convolution to the FC layers. ``keypoints`` makes the last convolution plain (no batch norm or
ReLU), takes a softmax over each of its maps and feeds the FC layers the expected image position
of each map (a spatial soft-argmax, as in Levine et al.'s visuomotor policies): two numbers per
map that move smoothly with the link a map locks onto. The small preset uses it, without
dropout (docs/design.md gives the measured reasons).

With ``variance`` a second head estimates the log-variance of each joint's error on this image
(:meth:`InverseCNN.predict_with_variance`), which grows where something in front of the robot
hides what the estimate rests on. It reads the last convolution's features detached, with each
keypoint map's sharpness (:func:`keypoint_sharpness`), so the estimate trains as it does without it.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor, nn

from ..settings import ImageSize, as_image_size, size_text
from .forward import StateNormalizer, float32_region


@dataclass(frozen=True)
class InverseConfig:
    """Five convolutions (out channels, kernel, stride, max-pool after: 1 for none), then the
    hidden widths of the fully-connected layers (the fourth FC layer emits the joints); ``head``
    says how the FC layers read the last convolution and ``variance`` whether the CNN also
    estimates each joint's error variance (see the module's docstring)."""

    image_size: int | ImageSize  # (height, width); an int is a square, as older files hold it
    convs: tuple[tuple[int, int, int, int], ...]
    fc: tuple[int, ...]
    dropout: float = 0.5
    head: str = "flatten"
    variance: bool = False

    def __post_init__(self) -> None:
        object.__setattr__(self, "image_size", as_image_size(self.image_size))
        if len(self.convs) != 5 or len(self.fc) != 3:
            raise ValueError(
                f"an inverse CNN has 5 convolutions and 3 hidden FC layers, got {len(self.convs)} and {len(self.fc)}"
            )
        if not 0 <= self.dropout < 1:
            raise ValueError(f"dropout must be in [0, 1), got {self.dropout}")
        if self.head not in HEADS:
            raise ValueError(f"unknown inverse head {self.head!r}; choose one of {', '.join(HEADS)}")


HEADS = ("flatten", "keypoints")
LOG_VARIANCE_RANGE = (-16.0, 8.0)  # the predicted log-variance (normalised joints) is clamped to this


INVERSE_PRESETS = {
    # VGG CNN-S at 256x256: 96@7x7/2 pool 3, 256@5x5 pool 2, 512@3x3 x3 pool 3; FC 4096, 4096, 1024.
    "paper": InverseConfig(
        256, ((96, 7, 2, 3), (256, 5, 1, 2), (512, 3, 1, 1), (512, 3, 1, 1), (512, 3, 1, 3)), (4096, 4096, 1024)
    ),
    # 64x64 on 2 CPU cores: the same shape, narrower; 64 keypoint maps at 16x16; no dropout.
    "small": InverseConfig(
        64,
        ((32, 5, 2, 1), (64, 3, 1, 2), (128, 3, 1, 1), (128, 3, 1, 1), (64, 3, 1, 1)),
        (512, 256, 128),
        dropout=0.0,
        head="keypoints",
    ),
}


def inverse_preset(name: str, image_size: int | ImageSize | None = None) -> InverseConfig:
    """The named preset for ``image_size`` (the layers are the same at any size: the first FC
    layer takes whatever the convolutions leave)."""
    if name not in INVERSE_PRESETS:
        raise ValueError(f"unknown preset {name!r}; choose one of {', '.join(INVERSE_PRESETS)}")
    base = INVERSE_PRESETS[name]
    return base if image_size is None else dataclasses.replace(base, image_size=as_image_size(image_size))


class InverseCNN(nn.Module):
    """Image [B, 3, H, W] in [0, 1] -> joint state [B, n] in radians."""

    kind = "inverse"

    def __init__(self, dof: int, config: InverseConfig) -> None:
        super().__init__()
        self.dof, self.config, self.image_size = dof, config, config.image_size
        self.normalizer = StateNormalizer(dof)
        layers: list[nn.Module] = []
        channels, (h, w) = 3, config.image_size
        keypoints = config.head == "keypoints"
        for i, (out, kernel, stride, pool) in enumerate(config.convs):
            if keypoints and i == len(config.convs) - 1:  # the keypoint logits: a plain convolution
                layers.append(nn.Conv2d(channels, out, kernel, stride=stride, padding=kernel // 2))
            else:
                layers += [
                    nn.Conv2d(channels, out, kernel, stride=stride, padding=kernel // 2, bias=False),
                    nn.BatchNorm2d(out),
                    nn.ReLU(inplace=True),
                ]
            h, w = ((side + 2 * (kernel // 2) - kernel) // stride + 1 for side in (h, w))
            if pool > 1:
                layers.append(nn.MaxPool2d(pool))
                h, w = h // pool, w // pool
            channels = out
        if min(h, w) < 1:
            raise ValueError(f"a {size_text(config.image_size)} image is too small for these convolutions")
        self.features = nn.Sequential(*layers)
        fc: list[nn.Module] = []
        width = 2 * channels if keypoints else channels * h * w
        for hidden in config.fc:
            fc += [nn.Linear(width, hidden), nn.ReLU(inplace=True), nn.Dropout(config.dropout)]
            width = hidden
        fc.append(nn.Linear(width, dof))
        self.head = nn.Sequential(*fc)
        if config.variance:
            inputs = 3 * channels if keypoints else channels * h * w
            hidden = config.fc[-1]
            with torch.random.fork_rng(devices=[]):  # the random draws after it stay as without it
                self.variance_head = nn.Sequential(
                    nn.Linear(inputs, hidden), nn.ReLU(inplace=True), nn.Linear(hidden, dof)
                )

    def forward(self, image: Tensor, log_variance: bool = False) -> Tensor | tuple[Tensor, Tensor | None]:
        """Joint states [B, n] in radians; with ``log_variance``, also the log-variance [B, n] of
        each joint's error in normalised units (None for a CNN without ``variance``)."""
        maps = self.features(image * 2 - 1)
        # The head stays float32 under a bfloat16 autocast: bfloat16's 8-bit mantissa would round
        # the keypoint positions and the joints (about 0.4 degrees a step) coarser than the errors.
        with float32_region(maps):
            maps = maps.to(image.dtype)
            keypoints = self.config.head == "keypoints"
            features = spatial_soft_argmax(maps) if keypoints else maps.flatten(1)
            mean = self.normalizer.mean + self.normalizer.scale * self.head(features)
            if not log_variance:
                return mean
            if not self.config.variance:
                return mean, None
            seen = torch.cat([features, keypoint_sharpness(maps)], 1) if keypoints else features
            return mean, self.variance_head(seen.detach()).clamp(*LOG_VARIANCE_RANGE)

    def variance(self, log_variance: Tensor) -> Tensor:
        """Radians² [B, n] from :meth:`forward`'s normalised log-variance."""
        return log_variance.exp() * self.normalizer.scale**2

    @torch.no_grad()
    def predict(self, images: Tensor | np.ndarray, batch_size: int = 128) -> Tensor:
        """Joint states [T, n] (radians) for images [T, 3, H, W] in [0, 1] or uint8 [T, H, W, 3]."""
        return self._predict(images, batch_size)[0]

    @torch.no_grad()
    def predict_with_variance(self, images: Tensor | np.ndarray, batch_size: int = 128) -> tuple[Tensor, Tensor]:
        """Joint states [T, n] (radians) and the CNN's estimate of each one's error variance [T, n]
        (radians²), for a CNN built with ``variance``."""
        if not self.config.variance:
            raise ValueError("this inverse CNN does not estimate its error variance (train it with --uncertainty)")
        return self._predict(images, batch_size)

    def _predict(self, images: Tensor | np.ndarray, batch_size: int) -> tuple[Tensor, Tensor | None]:
        images = torch.as_tensor(images)
        if images.dtype == torch.uint8:
            if images.dim() != 4 or images.shape[-1] != 3:
                raise ValueError(f"uint8 images must have shape [T, H, W, 3], got {list(images.shape)}")
            images = images.permute(0, 3, 1, 2).float().div(255)
        H, W = self.image_size
        if images.dim() != 4 or tuple(images.shape[1:]) != (3, H, W):
            raise ValueError(
                f"images must have shape [T, 3, {H}, {W}] for this {size_text(self.image_size)} model, "
                f"got {list(images.shape)}"
            )
        if not bool(torch.isfinite(images).all()):
            raise ValueError("images contain NaN or infinite values")
        was_training = self.training
        if was_training:  # train() and eval() walk every module: a tracker's per-frame call skips them
            self.eval()
        device = self.normalizer.mean.device
        means, variances = [torch.empty(0, self.dof)], [torch.empty(0, self.dof)]
        try:
            for chunk in images.split(batch_size):
                mean, log_variance = self(chunk.to(device).float(), log_variance=True)
                means.append(mean.cpu())
                if log_variance is not None:
                    variances.append(self.variance(log_variance).cpu())
        finally:
            if was_training:
                self.train()
        return torch.cat(means), torch.cat(variances) if self.config.variance else None


def keypoint_sharpness(maps: Tensor) -> Tensor:
    """[B, K, h, w] -> [B, K]: the log of each map's largest softmax weight times h w, 0 for a
    flat map and log(h w) for a single peak."""
    B, K, h, w = maps.shape
    return torch.log_softmax(maps.flatten(2), dim=-1).amax(-1) + math.log(h * w)


def spatial_soft_argmax(maps: Tensor) -> Tensor:
    """[B, K, h, w] -> [B, 2K]: each map's softmax-weighted mean (x, y) position, in [-1, 1]."""
    B, K, h, w = maps.shape
    weights = torch.softmax(maps.flatten(2), dim=-1).view(B, K, h, w)
    xs = torch.linspace(-1, 1, w, device=maps.device, dtype=maps.dtype)
    ys = torch.linspace(-1, 1, h, device=maps.device, dtype=maps.dtype)
    return torch.cat([(weights.sum(2) * xs).sum(-1), (weights.sum(3) * ys).sum(-1)], dim=1)
