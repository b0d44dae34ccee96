"""Camera frames to a model's input: a crop box (by default the largest centred box of the
model's aspect ratio: the whole of a 640x480 frame for an 80x60 model, its centred square for a
64 px one) resized to the model's (height, width). Importers and trackers share it, so a model
sees footage framed as its training data was."""

from __future__ import annotations

import cv2
import numpy as np

from ..settings import SettingError


def parse_crop(text: str) -> tuple[int, int, int, int]:
    """``x,y,w,h`` in pixels (x, y the top left corner) as a tuple of ints."""
    try:
        values = tuple(int(v) for v in text.split(","))
    except ValueError:
        values = ()
    if len(values) != 4:
        raise SettingError(f"`crop` {text!r} must be x,y,w,h: four integers in pixels")
    return values  # type: ignore[return-value]


def crop_box(
    height: int,
    width: int,
    crop: tuple[int, int, int, int] | None = None,
    size: tuple[int, int] = (1, 1),
) -> tuple[int, int, int, int]:
    """The (x, y, w, h) box of a ``width`` x ``height`` frame: ``crop`` checked to lie inside
    it, or, when None, the largest centred box of the aspect ratio of ``size`` (height, width;
    a square by default)."""
    if crop is None:
        H, W = size
        w, h = min(width, round(height * W / H)), min(height, round(width * H / W))
        return (width - w) // 2, (height - h) // 2, w, h
    x, y, w, h = (int(v) for v in crop)
    if w < 1 or h < 1 or x < 0 or y < 0 or x + w > width or y + h > height:
        raise ValueError(f"crop {x},{y},{w},{h} (x,y,w,h) does not lie inside the {width}x{height} frame")
    return x, y, w, h


DEFAULT_WIDTH = 64  # an imported store's width unless --size says otherwise


def camera_size(height: int, width: int) -> tuple[int, int]:
    """The default (H, W) of a store imported from ``width`` x ``height`` frames: 64 px wide at the
    camera's aspect ratio, the height rounded to a multiple of 4 (64x48 for 640x480, 64x36 for
    1280x720, 64x64 for a square camera; docs/results.md measures why whole frames)."""
    if height < 1 or width < 1:
        raise ValueError(f"a frame must have positive sides, got {width}x{height}")
    return max(8, 4 * round(DEFAULT_WIDTH * height / width / 4)), DEFAULT_WIDTH


def crop_resize(image: np.ndarray, box: tuple[int, int, int, int], size: tuple[int, int]) -> np.ndarray:
    """``image`` [h, w, 3] cut to ``box`` and resized to [H, W, 3] for ``size`` (H, W) (area
    averaging when it shrinks, as a camera's pixels average the scene)."""
    x, y, w, h = box
    H, W = size
    part = image[y : y + h, x : x + w]
    interpolation = cv2.INTER_AREA if w > W and h > H else cv2.INTER_LINEAR
    return np.ascontiguousarray(cv2.resize(part, (W, H), interpolation=interpolation))


def fit_resize(image: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """An [h, w, 3] image cut to its largest centred box of the aspect of ``size`` (H, W) and
    resized to [H, W, 3]."""
    return crop_resize(image, crop_box(*image.shape[:2], size=size), size)
