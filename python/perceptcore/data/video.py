"""A video file plus a CSV joint log into a store, through OpenCV.

Frame i of the video is at time ``video_start + i / fps`` on the CSV's clock (fps from the file
unless given). The CSV has a header row, a time column in seconds and one column per joint;
frames are paired with the joints as :mod:`perceptcore.data.pairing` describes.

Example:
    >>> import os, tempfile
    >>> import cv2, numpy as np
    >>> from perceptcore import data
    >>> from perceptcore.data.video import import_video
    >>> folder = tempfile.mkdtemp()
    >>> video = cv2.VideoWriter(os.path.join(folder, "arm.avi"), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (64, 48))
    >>> for i in range(20):  # two seconds at 10 frames/s
    ...     _ = video.write(np.full((48, 64, 3), 10 * i, np.uint8))
    >>> video.release()
    >>> t = np.arange(40) / 20  # the joint log at 20 Hz
    >>> log = os.path.join(folder, "joints.csv")
    >>> np.savetxt(log, np.c_[t, np.sin(t)], delimiter=",", header="time,elbow", comments="")
    >>> out = os.path.join(folder, "arm.h5")
    >>> store = data.open(import_video(os.path.join(folder, "arm.avi"), log, out, joints=["elbow"], progress=False))
    >>> len(store), store.image_size, store.joint_names
    (20, (48, 64), ['elbow'])
"""

from __future__ import annotations

import dataclasses
import math
import os
from dataclasses import dataclass
from importlib.metadata import version
from pathlib import Path

import cv2
import numpy as np

from .._io import progress_bar
from ..settings import ImageSize, SettingError, setting
from .csvfile import read_columns
from .framing import camera_size, fit_resize
from .pairing import LogImportSettings, Recording, pair_with_joints, store_recordings


def read_joint_csv(path: str | os.PathLike, time_column: str, joints: list[str]) -> tuple[np.ndarray, np.ndarray]:
    """(times [j], positions [j, n]) from a CSV; errors name the file, the row and the column."""
    data = read_columns(path, [time_column, *joints])
    if np.any(np.diff(data[:, 0]) <= 0):
        line = int(np.flatnonzero(np.diff(data[:, 0]) <= 0)[0]) + 3
        raise ValueError(f"CSV {str(path)!r}, line {line}: times in {time_column!r} must increase")
    return data[:, 0], data[:, 1:]


def read_video(
    path: str | os.PathLike, size: ImageSize | None, fps: float | None, progress: bool = True
) -> tuple[np.ndarray, float]:
    """All frames of a video as RGB uint8 [m, H, W, 3] for ``size`` (H, W) (cut to its aspect
    ratio, resized; None: :func:`~perceptcore.data.framing.camera_size` of the frames), and its fps."""
    name = str(path)
    if not Path(path).is_file():
        raise FileNotFoundError(f"video {name!r} does not exist")
    capture = cv2.VideoCapture(name)
    try:
        if not capture.isOpened():
            raise ValueError(f"video {name!r} cannot be opened by OpenCV")
        file_fps = capture.get(cv2.CAP_PROP_FPS)
        if fps is None:
            if not (file_fps > 0 and math.isfinite(file_fps)):
                raise SettingError(f"video {name!r} does not say its frame rate; give `fps`")
            fps = float(file_fps)
        count = int(capture.get(cv2.CAP_PROP_FRAME_COUNT)) or None
        frames = []
        with progress_bar(total=count, unit="frame", desc=f"read {Path(path).name}", enabled=progress) as bar:
            while True:
                ok, bgr = capture.read()
                if not ok:
                    break
                size = size or camera_size(*bgr.shape[:2])
                frames.append(fit_resize(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), size))
                bar.update()
    finally:
        capture.release()
    if not frames:
        raise ValueError(f"video {name!r} has no frame OpenCV can decode")
    return np.stack(frames), fps


@dataclass(frozen=True)
class VideoSettings(LogImportSettings):
    """What ``perceptcore data import-video`` reads from the CSV and how the video's frames are timed."""

    time_column: str = setting("time", "the CSV's column of times in seconds")
    video_start: float = setting(0.0, "time of the first frame on the CSV's clock")
    fps: float | None = setting(None, "frame rate, if the file does not say")

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.fps is not None and not self.fps > 0:
            raise SettingError(f"`max_gap` and `fps` must be > 0; got {self.max_gap} and {self.fps}")


def import_video(
    video: str | os.PathLike,
    csv_path: str | os.PathLike,
    out: str | os.PathLike,
    settings: VideoSettings | None = None,
    *,
    progress: bool = True,
    **fields,
) -> Path:
    """Imports a video and its joint log into the store at ``out`` (see the module docstring).

    Args:
        video: any file OpenCV decodes.
        csv_path: the joint log, a time column and one column per joint.
        out: the store to write (``.h5``).
        settings: what to read; ``fields`` (``joints=`` at least) set or override its fields.
        progress: show a progress bar.

    Returns:
        The store's path.
    """
    s = dataclasses.replace(settings, **fields) if settings else VideoSettings(**fields)
    joints, time_column, video_start, time_offset, max_gap = (
        s.joints,
        s.time_column,
        s.video_start,
        s.time_offset,
        s.max_gap,
    )
    joint_times, positions = read_joint_csv(csv_path, time_column, joints)
    images, fps = read_video(video, s.image_size, s.fps, progress)
    size = images.shape[1:3]
    times = video_start + np.arange(len(images)) / fps - time_offset
    pairing = pair_with_joints(times, joint_times, positions, max_gap)
    if not pairing.keep.any():
        raise SettingError(
            f"no frame of {str(video)!r} (times {times[0]:.3f} to {times[-1]:.3f} s) lies within "
            f"`max_gap` of the joint log's times ({joint_times[0]:.3f} to {joint_times[-1]:.3f} s)"
        )
    source = {
        "importer": "perceptcore data import-video",
        "perceptcore": version("perceptcore"),
        "video": str(video),
        "csv": str(csv_path),
        "joints": joints,
        "size": list(size),
        "time_column": time_column,
        "video_start": video_start,
        "time_offset": time_offset,
        "fps": fps,
        "max_gap": max_gap,
        "splits": s.splits,
        "seed": s.seed,
    }
    return store_recordings(
        out,
        [Recording(str(video), images, times, pairing)],
        joint_names=joints,
        size=size,
        robot=s.robot,
        source=source,
        splits=s.splits,
        seed=s.seed,
    )
