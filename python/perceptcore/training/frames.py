"""A split's frames for training and evaluation: in memory where they fit a budget, else read
from the store as each batch asks for them, the next batch read ahead on a thread while the
current one trains, so that a store several times larger than the memory trains.

The budget is :class:`~perceptcore.models.config.TrainOptions`'s ``frame_memory``, as
:func:`perceptcore.settings.memory_bytes` reads it (``auto``: half the memory the system has
available; or a size such as ``2G``): a split whose images take more is streamed. Either way the batches hold the same images, so training gives the same
weights.
"""

from __future__ import annotations

from concurrent.futures import Future, ThreadPoolExecutor

import numpy as np
import torch

from ..data import PerceptDataset
from ..data import open as open_dataset


class StoreFrames:
    """Images of some frames of one or more splits, read from their stores by row: uint8
    [b, H, W, 3] for ``frames[rows]``, ``.shape`` as an in-memory tensor's. :meth:`prefetch`
    starts reading rows on a thread; indexing with the same rows then takes them."""

    def __init__(self, parts: list[tuple[PerceptDataset, torch.Tensor]]) -> None:
        self.parts = parts
        self.starts = np.cumsum([0] + [len(items) for _, items in parts])
        H, W = parts[0][0].image_size
        self.shape = (int(self.starts[-1]), H, W, 3)
        self._reader = ThreadPoolExecutor(max_workers=1, thread_name_prefix="perceptcore-frames")
        self._ahead: tuple[torch.Tensor, Future] | None = None

    def __len__(self) -> int:
        return self.shape[0]

    def _read(self, rows: torch.Tensor) -> torch.Tensor:
        rows = torch.as_tensor(rows, dtype=torch.int64).reshape(-1)
        out = torch.empty((len(rows), *self.shape[1:]), dtype=torch.uint8)
        part = np.searchsorted(self.starts, rows.numpy(), side="right") - 1
        for p, (dataset, items) in enumerate(self.parts):
            mine = np.flatnonzero(part == p)
            if len(mine):
                out[mine] = dataset.images(items[rows[mine] - int(self.starts[p])])
        return out

    def prefetch(self, rows: torch.Tensor) -> None:
        self._ahead = (rows, self._reader.submit(self._read, rows))

    def __getitem__(self, rows) -> torch.Tensor:
        if self._ahead is not None and torch.equal(self._ahead[0], torch.as_tensor(rows)):
            future = self._ahead[1]
            self._ahead = None
            return future.result()
        return self._read(rows)

    def split(self, size: int):
        """The images in runs of ``size`` rows, as a tensor's ``split``."""
        for start in range(0, len(self), size):
            yield self._read(torch.arange(start, min(start + size, len(self))))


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
        self.streamed = memory is not None and len(keep) * H * W * 3 > memory
        # Only the kept frames' images are read.
        self.images = StoreFrames(chosen) if self.streamed else torch.cat([ds.images(i) for ds, i in chosen])

    def __len__(self) -> int:
        return len(self.states)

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
