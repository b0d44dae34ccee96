"""What ``perceptcore view`` shows: a forward model (from a model file or a run folder), or a
tracking run (a ``track`` output folder, or a model file tracked through footage at start-up).

A :class:`ModelTarget` renders the model at a joint state with what the image is made of: for
k-NN-FLOW the k references, each one's flow, warped image and blend weight, the painted image,
and the occlusion map from the flow symmetry towards the first reference. A
:class:`TrackTarget` holds a tracking run's estimates, their uncertainty, the truth where known
and the overlay video's frames.
"""

from __future__ import annotations

import json
import math
import os
import random
import shutil
import tempfile
import threading
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from ..data import open as open_dataset
from ..models.forward import ForwardModel, KNNFlow, NearestNeighbor
from ..occlusion import symmetry_error
from ..settings import SettingError, as_image_size, size_text
from .pictures import colour_wheel, data_url, flow_colours, heat, rgb

OCCLUSION_TOP = 4.0  # pixels of flow round-trip error at the top of the occlusion map's scale
OCCLUDED = 1.0  # pixels of round-trip error above which a moving pixel counts as hidden
MOVING = 0.5  # pixels of flow above which a pixel moves (as perceptcore.occlusion.detect_occlusion)
ERROR_TOP = 0.25  # absolute pixel error (of 1) at the top of the error map's scale


