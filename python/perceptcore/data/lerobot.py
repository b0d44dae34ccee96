"""LeRobot datasets (the Hugging Face hub's format for robot recordings) into a store.

A LeRobot dataset is a folder with ``meta/info.json`` (the codebase version, the frame rate, the
features and the ``data_path`` and ``video_path`` templates), Parquet tables of the per-frame
values (``timestamp``, ``episode_index``, the joint state) and one MP4 per camera (AV1, H.264 or
HEVC, which PyAV decodes). Two layouts are read, from the templates in ``info.json``:

- **v2.0 / v2.1**: one Parquet file and one video per episode and camera, in chunks of
  ``chunks_size`` episodes; ``meta/episodes.jsonl`` lists the episodes.
- **v3.0**: episodes concatenated into chunked ``file-NNN.parquet`` and ``file-NNN.mp4`` files;
  ``meta/episodes/`` Parquet tables give each episode's data file and, per camera, its video file
  and ``from_timestamp``, the time in that video where the episode starts.

Each Parquet row's image is the video frame whose presentation time is the row's ``timestamp``
(plus the episode's ``from_timestamp``) to within half a frame; a row without one is an error
naming the episode and the time. Videos are decoded as a stream (from the key frame before an
episode's start), each frame cut to the largest centred box of the store's aspect ratio and
resized as it comes. With a time offset d (:mod:`perceptcore.data.pairing`), the frame of the row
at t gets the state interpolated at t - d between the episode's rows, and the frames for which
that lies outside the episode are left out. Each episode becomes one trajectory (its id the
episode index, gaps kept); the splits are dealt by trajectory.

A state feature's ``names`` may be a list, a list of lists or a dict of lists (as published
datasets have them), read in order as one list.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import sys
from dataclasses import dataclass
from importlib.metadata import version
from pathlib import Path

import numpy as np

from .._io import progress_bar
from ..settings import ImageSize, SettingError, check_distinct, names, setting
from .framing import camera_size, fit_resize
from .pairing import ImportSettings, pair_with_joints
from .shards import Shard, shard_setting
from .splits import assign_splits, parse_splits
from .store import Camera, StoreWriter

VERSIONS = ("v2.0", "v2.1", "v3.0")
UNITS = ("rad", "deg")
DEGREES_LIKELY = 4 * math.pi  # |state| above which values given as radians look like degrees


def parse_episodes(text: str) -> list[int]:
    """``0:50`` (50 excluded), ``3,7,9``, or both (``0:5,9``) -> sorted episode indices."""
    chosen: set[int] = set()
    for part in filter(None, (p.strip() for p in text.split(","))):
        lo, sep, hi = part.partition(":")
        try:
            if sep:
                start, stop = int(lo), int(hi)
                if stop <= start:
                    raise ValueError
                chosen.update(range(start, stop))
            else:
                chosen.add(int(part))
        except ValueError:
            raise SettingError(
                f"`episodes` {text!r}: {part!r} is not an episode index or a range A:B with A < B"
            ) from None
    if not chosen or min(chosen) < 0:
        raise SettingError(f"`episodes` {text!r} selects no episode (indices are >= 0)")
    return sorted(chosen)


@dataclass(frozen=True)
class LeRobotSettings(ImportSettings):
    """What ``perceptcore data import-lerobot`` reads (see the module docstring)."""

    camera: list[str] = setting(
        help="a camera's feature key, e.g. observation.images.top; repeat for several (one store, a camera each)",
        repeat=True,
        metavar="KEY",
    )
    joints: list[str] | None = setting(None, "joints to keep, in this order (default: all)", parse=names)
    state_key: str = setting("observation.state", "the feature holding the joint state")
    unit: str = setting("rad", "what the state's values are: rad or deg (the store holds radians)", choices=UNITS)
    episodes: str | None = setting(None, "episodes to import, e.g. 0:50 or 3,7,9 (default: all)", metavar="SPEC")
    shard: Shard | None = shard_setting("import", "episodes")

    def __post_init__(self) -> None:
        super().__post_init__()
        check_distinct(self, "camera")
        if self.unit not in UNITS:
            raise SettingError(f"`unit` must be rad or deg, got {self.unit!r}")
        if self.episodes is not None:
            parse_episodes(self.episodes)
        if self.shard is not None:
            object.__setattr__(self, "shard", Shard.parse(self.shard))


@dataclass
class Episode:
    """One episode's rows (``timestamps`` [m] seconds, ``states`` [m, n] as recorded) and where
    its frames are: ``video`` from ``offset`` seconds on."""

    index: int
    timestamps: np.ndarray
    states: np.ndarray
    video: Path
    offset: float


class LeRobotDataset:
    """The metadata of the LeRobot dataset in ``root``; :meth:`episode` reads one episode."""

    def __init__(self, root: str | os.PathLike) -> None:
        self.root = Path(root)
        meta = self.root / "meta" / "info.json"
        if not self.root.is_dir():
            raise FileNotFoundError(f"LeRobot dataset {str(root)!r} does not exist")
        if not meta.is_file():
            raise ValueError(f"{str(root)!r} is not a LeRobot dataset: it has no meta/info.json")
        try:
            self.info = json.loads(meta.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as err:
            raise ValueError(f"{str(meta)!r} is not JSON ({err})") from None
        self.version = str(self.info.get("codebase_version"))
        if self.version not in VERSIONS:
            raise ValueError(
                f"{str(root)!r} is a LeRobot dataset of codebase version {self.version!r}; perceptcore reads "
                f"{', '.join(VERSIONS)}"
            )
        for key in ("features", "data_path", "video_path", "fps"):
            if key not in self.info:
                raise ValueError(f"{str(meta)!r} lacks {key!r}")
        self.features: dict = self.info["features"]
        self.fps = float(self.info["fps"])
        self.cameras = sorted(k for k, f in self.features.items() if isinstance(f, dict) and f.get("dtype") == "video")
        self.robot = str(self.info.get("robot_type") or "unknown")
        self._episodes = self._read_episodes()
        self._table: tuple[Path, object] | None = None  # the last data file read: v3.0 files hold many episodes

    def joint_names(self, state_key: str) -> list[str]:
        """The state feature's joint names: its ``names`` (a list, nested lists or a dict of lists,
        flattened in order), or ``state_0 ...`` where it has none."""
        feature = self.features.get(state_key)
        if not isinstance(feature, dict) or "shape" not in feature:
            vectors = sorted(k for k, f in self.features.items() if isinstance(f, dict) and f.get("dtype") != "video")
            raise ValueError(f"the dataset has no feature {state_key!r}; its features: {', '.join(vectors)}")
        width = int(np.prod(feature["shape"]))
        given = feature.get("names")
        if given is None:
            return [f"state_{i}" for i in range(width)]
        flat = _flatten_names(given)
        if flat is None or len(flat) != width or len(set(flat)) != width:
            raise ValueError(
                f"feature {state_key!r} has names {json.dumps(given)[:200]}, not {width} distinct joint names"
            )
        return flat

    def check_camera(self, camera: str) -> None:
        if camera not in self.cameras:
            raise ValueError(f"the dataset has no camera {camera!r}; its cameras: {', '.join(self.cameras) or 'none'}")

    @property
    def episode_indices(self) -> list[int]:
        return sorted(self._episodes)

    def _read_episodes(self) -> dict[int, dict]:
        """Episode index -> its metadata row (v3.0) or {"length": ...} (v2)."""
        if self.version == "v3.0":
            import pyarrow.parquet as pq

            files = sorted((self.root / "meta" / "episodes").glob("chunk-*/file-*.parquet"))
            if not files:
                raise ValueError(f"{str(self.root)!r} is a v3.0 dataset without meta/episodes/chunk-*/file-*.parquet")
            rows = [row for f in files for row in _read_parquet(pq, f).to_pylist()]
            return {int(row["episode_index"]): row for row in rows}
        listing = self.root / "meta" / "episodes.jsonl"
        if listing.is_file():
            lines = [json.loads(line) for line in listing.read_text().splitlines() if line.strip()]
            return {int(d["episode_index"]): d for d in lines}
        # No listing: the episodes are the data files there are (indices may have gaps).
        found = sorted(self.root.glob("data/chunk-*/episode_*.parquet"))
        return {int(f.stem.rpartition("_")[2]): {} for f in found if f.stem.rpartition("_")[2].isdigit()}

    def _path(self, template: str, **fields) -> Path:
        try:
            return self.root / template.format(**fields)
        except (KeyError, IndexError, ValueError) as err:
            raise ValueError(f"meta/info.json's path template {template!r} cannot be filled ({err})") from None

    def episode(self, index: int, camera: str, state_key: str) -> Episode:
        """Episode ``index``'s rows, sorted by time, and its video of ``camera``."""
        import pyarrow.parquet as pq

        if index not in self._episodes:
            raise ValueError(f"the dataset has no episode {index}; it has {_ranges(self.episode_indices)}")
        if self.version == "v3.0":
            meta = self._episodes[index]
            prefix = f"videos/{camera}/"
            try:
                data = self._path(
                    self.info["data_path"], chunk_index=meta["data/chunk_index"], file_index=meta["data/file_index"]
                )
                video = self._path(
                    self.info["video_path"],
                    video_key=camera,
                    chunk_index=meta[prefix + "chunk_index"],
                    file_index=meta[prefix + "file_index"],
                )
                offset = float(meta[prefix + "from_timestamp"])
            except KeyError as err:
                raise ValueError(f"meta/episodes has no column {err.args[0]!r} for episode {index}") from None
        else:
            chunk = index // int(self.info.get("chunks_size", 1000))
            data = self._path(self.info["data_path"], episode_chunk=chunk, episode_index=index)
            video = self._path(self.info["video_path"], episode_chunk=chunk, episode_index=index, video_key=camera)
            offset = 0.0
        if not data.is_file():
            raise FileNotFoundError(f"episode {index}'s Parquet file {str(data)!r} does not exist")
        if not video.is_file():
            raise FileNotFoundError(f"episode {index}'s video {str(video)!r} does not exist")
        if self._table is None or self._table[0] != data:
            self._table = (data, _read_parquet(pq, data))
        table = self._table[1]
        for column in ("timestamp", "episode_index", state_key):
            if column not in table.column_names:
                raise ValueError(f"{str(data)!r} has no column {column!r}")
        episode = np.asarray(table.column("episode_index").to_numpy(zero_copy_only=False))
        rows = np.flatnonzero(episode == index)
        if len(rows) == 0:
            raise ValueError(f"{str(data)!r} has no rows of episode {index}")
        times = np.asarray(table.column("timestamp").to_numpy(zero_copy_only=False), np.float64)[rows]
        states = np.asarray(table.column(state_key).take(rows).to_pylist(), np.float64)
        order = np.argsort(times, kind="stable")
        return Episode(index, times[order], states[order].reshape(len(rows), -1), video, offset)


