"""The motion between two frames measured from the images: OpenCV's DIS optical flow.

A frame of a store is a few dozen pixels a side, smaller than DIS's 8 px patches resolve well,
so each pair is upsampled (``upscale``) before the flow is computed and the flow scaled back.
The flow is backward, as :func:`perceptcore.warp` takes it: warping ``second`` by the flow from
``first`` to ``second`` shows ``first``.
"""

from __future__ import annotations

import cv2
import numpy as np

UPSCALE = 4


def optical_flow(first: np.ndarray, second: np.ndarray, upscale: int = UPSCALE) -> np.ndarray:
    """Flow float32 [2, H, W] in pixels from uint8 RGB ``first`` [H, W, 3] to ``second``:
    first(p) ~ second(p + flow(p)), channel 0 along x."""
    if first.shape != second.shape or first.ndim != 3 or first.shape[2] != 3 or first.dtype != np.uint8:
        raise ValueError(f"optical_flow takes two uint8 [H, W, 3] frames, got {first.shape} and {second.shape}")
    H, W = first.shape[:2]
    big = [
        cv2.resize(cv2.cvtColor(image, cv2.COLOR_RGB2GRAY), (W * upscale, H * upscale), interpolation=cv2.INTER_CUBIC)
        for image in (first, second)
    ]
    flow = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM).calc(big[0], big[1], None)
    return cv2.resize(flow, (W, H), interpolation=cv2.INTER_AREA).transpose(2, 0, 1) / upscale