class ModelTarget:
    """A forward model for joints ``joint_names`` over [``low``, ``high``] (radians); ``test``
    (a store split of the model's image size), where given, supplies random test states with
    their true images. Rendering is serialised: tabs share one model. A model file of several
    cameras is a target per camera, ``views`` by name, the first's; :meth:`at` picks one."""

    kind = "model"

    def __init__(
        self,
        forward: ForwardModel,
        joint_names: list[str],
        low: np.ndarray,
        high: np.ndarray,
        description: str,
        name: str,
        test=None,
        camera: str | None = None,
    ) -> None:
        self.forward, self.joint_names, self.description, self.name = forward, joint_names, description, name
        self.camera, self.views = camera, {camera: self}
        self.low, self.high = np.asarray(low, np.float64), np.asarray(high, np.float64)
        self.test = test
        self.device = next(iter(forward.buffers())).device
        self.lock = threading.Lock()
        self.random = random.Random(0)

    def at(self, camera: str | None) -> ModelTarget:
        """The target of ``camera`` (None: the first); a ValueError names the cameras there are."""
        if camera is None:
            return self
        if camera not in self.views:
            raise ValueError(f"there is no camera {camera!r}; the cameras: {', '.join(map(str, self.views))}")
        return self.views[camera]

    def info(self) -> dict:
        k = getattr(self.forward, "k", 1) if isinstance(self.forward, KNNFlow) else 0
        return {
            "kind": self.kind,
            "cameras": [str(name) for name in self.views] if len(self.views) > 1 else [],
            "description": self.description,
            "model": self.name,
            "image_size": size_text(self.forward.image_size),
            "k": k,
            "flow": isinstance(self.forward, KNNFlow),
            "paint": isinstance(self.forward, KNNFlow) and self.forward.background is not None,
            "joints": [
                {
                    "name": name,
                    "low_deg": math.degrees(lo),
                    "high_deg": math.degrees(hi),
                    "value_deg": math.degrees(mid),
                }
                for name, lo, hi, mid in zip(
                    self.joint_names, self.low, self.high, (self.low + self.high) / 2, strict=True
                )
            ],
            "test_frames": 0 if self.test is None else len(self.test),
            "wheel": data_url(colour_wheel()),
            "occluded_px": OCCLUDED,
            "occlusion_top_px": OCCLUSION_TOP,
            "error_top": ERROR_TOP,
        }

    def warm_up(self) -> None:
        """One render at the middle of the ranges: the first one pays for allocations."""
        self.render(np.degrees((self.low + self.high) / 2).tolist())

    def clamp(self, state_deg: Sequence[float]) -> np.ndarray:
        """Degrees -> radians, each joint clamped to its range; a wrong count or a value that is
        not finite is a ValueError."""
        x = np.asarray(state_deg, np.float64)
        if x.shape != (len(self.joint_names),):
            raise ValueError(f"a state has {len(self.joint_names)} joints, got {x.size} values")
        if not np.isfinite(x).all():
            raise ValueError("a state must be finite numbers of degrees")
        return np.clip(np.radians(x), self.low, self.high)

    def test_state(self) -> dict:
        """A random test frame's index and state (degrees)."""
        if self.test is None:
            raise ValueError("this model has no test split to draw from")
        index = self.random.randrange(len(self.test))
        return {"index": index, "state_deg": np.degrees(self.test.states[index].double().numpy()).tolist()}

    def render(self, state_deg: Sequence[float], test_index: int | None = None) -> dict:
        """The prediction at a state (degrees, clamped to the ranges) with its parts, and with
        ``test_index`` the test frame's true image and the per-pixel error; ``server_ms`` is the
        time it took."""
        started = time.perf_counter()
        x = self.clamp(state_deg)
        if test_index is not None and not (self.test is not None and 0 <= test_index < len(self.test)):
            raise ValueError(f"there is no test frame {test_index}")
        state = torch.from_numpy(x).float().to(self.device).view(1, -1)
        with self.lock, torch.no_grad():
            out = {"state_deg": np.degrees(x).tolist(), "references": [], "painted": None, "occlusion": None}
            if isinstance(self.forward, KNNFlow):
                image = self._explain(state, out)
            else:
                image = self.forward.render(state)[0]
                if isinstance(self.forward, NearestNeighbor):
                    refs = self.forward.references
                    index = int(refs.neighbours(state, 1)[0, 0])
                    out["references"] = [self._reference(refs, index)]
            out["image"] = data_url(rgb(image))
            if test_index is not None:
                truth = self.test.images([test_index])[0].to(self.device).permute(2, 0, 1).float() / 255
                error = (image - truth).abs().mean(0)
                out["truth"] = data_url(rgb(truth))
                out["error"] = data_url(heat(error, ERROR_TOP))
                out["mean_l1"] = float(error.mean())
        out["server_ms"] = 1000 * (time.perf_counter() - started)
        return out

    def _reference(self, refs, index: int) -> dict:
        return {
            "index": index,
            "trajectory": int(refs.trajectory[index]),
            "state_deg": np.degrees(refs.states[index].double().numpy()).tolist(),
            "image": data_url(refs.images[index].numpy()),
        }

    def _explain(self, state: torch.Tensor, out: dict) -> torch.Tensor:
        model = self.forward
        refs = model.references
        indices = refs.neighbours(state, model.k)
        ref_states, ref_images = refs.gather(indices, self.device)
        parts = model.explain(state, ref_states, ref_images)
        for j, index in enumerate(indices[0].tolist()):
            flow, full = flow_colours(parts.flow[0, j])
            entry = self._reference(refs, index)
            entry.update(
                warped=data_url(rgb(parts.warped[0, j])),
                flow=data_url(flow),
                flow_full_px=full,
                weight=None if parts.weights is None else data_url(heat(parts.weights[0, j], 1.0)),
            )
            out["references"].append(entry)
        if parts.painted is not None:
            out["painted"] = {
                "image": data_url(rgb(parts.painted[0])),
                "weight": data_url(heat(parts.weights[0, -1], 1.0)),
            }
        # Where the flow moves pixels (the robot, for a model that has learnt it), a round trip
        # that does not come back marks them hidden in the reference; still pixels are grey.
        error = symmetry_error(model, state[0], ref_states[0, 0])
        moving = (parts.flow[0, 0].norm(dim=0) > MOVING).cpu()
        picture = heat(error, OCCLUSION_TOP)
        picture[~moving.numpy()] = 200
        out["occlusion"] = {
            "map": data_url(picture),
            "moving_share": float(moving.float().mean()),
            "hidden_share": float((moving & (error > OCCLUDED)).float().sum() / moving.sum().clamp(min=1)),
        }
        return parts.image[0]