def _flatten_names(given) -> list[str] | None:
    """``names`` as one list of strings (lists and dict values in order), None if it is not one."""
    if isinstance(given, str):
        return [given]
    if isinstance(given, dict):
        given = list(given.values())
    if not isinstance(given, list):
        return None
    flat: list[str] = []
    for item in given:
        part = _flatten_names(item)
        if part is None:
            return None
        flat += part
    return flat


def _read_parquet(pq, path: Path):
    try:
        return pq.read_table(path)
    except Exception as err:  # pyarrow raises several kinds for a file that is not Parquet
        raise ValueError(f"{str(path)!r} cannot be read as Parquet ({type(err).__name__}: {err})") from None


def _ranges(indices: list[int]) -> str:
    if not indices:
        return "none"
    if indices == list(range(indices[0], indices[-1] + 1)):
        return f"{indices[0]} to {indices[-1]}"
    return ", ".join(map(str, indices[:20])) + (" ..." if len(indices) > 20 else "")


def video_size(episode: Episode) -> tuple[int, int]:
    """(height, width) of the frames of ``episode``'s video."""
    import av

    try:
        with av.open(str(episode.video)) as container:
            stream = container.streams.video[0]
            return stream.codec_context.height, stream.codec_context.width
    except (av.error.FFmpegError, IndexError) as err:
        raise ValueError(f"episode {episode.index}'s video {str(episode.video)!r} cannot be read ({err})") from None


