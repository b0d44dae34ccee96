"""Network sizes. ``paper``: the paper's 256x256 forward branch (six fully-connected layers up to
a 256x8x8 bottleneck, five up-sampling stages; about 38 M parameters). ``small``: 64x64 with
widths that train on 2 CPU cores (the highest-resolution convolutions dominate, so they get the
fewest channels). Every width can be overridden."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from ..settings import ImageSize, as_image_size, size_text

MIN_START = 6  # the trunk's first map has a shorter side of at least this many cells...
MAX_START = 24  # ...and a longer side of at most this many


def start_grid(size: ImageSize) -> tuple[int, int, int]:
    """(stages, h, w): the trunk's first map is h x w and each of ``stages`` doublings follows,
    the most doublings that divide both sides and leave a map of at least ``MIN_START`` cells a
    side (8 x 8 for every square of 8 times a power of two; 8 x 6 for 64x48; 20 x 15 for 80x60)."""
    H, W = size
    stages = 0
    while H % 2 ** (stages + 1) == 0 and W % 2 ** (stages + 1) == 0 and min(H, W) // 2 ** (stages + 1) >= MIN_START:
        stages += 1
    h, w = H // 2**stages, W // 2**stages
    if max(h, w) > MAX_START:
        raise ValueError(
            f"a {size_text(size)} image starts the trunk at {w}x{h} cells, more than {MAX_START} a side: "
            "choose sides with a larger power of two in common (64, 64x48, 96x72, 128x96 ...)"
        )
    return stages, h, w


@dataclass(frozen=True)
class TrunkConfig:
    """State vector -> image-sized map: FC layers to ``bottleneck`` x h x w (:func:`start_grid`),
    then one stage per doubling (a stride-2 transposed convolution followed by a convolution) up
    to ``image_size`` (height, width; an int is a square, as older files hold it)."""

    image_size: int | ImageSize
    fc: tuple[int, ...]  # hidden widths of the fully-connected layers (the last FC layer gives the bottleneck)
    bottleneck: int  # channels of the first map
    channels: tuple[int, ...]  # output channels of each up-sampling stage, one per doubling

    def __post_init__(self) -> None:
        object.__setattr__(self, "image_size", as_image_size(self.image_size))
        stages = start_grid(self.image_size)[0]
        if len(self.channels) != stages:
            raise ValueError(
                f"a {size_text(self.image_size)} trunk needs {stages} stage widths, got {len(self.channels)}"
            )


PRESETS = {
    "paper": TrunkConfig(256, (256, 512, 1024, 1024, 2048), 256, (128, 64, 32, 16, 16)),
    "small": TrunkConfig(64, (64, 128, 256, 256, 512), 32, (32, 16, 8)),
}


def trunk_preset(name: str, image_size: int | ImageSize | None = None) -> TrunkConfig:
    """The named preset, adapted to ``image_size`` (stages added or removed at the high end)."""
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; choose one of {', '.join(PRESETS)}")
    base = PRESETS[name]
    if image_size is None:
        return base
    size = as_image_size(image_size)
    stages = start_grid(size)[0]
    channels = (base.channels + (base.channels[-1],) * 8)[:stages]
    return dataclasses.replace(base, image_size=size, channels=channels)
