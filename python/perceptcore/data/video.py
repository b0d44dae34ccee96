"""A video file plus a CSV joint log into a store, through OpenCV.

Frame i of the video is at time ``video_start + i / fps`` on the CSV's clock (fps from the file
unless given). The CSV has a header row, a time column in seconds and one column per joint;
frames are paired with the joints as :mod:`perceptcore.data.pairing` describes. Several videos
of the same run (synchronised cameras, the same start) make a store of several cameras: the first
video's frames are the rows, each other video gives its frame nearest each row's time.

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
from collections.abc import Sequence
from dataclasses import dataclass
from importlib.metadata import version
from pathlib import Path

import cv2
import numpy as np

from .._io import progress_bar
from ..settings import ImageSize, SettingError, setting
from .csvfile import read_columns
from .framing import camera_size, fit_resize
from .pairing import LogImportSettings, Recording, match_streams, pair_with_joints, store_recordings
from .store import DEFAULT_CAMERA


def read_joint_csv(path: str | os.PathLike, time_column: str, joints: list[str]) -> tuple[np.ndarray, np.ndarray]:
    """(times [j], positions [j, n]) from a CSV; errors name the file, the row and the column."""
    data = read_columns(path, [time_column, *joints])
    if np.any(np.diff(data[:, 0]) <= 0):
        line = int(np.flatnonzero(np.diff(data[:, 0]) <= 0)[0]) + 3
        raise ValueError(f"CSV {str(path)!r}, line {line}: times in {time_column!r} must increase")
    return data[:, 0], data[:, 1:]


def read_video(
    path: str | os.PathLike, size: ImageSize | None, fps: float | None, progress: bool = True
) -> tuple[np.ndarray, float, tuple[int, int]]:
    """All frames of a video as RGB uint8 [m, H, W, 3] for ``size`` (H, W) (cut to its aspect
    ratio, resized; None: :func:`~perceptcore.data.framing.camera_size` of the frames), its fps,
    and the (height, width) of its frames."""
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
                frame_size = bgr.shape[:2]
                frames.append(fit_resize(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), size))
                bar.update()
    finally:
        capture.release()
    if not frames:
        raise ValueError(f"video {name!r} has no frame OpenCV can decode")
    return np.stack(frames), fps, frame_size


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
    video: str | os.PathLike | Sequence[str | os.PathLike],
    csv_path: str | os.PathLike,
    out: str | os.PathLike,
    settings: VideoSettings | None = None,
    *,
    progress: bool = True,
    **fields,
) -> Path:
    """Imports a video (or several synchronised ones, a camera each) and its joint log into the
    store at ``out`` (see the module docstring).

    Args:
        video: any file OpenCV decodes, or several: the first one's frames are the store's rows,
            each other video gives the frame nearest each row's time (within half of its frame
            interval; a row without one is dropped), and the cameras are named by the files' stems.
        csv_path: the joint log, a time column and one column per joint.
        out: the store to write (``.h5``).
        settings: what to read; ``fields`` (``joints=`` at least) set or override its fields.
        progress: show a progress bar.

    Returns:
        The store's path.
    """
    s = dataclasses.replace(settings, **fields) if settings else VideoSettings(**fields)
    videos = [video] if isinstance(video, str | os.PathLike) else list(video)
    names = [Path(v).stem for v in videos]
    if len(set(names)) != len(names):
        raise ValueError(f"the videos name their cameras by file name, which must differ: {', '.join(names)}")
    joint_times, positions = read_joint_csv(csv_path, s.time_column, s.joints)
    streams = [read_video(v, s.image_size, s.fps, progress) for v in videos]
    times = [s.video_start + np.arange(len(images)) / fps - s.time_offset for images, fps, _ in streams]
    others = [(name, t, images, 0.5 / fps) for name, (images, fps, _), t in zip(names[1:], streams[1:], times[1:])]
    usable, views = match_streams(times[0], others)
    pairing = pair_with_joints(times[0], joint_times, positions, s.max_gap, usable)
    if not pairing.keep.any():
        others = " and a frame of each other video" if views else ""
        raise SettingError(
            f"no frame of {str(videos[0])!r} (times {times[0][0]:.3f} to {times[0][-1]:.3f} s) lies within "
            f"`max_gap` of the joint log's times ({joint_times[0]:.3f} to {joint_times[-1]:.3f} s){others}"
        )
    size = streams[0][0].shape[1:3]
    source = {
        "importer": "perceptcore data import-video",
        "perceptcore": version("perceptcore"),
        "video": str(videos[0]),
        **({"videos": [str(v) for v in videos]} if views else {}),
        "csv": str(csv_path),
        "joints": s.joints,
        "size": list(size),
        "time_column": s.time_column,
        "video_start": s.video_start,
        "time_offset": s.time_offset,
        "fps": streams[0][1],
        "max_gap": s.max_gap,
        "splits": s.splits,
        "seed": s.seed,
    }
    recording = Recording(str(videos[0]), streams[0][0], times[0], pairing, views, [f for _, _, f in streams])
    return store_recordings(out, [recording], s, source=source, camera_name=names[0] if views else DEFAULT_CAMERA)
