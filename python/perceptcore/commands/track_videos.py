"""The videos ``perceptcore track`` writes beside its estimates, ``overlay.mp4`` and
``outliers.mp4``, each encoded on a worker thread of its own: the forward model's renders of the
overlay and the H.264 encoder (which lets go of the GIL) run beside the tracking, one batch of
frames after another, instead of between its frames."""

from __future__ import annotations

import math
from collections import deque
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path

import numpy as np
import torch

from .figures import H264Writer, to_uint8

OVERLAY_BATCH = 32  # frames rendered by the forward model at once for the overlay
OVERLAY_TILE = 192  # the overlay's tiles are at least this many pixels wide
QUEUED_BATCHES = 2  # batches a video's worker may fall behind before the tracking waits for it


def overlay_scale(size: tuple[int, int]) -> int:
    """How many times a model's (H, W) image is enlarged in the overlay and outlier videos."""
    return max(1, math.ceil(OVERLAY_TILE / size[1]))


def camera_rows(rows: list[np.ndarray]) -> np.ndarray:
    """Each camera's row of tiles [T, h, w, 3], enlarged by :func:`overlay_scale`, one under
    the other and padded with black on the right to the widest: [T, sum h, max w, 3]."""
    width = max(row.shape[2] for row in rows)
    return np.concatenate([np.pad(row, ((0, 0), (0, 0), (0, width - row.shape[2]), (0, 0))) for row in rows], axis=1)


class _VideoWorker:
    """An H.264 file written by jobs that run in order on one worker thread. At most
    ``QUEUED_BATCHES`` jobs wait; a job's error is raised by the next :meth:`submit` or by
    :meth:`close`. The frame rate is set from the first batch's times (their median step)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.writer: H264Writer | None = None
        self._worker = ThreadPoolExecutor(1, thread_name_prefix=path.stem)
        self._jobs: deque[Future] = deque()

    def submit(self, job, *args) -> None:
        self._jobs.append(self._worker.submit(job, *args))
        while len(self._jobs) > QUEUED_BATCHES:
            self._jobs.popleft().result()

    def write(self, frames, times: list[float]) -> None:
        """Appends frames [T, H, W, 3] uint8; on the worker thread."""
        if self.writer is None:
            steps = np.diff(times)
            steps = steps[steps > 0]
            fps = float(1 / np.median(steps)) if len(steps) else 30.0
            self.writer = H264Writer(self.path, min(max(fps, 1.0), 240.0))
        for frame in frames:
            self.writer.write(frame)

    def close(self) -> None:
        """Waits for every job and finishes the file."""
        try:
            while self._jobs:
                self._jobs.popleft().result()
        finally:
            self.abandon()

    def abandon(self) -> None:
        """Drops the jobs not yet started, waits for the one running and closes the file as it
        stands: the tracking failed, and the folder holding the file goes."""
        self._worker.shutdown(cancel_futures=True)
        self._jobs.clear()
        if self.writer is not None:
            writer, self.writer = self.writer, None
            writer.close()


class Overlay:
    """``overlay.mp4``: [observed | predicted at the estimate | residual] per frame, a row per
    camera, rendered in batches by each camera's forward model on the video's worker thread.
    A camera without a frame at a step shows black."""

    def __init__(self, path: Path, model) -> None:
        self.views = model.views
        self.video = _VideoWorker(path)
        self.images: list[dict] = []
        self.states: list[np.ndarray] = []
        self.times: list[float] = []

    def add(self, images: dict, state: np.ndarray, t: float) -> None:
        self.images.append(images)
        self.states.append(state)
        self.times.append(t)
        if len(self.images) == OVERLAY_BATCH:
            self._flush()

    def _flush(self) -> None:
        if self.images:
            self.video.submit(self._render, self.images, np.stack(self.states), self.times)
            self.images, self.states, self.times = [], [], []

    def _render(self, images: list[dict], states: np.ndarray, times: list[float]) -> None:
        rows = []
        for name, view in self.views.items():
            predicted = to_uint8(view.forward.predict(torch.from_numpy(states).float()))
            black = np.zeros_like(predicted[0])
            observed = np.stack([step.get(name, black) for step in images])
            residual = np.clip(128 + (observed.astype(np.int16) - predicted) // 2, 0, 255).astype(np.uint8)
            residual[[name not in step for step in images]] = 0
            scale = overlay_scale(view.image_size)
            rows.append(np.concatenate([observed, predicted, residual], axis=2).repeat(scale, 1).repeat(scale, 2))
        self.video.write(camera_rows(rows), times)

    def close(self) -> None:
        self._flush()
        self.video.close()

    def abandon(self) -> None:
        self.video.abandon()


class Outliers:
    """``outliers.mp4``: [the frame as the model saw it | the same with each pixel tinted red by
    how little the robust update weighed it | the weights, black 0 to white 1] per frame, a row
    per camera (black where it had no frame), encoded in batches on the video's worker thread."""

    def __init__(self, path: Path, model) -> None:
        self.sizes = {name: view.image_size for name, view in model.views.items()}
        self.video = _VideoWorker(path)
        self.tiles: list[np.ndarray] = []
        self.times: list[float] = []

    def add(self, images: dict, weights: dict, t: float) -> None:
        rows = []
        for name, size in self.sizes.items():
            scale = overlay_scale(size)
            if name not in images:
                rows.append(np.zeros((1, size[0] * scale, 3 * size[1] * scale, 3), np.uint8))
                continue
            image = images[name]
            w = weights.get(name, np.ones(image.shape[:2], np.float32))
            ignored = (1 - w)[..., None]
            tinted = (image * (1 - ignored) + np.array([255.0, 0.0, 0.0]) * ignored).astype(np.uint8)
            grey = np.repeat((w[..., None] * 255).round().astype(np.uint8), 3, axis=2)
            rows.append(np.concatenate([image, tinted, grey], axis=1).repeat(scale, 0).repeat(scale, 1)[None])
        self.tiles.append(camera_rows(rows)[0])
        self.times.append(t)
        if len(self.tiles) == OVERLAY_BATCH:
            self._flush()

    def _flush(self) -> None:
        if self.tiles:
            self.video.submit(self.video.write, self.tiles, self.times)
            self.tiles, self.times = [], []

    def close(self) -> None:
        self._flush()
        self.video.close()

    def abandon(self) -> None:
        self.video.abandon()
