"""Footage to track: RGB frames with their times, from

- a video file (whatever PyAV decodes): time from the container's time stamps, in seconds from
  the first frame;
- a folder of PNG or JPEG images, in natural sort order (``frame2`` before ``frame10``):
  time = index / fps;
- a ROS 1 bag, or a ROS 2 bag (a folder, or one ``.mcap`` / ``.db3`` file), one image topic of
  ``sensor_msgs/Image`` or ``CompressedImage``: time = the header stamp in seconds;
- a perceptcore store (one split, or one trajectory of it): time from the store, and the true
  states come along;
- a live camera (an OpenCV device index): time from the system clock, from the first frame.

Several cameras: :class:`SyncedFootage` steps through sources of several cameras, the first
source's frames giving the steps and each other source's frame nearest a step's time (within half
of that source's frame interval) joining it; a store of several cameras gives every camera's
frame of each row (:meth:`StoreFootage.see_through`). Their frames' ``image`` is then a dict of
each camera's image by name.

:func:`open_footage` checks the source before any frame is read, so that a missing file, an
empty folder or a missing topic is an error before any work.
"""

from __future__ import annotations

import os
import re
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import h5py
import numpy as np

from ..settings import SettingError

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
BAG_SUFFIXES = (".bag", ".mcap", ".db3")


@dataclass
class Frame:
    """One frame: RGB uint8 [H, W, 3] (or, from several cameras, such images by camera name),
    its time in seconds, the true state [n] where known, and whether a new recording starts
    here (a store's next trajectory)."""

    image: np.ndarray | dict[str, np.ndarray]
    time: float
    truth: np.ndarray | None = None
    new_track: bool = False


class Footage:
    """A source of frames: iterate it once. ``count`` is the number of frames where known,
    ``joint_names`` the names of ``Frame.truth`` (None where there is no truth)."""

    kind = "footage"
    count: int | None = None
    joint_names: list[str] | None = None

    def __init__(self, name: str) -> None:
        self.name = name

    def __iter__(self) -> Iterator[Frame]:
        raise NotImplementedError

    def describe(self) -> dict:
        return {"kind": self.kind, "path": self.name}

    def span(self) -> tuple[float, float] | None:
        """The times of the first and the last frame where they are known before reading the
        frames (None: not known)."""
        return None


def natural_key(name: str) -> list:
    """Sort key that orders the digit runs of a name by value: frame2 < frame10."""
    return [int(part) if part.isdigit() else part.lower() for part in re.split(r"(\d+)", name)]


class ImageFolder(Footage):
    kind = "images"

    def __init__(self, folder: Path, fps: float) -> None:
        super().__init__(str(folder))
        self.files = sorted(
            (p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES),
            key=lambda p: natural_key(p.name),
        )
        if not self.files:
            raise ValueError(f"folder {str(folder)!r} has no PNG or JPEG image")
        self.fps, self.count = fps, len(self.files)

    def __iter__(self) -> Iterator[Frame]:
        for i, path in enumerate(self.files):
            bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
            if bgr is None:
                raise ValueError(f"image {str(path)!r} cannot be decoded")
            yield Frame(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), i / self.fps)

    def describe(self) -> dict:
        return {**super().describe(), "fps": self.fps, "first": self.files[0].name, "last": self.files[-1].name}

    def span(self) -> tuple[float, float]:
        return 0.0, (len(self.files) - 1) / self.fps


class VideoFile(Footage):
    kind = "video"

    def __init__(self, path: Path) -> None:
        import av

        super().__init__(str(path))
        try:
            with av.open(str(path)) as container:
                if not container.streams.video:
                    raise ValueError(f"file {str(path)!r} has no video stream")
                stream = container.streams.video[0]
                self.codec, self.count = stream.codec_context.name, (stream.frames or None)
                self.size = (stream.codec_context.width, stream.codec_context.height)
                seconds = stream.duration * stream.time_base if stream.duration and stream.time_base else None
                self.duration = float(seconds) if seconds is not None else None
        except av.FFmpegError as err:
            raise ValueError(f"file {str(path)!r} is not a video that PyAV can decode ({err})") from None

    def __iter__(self) -> Iterator[Frame]:
        import av

        try:
            with av.open(self.name) as container:
                stream = container.streams.video[0]
                stream.thread_type = "AUTO"
                rate = float(stream.average_rate or 30)
                first = None
                for i, frame in enumerate(container.decode(stream)):
                    t = frame.time if frame.time is not None else i / rate
                    first = t if first is None else first
                    yield Frame(frame.to_ndarray(format="rgb24"), float(t - first))
        except av.FFmpegError as err:
            raise ValueError(f"video {self.name!r} cannot be decoded ({err})") from None

    def describe(self) -> dict:
        return {**super().describe(), "codec": self.codec, "width": self.size[0], "height": self.size[1]}

    def span(self) -> tuple[float, float] | None:
        return None if self.duration is None else (0.0, self.duration)