def episode_frames(episode: Episode, fps: float, size: ImageSize) -> np.ndarray:
    """The frame of each row of ``episode``, uint8 [m, H, W, 3] RGB for ``size`` (H, W): decoded as a stream
    from the key frame before its start, each frame matched to the row whose time (plus the
    episode's offset) it is within half a frame of."""
    import av

    wanted = episode.offset + episode.timestamps
    half = 0.5 / fps
    out = np.empty((len(wanted), *size, 3), np.uint8)
    row = 0
    try:
        with av.open(str(episode.video)) as container:
            stream = container.streams.video[0]
            stream.thread_type = "AUTO"
            if episode.offset > 0:
                container.seek(int(max(wanted[0] - half, 0) / stream.time_base), stream=stream, backward=True)
            for frame in container.decode(stream):
                if frame.pts is None:
                    continue
                t = float(frame.pts * stream.time_base)
                if row < len(wanted) and t > wanted[row] + half:
                    _missing(episode, row)
                if row == len(wanted):
                    break
                if abs(t - wanted[row]) <= half:
                    image = frame.to_ndarray(format="rgb24")
                    while row < len(wanted) and abs(t - wanted[row]) <= half:
                        out[row] = fit_resize(image, size)
                        row += 1
    except av.error.FFmpegError as err:
        raise ValueError(f"episode {episode.index}'s video {str(episode.video)!r} cannot be decoded ({err})") from None
    if row < len(wanted):
        _missing(episode, row)
    return out


