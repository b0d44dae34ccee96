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
import math
import os
from dataclasses import dataclass
from importlib.metadata import version
from pathlib import Path

import cv2
import numpy as np

from .._io import progress_bar
from ..settings import ImageSize, check_distinct, setting
from .framing import camera_size, fit_resize
from .pairing import LogImportSettings, Recording, match_streams, pair_with_joints, store_recordings
from .shards import Shard, shard_setting
from .store import DEFAULT_CAMERA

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


def camera_name(topic: str) -> str:
    """The store's name for the camera of an image topic: ``/left/image_raw`` -> ``left.image_raw``."""
    return topic.strip("/").replace("/", ".") or topic


def read_bag(
    bag: str | os.PathLike,
    settings: RosbagSettings,
    sizes: dict[str, ImageSize | None],
    progress: bool = True,
    images: bool = True,
) -> Recording:
    """Reads one bag's images and joint samples and pairs them as ``settings`` say. Each image
    topic's frames are resized to its entry of ``sizes`` (None: set to
    :func:`~perceptcore.data.framing.camera_size` of its first image); the first topic's frames
    are the rows, each further topic gives its frame nearest each row's stamp (within half its
    median interval; a row without one is dropped). ``images=False`` decodes only each topic's
    first image: the recording's pairing from its stamps, its images None."""
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    path, name = Path(bag), str(bag)
    if not path.exists():
        raise FileNotFoundError(f"bag {name!r} does not exist")
    try:
        with AnyReader([path], default_typestore=get_typestore(Stores.LATEST)) as reader:
            topics = {c.topic: c.msgtype for c in reader.connections}
            wanted = [(t, IMAGE_TYPES) for t in settings.image_topic] + [(settings.joint_topic, (JOINT_TYPE,))]
            for topic, allowed in wanted:
                if topic not in topics:
                    listing = ", ".join(f"{t} ({m})" for t, m in sorted(topics.items())) or "none"
                    raise BagError(f"bag {name!r} has no topic {topic!r}; its topics: {listing}")
                if topics[topic] not in allowed:
                    raise BagError(f"topic {topic!r} in bag {name!r} is {topics[topic]}, not {' or '.join(allowed)}")
            frames, joint_times, positions, seen, shapes = _read_messages(
                reader, path, settings, sizes, progress, images
            )
    except (BagError, FileNotFoundError):
        raise
    except Exception as err:  # rosbags reports a damaged bag with many exception types
        raise BagError(f"bag {name!r} cannot be read: {type(err).__name__}: {err}") from None
    joint_topic, joints = settings.joint_topic, settings.joints
    unknown = [j for j in joints if j not in seen]
    if unknown:
        raise BagError(
            f"joint {', '.join(map(repr, unknown))} is not in {joint_topic!r} of bag {name!r}; it has {', '.join(sorted(seen)) or 'no joints'}"
        )
    for topic, (times, _) in frames.items():
        if not times:
            raise BagError(f"topic {topic!r} in bag {name!r} has no messages")
    if not joint_times:
        raise BagError(f"no message on {joint_topic!r} in bag {name!r} has all of {', '.join(joints)}")
    recording = _pair(name, frames, np.asarray(joint_times), np.stack(positions), settings)
    recording.frame_sizes = [shapes[topic] for topic in settings.image_topic]
    return recording