class TrackTarget:
    """A ``perceptcore track`` output folder: ``summary.json``, ``estimates.csv``, ``truth.csv``
    where the truth was known, and the frames of ``overlay.mp4`` and ``outliers.mp4`` (a robust
    track's pixel weights) where they were written."""

    kind = "track"

    def __init__(self, folder: str | os.PathLike, cleanup: Path | None = None) -> None:
        from ..commands.track_videos import overlay_scale

        self.folder, self.cleanup = Path(folder), cleanup
        where = str(self.folder / "summary.json")
        try:
            self.summary = json.loads((self.folder / "summary.json").read_text())
            names = list(self.summary["joint_names"])
        except (json.JSONDecodeError, UnicodeDecodeError, KeyError, TypeError) as err:
            raise ValueError(f"{where!r} is not a track summary ({err})") from None
        self.joint_names, n = names, len(names)
        table = _read_csv(self.folder / "estimates.csv", 2 + 2 * n)
        self.times, self.means, self.stds = table[:, 1], table[:, 2 : 2 + n], table[:, 2 + n :]
        self.truth = None
        if (self.folder / "truth.csv").is_file():
            self.truth = _read_csv(self.folder / "truth.csv", 2 + n)[:, 2:]
        source = self.summary.get("source") or {}
        what = f"{source.get('kind', 'footage')} {Path(str(source.get('path', ''))).name}".strip()
        self.description = (
            f"tracking run {self.folder} ({self.summary.get('method', '?')}, {len(self.times)} frames of {what})"
        )
        # Each camera's row of tiles in the videos: (name, top, tile size), one row for one camera.
        cameras = self.summary.get("cameras") or {None: {"model_size": self.summary["crop"]["model_size"]}}
        self.rows, top = [], 0
        for name, camera in cameras.items():
            size = as_image_size(camera["model_size"])
            tile = tuple(side * overlay_scale(size) for side in size)
            self.rows.append((name, top, tile))
            top += tile[0]
        self.tiles: list[dict] = []
        if (self.folder / "overlay.mp4").is_file():
            self.tiles = _video_tiles(self.folder / "overlay.mp4", self.rows)
        self.outlier_tiles: list[dict] = []
        if (self.folder / "outliers.mp4").is_file():
            self.outlier_tiles = _video_tiles(self.folder / "outliers.mp4", self.rows)

    def close(self) -> None:
        if self.cleanup is not None:
            shutil.rmtree(self.cleanup, ignore_errors=True)

    def info(self) -> dict:
        return {
            "kind": self.kind,
            "description": self.description,
            "method": self.summary.get("method"),
            "model": self.summary.get("model_description"),
            "joints": self.joint_names,
            "frames": len(self.times),
            "times": self.times.tolist(),
            "mean_deg": _per_joint_degrees(self.means),
            "std_deg": _per_joint_degrees(self.stds),
            "truth_deg": None if self.truth is None else _per_joint_degrees(self.truth),
            "rmse_deg": self.summary.get("rmse_deg"),
            "video": bool(self.tiles),
            "outliers": bool(self.outlier_tiles),
            "cameras": [str(name) for name, _, _ in self.rows] if len(self.rows) > 1 else [],
        }

    def frame(self, index: int, camera: str | None = None) -> dict:
        """Frame ``index`` (clamped to the run) of ``camera`` (None: the first): the footage as
        the model saw it, the prediction at the estimate and the residual, where the overlay was
        written; the footage tinted where the robust update ignored it and its pixel weights,
        where it was robust."""
        names = [name for name, _, _ in self.rows]
        if camera is not None and camera not in names:
            raise ValueError(f"there is no camera {camera!r}; the cameras: {', '.join(map(str, names))}")
        camera = names[0] if camera is None else camera
        i = min(max(int(index), 0), len(self.times) - 1)
        out = {"index": i, "time": float(self.times[i])}
        if self.tiles:
            footage, prediction, residual = self.tiles[min(i, len(self.tiles) - 1)][camera]
            out.update(footage=footage, prediction=prediction, residual=residual)
        if self.outlier_tiles:
            _, tinted, weights = self.outlier_tiles[min(i, len(self.outlier_tiles) - 1)][camera]
            out.update(outliers=tinted, weights=weights)
        return out


def _per_joint_degrees(radians: np.ndarray) -> list[list[float | None]]:
    """[T, n] radians -> n lists of T degrees (None where NaN: JSON has no NaN)."""
    return [[None if math.isnan(v) else v for v in row] for row in np.degrees(radians).T.tolist()]


def _read_csv(path: Path, columns: int) -> np.ndarray:
    try:
        table = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
    except (OSError, ValueError) as err:
        raise ValueError(f"{str(path)!r} cannot be read as a table of numbers ({err})") from None
    if table.shape[1] != columns or len(table) == 0:
        raise ValueError(
            f"{str(path)!r} has {table.shape[1]} columns and {len(table)} rows; expected {columns} columns"
        )
    return table


