"""Pairing camera frames with joint samples, shared by the importers.

Each image is given the joint positions linearly interpolated at its time stamp between the
joint samples just before and just after it (a sample at exactly its stamp is used as is). An
image whose nearest samples on either side are more than ``max_gap`` seconds away (or that lies
before the first or after the last sample) is dropped. A new trajectory starts at the first kept
image of a recording, after any dropped image, and wherever consecutive kept images have a
joint-sample gap of more than ``max_gap`` between them.

Every importer takes a time offset d (``time_offset``, seconds; ``perceptcore align``
estimates it): a frame stamped t shows the robot as it was at t - d on the joint log's clock (a
camera's latency, for d > 0), so it is paired with the joints at t - d, and the store's ``time``
is t - d.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..settings import STORE_SIDES, ImageSize, SettingError, as_image_size, image_size, names, seed_setting, setting
from .splits import DEFAULT_SPLITS, assign_splits, parse_splits
from .store import DEFAULT_CAMERA, Camera, StoreWriter

MAX_TIME_OFFSET = 10.0  # seconds; more is a wrong clock rather than a latency


@dataclass(frozen=True, kw_only=True)
class ImportSettings:
    """What every importer takes: the stored image size, the frames' time offset and the splits."""

    image_size: ImageSize | None = setting(
        None,
        "a side (a square) or width x height, e.g. 80x60; frames are cut to its aspect ratio "
        "(default: 64 wide at the camera's aspect ratio, 64x48 for 640x480)",
        flag="--size",
        parse=image_size,
        metavar="SIZE",
    )
    time_offset: float = setting(
        0.0, "seconds by which the frames lag the joint log (perceptcore align estimates it)", metavar="SECONDS"
    )
    splits: str = setting(DEFAULT_SPLITS, "split sizes, name=size,...")
    seed: int = seed_setting("the splits")

    def __post_init__(self) -> None:
        if self.image_size is not None:
            try:
                object.__setattr__(self, "image_size", as_image_size(self.image_size, "`image_size`", STORE_SIDES))
            except ValueError as err:
                raise SettingError(str(err)) from None
        if not (math.isfinite(self.time_offset) and abs(self.time_offset) <= MAX_TIME_OFFSET):
            raise SettingError(
                f"`time_offset` must be a finite number of seconds within +-{MAX_TIME_OFFSET:g}, got {self.time_offset}"
            )
        parse_splits(self.splits)


@dataclass(frozen=True, kw_only=True)
class LogImportSettings(ImportSettings):
    """What the importers of frames and a separate joint log take: the joints, how far apart a
    frame and its joint samples may be, and the robot's name."""

    joints: list[str] = setting(help="joint names, comma separated", parse=names)
    max_gap: float = setting(0.1, "seconds between a frame and the joint samples it is paired with")
    robot: str = setting("unknown", "robot name stored in the file")

    def __post_init__(self) -> None:
        super().__post_init__()
        if not self.joints:
            raise SettingError("`joints` names no joint")
        if not self.max_gap > 0:
            raise SettingError(f"`max_gap` must be > 0, got {self.max_gap}")


@dataclass
class Pairing:
    keep: np.ndarray  # bool [images]
    states: np.ndarray  # float64 [kept, n]
    new_trajectory: np.ndarray  # bool [kept]: this kept image starts a trajectory


def pair_with_joints(
    image_times: np.ndarray,
    joint_times: np.ndarray,
    joint_positions: np.ndarray,
    max_gap: float,
    usable: np.ndarray | None = None,
) -> Pairing:
    """Pairs images (times [m], increasing) with joint samples (times [j] in any order,
    positions [j, n]); see the module docstring. An image that ``usable`` [m] marks False is
    dropped as one without joint samples is (another camera has no frame at its time)."""
    image_times = np.asarray(image_times, np.float64)
    if np.any(np.diff(image_times) < 0):
        raise ValueError("image time stamps must be in increasing order")
    order = np.argsort(joint_times, kind="stable")
    jt = np.asarray(joint_times, np.float64)[order]
    jp = np.asarray(joint_positions, np.float64)[order]
    # Of samples sharing a stamp, the last one recorded counts.
    last = np.append(jt[1:] != jt[:-1], True)
    jt, jp = jt[last], jp[last]
    right = np.searchsorted(jt, image_times, side="left")  # first sample at or after the image
    exact = (right < len(jt)) & (jt[np.minimum(right, len(jt) - 1)] == image_times)
    left = right - 1
    inside = (left >= 0) & (right < len(jt))
    li, ri = np.clip(left, 0, len(jt) - 1), np.clip(right, 0, len(jt) - 1)
    close = inside & (image_times - jt[li] <= max_gap) & (jt[ri] - image_times <= max_gap)
    keep = (exact | close) & (True if usable is None else np.asarray(usable, bool))
    span = np.where(inside, jt[ri] - jt[li], 1.0)
    weight = np.where(exact | ~inside, 0.0, (image_times - jt[li]) / np.where(span > 0, span, 1.0))
    states = np.where(exact[:, None], jp[ri], jp[li] + weight[:, None] * (jp[ri] - jp[li]))[keep]
    gaps = np.diff(jt)  # gaps[k]: between samples k and k + 1
    kept = np.flatnonzero(keep)
    new = np.ones(len(kept), bool)
    for i in range(1, len(kept)):
        a, b = kept[i - 1], kept[i]
        if b != a + 1:
            continue
        # The samples from the first at or after image a to the last before (or at) image b.
        lo, hi = ri[a], ri[b] if exact[b] else li[b]
        new[i] = gaps[lo:hi].max(initial=0.0) > max_gap
    return Pairing(keep, states, new)


