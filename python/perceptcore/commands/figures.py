"""Pictures and videos: labelled image grids, MP4 and GIF (written atomically)."""

from __future__ import annotations

import math
import os
from fractions import Fraction
from pathlib import Path

import cv2
import numpy as np
import torch

from .._io import atomic_output


def to_uint8(images: torch.Tensor) -> np.ndarray:
    """[N, 3, H, W] floats in [0, 1] -> [N, H, W, 3] uint8 RGB."""
    return (images.clamp(0, 1) * 255).round().byte().permute(0, 2, 3, 1).cpu().numpy()


def grid_scale(size: tuple[int, int]) -> int:
    """How many times images of ``size`` (H, W) are enlarged in a figure's grid: to about 128 px."""
    return max(1, 128 // max(size))


LABEL_FONT = (cv2.FONT_HERSHEY_SIMPLEX, 0.45, 1)  # face, scale, thickness


def labelled_grid(rows: list[tuple[str, np.ndarray]], scale: int = 1, label_width: int = 110) -> np.ndarray:
    """RGB grid: one row per (label, images [N, H, W, 3]), the label on a white left margin at
    least ``label_width`` wide, wider where a label needs it."""
    face, size, thickness = LABEL_FONT
    longest = max((cv2.getTextSize(label, face, size, thickness)[0][0] for label, _ in rows), default=0)
    label_width = max(label_width, longest + 8)
    tiles = []
    for label, images in rows:
        strip = np.concatenate([np.pad(im, ((1, 1), (1, 1), (0, 0)), constant_values=255) for im in images], axis=1)
        strip = cv2.resize(strip, None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)
        margin = np.full((strip.shape[0], label_width, 3), 255, np.uint8)
        cv2.putText(margin, label, (4, strip.shape[0] // 2 + 5), face, size, (0, 0, 0), thickness, cv2.LINE_AA)
        tiles.append(np.concatenate([margin, strip], axis=1))
    return np.concatenate(tiles, axis=0)


class H264Writer:
    """An H.264 MP4 (yuv420p, which browsers and phones play), written frame by frame through
    PyAV: RGB uint8 [H, W, 3] frames of one size (odd sides are padded by a pixel of black),
    frame i at i / fps, the index (moov) ahead of the frames so that a browser can start playing
    before it has the whole file."""

    def __init__(self, path: str | os.PathLike, fps: float, crf: int = 18) -> None:
        import av

        if not (math.isfinite(fps) and fps > 0):
            raise ValueError(f"video frame rate must be finite and > 0, got {fps}")
        self.path = Path(path)
        self._container = av.open(str(path), "w", format="mp4", options={"movflags": "+faststart"})
        self._stream = self._container.add_stream("libx264", rate=Fraction(fps).limit_denominator(1001))
        self._stream.pix_fmt = "yuv420p"
        self._stream.options = {"crf": str(crf), "preset": "veryfast"}
        self._shape: tuple[int, int] | None = None
        self.frames = 0

    def write(self, frame: np.ndarray) -> None:
        import av

        H, W = frame.shape[:2]
        if self._shape is None:
            self._shape = (H, W)
            self._stream.height, self._stream.width = H + H % 2, W + W % 2
        elif (H, W) != self._shape:
            raise ValueError(f"video frames must all be {self._shape[1]}x{self._shape[0]}, got {W}x{H}")
        frame = np.pad(frame, ((0, H % 2), (0, W % 2), (0, 0)))
        for packet in self._stream.encode(av.VideoFrame.from_ndarray(np.ascontiguousarray(frame), format="rgb24")):
            self._container.mux(packet)
        self.frames += 1

    def close(self) -> None:
        if self._shape is not None:
            for packet in self._stream.encode():
                self._container.mux(packet)
        self._container.close()

    def __enter__(self) -> H264Writer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def write_mp4(path: str | os.PathLike, frames: np.ndarray, fps: float) -> Path:
    """frames [T, H, W, 3] RGB uint8 as an H.264 MP4, atomically."""
    with atomic_output(path) as tmp, H264Writer(tmp, fps) as writer:
        for frame in frames:
            writer.write(frame)
    return Path(path)


GIF_PALETTE_FRAMES = 16  # frames the shared palette is fitted to


def write_gif(path: str | os.PathLike, frames: np.ndarray, fps: float) -> Path:
    """frames [T, H, W, 3] RGB uint8 as a looping GIF (Pillow), atomically. Every frame uses one
    256-colour palette fitted to frames spread over the video, so colours do not flicker from
    frame to frame; a GIF's delays are in hundredths of a second (at least 2), so the frame
    rate is rounded to that."""
    from PIL import Image

    if len(frames) == 0:
        raise ValueError("a GIF needs at least one frame")
    sample = frames[np.linspace(0, len(frames) - 1, min(len(frames), GIF_PALETTE_FRAMES)).round().astype(int)]
    palette = Image.fromarray(np.concatenate(list(sample), axis=0)).quantize(256, method=Image.Quantize.MEDIANCUT)
    images = [Image.fromarray(f).quantize(palette=palette, dither=Image.Dither.NONE) for f in frames]
    delay = max(2, round(100 / fps)) * 10  # milliseconds, a multiple of 10
    with atomic_output(path) as tmp:
        images[0].save(tmp, format="GIF", save_all=True, append_images=images[1:], duration=delay, loop=0)
    return Path(path)


def plot_tracking(
    path: str | os.PathLike,
    estimates: np.ndarray,
    joint_names: list[str],
    title: str,
    *,
    truth: np.ndarray | None = None,
    rmse_deg: list[float] | None = None,
    std: np.ndarray | None = None,
    times: np.ndarray | None = None,
    marks: list[float] = (),
) -> Path:
    """The paper's Fig. 7: a row per joint, the estimate (black) in degrees over the frames (or
    ``times`` in seconds), the truth (red) where given, a +-2 sigma band where ``std`` is given,
    dashed lines at ``marks`` (re-initialisations), and the joint's RMSE in its title."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    n = estimates.shape[1]
    fig, axes = plt.subplots(n, 1, figsize=(7, 1.6 * n + 0.6), sharex=True, squeeze=False)
    x = np.arange(len(estimates)) if times is None else np.asarray(times)
    for j, ax in enumerate(axes[:, 0]):
        mean = np.degrees(estimates[:, j])
        if std is not None:
            band = 2 * np.degrees(std[:, j])
            ax.fill_between(x, mean - band, mean + band, color="tab:blue", alpha=0.25, lw=0, label="±2σ")
        if truth is not None:
            ax.plot(x, np.degrees(truth[:, j]), color="tab:red", lw=1.5, label="ground truth")
        ax.plot(x, mean, color="black", lw=1.0, label="estimate")
        for mark in marks:
            ax.axvline(mark, color="tab:orange", lw=0.8, ls="--")
        heading = joint_names[j]
        if rmse_deg is not None:
            heading += ": diverged" if not np.isfinite(rmse_deg[j]) else f": RMSE {rmse_deg[j]:.2f}°"
        ax.set_title(heading, fontsize=9)
        ax.set_ylabel("degrees", fontsize=8)
        ax.tick_params(labelsize=7)
    axes[0, 0].legend(fontsize=7, loc="upper right")
    axes[-1, 0].set_xlabel("frame" if times is None else "seconds", fontsize=8)
    inch = 1 / fig.get_figheight()  # in figure coordinates
    fig.suptitle(title, fontsize=10, y=1 - 0.08 * inch, va="top")
    fig.tight_layout(rect=(0, 0, 1, 1 - 0.1 * inch))  # the title above the first row's, not over it
    with atomic_output(path) as tmp:
        fig.savefig(tmp, dpi=90)
    plt.close(fig)
    return Path(path)