def _missing(episode: Episode, row: int):
    raise ValueError(
        f"episode {episode.index}: no frame of {str(episode.video)!r} at {episode.timestamps[row]:.3f} s "
        f"(video time {episode.offset + episode.timestamps[row]:.3f} s, within half a frame)"
    )


def _episode(
    dataset: LeRobotDataset, index: int, settings: LeRobotSettings, columns: list[int], width: int, sizes: list
) -> tuple[list[np.ndarray], np.ndarray, np.ndarray, float]:
    """One episode's (each camera's frames, states of the chosen joints in radians, times, the
    largest value as recorded), the states interpolated at each frame's time less the time
    offset where there is one."""
    episodes = [dataset.episode(index, camera, settings.state_key) for camera in settings.camera]
    episode = episodes[0]
    if episode.states.shape[1] != width:
        raise ValueError(f"episode {index}: {settings.state_key!r} has {episode.states.shape[1]} values, not {width}")
    states = episode.states[:, columns]
    if not np.isfinite(states).all():
        raise ValueError(f"episode {index}: {settings.state_key!r} holds NaN or infinite values")
    largest = float(np.abs(states).max())
    if settings.unit == "deg":
        states = np.radians(states)
    images = [episode_frames(e, dataset.fps, size) for e, size in zip(episodes, sizes)]
    times = episode.timestamps
    if settings.time_offset:
        times = times - settings.time_offset
        pairing = pair_with_joints(times, episode.timestamps, states, 1.5 / dataset.fps)
        if not pairing.keep.any():
            raise SettingError(f"episode {index}: `time_offset` {settings.time_offset:g} s leaves no frame")
        images, times, states = [i[pairing.keep] for i in images], times[pairing.keep], pairing.states
    return images, states, times, largest


def _source(root, dataset: LeRobotDataset, settings: LeRobotSettings, joints: list[str], size: ImageSize) -> dict:
    """The store's ``source``: the dataset, camera, state feature and how it was imported."""
    return {
        "importer": "perceptcore data import-lerobot",
        "perceptcore": version("perceptcore"),
        "dataset": str(Path(root).resolve()),
        "codebase_version": dataset.version,
        "video_key": settings.camera[0],
        **({"video_keys": settings.camera} if len(settings.camera) > 1 else {}),
        "state_key": settings.state_key,
        "joints": joints,
        "unit": settings.unit,
        "episodes": settings.episodes or "all",
        "size": list(size),
        "time_offset": settings.time_offset,
        "splits": settings.splits,
        "seed": settings.seed,
    }


