"""The HDF5 dataset store: one file per dataset, a flat layout, splits stored in the file.

Layout (schema version 1)::

    images      uint8   [N, H, W, 3]  RGB, chunked one frame per chunk, gzip (level 4)
    states      float32 [N, n]        joint positions, radians
    trajectory  int64   [N]           recording id; frames of one id are in time order
    time        float64 [N]           seconds
    masks       uint8   [N, H, W]     optional: 0 background, 1 robot, 2 occluder, 3 distractor
    depth       float32 [N, H, W]     optional: metres along the optical axis
    splits/<name> int64 [*]           sorted frame indices of reference, train, val, test

File attributes: ``schema_version``, ``robot``, ``joint_names``, ``image_size`` [H, W], ``fps``
(0 where frames are independent), ``camera_intrinsics`` 3x3 K in pixels and
``camera_extrinsics`` 4x4 world-to-camera (OpenCV axes: x right, y down, z forward) where known,
and ``source``: JSON of the command or generator config that made the file.

A store of several synchronised cameras (schema version 2) keeps its first camera as above and
lists every camera's name in the attribute ``camera_names``; each further camera is a group
``cameras/<name>`` with its own ``images`` (and ``masks``, ``depth`` where the store has them)
of the same frames, and its own ``image_size``, ``camera_intrinsics`` and ``camera_extrinsics``
attributes. A store of one camera is written as version 1, as before; its camera is called
``camera``.

Frames, masks and depth are gzip-compressed, which every HDF5 tool reads (h5py, h5dump,
HDFView) and which writes the same data into the same bytes; stores written with h5py's lzf
filter open as well.
"""

from __future__ import annotations

import contextlib
import glob
import json
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np
import torch

from .._io import temporary_beside
from ..settings import STORE_SIDES, ImageSize, as_image_size

SCHEMA_VERSION = 2  # the newest this reads: 1, one camera; 2, several
ONE_CAMERA_SCHEMA = 1
DEFAULT_CAMERA = "camera"  # the name of a one-camera store's camera
FRAMES = {"compression": "gzip", "compression_opts": 4}  # per-frame chunks: docs/benchmarks.md
REQUIRED = ("images", "states", "trajectory", "time")


@dataclass(frozen=True)
class Camera:
    """A further camera of a store: its name, image size and, where known, its 3x3 intrinsics,
    4x4 world-to-camera extrinsics, and the (height, width) of the source's frames that an
    importer cut and resized to the image size."""

    name: str
    image_size: int | ImageSize
    intrinsics: np.ndarray | None = None
    extrinsics: np.ndarray | None = None
    frame_size: tuple[int, int] | None = None


def _check_camera_names(names: list[str]) -> None:
    for name in names:
        if not (isinstance(name, str) and name.strip() and "/" not in name and name == name.strip()):
            raise ValueError(f"a camera's name must be a non-empty name without '/', got {name!r}")
    if len(set(names)) != len(names):
        raise ValueError(f"the cameras' names must differ, got {', '.join(names)}")


def _camera_attrs(size: ImageSize, intrinsics, extrinsics, frame_size=None) -> dict:
    attrs = {"image_size": np.array(size, dtype=np.int64)}
    if frame_size is not None:
        attrs["source_frame_size"] = np.array(as_image_size(frame_size), dtype=np.int64)
    if intrinsics is not None:
        attrs["camera_intrinsics"] = np.asarray(intrinsics, dtype=np.float64)
    if extrinsics is not None:
        attrs["camera_extrinsics"] = np.asarray(extrinsics, dtype=np.float64)
    return attrs