@dataclass
class Recording:
    """One bag or video after pairing: its images [m, H, W, 3] (None: read by its time stamps
    alone) and their times [m], increasing; ``views``: each further camera's frames
    [m, H', W', 3] at the same times (or None), by name;
    ``frame_sizes``: the (height, width) of each camera's source frames, the first's first."""

    name: str
    images: np.ndarray
    times: np.ndarray
    pairing: Pairing
    views: dict[str, np.ndarray] = field(default_factory=dict)
    frame_sizes: list[tuple[int, int]] = field(default_factory=list)


def match_streams(times: np.ndarray, streams: list[tuple[str, np.ndarray, np.ndarray, float]]) -> tuple:
    """Each further stream's frame nearest each of ``times``: for streams of (name, frame times,
    frames, tolerance in seconds), (whether every stream has one within its tolerance [m], the
    frames [m, ...] by name; None for a stream whose frames are None)."""
    usable, views = np.ones(len(times), bool), {}
    for name, frame_times, frames, tolerance in streams:
        index, near = nearest_frames(times, frame_times, tolerance)
        usable &= near
        views[name] = None if frames is None else frames[index]
    return usable, views


def nearest_frames(times: np.ndarray, frame_times: np.ndarray, tolerance: float) -> tuple[np.ndarray, np.ndarray]:
    """For each of ``times``, the index of the nearest of ``frame_times`` (increasing) and
    whether it lies within ``tolerance`` seconds: another camera's frame at each time."""
    frame_times = np.asarray(frame_times, np.float64)
    right = np.clip(np.searchsorted(frame_times, times), 0, len(frame_times) - 1)
    left = np.clip(right - 1, 0, len(frame_times) - 1)
    index = np.where(np.abs(frame_times[left] - times) <= np.abs(frame_times[right] - times), left, right)
    return index, np.abs(frame_times[index] - times) <= tolerance


def store_recordings(
    out, recordings: list[Recording], settings: LogImportSettings, *, source: dict, camera_name: str = DEFAULT_CAMERA
) -> Path:
    """Writes the kept frames of the recordings to one store, with the joints, robot name and
    splits of ``settings``; every recording starts at least one trajectory. ``fps`` is taken
    from the median frame interval. Recordings with ``views`` make a store of several cameras,
    the first one called ``camera_name``.

    With ``settings.shard`` (a :class:`~perceptcore.data.shards.Shard`), only the shard's run of
    the recordings is written, as the store of all of them holds it; the others need only their
    name, times, pairing and frame sizes (their images may be None, the recording read by its
    time stamps alone)."""
    trajectory, next_id = [], 0
    for rec in recordings:
        if not rec.pairing.keep.any():
            raise SettingError(f"{rec.name}: no image has joint samples within `max_gap` of its time stamp")
        ids = np.cumsum(rec.pairing.new_trajectory) - 1 + next_id
        trajectory.append(ids)
        next_id = int(ids[-1]) + 1
    intervals = np.concatenate([np.diff(rec.times) for rec in recordings])
    intervals = intervals[intervals > 0]
    fps = float(1.0 / np.median(intervals)) if len(intervals) else 0.0
    # The source's frame sizes where every recording had the same.
    shared = all(rec.frame_sizes == recordings[0].frame_sizes for rec in recordings)
    frame_sizes = recordings[0].frame_sizes if shared and recordings[0].frame_sizes else None
    every = np.arange(next_id)
    shard = getattr(settings, "shard", None)
    if shard is not None:
        chosen = shard.take(range(len(recordings)), "recordings")
        recordings, trajectory = [recordings[i] for i in chosen], [trajectory[i] for i in chosen]
    first = recordings[0]
    names = list(first.views)
    frame_sizes = frame_sizes or [None] * (len(names) + 1)
    cameras = [Camera(name, first.views[name].shape[1:3], frame_size=f) for name, f in zip(names, frame_sizes[1:])]
    more = {"camera_name": camera_name, "cameras": cameras} if cameras else {}
    with StoreWriter(
        out,
        joint_names=settings.joints,
        image_size=first.images.shape[1:3],
        robot=settings.robot,
        source=source,
        fps=fps,
        camera_frame_size=frame_sizes[0],
        shard=None if shard is None else shard.attribute(settings.splits, settings.seed),
        **more,
    ) as writer:
        for rec, ids in zip(recordings, trajectory):
            keep = rec.pairing.keep
            writer.append(
                views={name: {"images": rec.views[name][keep]} for name in names},
                images=rec.images[keep],
                states=rec.pairing.states.astype(np.float32),
                trajectory=ids.astype(np.int64),
                time=rec.times[keep],
            )
        return writer.close(
            assign_splits(np.concatenate(trajectory), parse_splits(settings.splits), settings.seed, every)
        )
