"""Frames read from a store (or a model file) as they are asked for, for splits and reference
sets larger than the memory they may take (:mod:`perceptcore.training.frames`,
:class:`perceptcore.models.ReferenceSet`, :func:`perceptcore.load`)."""

from __future__ import annotations

import os
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path

import h5py
import numpy as np
import torch

from .store import PerceptDataset, read_rows


def image_bytes(dataset: PerceptDataset) -> int:
    """What a split's images take in memory, uint8."""
    H, W = dataset.image_size
    return len(dataset) * H * W * 3


def frames_of(dataset: PerceptDataset, memory: int | None) -> torch.Tensor | StoreFrames:
    """A split's images: uint8 [N, H, W, 3] in memory where they take at most ``memory`` bytes
    (None: always), else a :class:`StoreFrames` reading them from the store."""
    if memory is not None and image_bytes(dataset) > memory:
        return StoreFrames([(dataset, torch.arange(len(dataset)))])
    return dataset.images(range(len(dataset)))


class FileImages:
    """The frames of one dataset of an HDF5 file (uint8 [N, H, W, 3], one a chunk), read by
    row: a model file's reference images where they are paged. Each process that reads opens
    the file itself."""

    def __init__(self, path: str | os.PathLike, name: str) -> None:
        self.path, self.name = Path(path), name
        with h5py.File(self.path, "r") as f:
            shape = f[name].shape
        self.image_size = (int(shape[1]), int(shape[2]))
        self._count = int(shape[0])
        self._file: h5py.File | None = None
        self._pid: int | None = None

    def __len__(self) -> int:
        return self._count

    def images(self, rows) -> torch.Tensor:
        if self._file is None or self._pid != os.getpid():
            self._file, self._pid = h5py.File(self.path, "r"), os.getpid()
        return read_rows(self._file[self.name], np.asarray(rows, np.int64))

    def __getstate__(self) -> dict:
        return {**self.__dict__, "_file": None, "_pid": None}


class StoreFrames:
    """Images of some frames of one or more splits (or :class:`FileImages`), read from their
    files by row: uint8 [b, H, W, 3] for ``frames[rows]`` ([H, W, 3] for one int), ``.shape`` as
    an in-memory tensor's. :meth:`prefetch` starts reading rows on a thread; indexing with the
    same rows then takes them."""

    def __init__(self, parts: list[tuple[PerceptDataset | FileImages, torch.Tensor]]) -> None:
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
        if len(rows) and not (0 <= int(rows.min()) and int(rows.max()) < len(self)):
            raise IndexError(f"rows {int(rows.min())} to {int(rows.max())} are not all within the {len(self)} frames")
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
        if isinstance(rows, int | np.integer):
            return self._read(torch.tensor([rows]))[0]
        if self._ahead is not None and torch.equal(self._ahead[0], torch.as_tensor(rows)):
            future = self._ahead[1]
            self._ahead = None
            return future.result()
        return self._read(rows)

    def __getstate__(self) -> dict:
        return {**self.__dict__, "_reader": None, "_ahead": None}

    def split(self, size: int):
        """The images in runs of ``size`` rows, as a tensor's ``split``."""
        for start in range(0, len(self), size):
            yield self._read(torch.arange(start, min(start + size, len(self))))
