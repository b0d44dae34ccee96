"""Pictures and videos: labelled image grids, MP4 and GIF (written atomically)."""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np
import torch

from .._io import atomic_output


def to_uint8(images: torch.Tensor) -> np.ndarray:
    """[N, 3, H, W] floats in [0, 1] -> [N, H, W, 3] uint8 RGB."""
    return (images.clamp(0, 1) * 255).round().byte().permute(0, 2, 3, 1).cpu().numpy()


def labelled_grid(rows: list[tuple[str, np.ndarray]], scale: int = 1, label_width: int = 110) -> np.ndarray:
    """RGB grid: one row per (label, images [N, H, W, 3]), the label on a white left margin."""
    tiles = []
    for label, images in rows:
        strip = np.concatenate([np.pad(im, ((1, 1), (1, 1), (0, 0)), constant_values=255) for im in images], axis=1)
        strip = cv2.resize(strip, None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)
        margin = np.full((strip.shape[0], label_width, 3), 255, np.uint8)
        cv2.putText(margin, label, (4, strip.shape[0] // 2 + 5), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
        tiles.append(np.concatenate([margin, strip], axis=1))
    return np.concatenate(tiles, axis=0)


def write_mp4(path: str | os.PathLike, frames: np.ndarray, fps: float) -> Path:
    """frames [T, H, W, 3] RGB uint8 as an MPEG-4 (mp4v) video."""
    T, H, W, _ = frames.shape
    with atomic_output(path) as tmp:
        writer = cv2.VideoWriter(str(tmp), cv2.VideoWriter_fourcc(*"mp4v"), float(fps), (W, H))
        try:
            if not writer.isOpened():
                raise RuntimeError(f"OpenCV cannot write an MP4 video to {str(path)!r}")
            for frame in frames:
                writer.write(cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
        finally:
            writer.release()
    return Path(path)


def write_gif(path: str | os.PathLike, frames: np.ndarray, fps: float) -> Path:
    animation = cv2.Animation()
    animation.frames = [cv2.cvtColor(f, cv2.COLOR_RGB2BGR) for f in frames]
    animation.durations = [max(int(round(1000 / fps)), 10)] * len(frames)
    with atomic_output(path) as tmp:
        if not cv2.imwriteanimation(str(tmp), animation):
            raise RuntimeError(f"OpenCV cannot write a GIF to {str(path)!r}")
    return Path(path)


def plot_tracking(path: str | os.PathLike, truth: np.ndarray, estimates: np.ndarray, joint_names: list[str],
                  title: str, rmse_deg: list[float]) -> Path:  # fmt: skip
    """The paper's Fig. 7: a row per joint, truth (red) and estimate (black) in degrees over the
    frames, the joint's RMSE in its title."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    n = truth.shape[1]
    fig, axes = plt.subplots(n, 1, figsize=(7, 1.6 * n + 0.6), sharex=True, squeeze=False)
    frames = np.arange(len(truth))
    for j, ax in enumerate(axes[:, 0]):
        ax.plot(frames, np.degrees(truth[:, j]), color="tab:red", lw=1.5, label="ground truth")
        ax.plot(frames, np.degrees(estimates[:, j]), color="black", lw=1.0, label="estimate")
        rmse = "diverged" if not np.isfinite(rmse_deg[j]) else f"RMSE {rmse_deg[j]:.2f}°"
        ax.set_title(f"{joint_names[j]}: {rmse}", fontsize=9)
        ax.set_ylabel("degrees", fontsize=8)
        ax.tick_params(labelsize=7)
    axes[0, 0].legend(fontsize=7, loc="upper right")
    axes[-1, 0].set_xlabel("frame", fontsize=8)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    with atomic_output(path) as tmp:
        fig.savefig(tmp, dpi=90)
    plt.close(fig)
    return Path(path)
