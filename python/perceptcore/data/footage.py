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
    """One frame: RGB uint8 [H, W, 3], its time in seconds, the true state [n] where known, and
    whether a new recording starts here (a store's next trajectory)."""

    image: np.ndarray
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

    def __iter__(self) -> Iterator[Frame]:
        previous = None
        for start in range(0, len(self.rows), 256):
            rows = self.rows[start : start + 256]
            images = self.store.images(rows).numpy()
            for row, image in zip(rows.tolist(), images):
                traj = int(self.store.trajectory[row])
                yield Frame(
                    image,
                    float(self.store.time[row]),
                    self.store.states[row].double().numpy(),
                    new_track=previous is not None and traj != previous,
                )
                previous = traj

    def see_through(self, camera: str | None) -> None:
        """Gives the frames of the store's ``camera`` (None: its first), the rows the same."""
        from .store import open as open_store

        if camera not in (None, self.store.camera):
            self.store = open_store(self.store.path, split=self.split, camera=camera)

    def describe(self) -> dict:
        return {**super().describe(), "split": self.split, "trajectory": self.trajectory, "camera": self.store.camera}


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