def _read_messages(reader, path: Path, settings: RosbagSettings, sizes: dict, progress: bool, images: bool) -> tuple:
    """Every image topic's (stamps, frames), the joint samples' stamps, positions and the joint
    names seen, in the bag's order, and each image topic's (height, width) of its first image.
    ``images=False``: the frames are left out (only the first of each topic is decoded)."""
    name, joints = str(path), settings.joints
    connections = [c for c in reader.connections if c.topic in (*settings.image_topic, settings.joint_topic)]
    frames = {topic: ([], []) for topic in settings.image_topic}
    joint_times, positions, seen, shapes = [], [], set(), {}
    messages = reader.messages(connections=connections)
    total = sum(c.msgcount for c in connections)
    for connection, _, raw in progress_bar(
        messages, total=total, unit="msg", desc=f"read {path.name}", enabled=progress
    ):
        msg = reader.deserialize(raw, connection.msgtype)
        t = _stamp(msg)
        where = f"bag {name!r}, {connection.topic} at {t:.6f} s"
        if connection.topic in frames:
            frames[connection.topic][0].append(t)
            if not images and connection.topic in shapes:
                continue
            image = decode_image(msg, connection.msgtype, where)
            sizes[connection.topic] = sizes[connection.topic] or camera_size(*image.shape[:2])
            shapes.setdefault(connection.topic, image.shape[:2])
            if images:
                frames[connection.topic][1].append(fit_resize(image, sizes[connection.topic]))
            continue
        names = list(msg.name)
        seen.update(names)
        if not all(j in names for j in joints):
            continue
        if len(msg.position) < len(names):
            raise BagError(f"{where}: {len(names)} names but {len(msg.position)} positions")
        sample = np.array([msg.position[names.index(j)] for j in joints], np.float64)
        if not np.isfinite(sample).all():
            bad = [j for j, v in zip(joints, sample) if not np.isfinite(v)]
            raise BagError(f"{where}: joint {', '.join(bad)} is NaN or infinite")
        joint_times.append(t)
        positions.append(sample)
    return frames, joint_times, positions, seen, shapes


def _pair(
    name: str, frames: dict, joint_times: np.ndarray, positions: np.ndarray, settings: RosbagSettings
) -> Recording:
    """The first topic's frames as rows, paired with the joints; the other topics' nearest frames beside them."""
    streams = []
    for topic in settings.image_topic:
        times, images = frames[topic]
        order = np.argsort(times, kind="stable")
        streams.append((np.asarray(times)[order] - settings.time_offset, np.stack(images)[order] if images else None))
    times, images = streams[0]
    others = [
        (camera_name(topic), t, frames, 0.5 * float(np.median(np.diff(t))) if len(t) > 1 else math.inf)
        for topic, (t, frames) in zip(settings.image_topic[1:], streams[1:])
    ]
    usable, views = match_streams(times, others)
    pairing = pair_with_joints(times, joint_times, positions, settings.max_gap, usable)
    return Recording(name, images, times, pairing, views)


@dataclass(frozen=True)
class RosbagSettings(LogImportSettings):
    """What ``perceptcore data import-rosbag`` reads: an image topic and a joint-state topic."""

    image_topic: list[str] = setting(
        help="a sensor_msgs/Image or CompressedImage topic; repeat for several (one store, a camera each)",
        repeat=True,
        metavar="TOPIC",
    )
    joint_topic: str = setting(help="the sensor_msgs/JointState topic")
    shard: Shard | None = shard_setting("import", "bags")

    def __post_init__(self) -> None:
        super().__post_init__()
        check_distinct(self, "image_topic", camera_name)  # topics of different cameras
        if self.shard is not None:
            object.__setattr__(self, "shard", Shard.parse(self.shard))


def import_rosbags(
    bags: list[str],
    out: str | os.PathLike,
    settings: RosbagSettings | None = None,
    *,
    progress: bool = True,
    **fields,
) -> Path:
    """Imports one or more bags into the store at ``out``; each bag is at least one trajectory.

    With ``settings.shard`` I/N, only the I-th of N runs of consecutive bags is imported, as the
    store of all bags holds it (:mod:`perceptcore.data.shards`): the other bags are read for
    their time stamps alone, since their trajectories come before or after the shard's and
    their frame intervals set the store's fps.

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
    sizes = {topic: s.image_size for topic in s.image_topic}  # the first bag's set the others' where None
    mine = set(range(len(bags)) if s.shard is None else s.shard.take(range(len(bags)), "bags"))
    recordings = [read_bag(bag, s, sizes, progress, images=i in mine) for i, bag in enumerate(bags)]
    size = sizes[s.image_topic[0]]
    source = {
        "importer": "perceptcore data import-rosbag",
        "perceptcore": version("perceptcore"),
        "bags": [str(b) for b in bags],
        "image_topic": s.image_topic[0],
        **({"image_topics": s.image_topic} if len(s.image_topic) > 1 else {}),
        "joint_topic": s.joint_topic,
        "joints": s.joints,
        "size": list(size),
        "max_gap": s.max_gap,
        "time_offset": s.time_offset,
        "splits": s.splits,
        "seed": s.seed,
    }
    first = camera_name(s.image_topic[0]) if len(s.image_topic) > 1 else DEFAULT_CAMERA
    return store_recordings(out, recordings, s, source=source, camera_name=first)