class RosBag(Footage):
    kind = "rosbag"

    def __init__(self, path: Path, topic: str | None) -> None:
        from rosbags.highlevel import AnyReader

        from .rosbag import IMAGE_TYPES

        super().__init__(str(path))
        try:
            with AnyReader([path]) as reader:
                topics = {c.topic: c.msgtype for c in reader.connections}
                counts = {c.topic: c.msgcount for c in reader.connections}
        except Exception as err:  # rosbags reports a damaged bag with many exception types
            raise ValueError(f"bag {str(path)!r} cannot be read: {type(err).__name__}: {err}") from None
        images = sorted(t for t, m in topics.items() if m in IMAGE_TYPES)
        listing = ", ".join(images) or "none"
        if topic is None:
            raise SettingError(f"bag {str(path)!r} needs `image_topic`; its image topics: {listing}")
        if topic not in topics:
            raise ValueError(f"bag {str(path)!r} has no topic {topic!r}; its image topics: {listing}")
        if topics[topic] not in IMAGE_TYPES:
            raise ValueError(f"topic {topic!r} in bag {str(path)!r} is {topics[topic]}, not {' or '.join(IMAGE_TYPES)}")
        if not counts[topic]:
            raise ValueError(f"topic {topic!r} in bag {str(path)!r} has no messages")
        self.path, self.topic, self.count = path, topic, counts[topic]

    def __iter__(self) -> Iterator[Frame]:
        from rosbags.highlevel import AnyReader
        from rosbags.typesys import Stores, get_typestore

        from .rosbag import decode_image

        with AnyReader([self.path], default_typestore=get_typestore(Stores.LATEST)) as reader:
            connections = [c for c in reader.connections if c.topic == self.topic]
            for connection, _, raw in reader.messages(connections=connections):
                try:
                    msg = reader.deserialize(raw, connection.msgtype)
                except Exception as err:  # rosbags raises several kinds on a damaged message
                    raise ValueError(f"bag {self.name!r}: a message on {self.topic} cannot be read ({err})") from None
                t = msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9
                yield Frame(decode_image(msg, connection.msgtype, f"bag {self.name!r}, {self.topic} at {t:.6f} s"), t)

    def describe(self) -> dict:
        return {**super().describe(), "image_topic": self.topic}


class StoreFootage(Footage):
    kind = "store"

    def __init__(self, path: Path, split: str | None, trajectory: int | None) -> None:
        import torch

        from .store import open as open_store

        super().__init__(str(path))
        self.store = open_store(path, split=split)
        rows = torch.arange(len(self.store))
        if trajectory is not None:
            rows = torch.nonzero(self.store.trajectory == trajectory).flatten()
            if not len(rows):
                ids = torch.unique(self.store.trajectory).tolist()
                raise ValueError(
                    f"{str(path)!r} (split {split}) has no trajectory {trajectory}; it has {ids[0]}..{ids[-1]}"
                )
        # Trajectory by trajectory, each in time order.
        order = np.lexsort((self.store.time[rows].numpy(), self.store.trajectory[rows].numpy()))
        self.rows = rows[torch.from_numpy(order)]
        if not len(self.rows):
            raise ValueError(f"split {split!r} of {str(path)!r} is empty")
        self.split, self.trajectory, self.count = split, trajectory, len(self.rows)
        self.joint_names = self.store.joint_names

        self.views: dict | None = None  # the stores of each camera, where frames come by camera

    def __iter__(self) -> Iterator[Frame]:
        previous = None
        for start in range(0, len(self.rows), 256):
            rows = self.rows[start : start + 256]
            if self.views is None:
                images = list(self.store.images(rows).numpy())
            else:
                by_camera = {name: view.images(rows).numpy() for name, view in self.views.items()}
                images = [dict(zip(by_camera, step)) for step in zip(*by_camera.values())]
            for row, image in zip(rows.tolist(), images):
                traj = int(self.store.trajectory[row])
                yield Frame(
                    image,
                    float(self.store.time[row]),
                    self.store.states[row].double().numpy(),
                    new_track=previous is not None and traj != previous,
                )
                previous = traj

    def see_through(self, cameras: list) -> None:
        """Gives the frames of the store's ``cameras`` (None: its first), the rows the same: one
        camera's as images, several cameras' as each row's frame of each, by name."""
        from .store import open as open_store

        if len(cameras) > 1:
            self.views = {name: open_store(self.store.path, split=self.split, camera=name) for name in cameras}
        elif cameras[0] not in (None, self.store.camera):
            self.store = open_store(self.store.path, split=self.split, camera=cameras[0])

    def describe(self) -> dict:
        camera = list(self.views) if self.views is not None else self.store.camera
        return {**super().describe(), "split": self.split, "trajectory": self.trajectory, "camera": camera}

    def span(self) -> tuple[float, float]:
        times = self.store.time[self.rows]
        return float(times.min()), float(times.max())


