"""Frames read from a store as they are asked for, for splits and reference sets larger than
the memory they may take (:mod:`perceptcore.training.frames`, :class:`perceptcore.models.ReferenceSet`)."""

from __future__ import annotations

from concurrent.futures import Future, ThreadPoolExecutor

import numpy as np
import torch

from .store import PerceptDataset


def image_bytes(dataset: PerceptDataset) -> int:
    """What a split's images take in memory, uint8."""
    H, W = dataset.image_size
    return len(dataset) * H * W * 3


class StoreFrames:
    """Images of some frames of one or more splits, read from their stores by row: uint8
    [b, H, W, 3] for ``frames[rows]``, ``.shape`` as an in-memory tensor's. :meth:`prefetch`
    starts reading rows on a thread; indexing with the same rows then takes them."""

    def __init__(self, parts: list[tuple[PerceptDataset, torch.Tensor]]) -> None:
        self.parts = parts
        self.starts = np.cumsum([0] + [len(items) for _, items in parts])
        H, W = parts[0][0].image_size
        self.shape = (int(self.starts[-1]), H, W, 3)
        self._reader: ThreadPoolExecutor | None = None  # made at the first prefetch
        self._ahead: tuple[torch.Tensor, Future] | None = None

    def __len__(self) -> int:
        return self.shape[0]

    def locate(self, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Each of ``rows`` as (its part, its item there)."""
        part = np.searchsorted(self.starts, rows, side="right") - 1
        return part, rows - self.starts[part]

    def _read(self, rows: torch.Tensor) -> torch.Tensor:
        rows = torch.as_tensor(rows, dtype=torch.int64).reshape(-1)
        out = torch.empty((len(rows), *self.shape[1:]), dtype=torch.uint8)
        part, local = self.locate(rows.numpy())
        for p, (dataset, items) in enumerate(self.parts):
            mine = np.flatnonzero(part == p)
            if len(mine):
                out[mine] = dataset.images(items[local[mine]])
        return out

    def prefetch(self, rows: torch.Tensor) -> None:
        if self._reader is None:
            self._reader = ThreadPoolExecutor(max_workers=1, thread_name_prefix="perceptcore-frames")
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
