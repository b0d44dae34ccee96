"""Network sizes. ``paper``: the paper's 256x256 forward branch (six fully-connected layers up to
a 256x8x8 bottleneck, five up-sampling stages; about 38 M parameters). ``small``: 64x64 with
widths that train on 2 CPU cores (the highest-resolution convolutions dominate, so they get the
fewest channels). Every width can be overridden."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass


@dataclass(frozen=True)
class TrunkConfig:
    """State vector -> image-sized map: FC layers to ``bottleneck`` x 8 x 8, then one stage per
    doubling (a stride-2 transposed convolution followed by a convolution) up to ``image_size``."""

    image_size: int
    fc: tuple[int, ...]  # hidden widths of the fully-connected layers (the last FC layer gives the bottleneck)
    bottleneck: int  # channels at 8 x 8
    channels: tuple[int, ...]  # output channels of each up-sampling stage, log2(image_size / 8) of them

    def __post_init__(self) -> None:
        stages = math.log2(self.image_size / 8) if self.image_size >= 8 else -1
        if stages != int(stages) or stages < 0:
            raise ValueError(f"image size must be 8 times a power of two, got {self.image_size}")
        if len(self.channels) != int(stages):
            raise ValueError(f"a {self.image_size}px trunk needs {int(stages)} stage widths, got {len(self.channels)}")


PRESETS = {
    "paper": TrunkConfig(256, (256, 512, 1024, 1024, 2048), 256, (128, 64, 32, 16, 16)),
    "small": TrunkConfig(64, (64, 128, 256, 256, 512), 32, (32, 16, 8)),
}


def trunk_preset(name: str, image_size: int | None = None) -> TrunkConfig:
    """The named preset, adapted to ``image_size`` (stages added or removed at the high end)."""
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; choose one of {', '.join(PRESETS)}")
    base = PRESETS[name]
    if image_size is None or image_size == base.image_size:
        return base
    stages = math.log2(image_size / 8) if image_size >= 8 else -1
    if stages != int(stages) or stages < 0:
        raise ValueError(f"image size must be 8 times a power of two, got {image_size}")
    channels = (base.channels + (base.channels[-1],) * 8)[: int(stages)]
    return dataclasses.replace(base, image_size=image_size, channels=channels)
