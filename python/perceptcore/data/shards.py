"""Stores made in parts: each of N processes, jobs or cluster workers writes one shard, a
deterministic part of the work (``--shard I/N``), and :func:`merge` joins the shards into the
store one process writes with the same settings: the same states, the same bytes in every image,
the same splits.

The work is shared out by trajectory (a simulated trajectory, a recording, an episode; a frame
of a ``uniform`` dataset is its own): shard I of N takes the I-th of N runs of consecutive
trajectories, as equal in count as they can be. A shard is a store of its own (it opens, trains
and evaluates alone), whose splits are the whole store's restricted to its frames; its attribute
``shard`` (JSON) says which part it is and how the whole store's splits are dealt, so that
:func:`merge` can check the parts and deal the splits over all of them.

Example:
    >>> import os, tempfile
    >>> from perceptcore import data
    >>> from perceptcore.data import shards, sim
    >>> folder = tempfile.mkdtemp()
    >>> parts = [
    ...     sim.generate(os.path.join(folder, f"part{i}.h5"), n=12, image_size=16, shard=f"{i}/3", progress=False)
    ...     for i in range(3)
    ... ]
    >>> whole = shards.merge(parts, os.path.join(folder, "whole.h5"), progress=False)
    >>> len(data.open(whole)), [len(data.open(p)) for p in parts]
    (12, [4, 4, 4])
"""

from __future__ import annotations

import glob
import json
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np
import torch

from .._io import progress_bar
from ..settings import SettingError, setting
from .paging import StoreFrames
from .splits import assign_splits, parse_splits
from .store import CAMERA_ATTRIBUTES, Camera, PerceptDataset, StoreWriter, _camera_group, _open_h5, camera_names