class StoreWriter:
    """Writes a store frame batch by frame batch into a temporary file that is renamed into place
    by :meth:`close`; leaving the ``with`` block without ``close()`` (an exception) removes it.

    Args:
        path: the store to write (``.h5``).
        joint_names: the joints, in the order of the states' columns.
        image_size: (height, width) of every image, or one side of a square.
        robot: the robot's name.
        source: how the data was made (JSON), kept in the file.
        fps: the frame rate (0: frames are not a video).
        masks, depth: whether the store holds per-pixel masks and depth.
        camera_intrinsics, camera_extrinsics: the camera's 3x3 and 4x4 matrices, where known.
        camera_frame_size: the (height, width) of the source's frames before they were cut and
            resized, where imported.
        camera_name: the first camera's name, where there are several.
        cameras: the further cameras; :meth:`append` then takes each one's frames in ``views``.
        shard: for a shard of a store made in parts, which part and how the whole is split
            (:mod:`perceptcore.data.shards`), kept as the attribute ``shard``.

    Example:
        >>> import os, tempfile
        >>> import numpy as np
        >>> from perceptcore import data
        >>> path = os.path.join(tempfile.mkdtemp(), "tiny.h5")
        >>> with data.StoreWriter(path, joint_names=["a"], image_size=(8, 8), robot="toy", source={}) as writer:
        ...     writer.append(
        ...         images=np.zeros((4, 8, 8, 3), np.uint8),
        ...         states=np.linspace(0, 1, 4, dtype=np.float32)[:, None],
        ...         trajectory=np.zeros(4, np.int64),
        ...         time=np.arange(4) / 30,
        ...     )
        ...     path = writer.close({"train": np.arange(3), "test": np.array([3])})
        >>> test = data.open(path, split="test")
        >>> len(test), test[0]["state"].tolist()
        (1, [1.0])
    """

    def __init__(
        self,
        path: str | os.PathLike,
        *,
        joint_names: list[str],
        image_size: int | tuple[int, int],
        robot: str,
        source: dict,
        fps: float = 0.0,
        masks: bool = False,
        depth: bool = False,
        camera_intrinsics: np.ndarray | None = None,
        camera_extrinsics: np.ndarray | None = None,
        camera_frame_size: tuple[int, int] | None = None,
        camera_name: str = DEFAULT_CAMERA,
        cameras: Sequence[Camera] = (),
        shard: dict | None = None,
    ) -> None:
        self.path = Path(path)
        size = as_image_size(image_size, "image_size", STORE_SIDES)
        sizes = [as_image_size(c.image_size, f"camera {c.name!r}'s image_size", STORE_SIDES) for c in cameras]
        _check_camera_names([camera_name, *(c.name for c in cameras)])
        self._tmp = temporary_beside(self.path)
        self._file = h5py.File(self._tmp, "w")
        f, n = self._file, len(joint_names)
        first = _camera_attrs(size, camera_intrinsics, camera_extrinsics, camera_frame_size)
        attrs = {
            "schema_version": SCHEMA_VERSION if cameras else ONE_CAMERA_SCHEMA,
            "robot": robot,
            "joint_names": np.array(joint_names, dtype=h5py.string_dtype()),
            "image_size": first.pop("image_size"),
            "fps": float(fps),
            "source": json.dumps(source, sort_keys=True),
            **first,
        }
        if cameras:
            attrs["camera_names"] = np.array([camera_name, *(c.name for c in cameras)], dtype=h5py.string_dtype())
        if shard is not None:
            attrs["shard"] = json.dumps(shard, sort_keys=True)
        f.attrs.update(attrs)
        # No time stamps in the file, so that the same input gives the same bytes.
        self._opts = opts = {"track_times": False}
        optional = ("masks",) * masks + ("depth",) * depth
        self._data = {  # in this order, so that one-camera stores keep their bytes
            **self._frames(f, size, ("images",)),
            "states": f.create_dataset("states", (0, n), np.float32, maxshape=(None, n), chunks=(4096, n), **opts),
            "trajectory": f.create_dataset("trajectory", (0,), np.int64, maxshape=(None,), chunks=(4096,), **opts),
            "time": f.create_dataset("time", (0,), np.float64, maxshape=(None,), chunks=(4096,), **opts),
            **self._frames(f, size, optional),
        }
        self._views = {}
        if cameras:
            group = f.create_group("cameras", track_order=True)
            for camera, camera_size in zip(cameras, sizes):
                sub = group.create_group(camera.name)
                sub.attrs.update(_camera_attrs(camera_size, camera.intrinsics, camera.extrinsics, camera.frame_size))
                self._views[camera.name] = self._frames(sub, camera_size, ("images", *optional))
        self._n = 0

    def _frames(self, group: h5py.Group, size: ImageSize, parts: Sequence[str]) -> dict:
        """Empty datasets of one camera's ``parts`` (images, masks, depth) in ``group``, a frame a chunk."""
        H, W = size
        shapes = {"images": ((H, W, 3), np.uint8), "masks": ((H, W), np.uint8), "depth": ((H, W), np.float32)}
        return {
            name: group.create_dataset(
                name,
                (0, *shapes[name][0]),
                shapes[name][1],
                maxshape=(None, *shapes[name][0]),
                chunks=(1, *shapes[name][0]),
                **FRAMES,
                **self._opts,
            )
            for name in parts
        }

    def __enter__(self) -> StoreWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.abort()

    def abort(self) -> None:
        """Discards the file unless :meth:`close` has put it in place."""
        if self._file.id.valid:
            self._file.close()
        self._tmp.unlink(missing_ok=True)

    def __len__(self) -> int:
        return self._n

    def append(self, views: dict[str, dict[str, np.ndarray]] | None = None, **arrays: np.ndarray) -> None:
        """Appends a batch: images [b, H, W, 3] uint8, states [b, n], trajectory [b], time [b],
        and masks / depth when the store has them; ``views``: each further camera's images (and
        masks, depth) of the same b frames, by name."""
        if set(arrays) != set(self._data):
            raise ValueError(f"append needs exactly {sorted(self._data)}, got {sorted(arrays)}")
        views = views or {}
        if set(views) != set(self._views):
            raise ValueError(f"append needs the frames of cameras {sorted(self._views)}, got {sorted(views)}")
        for name, frames in views.items():
            if set(frames) != set(self._views[name]):
                raise ValueError(f"camera {name!r} needs exactly {sorted(self._views[name])}, got {sorted(frames)}")
        b = len(arrays["states"])
        columns = [(self._data[k], v, k) for k, v in arrays.items()]
        columns += [
            (self._views[c][k], v, f"camera {c!r}'s {k}") for c, frames in views.items() for k, v in frames.items()
        ]
        for ds, value, name in columns:  # every shape checked before anything is written
            if np.shape(value) != (b, *ds.shape[1:]):
                raise ValueError(f"{name} must have shape {[b, *ds.shape[1:]]}, got {list(np.shape(value))}")
            if name == "states" and not np.isfinite(value).all():
                raise ValueError("states contain NaN or infinite values")
        for ds, value, _ in columns:
            ds.resize(self._n + b, axis=0)
            ds[self._n :] = np.asarray(value)
        self._n += b

    def copy_frames(self, f: h5py.File, progress=None) -> None:
        """Appends every frame of the open store ``f``, whose cameras and parts are this store's:
        images, masks and depth as their compressed chunks are, where both use one chunk a frame
        and the same filter (the same bytes a decode and an encode would give), else decoded and
        encoded again. ``progress``, a tqdm bar, advances by the frames copied."""
        n, b = self._n, len(f["states"])
        groups = [(self._data, f)] + [(self._views[name], f["cameras"][name]) for name in self._views]
        for target, source in groups:
            for name, ds in target.items():
                if name not in source:
                    raise ValueError(f"{str(f.filename)!r} has no {name}, which this store holds")
                ds.resize(n + b, axis=0)
                _copy_rows(source[name], ds, n)
        self._n += b
        if progress is not None:
            progress.update(b)

    def close(self, splits: dict[str, np.ndarray]) -> Path:
        """Writes the splits, closes the file and renames it into place; returns the path."""
        if self._n == 0:
            raise ValueError(f"no frames to write to {str(self.path)!r}")
        group = self._file.create_group("splits", track_order=True)
        for name, indices in splits.items():
            group.create_dataset(name, data=np.asarray(indices, dtype=np.int64), **self._opts)
        self._file.close()
        os.replace(self._tmp, self.path)
        return self.path


