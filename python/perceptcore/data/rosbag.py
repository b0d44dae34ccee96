"""ROS bags (ROS1 ``.bag`` files, ROS2 bag folders with sqlite3 or mcap storage) into a store,
read with ``rosbags`` (no ROS install).

One image topic (``sensor_msgs/Image`` in rgb8, bgr8, rgba8, bgra8 or mono8, or
``sensor_msgs/CompressedImage``) and one ``sensor_msgs/JointState`` topic. Joints are picked by
name in each message (publishers order them differently; messages without all of them, such as
a gripper's own joint states, are skipped). Images are paired with the joints at their header
stamps as :mod:`perceptcore.data.pairing` describes, centre-cropped and resized.
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass
from importlib.metadata import version
from pathlib import Path

import cv2
import numpy as np

from .._io import progress_bar
from ..settings import ImageSize, setting
from .framing import camera_size, fit_resize
from .pairing import LogImportSettings, Recording, pair_with_joints, store_recordings

IMAGE_TYPES = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")
JOINT_TYPE = "sensor_msgs/msg/JointState"
_CHANNELS = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4, "mono8": 1}
_TO_RGB = {
    "bgr8": cv2.COLOR_BGR2RGB,
    "rgba8": cv2.COLOR_RGBA2RGB,
    "bgra8": cv2.COLOR_BGRA2RGB,
    "mono8": cv2.COLOR_GRAY2RGB,
}


class BagError(ValueError):
    """A bag that cannot be imported as asked (missing topic, unknown joint, bad message)."""


def _stamp(msg) -> float:
    return msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9


def decode_image(msg, msgtype: str, where: str) -> np.ndarray:
    """An Image or CompressedImage message as RGB uint8 [H, W, 3]."""
    if msgtype.endswith("CompressedImage"):
        bgr = cv2.imdecode(np.asarray(msg.data, np.uint8), cv2.IMREAD_COLOR)
        if bgr is None:
            raise BagError(f"{where}: a CompressedImage ({msg.format!r}) cannot be decoded")
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    channels = _CHANNELS.get(msg.encoding)
    if channels is None:
        raise BagError(f"{where}: image encoding {msg.encoding!r} is not supported; use one of {', '.join(_CHANNELS)}")
    H, W, step = int(msg.height), int(msg.width), int(msg.step)
    data = np.asarray(msg.data, np.uint8)
    if step < W * channels or data.size < H * step:
        raise BagError(f"{where}: image data ({data.size} bytes, step {step}) does not fit {W}x{H} {msg.encoding}")
    image = data[: H * step].reshape(H, step)[:, : W * channels].reshape(H, W, channels)
    return cv2.cvtColor(image, _TO_RGB[msg.encoding]) if msg.encoding in _TO_RGB else image.copy()


def read_bag(
    bag: str | os.PathLike, settings: RosbagSettings, size: ImageSize | None, progress: bool = True
) -> Recording:
    """Reads one bag's images (resized to ``size``; None: :func:`~perceptcore.data.framing.camera_size`
    of its first image) and joint samples and pairs them as ``settings`` say."""
    image_topic, joint_topic, joints = settings.image_topic, settings.joint_topic, settings.joints
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    path = Path(bag)
    name = str(bag)
    if not path.exists():
        raise FileNotFoundError(f"bag {name!r} does not exist")
    try:
        with AnyReader([path], default_typestore=get_typestore(Stores.LATEST)) as reader:
            topics = {c.topic: c.msgtype for c in reader.connections}
            for topic, allowed in ((image_topic, IMAGE_TYPES), (joint_topic, (JOINT_TYPE,))):
                if topic not in topics:
                    listing = ", ".join(f"{t} ({m})" for t, m in sorted(topics.items())) or "none"
                    raise BagError(f"bag {name!r} has no topic {topic!r}; its topics: {listing}")
                if topics[topic] not in allowed:
                    raise BagError(f"topic {topic!r} in bag {name!r} is {topics[topic]}, not {' or '.join(allowed)}")
            connections = [c for c in reader.connections if c.topic in (image_topic, joint_topic)]
            total = sum(c.msgcount for c in connections)
            image_times, images, joint_times, positions, seen = [], [], [], [], set()
            for connection, _, raw in progress_bar(
                reader.messages(connections=connections),
                total=total,
                unit="msg",
                desc=f"read {path.name}",
                enabled=progress,
            ):
                msg = reader.deserialize(raw, connection.msgtype)
                t = _stamp(msg)
                if connection.topic == image_topic:
                    where = f"bag {name!r}, {image_topic} at {t:.6f} s"
                    image = decode_image(msg, connection.msgtype, where)
                    size = size or camera_size(*image.shape[:2])
                    images.append(fit_resize(image, size))
                    image_times.append(t)
                    continue
                names = list(msg.name)
                seen.update(names)
                if not all(j in names for j in joints):
                    continue
                if len(msg.position) < len(names):
                    raise BagError(
                        f"bag {name!r}, {joint_topic} at {t:.6f} s: {len(names)} names but {len(msg.position)} positions"
                    )
                sample = np.array([msg.position[names.index(j)] for j in joints], np.float64)
                if not np.isfinite(sample).all():
                    bad = [j for j, v in zip(joints, sample) if not np.isfinite(v)]
                    raise BagError(
                        f"bag {name!r}, {joint_topic} at {t:.6f} s: joint {', '.join(bad)} is NaN or infinite"
                    )
                joint_times.append(t)
                positions.append(sample)
    except (BagError, FileNotFoundError):
        raise
    except Exception as err:  # rosbags reports a damaged bag with many exception types
        raise BagError(f"bag {name!r} cannot be read: {type(err).__name__}: {err}") from None
    unknown = [j for j in joints if j not in seen]
    if unknown:
        raise BagError(
            f"joint {', '.join(map(repr, unknown))} is not in {joint_topic!r} of bag {name!r}; it has {', '.join(sorted(seen)) or 'no joints'}"
        )
    if not images:
        raise BagError(f"topic {image_topic!r} in bag {name!r} has no messages")
    if not joint_times:
        raise BagError(f"no message on {joint_topic!r} in bag {name!r} has all of {', '.join(joints)}")
    order = np.argsort(image_times, kind="stable")
    times = np.asarray(image_times)[order] - settings.time_offset
    stacked = np.stack(images)[order]
    pairing = pair_with_joints(times, np.asarray(joint_times), np.stack(positions), settings.max_gap)
    return Recording(name, stacked, times, pairing)


@dataclass(frozen=True)
class RosbagSettings(LogImportSettings):
    """What ``perceptcore data import-rosbag`` reads: an image topic and a joint-state topic."""

    image_topic: str = setting(help="the sensor_msgs/Image or CompressedImage topic")
    joint_topic: str = setting(help="the sensor_msgs/JointState topic")


def import_rosbags(
    bags: list[str],
    out: str | os.PathLike,
    settings: RosbagSettings | None = None,
    *,
    progress: bool = True,
    **fields,
) -> Path:
    """Imports one or more bags into the store at ``out``; each bag is at least one trajectory.

    Args:
        bags: ROS 1 ``.bag`` files or ROS 2 bag folders.
        out: the store to write (``.h5``).
        settings: what to read; ``fields`` (``image_topic=``, ``joint_topic=``, ``joints=`` at
            least) set or override its fields.
        progress: show a progress bar per bag.

    Returns:
        The store's path.

    Example:
        >>> from perceptcore.data.rosbag import RosbagSettings
        >>> settings = RosbagSettings(image_topic="/camera/color", joint_topic="/joint_states", joints=["elbow"])
        >>> settings.max_gap, settings.image_size  # each frame within 0.1 s of a joint sample; 64 px wide
        (0.1, None)
        >>> RosbagSettings(image_topic="/camera/color", joint_topic="/joint_states", joints=[])
        Traceback (most recent call last):
        perceptcore.settings.SettingError: joints names no joint
    """
    s = dataclasses.replace(settings, **fields) if settings else RosbagSettings(**fields)
    if not bags:
        raise ValueError("give at least one bag")
    size, recordings = s.image_size, []
    for bag in bags:  # the first bag's images set the size of the others' where image_size does not
        recordings.append(read_bag(bag, s, size, progress))
        size = recordings[-1].images.shape[1:3]
    source = {
        "importer": "perceptcore data import-rosbag",
        "perceptcore": version("perceptcore"),
        "bags": [str(b) for b in bags],
        "image_topic": s.image_topic,
        "joint_topic": s.joint_topic,
        "joints": s.joints,
        "size": list(size),
        "max_gap": s.max_gap,
        "time_offset": s.time_offset,
        "splits": s.splits,
        "seed": s.seed,
    }
    return store_recordings(
        out, recordings, joint_names=s.joints, size=size, robot=s.robot, source=source, splits=s.splits, seed=s.seed
    )