def _video_tiles(path: Path, rows: list[tuple]) -> list[dict]:
    """Each frame's three tiles per camera (overlay.mp4: footage, prediction, residual;
    outliers.mp4: footage, tinted, weights) as JPEG data URLs, by camera: ``rows`` says where
    each camera's row is, (name, top, (height, width) of a tile)."""
    import av

    tiles = []
    try:
        with av.open(str(path)) as container:
            for frame in container.decode(video=0):
                image = frame.to_ndarray(format="rgb24")
                tiles.append(
                    {
                        name: tuple(data_url(image[y : y + h, j * w : (j + 1) * w], "jpg") for j in range(3))
                        for name, y, (h, w) in rows
                    }
                )
    except av.error.FFmpegError as err:
        raise ValueError(f"{str(path)!r} cannot be decoded ({err})") from None
    return tiles


def _test_split(store: str | None, image_size: tuple[int, int], camera: str | None):
    """The test split of ``store`` seen by ``camera`` when it exists there at the model's image
    size, else None."""
    if store is None or not Path(store).is_file():
        return None
    dataset = open_dataset(store)
    if "test" not in dataset.splits or camera not in (None, *dataset.cameras):
        return None
    test = open_dataset(store, split="test", camera=camera)
    return test if test.image_size == tuple(image_size) else None


def open_target(
    path: str | os.PathLike,
    *,
    footage: str | None = None,
    data: str | None = None,
    device: str = "cpu",
    progress: bool = True,
    robust: bool = False,
) -> ModelTarget | TrackTarget:
    """The target at ``path``: a model file (with ``footage``: tracked through it first,
    ``robust`` as ``track --robust``), a forward-model run folder, or a ``track`` output folder.
    ``data`` is the store to draw test states from (default: the one the model learnt from)."""
    from ..commands.export import training_range
    from ..modelfile import load
    from ..models.checkpoint import load_model

    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(f"{str(path)!r} does not exist")
    if footage is not None and not p.is_file():
        raise SettingError("`footage` needs a model file (perceptcore export) as TARGET")
    if robust and footage is None:
        raise SettingError("`robust` tracks `footage`; a track folder shows its own weights where it was robust")
    if p.is_dir():
        if (p / "summary.json").is_file() and (p / "estimates.csv").is_file():
            return TrackTarget(p)
        if not (p / "config.json").is_file():
            raise ValueError(
                f"{str(path)!r} is neither a forward-model run folder (config.json) nor a track output "
                "folder (summary.json, estimates.csv)"
            )
        run = load_model(p, kind="forward", data=data, device=device)
        store = data or run.config.data
        low, high = training_range(store, ("train", "reference"))
        test = _test_split(store, run.model.image_size, run.config.camera)
        return ModelTarget(run.model, run.config.joint_names, low, high, f"run {p}", run.config.name, test)
    if footage is not None:
        return _tracked(p, footage, device, progress, robust)
    model = load(p, device=device)
    if model.forward is None:
        raise SettingError(f"model file {str(path)!r} has no forward model to show; view a tracking run with `footage`")
    targets = {}
    for camera, view in model.views.items():
        store = data or view.info.get("provenance", {}).get("forward", {}).get("data")
        test = _test_split(store, view.image_size, camera)
        name = view.forward_config.name
        where = f"model file {p}" + (f", camera {camera}" if model.others else "")
        targets[camera] = ModelTarget(
            view.forward, model.joint_names, model.joint_low, model.joint_high, where, name, test, camera
        )
    first = targets[model.camera]
    first.views = targets
    return first


def _tracked(model_path: Path, footage: str, device: str, progress: bool, robust: bool) -> TrackTarget:
    from ..commands.track import track

    folder = Path(tempfile.mkdtemp(prefix="perceptcore-view-"))
    try:
        track(model_path, footage, folder / "track", device=device, progress=progress, robust=robust)
        target = TrackTarget(folder / "track", cleanup=folder)
        target.description = (
            f"{model_path.name} tracking {footage} ({target.summary['method']}, {len(target.times)} frames)"
        )
        return target
    except BaseException:
        shutil.rmtree(folder, ignore_errors=True)
        raise