def _chosen_episodes(root, dataset: LeRobotDataset, settings: LeRobotSettings) -> list[int]:
    """The episodes ``settings`` selects (default: all), each checked to be in the dataset."""
    episodes = dataset.episode_indices if settings.episodes is None else parse_episodes(settings.episodes)
    unknown = sorted(set(episodes) - set(dataset.episode_indices))
    if unknown:
        raise SettingError(
            f"`episodes`: the dataset has no episode {unknown[0]}; it has {_ranges(dataset.episode_indices)}"
        )
    if not episodes:
        raise ValueError(f"{str(root)!r} lists no episodes")
    return episodes


def import_lerobot(
    root: str | os.PathLike,
    out: str | os.PathLike,
    settings: LeRobotSettings | None = None,
    *,
    progress: bool = True,
    **fields,
) -> Path:
    """Imports the LeRobot dataset in ``root`` into the store at ``out`` (see the module docstring).

    Args:
        root: the dataset's folder (with ``meta/info.json``).
        out: the store to write (``.h5``).
        settings: what to read; ``fields`` (``camera=`` at least) set or override its fields.
        progress: show a progress bar over the episodes.

    Returns:
        The store's path.

    Example:
        >>> from perceptcore.data.lerobot import LeRobotSettings, parse_episodes
        >>> settings = LeRobotSettings("observation.images.top", episodes="0:3,7", unit="deg")
        >>> parse_episodes(settings.episodes), settings.state_key
        ([0, 1, 2, 7], 'observation.state')
    """
    settings = dataclasses.replace(settings, **fields) if settings else LeRobotSettings(**fields)
    dataset = LeRobotDataset(root)
    for camera in settings.camera:
        dataset.check_camera(camera)
    available = dataset.joint_names(settings.state_key)
    chosen = settings.joints or available
    missing = [j for j in chosen if j not in available]
    if missing:
        raise ValueError(
            f"feature {settings.state_key!r} has no joint {missing[0]!r}; its joints: {', '.join(available)}"
        )
    columns = [available.index(j) for j in chosen]
    episodes = _chosen_episodes(root, dataset, settings)
    frame_sizes = [video_size(dataset.episode(episodes[0], camera, settings.state_key)) for camera in settings.camera]
    sizes = [settings.image_size or camera_size(*frame_size) for frame_size in frame_sizes]
    source = _source(root, dataset, settings, chosen, sizes[0])
    more = [Camera(name, size, frame_size=f) for name, size, f in zip(settings.camera[1:], sizes[1:], frame_sizes[1:])]
    store = {"camera_name": settings.camera[0], "cameras": more} if more else {}
    store["camera_frame_size"] = frame_sizes[0]
    every = episodes
    if settings.shard is not None:
        store["shard"] = settings.shard.attribute(settings.splits, settings.seed)
        episodes = settings.shard.take(every, "episodes")
    trajectory, largest = [], 0.0
    with (
        StoreWriter(
            out, joint_names=chosen, image_size=sizes[0], robot=dataset.robot, source=source, fps=dataset.fps, **store
        ) as writer,
        progress_bar(episodes, unit="episode", desc="import", enabled=progress) as bar,
    ):
        for index in bar:
            images, states, times, recorded = _episode(dataset, index, settings, columns, len(available), sizes)
            largest = max(largest, recorded)
            writer.append(
                views={camera.name: {"images": frames} for camera, frames in zip(more, images[1:])},
                images=images[0],
                states=states.astype(np.float32),
                trajectory=np.full(len(states), index, np.int64),
                time=times,
            )
            trajectory.append(np.full(len(states), index, np.int64))
        splits = parse_splits(settings.splits)
        path = writer.close(assign_splits(np.concatenate(trajectory), splits, settings.seed, np.asarray(every)))
    if settings.unit == "rad" and largest > DEGREES_LIKELY:
        print(
            f"perceptcore: warning: joint values reach {largest:.1f}, more than a joint turns in radians; "
            "if the dataset logs degrees, import it again with --unit deg",
            file=sys.stderr,
        )
    return path
