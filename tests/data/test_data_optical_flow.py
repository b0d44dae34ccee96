"""The optical flow measured between two frames (OpenCV DIS), in perceptcore.warp's convention."""

import numpy as np
import pytest
import torch

import perceptcore
from perceptcore.data.optical_flow import optical_flow


def _texture(h=48, w=64, seed=0):
    """A smooth random RGB texture, uint8 [h, w, 3]."""
    rng = np.random.default_rng(seed)
    coarse = torch.from_numpy(rng.random((1, 3, h // 6, w // 6))).float()
    fine = torch.nn.functional.interpolate(coarse, size=(h, w), mode="bicubic", align_corners=False)
    return (fine[0].permute(1, 2, 0).clamp(0, 1).numpy() * 255).astype(np.uint8)


def test_a_shifted_frame_gives_its_shift_and_warps_back():
    second = _texture()
    first = np.roll(second, (1, -2), axis=(0, 1))  # first(y, x) = second(y - 1, x + 2)
    flow = optical_flow(first, second)
    inner = flow[:, 8:-8, 8:-8]
    assert np.abs(inner[0] - 2).mean() < 0.2 and np.abs(inner[1] + 1).mean() < 0.2
    as_tensor = torch.from_numpy(second).permute(2, 0, 1)[None].float()
    warped = perceptcore.warp(as_tensor, torch.from_numpy(flow)[None].float())[0]
    error = (warped - torch.from_numpy(first).permute(2, 0, 1).float()).abs()[:, 8:-8, 8:-8].mean()
    still = (as_tensor[0] - torch.from_numpy(first).permute(2, 0, 1).float()).abs()[:, 8:-8, 8:-8].mean()
    assert error < 0.25 * still


def test_frames_of_other_shapes_are_refused():
    with pytest.raises(ValueError, match="two uint8"):
        optical_flow(_texture(), _texture(32, 32))