class Camera(Footage):
    kind = "camera"

    def __init__(self, index: int) -> None:
        super().__init__(f"camera {index}")
        self.index = index
        self.capture = cv2.VideoCapture(index)
        if not self.capture.isOpened():
            self.capture.release()
            raise ValueError(f"camera {index} cannot be opened (no such device, or it is in use)")

    def __iter__(self) -> Iterator[Frame]:
        start = None
        try:
            while True:
                ok, bgr = self.capture.read()
                if not ok:
                    return
                now = time.monotonic()
                start = now if start is None else start
                yield Frame(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), now - start)
        finally:
            self.capture.release()

    def describe(self) -> dict:
        return {"kind": self.kind, "device": self.index}


class SyncedFootage(Footage):
    """Sources of several cameras stepped through together by time: each frame of the first
    source is a step, and each other source's frame nearest its time joins it when it lies within
    half of that source's frame interval (the median of its intervals so far); a step without
    one lacks that camera. Frames carry images by camera name, and the first source's truth.
    Sources whose time spans are known must overlap; one that never joins a step is an error."""

    kind = "cameras"

    def __init__(self, sources: dict[str, Footage]) -> None:
        if not sources:
            raise SettingError("give at least one `source` NAME=PATH")
        live = [name for name, footage in sources.items() if isinstance(footage, Camera)]
        if live:
            raise SettingError(f"a live camera cannot be matched by time with other sources ({', '.join(live)})")
        names = list(sources)
        super().__init__(", ".join(f"{name}={footage.name}" for name, footage in sources.items()))
        self.sources, self.count = sources, sources[names[0]].count
        self.joint_names = sources[names[0]].joint_names
        first = sources[names[0]].span()
        for name in names[1:]:
            span = sources[name].span()
            if first is not None and span is not None and (span[0] > first[1] or span[1] < first[0]):
                raise ValueError(
                    self._apart(
                        name, f"({span[0]:.3f} to {span[1]:.3f} s, {names[0]} {first[0]:.3f} to {first[1]:.3f} s)"
                    )
                )

    def _apart(self, name: str, detail: str) -> str:
        first = next(iter(self.sources))
        return f"the clocks of source {name} ({self.sources[name].name}) and {first} do not overlap {detail}"

    def __iter__(self) -> Iterator[Frame]:
        names = list(self.sources)
        others = {name: _Nearest(iter(self.sources[name])) for name in names[1:]}
        for frame in self.sources[names[0]]:
            images = {names[0]: frame.image}
            for name, stream in others.items():
                image = stream.at(frame.time)
                if image is not None:
                    images[name] = image
            yield Frame(images, frame.time, frame.truth, frame.new_track)
        for name, stream in others.items():
            if not stream.joined:
                raise ValueError(self._apart(name, "(no frame of it lies within half its frame interval of a step)"))

    def describe(self) -> dict:
        return {"kind": self.kind, "sources": {name: footage.describe() for name, footage in self.sources.items()}}


class _Nearest:
    """A source's frame nearest each of increasing times, read once, one frame ahead."""

    def __init__(self, frames: Iterator[Frame]) -> None:
        self.frames = frames
        self.current, self.upcoming = next(frames, None), None
        self.intervals: list[float] = []
        self.joined = 0  # steps it joined
        self._advance()

    def _advance(self) -> None:
        self.upcoming = next(self.frames, None)
        if self.current is not None and self.upcoming is not None and len(self.intervals) < 101:
            self.intervals.append(self.upcoming.time - self.current.time)

    def at(self, t: float) -> np.ndarray | None:
        """The image nearest time ``t`` within half the frame interval, else None."""
        while self.upcoming is not None and abs(self.upcoming.time - t) <= abs(self.current.time - t):
            self.current = self.upcoming
            self._advance()
        if self.current is None or not self.intervals:
            return None
        if abs(self.current.time - t) > 0.5 * float(np.median(self.intervals)):
            return None
        self.joined += 1
        return self.current.image


def open_footage(
    source: str | os.PathLike | None,
    *,
    camera: int | None = None,
    image_topic: str | None = None,
    split: str | None = None,
    trajectory: int | None = None,
    fps: float = 30.0,
) -> Footage:
    """The footage at ``source`` (its kind told by what it is, see the module docstring), or
    camera ``camera``."""
    if camera is not None:
        if source is not None:
            raise SettingError("give SOURCE or `camera`, not both")
        return Camera(camera)
    if source is None:
        raise SettingError("give a SOURCE (video, image folder, bag or store) or `camera` N")
    if not fps > 0 or fps == float("inf"):
        raise SettingError(f"`fps` must be a finite number > 0, got {fps}")
    path = Path(source)
    if not path.exists():
        raise FileNotFoundError(f"source {str(path)!r} does not exist")
    if path.is_dir():
        return RosBag(path, image_topic) if (path / "metadata.yaml").is_file() else ImageFolder(path, fps)
    if path.suffix.lower() in BAG_SUFFIXES:
        return RosBag(path, image_topic)
    if h5py.is_hdf5(path):
        return StoreFootage(path, split, trajectory)
    return VideoFile(path)