@dataclass(frozen=True)
class Shard:
    """Part ``index`` (0 to ``count`` - 1) of a store made in ``count`` parts."""

    index: int
    count: int

    def __post_init__(self) -> None:
        if not (self.count >= 1 and 0 <= self.index < self.count):
            raise SettingError(f"`shard` {self.index}/{self.count}: I/N needs N >= 1 and 0 <= I < N")

    @classmethod
    def parse(cls, text: str | Shard) -> Shard:
        """``"I/N"`` (e.g. ``0/4`` to ``3/4``, as a Slurm array's task ids count) as a Shard."""
        if isinstance(text, Shard):
            return text
        index, sep, count = str(text).partition("/")
        try:
            numbers = int(index), int(count)
        except ValueError:
            numbers = None
        if not sep or numbers is None:
            raise SettingError(f"`shard` {text!r} is not I/N, e.g. 0/4")
        return cls(*numbers)

    def __str__(self) -> str:
        return f"{self.index}/{self.count}"

    def take(self, units: Sequence, what: str = "trajectories") -> list:
        """This shard's run of ``units`` (trajectory ids, episodes, recordings: ``what``), in their order."""
        units = list(units)
        if len(units) < self.count:
            raise SettingError(f"`shard` {self}: the work has {len(units)} {what}, fewer than the {self.count} shards")
        return units[len(units) * self.index // self.count : len(units) * (self.index + 1) // self.count]

    def attribute(self, splits: str, seed: int) -> dict:
        """The store's ``shard`` attribute: this part and how the whole store's splits are dealt."""
        return {"index": self.index, "count": self.count, "splits": splits, "seed": seed}


def shard_setting(verb: str, what: str):
    """The ``shard`` setting of a command that makes a store in parts: it ``verb``s only part I
    of N of ``what``."""
    return setting(
        None,
        f"{verb} only part I of N (0 <= I < N) of the {what}; perceptcore data merge joins the N parts "
        "into the store one process writes",
        parse=Shard.parse,
        metavar="I/N",
    )


def shard_of(f: h5py.File) -> dict | None:
    """The ``shard`` attribute of an open store (None: a whole store)."""
    text = f.attrs.get("shard")
    if text is None:
        return None
    try:
        shard = json.loads(text)
        Shard(int(shard["index"]), int(shard["count"]))
        parse_splits(str(shard["splits"]))
        int(shard["seed"])
    except (TypeError, ValueError, KeyError) as err:
        raise ValueError(f"dataset {str(f.filename)!r} has a broken shard attribute ({err})") from None
    return shard


def _plain(value):
    """An attribute's value as plain Python, to compare."""
    value = value.tolist() if isinstance(value, np.ndarray) else value
    if isinstance(value, list):
        return [v.decode() if isinstance(v, bytes) else v for v in value]
    return value.decode() if isinstance(value, bytes) else value


def _layout(f: h5py.File) -> dict:
    """Everything of a store that every shard of one store shares: attributes but the shard's,
    the cameras' attributes and which parts (masks, depth) each camera holds."""
    cameras = {}
    for name in camera_names(f):
        group = _camera_group(f, name)
        cameras[name] = {
            "parts": [part for part in ("images", "masks", "depth") if part in group],
            **{k: _plain(v) for k, v in group.attrs.items() if k in CAMERA_ATTRIBUTES},
        }
    return {"attrs": {k: _plain(v) for k, v in f.attrs.items() if k != "shard"}, "cameras": cameras}


def _writer_arguments(f: h5py.File) -> dict:
    """StoreWriter's arguments for a store laid out as the open store ``f``."""
    names = camera_names(f)
    first = f.attrs
    more = []
    for name in names[1:]:
        attrs = f["cameras"][name].attrs
        more.append(
            Camera(
                name,
                tuple(int(v) for v in attrs["image_size"]),
                attrs.get("camera_intrinsics"),
                attrs.get("camera_extrinsics"),
                tuple(int(v) for v in attrs["source_frame_size"]) if "source_frame_size" in attrs else None,
            )
        )
    frame_size = first.get("source_frame_size")
    return {
        "joint_names": [str(v) for v in _plain(np.atleast_1d(first["joint_names"]))],
        "image_size": tuple(int(v) for v in first["image_size"]),
        "robot": str(first["robot"]),
        "source": json.loads(first["source"]),
        "fps": float(first["fps"]),
        "masks": "masks" in f,
        "depth": "depth" in f,
        "camera_intrinsics": first.get("camera_intrinsics"),
        "camera_extrinsics": first.get("camera_extrinsics"),
        "camera_frame_size": None if frame_size is None else tuple(int(v) for v in frame_size),
        **({"camera_name": names[0], "cameras": more} if more else {}),
    }


def _checked(files: list[h5py.File], paths: list[Path]) -> list[int]:
    """The order of the shards by index, after checking that they are every part of one store."""
    shards = []
    for f, path in zip(files, paths):
        shard = shard_of(f)
        if shard is None:
            raise ValueError(f"dataset {str(path)!r} is a whole store, not a shard (it has no shard attribute)")
        shards.append(shard)
    count = shards[0]["count"]
    for shard, path in zip(shards, paths):
        if shard["count"] != count:
            raise ValueError(f"{str(path)!r} is shard {shard['index']}/{shard['count']}, not one of {count}")
    seen: dict[int, Path] = {}
    for shard, path in zip(shards, paths):
        if shard["index"] in seen:
            raise ValueError(
                f"shard {shard['index']}/{count} is given twice: {str(seen[shard['index']])!r} and {str(path)!r}"
            )
        seen[shard["index"]] = path
    missing = sorted(set(range(count)) - set(seen))
    if missing:
        raise ValueError(f"shard {missing[0]}/{count} is missing ({len(seen)} of {count} given)")
    first = _layout(files[0])
    for f, path, shard in zip(files, paths, shards):
        if (shard["splits"], shard["seed"]) != (shards[0]["splits"], shards[0]["seed"]) or _layout(f) != first:
            raise ValueError(f"{str(path)!r} is not a part of the same store as {str(paths[0])!r}: its settings differ")
    ids = [set(np.unique(f["trajectory"][()]).tolist()) for f in files]
    for i in range(len(ids)):
        for j in range(i + 1, len(ids)):
            if ids[i] & ids[j]:
                raise ValueError(f"{str(paths[i])!r} and {str(paths[j])!r} share trajectory {min(ids[i] & ids[j])}")
    return sorted(range(len(files)), key=lambda i: shards[i]["index"])


def merge(shards: Sequence[str | os.PathLike], out: str | os.PathLike, *, progress: bool = True) -> Path:
    """Joins every shard of a store into the store at ``out`` and returns its path.

    Args:
        shards: the shards' files, in any order (all N of them, each once).
        out: the store to write (``.h5``); written to a temporary file and renamed at the end.
        progress: show a progress bar over the frames.

    Returns:
        The merged store's path. Its frames are the shards' in shard order, its attributes the
        shards' but ``shard``, and its splits dealt over all the trajectories as one process
        deals them.

    Raises:
        ValueError: a file that is not a shard, a missing or repeated shard, or shards of
            different stores.
    """
    paths = [Path(p) for p in shards]
    if not paths:
        raise ValueError("merge needs the shards to join")
    if Path(out).resolve() in {p.resolve() for p in paths}:
        raise ValueError(f"output {str(out)!r} is one of the shards")
    files = []
    try:
        for path in paths:
            files.append(_open_h5(path))
        order = _checked(files, paths)
        shard = shard_of(files[0])
        total = sum(len(f["states"]) for f in files)
        trajectory = np.concatenate([files[i]["trajectory"][()] for i in order])
        splits = assign_splits(trajectory, parse_splits(shard["splits"]), int(shard["seed"]))
        with (
            StoreWriter(out, **_writer_arguments(files[0])) as writer,
            progress_bar(total=total, unit="frame", desc="merge", enabled=progress) as bar,
        ):
            for i in order:
                writer.copy_frames(files[i], bar)
            return writer.close(splits)
    finally:
        for f in files:
            f.close()


class ShardedStore(PerceptDataset):
    """Every shard of one store, opened as that store without merging: ``data.open(pattern)``
    for a pattern such as ``parts/wam-*.h5`` (or a list of the shards' paths). Frames are the
    shards' in shard order, the splits dealt over all of them as :func:`merge` deals them, and
    images read from each shard's file; everything else is :class:`PerceptDataset`'s."""

    def __init__(
        self,
        paths: str | os.PathLike | Sequence[str | os.PathLike],
        split: str | None = None,
        camera: str | None = None,
    ):
        pattern = isinstance(paths, str | os.PathLike)
        found = sorted(glob.glob(str(paths))) if pattern else [str(p) for p in paths]
        if not found:
            raise FileNotFoundError(f"pattern {paths!r} matches no store")
        files = []
        try:
            for path in found:
                files.append(_open_h5(path))
            order = _checked(files, [Path(p) for p in found])
            shard = shard_of(files[0])
        finally:
            for f in files:
                f.close()
        self.parts = [PerceptDataset(found[i], None, camera) for i in order]
        first = self.parts[0]
        self.path = Path(paths) if pattern else Path(found[order[0]])
        self.attrs = {k: v for k, v in first.attrs.items() if k != "shard"}
        self.cameras, self.camera, self.camera_attrs = first.cameras, first.camera, first.camera_attrs
        self.has_masks, self.has_depth = first.has_masks, first.has_depth
        self._frames = StoreFrames([(p, torch.arange(len(p))) for p in self.parts])
        trajectory = torch.cat([p.trajectory for p in self.parts])
        splits = assign_splits(trajectory.numpy(), parse_splits(shard["splits"]), int(shard["seed"]))
        self.splits = list(splits)
        self.split_rows = splits  # each split's rows of the whole store
        if split is not None and split not in splits:
            raise ValueError(f"the shards {str(paths)!r} have no split {split!r}; they have {self.splits or 'none'}")
        indices = np.arange(len(trajectory), dtype=np.int64) if split is None else splits[split]
        self.split = split
        self.indices = torch.from_numpy(indices)
        self.states = torch.cat([p.states for p in self.parts])[self.indices]
        self.trajectory = trajectory[self.indices]
        self.time = torch.cat([p.time for p in self.parts])[self.indices]
        self._file, self._pid = None, None

    def images(self, items) -> torch.Tensor:
        return self._frames[self.indices[torch.as_tensor(items, dtype=torch.int64)]]

    def __getitem__(self, item: int) -> dict[str, torch.Tensor]:
        if not -len(self) <= item < len(self):
            raise IndexError(f"item {item} is out of range for a split of {len(self)} frames")
        row = int(self.indices[item])
        part, local = self._frames.locate(np.array([row]))
        sample = self.parts[int(part[0])][int(local[0])]
        sample.update(index=self.indices[item])
        return sample
