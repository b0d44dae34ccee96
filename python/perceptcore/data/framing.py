"""Camera frames to a model's input: a crop box (by default the centred square, the model's
aspect) resized to the model's size. Importers and trackers share it, so a model sees footage
framed as its training data was."""

from __future__ import annotations

import cv2
import numpy as np


def parse_crop(text: str) -> tuple[int, int, int, int]:
    """``x,y,w,h`` in pixels (x, y the top left corner) as a tuple of ints."""
    try:
        values = tuple(int(v) for v in text.split(","))
    except ValueError:
        values = ()
    if len(values) != 4:
        raise ValueError(f"--crop {text!r} must be x,y,w,h: four integers in pixels")
    return values  # type: ignore[return-value]


def crop_box(height: int, width: int, crop: tuple[int, int, int, int] | None = None) -> tuple[int, int, int, int]:
    """The (x, y, w, h) box of a ``width`` x ``height`` frame: ``crop`` checked to lie inside
    it, or the centred square when None."""
    if crop is None:
        side = min(height, width)
        return (width - side) // 2, (height - side) // 2, side, side
    x, y, w, h = (int(v) for v in crop)
    if w < 1 or h < 1 or x < 0 or y < 0 or x + w > width or y + h > height:
        raise ValueError(f"crop {x},{y},{w},{h} (x,y,w,h) does not lie inside the {width}x{height} frame")
    return x, y, w, h


def crop_resize(image: np.ndarray, box: tuple[int, int, int, int], size: int) -> np.ndarray:
    """``image`` [H, W, 3] cut to ``box`` and resized to [size, size, 3] (area averaging when
    it shrinks, as a camera's pixels average the scene)."""
    x, y, w, h = box
    part = image[y : y + h, x : x + w]
    interpolation = cv2.INTER_AREA if min(w, h) > size else cv2.INTER_LINEAR
    return np.ascontiguousarray(cv2.resize(part, (size, size), interpolation=interpolation))


def square_resize(image: np.ndarray, size: int) -> np.ndarray:
    """Centre-crops an [H, W, 3] image to a square and resizes it to [size, size, 3]."""
    return crop_resize(image, crop_box(*image.shape[:2]), size)
