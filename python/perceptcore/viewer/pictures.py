"""The viewer's pictures: RGB, flow fields on a colour wheel and heat maps, as PNG data URLs."""

from __future__ import annotations

import base64

import cv2
import numpy as np
import torch

FLOW_FULL = 4.0  # pixels of flow at full saturation, at least


def data_url(rgb: np.ndarray, kind: str = "png") -> str:
    """uint8 [H, W, 3] RGB as a ``data:image/...`` URL (PNG, or JPEG for footage)."""
    ok, encoded = cv2.imencode(f".{kind}", cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2BGR))
    if not ok:
        raise RuntimeError(f"OpenCV cannot encode a {rgb.shape} image as {kind}")
    mime = "jpeg" if kind == "jpg" else kind
    return f"data:image/{mime};base64," + base64.b64encode(encoded.tobytes()).decode()


def rgb(image: torch.Tensor) -> np.ndarray:
    """float [3, S, S] in [0, 1] -> uint8 [S, S, 3]."""
    return (image.detach().float().clamp(0, 1).permute(1, 2, 0).cpu().numpy() * 255).round().astype(np.uint8)


def flow_colours(flow: torch.Tensor, full: float | None = None) -> tuple[np.ndarray, float]:
    """A flow [2, S, S] in pixels on the colour wheel (hue: direction, saturation: length; white
    where it is still), uint8 [S, S, 3], and the length in pixels drawn at full saturation (the
    99th percentile, at least ``FLOW_FULL``, unless ``full`` is given)."""
    f = flow.detach().float().cpu().numpy()
    length = np.hypot(f[0], f[1])
    if full is None:
        full = max(FLOW_FULL, float(np.percentile(length, 99)))
    hsv = np.empty((*length.shape, 3), np.uint8)
    hsv[..., 0] = (np.degrees(np.arctan2(f[1], f[0])) % 360 / 2).astype(np.uint8)
    hsv[..., 1] = (np.clip(length / full, 0, 1) * 255).astype(np.uint8)
    hsv[..., 2] = 255
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB), full


def colour_wheel(size: int = 64) -> np.ndarray:
    """The legend of :func:`flow_colours`: the flow at each pixel is its offset from the centre."""
    y, x = np.mgrid[0:size, 0:size].astype(np.float32) - (size - 1) / 2
    image, _ = flow_colours(torch.from_numpy(np.stack([x, y])), full=size / 2)
    image[np.hypot(x, y) > size / 2] = 255
    return image


def heat(values: torch.Tensor | np.ndarray, top: float) -> np.ndarray:
    """[S, S] values from 0 to ``top`` on the viridis scale, uint8 [S, S, 3]."""
    v = np.asarray(values.detach().float().cpu() if isinstance(values, torch.Tensor) else values, np.float32)
    scaled = (np.clip(v / top, 0, 1) * 255).astype(np.uint8)
    return cv2.cvtColor(cv2.applyColorMap(scaled, cv2.COLORMAP_VIRIDIS), cv2.COLOR_BGR2RGB)
