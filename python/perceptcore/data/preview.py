"""A contact sheet of a store's frames, to look at what a dataset holds."""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from .._io import write_png
from ..settings import check_at_least, setting
from .store import PerceptDataset

# Mask colours (RGB) blended over the image: robot red, occluder blue.
_MASK_COLOURS = {1: (230, 40, 40), 2: (40, 90, 230)}


def contact_sheet(dataset: PerceptDataset, count: int = 16, columns: int = 4) -> np.ndarray:
    """RGB uint8 grid of ``count`` frames spread evenly over the dataset; with masks, each frame
    is shown beside a copy with the robot tinted red and occluders blue."""
    if len(dataset) == 0:
        raise ValueError(f"{dataset!r} has no frames to show")
    items = np.unique(np.linspace(0, len(dataset) - 1, min(count, len(dataset))).round().astype(np.int64))
    images = dataset.images(items).numpy()
    tiles = []
    for item, image in zip(items, images):
        if dataset.has_masks:
            mask = dataset[int(item)]["mask"].numpy()
            tinted = image.astype(np.float32)
            for value, colour in _MASK_COLOURS.items():
                tinted[mask == value] = 0.4 * tinted[mask == value] + 0.6 * np.array(colour, np.float32)
            image = np.concatenate([image, tinted.astype(np.uint8)], axis=1)
        tiles.append(np.pad(image, ((1, 1), (1, 1), (0, 0)), constant_values=255))
    while len(tiles) % columns:
        tiles.append(np.full_like(tiles[0], 255))
    rows = [np.concatenate(tiles[i : i + columns], axis=1) for i in range(0, len(tiles), columns)]
    return np.concatenate(rows, axis=0)


@dataclass(frozen=True)
class PreviewSettings:
    """Which frames ``perceptcore data preview`` shows."""

    split: str | None = setting(None, "a split's frames (default: all)")
    count: int = setting(16, "frames shown, evenly spread")

    def __post_init__(self) -> None:
        check_at_least(self, 1, "count")


def preview(
    path: str | os.PathLike,
    out: str | os.PathLike,
    settings: PreviewSettings | None = None,
    *,
    scale: int | None = None,
    **fields,
) -> Path:
    """Writes :func:`contact_sheet` of the store at ``path`` as a PNG, one under the other for
    each camera of the store.

    Args:
        path: a store.
        out: the PNG to write.
        settings: the split and the number of frames; ``fields`` (``count=4``) set or override them.
        scale: the enlargement (nearest neighbour); default: small frames to about 128 pixels.

    Returns:
        ``out``.
    """
    s = dataclasses.replace(settings, **fields) if settings else PreviewSettings(**fields)
    dataset = PerceptDataset(path, s.split)
    sheets = []
    for camera in dataset.cameras:  # a sheet per camera, the same frames, one under the other
        view = dataset if camera == dataset.camera else PerceptDataset(path, s.split, camera)
        factor = scale or max(1, 128 // max(view.image_size))
        sheet = cv2.resize(contact_sheet(view, s.count), None, fx=factor, fy=factor, interpolation=cv2.INTER_NEAREST)
        if len(dataset.cameras) > 1:
            label = np.full((18, sheet.shape[1], 3), 255, np.uint8)
            cv2.putText(label, camera, (4, 13), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
            sheet = np.concatenate([label, sheet], axis=0)
        sheets.append(sheet)
    width = max(sheet.shape[1] for sheet in sheets)
    gap = np.full((8 * (len(sheets) > 1), width, 3), 255, np.uint8)
    padded = [np.pad(sheet, ((0, 0), (0, width - sheet.shape[1]), (0, 0)), constant_values=255) for sheet in sheets]
    return write_png(out, np.concatenate([part for sheet in padded for part in (sheet, gap)][:-1], axis=0))
