"""Pairing camera frames with joint samples, shared by the importers.

Each image is given the joint positions linearly interpolated at its time stamp between the
joint samples just before and just after it (a sample at exactly its stamp is used as is). An
image whose nearest samples on either side are more than ``max_gap`` seconds away (or that lies
before the first or after the last sample) is dropped. A new trajectory starts at the first kept
image of a recording, after any dropped image, and wherever consecutive kept images have a
joint-sample gap of more than ``max_gap`` between them.

Every importer takes a time offset d (``--time-offset``, seconds; ``perceptcore align``
estimates it): a frame stamped t shows the robot as it was at t - d on the joint log's clock (a
camera's latency, for d > 0), so it is paired with the joints at t - d, and the store's ``time``
is t - d.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .splits import assign_splits, parse_splits
from .store import StoreWriter

MAX_TIME_OFFSET = 10.0  # seconds; more is a wrong clock rather than a latency


def check_time_offset(offset: float) -> None:
    if not (math.isfinite(offset) and abs(offset) <= MAX_TIME_OFFSET):
        raise ValueError(f"--time-offset must be a finite number of seconds within +-{MAX_TIME_OFFSET:g}, got {offset}")


@dataclass
class Pairing:
    keep: np.ndarray  # bool [images]
    states: np.ndarray  # float64 [kept, n]
    new_trajectory: np.ndarray  # bool [kept]: this kept image starts a trajectory


def pair_with_joints(
    image_times: np.ndarray, joint_times: np.ndarray, joint_positions: np.ndarray, max_gap: float
) -> Pairing:
    """Pairs images (times [m], increasing) with joint samples (times [j] in any order,
    positions [j, n]); see the module docstring."""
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
    keep = exact | close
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
    """One bag or video after pairing: its images [m, H, W, 3] and their times [m], increasing."""

    name: str
    images: np.ndarray
    times: np.ndarray
    pairing: Pairing


def store_recordings(
    out,
    recordings: list[Recording],
    *,
    joint_names: list[str],
    size: tuple[int, int],
    robot: str,
    source: dict,
    splits: str,
    seed: int,
) -> Path:
    """Writes the kept frames of the recordings to one store; every recording starts at least
    one trajectory. ``fps`` is taken from the median frame interval."""
    trajectory, next_id = [], 0
    for rec in recordings:
        if not rec.pairing.keep.any():
            raise ValueError(f"{rec.name}: no image has joint samples within --max-gap of its time stamp")
        ids = np.cumsum(rec.pairing.new_trajectory) - 1 + next_id
        trajectory.append(ids)
        next_id = int(ids[-1]) + 1
    intervals = np.concatenate([np.diff(rec.times) for rec in recordings])
    intervals = intervals[intervals > 0]
    fps = float(1.0 / np.median(intervals)) if len(intervals) else 0.0
    all_trajectory = np.concatenate(trajectory)
    split_sizes = parse_splits(splits)
    with StoreWriter(out, joint_names=joint_names, image_size=size, robot=robot, source=source, fps=fps) as writer:
        for rec, ids in zip(recordings, trajectory):
            keep = rec.pairing.keep
            writer.append(
                images=rec.images[keep],
                states=rec.pairing.states.astype(np.float32),
                trajectory=ids.astype(np.int64),
                time=rec.times[keep],
            )
        return writer.close(assign_splits(all_trajectory, split_sizes, seed))