def _copy_rows(source: h5py.Dataset, target: h5py.Dataset, at: int) -> None:
    """Writes all rows of ``source`` into ``target`` from row ``at``: chunk by chunk, without
    decoding, where both have one chunk a row and the same filter."""
    same = source.chunks == target.chunks and source.chunks is not None and source.chunks[0] == 1
    same = same and (source.compression, source.compression_opts) == (target.compression, target.compression_opts)
    if not same or source.shape[1:] != target.shape[1:]:
        rows = max(1, (8 << 20) // max(1, source.dtype.itemsize * int(np.prod(source.shape[1:]))))  # 8 MB a step
        for start in range(0, len(source), rows):
            target[at + start : at + min(start + rows, len(source))] = source[start : start + rows]
        return
    zeros = (0,) * (source.ndim - 1)
    for row in range(len(source)):
        mask, chunk = source.id.read_direct_chunk((row, *zeros))
        target.id.write_direct_chunk((at + row, *zeros), chunk, mask)


def read_rows(frames: h5py.Dataset, rows: np.ndarray) -> torch.Tensor:
    """Rows of a dataset of frames (one a chunk) as uint8 [b, ...], in the order asked, read in
    the file's order."""
    out = np.empty((len(rows), *frames.shape[1:]), np.uint8)
    for i in np.argsort(rows, kind="stable"):
        frames.read_direct(out, np.s_[rows[i]], np.s_[i])
    return torch.from_numpy(out)


def _open_h5(path: str | os.PathLike) -> h5py.File:
    """Opens a store for reading, with errors that name the file and what is wrong with it."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"dataset {str(path)!r} does not exist")
    try:
        f = h5py.File(path, "r")
    except OSError as err:
        raise ValueError(f"dataset {str(path)!r} is not a readable HDF5 file ({err})") from None
    missing = [name for name in REQUIRED if name not in f]
    version = f.attrs.get("schema_version")
    if missing or version is None:
        f.close()
        what = f"lacks {', '.join(missing)}" if missing else "has no schema_version"
        raise ValueError(f"dataset {str(path)!r} is not a perceptcore store: it {what}")
    if int(version) > SCHEMA_VERSION:
        f.close()
        raise ValueError(
            f"dataset {str(path)!r} has schema version {int(version)}; this perceptcore reads up to {SCHEMA_VERSION}"
        )
    problem = _layout_problem(f)
    if problem:
        f.close()
        raise ValueError(f"dataset {str(path)!r} is not a valid perceptcore store: {problem}")
    return f


ATTRIBUTES = ("robot", "joint_names", "image_size", "fps", "source")
CAMERA_ATTRIBUTES = ("image_size", "camera_intrinsics", "camera_extrinsics", "source_frame_size")


def _layout_problem(f: h5py.File) -> str | None:
    """What is wrong with an open store's attributes and datasets (None: nothing), checked before
    any command uses them, so that a file from elsewhere fails with a message, not mid-work."""
    missing = [name for name in ATTRIBUTES if name not in f.attrs]
    if missing:
        return f"it lacks the attribute {', '.join(map(repr, missing))}"
    try:
        names = [str(v) for v in np.atleast_1d(f.attrs["joint_names"])]
        size = [int(v) for v in np.atleast_1d(f.attrs["image_size"])]
        float(f.attrs["fps"])
        json.loads(f.attrs["source"])
    except (TypeError, ValueError) as err:
        return f"an attribute has the wrong type ({err})"
    if not names or len(size) != 2 or min(size) < 1:
        return f"joint_names must name at least one joint and image_size be [H, W], got {names} and {size}"
    images, states, trajectory, times = (f[name] for name in REQUIRED)
    N = len(states)
    expected = {
        "images": (images, "u", (N, *size, 3)),
        "states": (states, "f", (N, len(names))),
        "trajectory": (trajectory, "iu", (N,)),
        "time": (times, "f", (N,)),
    }
    for name, (ds, kinds, shape) in expected.items():
        if not isinstance(ds, h5py.Dataset) or ds.dtype.kind not in kinds or ds.shape != shape:
            got = f"{ds.dtype} {list(ds.shape)}" if isinstance(ds, h5py.Dataset) else "a group"
            return f"{name} must be {'uint8' if name == 'images' else 'float' if 'f' in kinds else 'integer'} {list(shape)}, got {got}"
    if images.dtype != np.uint8:
        return f"images must be uint8, got {images.dtype}"
    if N == 0:
        return "it has no frames"
    problem = _cameras_problem(f, N, "masks" in f, "depth" in f)
    if problem:
        return problem
    for name, ds in f["splits"].items() if "splits" in f else []:
        rows = ds[()] if isinstance(ds, h5py.Dataset) else None
        if (
            rows is None
            or rows.ndim != 1
            or rows.dtype.kind not in "iu"
            or (len(rows) and (rows.min() < 0 or rows.max() >= N))
        ):
            return f"split {name!r} must hold frame indices in [0, {N})"
    return None


def camera_names(f: h5py.File) -> list[str]:
    """The cameras of an open store, the first one's frames at the top level."""
    if "camera_names" not in f.attrs:
        return [DEFAULT_CAMERA]
    return [v.decode() if isinstance(v, bytes) else str(v) for v in np.atleast_1d(f.attrs["camera_names"])]


def _camera_group(f: h5py.File, name: str) -> h5py.Group:
    """Where camera ``name``'s frames and attributes are."""
    return f if name == camera_names(f)[0] else f["cameras"][name]


def _cameras_problem(f: h5py.File, N: int, masks: bool, depth: bool) -> str | None:
    """What is wrong with a store's further cameras (None: nothing)."""
    names = camera_names(f)
    try:
        _check_camera_names(names)
    except ValueError as err:
        return f"its camera_names are wrong: {err}"
    for name in names[1:]:
        group = f.get(f"cameras/{name}")
        if not isinstance(group, h5py.Group):
            return f"it lists camera {name!r} but has no group cameras/{name}"
        try:
            H, W = (int(v) for v in np.atleast_1d(group.attrs["image_size"]))
        except (KeyError, TypeError, ValueError):
            return f"camera {name!r} has no image_size [H, W]"
        expected = {"images": (np.uint8, (N, H, W, 3)), "masks": (np.uint8, (N, H, W)), "depth": (None, (N, H, W))}
        for part in ["images"] + ["masks"] * masks + ["depth"] * depth:
            ds = group.get(part)
            dtype, shape = expected[part]
            if not isinstance(ds, h5py.Dataset) or ds.shape != shape or (dtype is not None and ds.dtype != dtype):
                got = f"{ds.dtype} {list(ds.shape)}" if isinstance(ds, h5py.Dataset) else "nothing"
                return f"camera {name!r}'s {part} must be {list(shape)}, got {got}"
    return None


def _attrs(f: h5py.File) -> dict:
    out = {}
    for key, value in f.attrs.items():
        if isinstance(value, np.ndarray) and value.dtype.kind in "OS":
            value = [v.decode() if isinstance(v, bytes) else str(v) for v in value]
        elif isinstance(value, bytes):
            value = value.decode()
        out[key] = value
    out["source"] = json.loads(out.get("source", "{}"))
    return out


class PerceptDataset(torch.utils.data.Dataset):
    """Random access to one split of a store, as a torch ``Dataset``.

    Each item is a dict: ``image`` float32 [3, H, W] in [0, 1], ``state`` float32 [n],
    ``trajectory`` and ``index`` (the frame's index in the file) int64, ``time`` float64, and
    ``mask`` uint8 [H, W] / ``depth`` float32 [H, W] where the store has them. The HDF5 file is
    opened lazily once per process, so the dataset works with ``DataLoader(num_workers > 0)``.

    Small per-frame arrays (states, trajectory, time, indices) are read into memory at once and
    are available as tensors: :attr:`states`, :attr:`trajectory`, :attr:`time`, :attr:`indices`.
    Images, masks and depth are those of :attr:`camera` (default the store's first of
    :attr:`cameras`), whose size and matrices :attr:`camera_attrs` holds.
    """

    def __init__(self, path: str | os.PathLike, split: str | None = None, camera: str | None = None) -> None:
        self.path = Path(path)
        with _open_h5(self.path) as f:
            self.attrs = _attrs(f)
            self.cameras = camera_names(f)
            if camera is not None and camera not in self.cameras:
                raise ValueError(
                    f"dataset {str(self.path)!r} has no camera {camera!r}; it has {', '.join(self.cameras)}"
                )
            self.camera = camera or self.cameras[0]
            group = _camera_group(f, self.camera)
            self.camera_attrs = {k: np.asarray(v) for k, v in group.attrs.items() if k in CAMERA_ATTRIBUTES}
            available = list(f["splits"]) if "splits" in f else []
            if split is None:
                indices = np.arange(len(f["states"]), dtype=np.int64)
            elif split not in available:
                raise ValueError(f"dataset {str(self.path)!r} has no split {split!r}; it has {available or 'none'}")
            else:
                indices = f["splits"][split][()]
            self.split = split
            self.splits = available
            self.has_masks = "masks" in group
            self.has_depth = "depth" in group
            self.indices = torch.from_numpy(indices)
            self.states = torch.from_numpy(f["states"][()][indices])
            self.trajectory = torch.from_numpy(f["trajectory"][()][indices])
            self.time = torch.from_numpy(f["time"][()][indices])
        self._file: h5py.File | None = None
        self._pid: int | None = None

    @property
    def joint_names(self) -> list[str]:
        return list(self.attrs["joint_names"])

    @property
    def image_size(self) -> tuple[int, int]:
        """(height, width) of this dataset's camera's images."""
        H, W = self.camera_attrs["image_size"]
        return int(H), int(W)

    @property
    def fps(self) -> float:
        return float(self.attrs["fps"])

    def __len__(self) -> int:
        return len(self.indices)

    def _h5(self) -> h5py.File:
        # A handle must not cross a fork: each worker process opens its own.
        if self._file is None or self._pid != os.getpid():
            self._file = h5py.File(self.path, "r")
            self._pid = os.getpid()
        return self._file

    def _frames(self) -> h5py.Group:
        """This dataset's camera's images, masks and depth."""
        return _camera_group(self._h5(), self.camera)

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["_file"] = None
        state["_pid"] = None
        return state

    def images(self, items: torch.Tensor | np.ndarray | list[int]) -> torch.Tensor:
        """Images of the given items of this split as uint8 [b, H, W, 3] (as stored)."""
        return read_rows(self._frames()["images"], self.indices[torch.as_tensor(items, dtype=torch.int64)].numpy())

    def __getitem__(self, item: int) -> dict[str, torch.Tensor]:
        if not -len(self) <= item < len(self):
            raise IndexError(f"item {item} is out of range for a split of {len(self)} frames")
        row = int(self.indices[item])
        f = self._frames()
        image = torch.from_numpy(f["images"][row]).permute(2, 0, 1).float().div_(255)
        sample = {
            "image": image,
            "state": self.states[item],
            "trajectory": self.trajectory[item],
            "time": self.time[item],
            "index": self.indices[item],
        }
        if self.has_masks:
            sample["mask"] = torch.from_numpy(f["masks"][row])
        if self.has_depth:
            sample["depth"] = torch.from_numpy(f["depth"][row])
        return sample

    def __repr__(self) -> str:
        H, W = self.image_size
        return (
            f"PerceptDataset({str(self.path)!r}, split={self.split!r}: {len(self)} frames, "
            f"{len(torch.unique(self.trajectory))} trajectories, {len(self.joint_names)} joints, {H}x{W})"
        )


def _names_shards(path) -> bool:
    """Whether ``path`` names the shards of a store: a list of paths or a pattern."""
    return isinstance(path, list | tuple) or glob.has_magic(str(path))


def open(  # noqa: A001
    path: str | os.PathLike | Sequence[str | os.PathLike], split: str | None = None, camera: str | None = None
) -> PerceptDataset:
    """Opens a store as a :class:`PerceptDataset` (an example: :class:`StoreWriter`).

    Args:
        path: a store (``.h5``); or every shard of one (:mod:`perceptcore.data.shards`), as a
            pattern such as ``parts/wam-*.h5`` or a list of paths, opened as the merged store.
        split: one of its named splits (``reference``, ``train``, ``val``, ``test``); None: every frame.
        camera: which camera's frames (default: the first); ``.cameras`` lists them.

    Returns:
        The split's frames, a torch ``Dataset``.
    """
    if _names_shards(path):
        from .shards import ShardedStore

        return ShardedStore(path, split, camera)
    return PerceptDataset(path, split, camera)


def info(path: str | os.PathLike) -> dict:
    """A summary of a store (what ``perceptcore data info`` prints).

    Args:
        path: a store (``.h5``), or the shards of one as :func:`open` takes them.

    Returns:
        Frames, trajectories, splits, joint ranges, image size, attributes, and, where it has
        masks, how it frames the robot (:class:`~perceptcore.data.camera.RobotExtent`); the
        image size, optional arrays and framing of the first camera, and under ``cameras`` of
        each camera by name.

    Example:
        >>> import os, tempfile
        >>> from perceptcore import data
        >>> from perceptcore.data import sim
        >>> path = sim.generate(os.path.join(tempfile.mkdtemp(), "a.h5"), n=10, image_size=16, progress=False)
        >>> summary = data.info(path)  # as JSON holds it
        >>> summary["frames"], summary["image_size"], sorted(summary["splits"])
        (10, [16, 16], ['reference', 'test', 'train', 'val'])
    """
    from .camera import RobotExtent

    if _names_shards(path):
        from .shards import ShardedStore

        store = ShardedStore(path)
        paths = [part.path for part in store.parts]
        states, trajectory, split_rows = store.states.numpy(), store.trajectory.numpy(), store.split_rows
    else:
        paths, split_rows = [path], None
    with contextlib.ExitStack() as stack:
        files = [stack.enter_context(_open_h5(p)) for p in paths]
        f = files[0]
        attrs = _attrs(f)
        attrs.pop("shard", None)
        if split_rows is None:
            states, trajectory = f["states"][()], f["trajectory"][()]
            split_rows = {name: f["splits"][name][()] for name in (f["splits"] if "splits" in f else [])}
        splits = {
            name: {"frames": len(rows), "trajectories": len(np.unique(trajectory[rows]))}
            for name, rows in split_rows.items()
        }
        cameras = {}
        for name in camera_names(f):
            groups = [_camera_group(g, name) for g in files]
            extent = None
            if "masks" in groups[0]:
                accumulate = RobotExtent()
                for group in groups:
                    for start in range(0, len(group["masks"]), 1024):
                        accumulate.add(group["masks"][start : start + 1024])
                extent = accumulate.summary()
            cameras[name] = {
                "image_size": [int(v) for v in groups[0].attrs["image_size"]],
                "optional": [part for part in ("masks", "depth") if part in groups[0]],
                "robot_extent": extent,
            }
        first = next(iter(cameras.values()))
        return {
            "path": str(path),
            "frames": len(states),
            "trajectories": len(np.unique(trajectory)),
            "image_size": first["image_size"],
            "robot": attrs["robot"],
            "fps": float(attrs["fps"]),
            "joints": {
                name: {"min": float(states[:, j].min()), "max": float(states[:, j].max())}
                for j, name in enumerate(attrs["joint_names"])
            },
            "splits": splits,
            "optional": first["optional"],
            "robot_extent": first["robot_extent"],
            "cameras": cameras,
            "schema_version": int(attrs["schema_version"]),
            "source": attrs["source"],
        }
