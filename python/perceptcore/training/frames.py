"""A split's frames for training and evaluation: in memory where they fit a budget, else read
from the store as each batch asks for them, the next batch read ahead on a thread while the
current one trains, so that a store several times larger than the memory trains.

The budget is :class:`~perceptcore.models.config.TrainOptions`'s ``frame_memory``, as
:func:`perceptcore.settings.memory_bytes` reads it (``auto``: half the memory the system has
available; or a size such as ``2G``): a split whose images take more is streamed. Either way
the batches hold the same images, so training gives the same weights.
"""

from __future__ import annotations

import torch

from ..data import open as open_dataset
from ..data.paging import StoreFrames


class Split:
    """One or more splits' frames: states [N, n] and trajectory [N] in memory, images uint8
    [N, H, W, 3] in memory where they take at most ``memory`` bytes (None: always), else a
    :class:`StoreFrames`. ``name`` may join splits with commas (``train,reference``); ``limit``
    takes evenly spaced frames; the images are ``camera``'s (default: the store's first)."""

    def __init__(
        self, path, name: str, limit: int | None = None, camera: str | None = None, memory: int | None = None
    ) -> None:
        parts = [open_dataset(path, split=part.strip(), camera=camera) for part in name.split(",")]
        total = sum(len(ds) for ds in parts)
        if total == 0:
            raise ValueError(f"split {name!r} of {str(path)!r} is empty")
        keep = torch.arange(total)
        if limit is not None and total > limit:
            keep = torch.linspace(0, total - 1, limit).round().long()
        chosen, start = [], 0
        for ds in parts:
            chosen.append((ds, keep[(keep >= start) & (keep < start + len(ds))] - start))
            start += len(ds)
        self.dataset = parts[0]
        self.states = torch.cat([ds.states[items].float() for ds, items in chosen])
        self.trajectory = torch.cat([ds.trajectory[items] for ds, items in chosen])
        H, W = parts[0].image_size
        streamed = memory is not None and len(keep) * H * W * 3 > memory
        # Only the kept frames' images are read.
        self.images = StoreFrames(chosen) if streamed else torch.cat([ds.images(i) for ds, i in chosen])

    def __len__(self) -> int:
        return len(self.states)

    @property
    def streamed(self) -> bool:
        """Whether the images are read from the store rather than held."""
        return isinstance(self.images, StoreFrames)

    def prefetch(self, rows: torch.Tensor) -> None:
        """Starts reading the images of ``rows`` (the next batch) where they are streamed."""
        if self.streamed:
            self.images.prefetch(rows)

    def targets(self, rows: torch.Tensor, device: torch.device) -> torch.Tensor:
        """Images of ``rows`` as float [b, 3, H, W] in [0, 1] on ``device``."""
        return self.images[rows].to(device).permute(0, 3, 1, 2).float().div_(255)

    def mean_image(self) -> torch.Tensor:
        """The per-pixel mean of the split's images, float [3, H, W] in [0, 1]."""
        total = torch.zeros(self.images.shape[1:], dtype=torch.float64)
        for chunk in self.images.split(1024):
            total += chunk.sum(0, dtype=torch.float64)
        return (total / (255 * len(self))).permute(2, 0, 1).float()
