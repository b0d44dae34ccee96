"""The portable model file (``.pcm``): a forward model, an inverse model or both, with all that
tracking needs, in one HDF5 file that loads without running code (no pickle: arrays, and JSON
in attributes).

Layout (format version 3)::

    attrs   format "perceptcore-model", format_version, perceptcore (the version that wrote it),
            metadata: JSON {robot, joint_names, image_size, joint_low, joint_high, gamma,
                            calibration, provenance, and camera: the store's camera the models
                            learnt, where it is not the first}
    forward/                      where there is a forward model
        attrs  config: JSON of the run config's model section, name
        weights/<parameter>       the state dict, one dataset per tensor
        references/states         float32 [N, n]   k-NN models: the reference set
        references/images         uint8 [N, H, W, 3], one frame per gzip chunk
        references/trajectory     int64 [N]
        noise/U [m, r], noise/s [r], attrs sigma2: the calibrated pixel noise R
    inverse/                      where there is an inverse model
        attrs  config, name
        weights/<parameter>
        covariance                float64 [n, n]: its error covariance on the val split
        standardised_covariance   float64 [n, n], where the CNN estimates its error variance: the
                                  second moment on val of its errors divided by its own std

A model file of several cameras (format version 4) keeps its first camera's models as above,
each further camera's under ``cameras/<name>/`` (``forward/`` and ``inverse/`` as above, and
attrs metadata: JSON {camera, image_size, and that camera's calibration and provenance}); the
top-level metadata then lists ``cameras`` (every camera's name, the first's first) and its
calibration's ``std_scale`` is that of the trackers fusing every camera. A file of one camera
is written as version 3, as before.

``gamma`` is the process noise Q = gamma I per frame; ``joint_low`` and ``joint_high`` bound
the estimates (the joint range of the training data). The KD-tree of a reference set is rebuilt
on load. ``image_size`` is [height, width]. Version 3 made it that pair (an int, a square side,
before); version 2 added the inverse CNN's variance output and ``standardised_covariance``.
Files of versions 1 and 2 read the same.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from importlib.metadata import version
from pathlib import Path

import h5py
import numpy as np
import torch

from ._io import atomic_output
from .data.paging import FileImages, StoreFrames
from .data.store import FRAMES
from .models.checkpoint import CONV_LAYOUT, build_forward, build_inverse
from .models.config import ForwardModelConfig, InverseModelConfig
from .models.forward import ForwardModel, KNNFlow, NearestNeighbor, ReferenceSet
from .models.inverse import InverseCNN
from .settings import ImageSize, as_image_size, from_dict, memory_bytes, size_text, to_dict
from .tracking.filters import MIN_GAMMA
from .tracking.noise import PixelNoise

FORMAT = "perceptcore-model"
FORMAT_VERSION = 4
ONE_CAMERA_VERSION = 3  # what a file of one camera is written as
WRITE_ROWS = 1024  # reference frames written at a time, so that paged ones need not fit in memory


@dataclass
class PerceptModel:
    """What a model file holds. ``forward`` and ``inverse`` are eval-mode networks (either may
    be None), each with its run config's model section (``forward_config``, ``inverse_config``,
    what :func:`perceptcore.models.build_forward` takes); ``pixel_noise`` goes with ``forward``,
    ``inverse_covariance`` [n, n] with ``inverse``, and ``inverse_standardised_covariance`` [n, n]
    with an inverse CNN that estimates its error variance (:meth:`inverse_estimates` says how
    they make each frame's covariance); ``joint_low``/``joint_high`` [n] bound the
    estimates; ``gamma`` is the per-frame process noise; ``info`` holds the calibration figures
    and where the models came from. ``perceptcore export`` makes one from run folders.

    Several cameras: ``others`` holds a model of each further camera, of the same joints, bounds
    and kinds of network, its own ``camera`` named (the first's too); :attr:`views` maps each
    camera's name to its model, this one first.

    Example:
        >>> import os, tempfile
        >>> import numpy as np, torch
        >>> import perceptcore
        >>> from perceptcore.models import build_inverse
        >>> from perceptcore.training.inverse import InverseSettings
        >>> config = InverseSettings().resolve(2, (16, 16))  # an untrained 16 px inverse CNN
        >>> model = perceptcore.PerceptModel(
        ...     ["shoulder", "elbow"], (16, 16), np.array([-1.0, -1.0]), np.array([1.0, 1.0]),
        ...     inverse=build_inverse(config).eval(), inverse_config=config,
        ...     inverse_covariance=0.01 * torch.eye(2, dtype=torch.float64),
        ... )
        >>> path = os.path.join(tempfile.mkdtemp(), "robot.pcm")
        >>> path = model.save(path)
        >>> perceptcore.load(path).describe()
        'unknown: 2 joints (shoulder, elbow), 16px, inverse CNN'
    """

    joint_names: list[str]
    image_size: ImageSize
    joint_low: np.ndarray
    joint_high: np.ndarray
    forward: ForwardModel | None = None
    forward_config: ForwardModelConfig | None = None
    inverse: InverseCNN | None = None
    inverse_config: InverseModelConfig | None = None
    pixel_noise: PixelNoise | None = None
    inverse_covariance: torch.Tensor | None = None
    inverse_standardised_covariance: torch.Tensor | None = None
    gamma: float = MIN_GAMMA
    robot: str = "unknown"
    info: dict = field(default_factory=dict)
    camera: str | None = None  # the camera of its store the models learnt (None: the store's first)
    others: list[PerceptModel] = field(default_factory=list)  # the models of further cameras
    format_version: int = FORMAT_VERSION

    def __post_init__(self) -> None:
        n = len(self.joint_names)
        self.image_size = as_image_size(self.image_size)
        self._check_networks(n)
        self.joint_low = np.asarray(self.joint_low, np.float64).reshape(-1)
        self.joint_high = np.asarray(self.joint_high, np.float64).reshape(-1)
        if len(self.joint_low) != n or len(self.joint_high) != n or not (self.joint_low <= self.joint_high).all():
            raise ValueError(f"joint_low and joint_high must be {n} values each with low <= high")
        self._check_others()

    def _check_others(self) -> None:
        if not self.others:
            return
        names = [self.camera, *(other.camera for other in self.others)]
        if None in names or len(set(names)) != len(names):
            raise ValueError(f"the cameras of a model of several need distinct names, got {names}")
        kinds = (self.forward is not None, self.inverse is not None)
        for other in self.others:
            if other.others or other.joint_names != self.joint_names:
                raise ValueError(f"camera {other.camera!r}'s model must be of one camera and joints {self.joint_names}")
            if (other.forward is not None, other.inverse is not None) != kinds:
                raise ValueError(f"camera {other.camera!r}'s model must have the same kinds of network as the first's")
            other.joint_low, other.joint_high, other.gamma, other.robot = (
                self.joint_low,
                self.joint_high,
                self.gamma,
                self.robot,
            )

    def _check_networks(self, n: int) -> None:
        if self.forward is None and self.inverse is None:
            raise ValueError("a model file needs a forward model, an inverse model or both")
        for net in (self.forward, self.inverse):
            size = None if net is None else as_image_size(net.image_size)
            if net is not None and (net.dof != n or size != self.image_size):
                raise ValueError(
                    f"a {net.dof}-joint {size_text(size)} network does not fit a model of {n} joints "
                    f"and {size_text(self.image_size)} images"
                )
        if (self.forward is None) != (self.forward_config is None) or (self.inverse is None) != (
            self.inverse_config is None
        ):
            raise ValueError("each network needs its config section")
        if (self.forward is None) != (self.pixel_noise is None):
            raise ValueError("a forward model needs its pixel noise, and pixel noise a forward model")
        if (self.inverse is None) != (self.inverse_covariance is None):
            raise ValueError("an inverse model needs its error covariance, and the covariance an inverse model")
        variance = self.inverse is not None and self.inverse.config.variance
        if variance != (self.inverse_standardised_covariance is not None):
            raise ValueError(
                "an inverse CNN that estimates its error variance needs its standardised covariance, "
                "and the standardised covariance such a CNN"
            )
        for name in ("inverse_covariance", "inverse_standardised_covariance"):
            value = getattr(self, name)
            if value is not None and (tuple(value.shape) != (n, n) or not bool(torch.isfinite(value).all())):
                raise ValueError(f"{name} must be a finite {n} x {n} matrix, got shape {tuple(value.shape)}")

    @property
    def dof(self) -> int:
        return len(self.joint_names)

    @property
    def views(self) -> dict[str | None, PerceptModel]:
        """Each camera's model by the camera's name, this one (the first camera) first."""
        return {self.camera: self, **{other.camera: other for other in self.others}}

    def view(self, camera: str | None) -> PerceptModel:
        """The model of ``camera`` (None: the first); raises naming the cameras it has."""
        views = self.views
        if camera not in views:
            names = ", ".join(str(name) for name in views)
            raise ValueError(f"the model file has no camera {camera!r}; its cameras: {names}")
        return views[camera]

    @property
    def bounds(self) -> tuple[torch.Tensor, torch.Tensor]:
        return torch.from_numpy(self.joint_low), torch.from_numpy(self.joint_high)

    def inverse_estimates(self, images: torch.Tensor | np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        """The inverse CNN's joint estimates [T, n] (radians, float64) of uint8 images
        [T, H, W, 3], and each one's error covariance [T, n, n]. A CNN that estimates its error
        variance gives diag(sigma) C diag(sigma), its own std sigma scaled and correlated by the
        standardised covariance C; any other, the same val error covariance for every frame."""
        if self.inverse is None:
            raise ValueError("this model file has no inverse model")
        if self.inverse_standardised_covariance is None:
            z = self.inverse.predict(images).double()
            return z, self.inverse_covariance.double().expand(len(z), -1, -1).clone()
        z, variance = self.inverse.predict_with_variance(images)
        sigma = variance.double().sqrt()
        return z.double(), sigma[:, :, None] * self.inverse_standardised_covariance.double() * sigma[:, None, :]

    def describe(self) -> str:
        parts = [f"{self.robot}: {self.dof} joints ({', '.join(self.joint_names)}), {size_text(self.image_size)}"]
        if self.forward is not None:
            parts.append(f"forward model {self.forward_config.name}")
        if self.inverse is not None:
            parts.append("inverse CNN" + (" with its error variance" if self.inverse.config.variance else ""))
        if self.others:
            cameras = (f"{name} ({size_text(view.image_size)})" for name, view in self.views.items())
            parts.append(f"{len(self.views)} cameras: {', '.join(cameras)}")
        return ", ".join(parts)

    def save(self, path: str | os.PathLike) -> Path:
        """Writes the file atomically (a temporary beside ``path``, renamed at the end)."""
        path = Path(path)
        with atomic_output(path) as tmp, h5py.File(tmp, "w", track_order=True) as f:
            metadata = {
                "robot": self.robot,
                "joint_names": self.joint_names,
                "image_size": list(self.image_size),
                "joint_low": self.joint_low.tolist(),
                "joint_high": self.joint_high.tolist(),
                "gamma": self.gamma,
                **({"camera": self.camera} if self.camera is not None else {}),
                **({"cameras": list(self.views)} if self.others else {}),
                **self.info,
            }
            f.attrs.update(
                {
                    "format": FORMAT,
                    "format_version": FORMAT_VERSION if self.others else ONE_CAMERA_VERSION,
                    "perceptcore": version("perceptcore"),
                    "metadata": json.dumps(metadata),
                }
            )
            self._write_networks(f)
            for other in self.others:
                group = f.create_group(f"cameras/{other.camera}", track_order=True)
                view = {"camera": other.camera, "image_size": list(other.image_size), **other.info}
                group.attrs["metadata"] = json.dumps(view)
                other._write_networks(group)
        return path

    def _write_networks(self, f: h5py.Group) -> None:
        """This camera's networks, references and noise models into ``f``."""
        if self.forward is not None:
            g = _write_network(f, "forward", self.forward, self.forward_config)
            refs = getattr(self.forward, "references", None)
            if refs is not None:
                r = g.create_group("references")
                r.create_dataset("states", data=refs.states.numpy().astype(np.float32))
                r.create_dataset("trajectory", data=refs.trajectory.numpy().astype(np.int64))
                shape = tuple(refs.images.shape)
                images = r.create_dataset("images", shape=shape, dtype=np.uint8, chunks=(1, *shape[1:]), **FRAMES)
                for start, chunk in zip(range(0, shape[0], WRITE_ROWS), refs.images.split(WRITE_ROWS)):
                    images[start : start + len(chunk)] = np.asarray(chunk)
            noise = g.create_group("noise")
            noise.create_dataset("U", data=self.pixel_noise.U.numpy().astype(np.float32))
            noise.create_dataset("s", data=self.pixel_noise.s.numpy().astype(np.float64))
            noise.attrs["sigma2"] = float(self.pixel_noise.sigma2)
        if self.inverse is not None:
            g = _write_network(f, "inverse", self.inverse, self.inverse_config)
            g.create_dataset("covariance", data=self.inverse_covariance.numpy().astype(np.float64))
            if self.inverse_standardised_covariance is not None:
                standardised = self.inverse_standardised_covariance.numpy().astype(np.float64)
                g.create_dataset("standardised_covariance", data=standardised)


def _write_network(f: h5py.File, name: str, net: torch.nn.Module, config) -> h5py.Group:
    g = f.create_group(name)
    g.attrs["config"] = json.dumps(to_dict(config))
    weights = g.create_group("weights", track_order=True)
    for key, tensor in net.state_dict().items():
        weights.create_dataset(key, data=tensor.detach().cpu().contiguous().numpy())
    return g


def _read_network(f: h5py.File, name: str, where: str, section: type) -> tuple:
    g = f[name]
    config = from_dict(section, json.loads(g.attrs["config"]), f"{where}: the {name} model's config")
    weights = {key: torch.as_tensor(np.asarray(ds[()])) for key, ds in g["weights"].items()}
    if not weights:
        raise ValueError(f"{where}: the {name} model has no weights")
    return config, weights


def _check_format(f: h5py.File, where: str) -> int:
    if f.attrs.get("format") != FORMAT:
        raise ValueError(f"{where} is not a perceptcore model file (no format attribute {FORMAT!r})")
    file_version = f.attrs.get("format_version")
    if not isinstance(file_version, int | np.integer) or file_version < 1:
        raise ValueError(f"{where} has an unknown format version {file_version!r}")
    if file_version > FORMAT_VERSION:
        raise ValueError(
            f"{where} has format version {int(file_version)}, newer than this perceptcore "
            f"({version('perceptcore')}) reads (up to {FORMAT_VERSION}); upgrade perceptcore"
        )
    return int(file_version)


def _read_networks(f: h5py.Group, where: str, device: str | torch.device, memory: int) -> dict:
    """A camera's networks, references (paged from the file where their images take more than
    ``memory`` bytes) and noise models, as PerceptModel's fields."""
    parts: dict = {}
    if "forward" in f:
        config, weights = _read_network(f, "forward", where, ForwardModelConfig)
        forward = build_forward(config)
        if isinstance(forward, KNNFlow | NearestNeighbor):
            r = f["forward/references"]
            stored = r["images"]
            if stored.size > memory:
                paged = FileImages(f.file.filename, stored.name)
                images = StoreFrames([(paged, torch.arange(len(paged)))])
            else:
                images = torch.from_numpy(stored[()])
            forward.set_references(
                ReferenceSet(torch.from_numpy(r["states"][()]), images, torch.from_numpy(r["trajectory"][()]))
            )
        forward.load_state_dict(weights)
        n = f["forward/noise"]
        parts.update(
            forward=forward.to(device, memory_format=CONV_LAYOUT).eval(),
            forward_config=config,
            pixel_noise=PixelNoise(
                torch.from_numpy(n["U"][()]).double(), torch.from_numpy(n["s"][()]).double(), float(n.attrs["sigma2"])
            ),
        )
    if "inverse" in f:
        config, weights = _read_network(f, "inverse", where, InverseModelConfig)
        inverse = build_inverse(config)
        inverse.load_state_dict(weights)
        parts.update(
            inverse=inverse.to(device, memory_format=CONV_LAYOUT).eval(),
            inverse_config=config,
            inverse_covariance=torch.from_numpy(f["inverse/covariance"][()]).double(),
        )
        if "standardised_covariance" in f["inverse"]:
            parts["inverse_standardised_covariance"] = torch.from_numpy(
                f["inverse/standardised_covariance"][()]
            ).double()
    return parts


def _read(f: h5py.File, where: str, device: str | torch.device, memory: int) -> PerceptModel:
    meta = json.loads(f.attrs["metadata"])
    joints = (list(meta["joint_names"]), np.asarray(meta["joint_low"]), np.asarray(meta["joint_high"]))
    others = []
    for name in meta.get("cameras", [])[1:]:
        group = f[f"cameras/{name}"]
        view = json.loads(group.attrs["metadata"])
        info = {k: v for k, v in view.items() if k not in ("camera", "image_size")}
        parts = _read_networks(group, f"{where}, camera {name!r}", device, memory)
        size = as_image_size(view["image_size"])
        others.append(PerceptModel(joints[0], size, *joints[1:], info=info, camera=str(view["camera"]), **parts))
    info = {k: v for k, v in meta.items() if k not in _FIELDS}
    return PerceptModel(
        joints[0],
        as_image_size(meta["image_size"]),
        *joints[1:],
        gamma=float(meta["gamma"]),
        robot=str(meta.get("robot", "unknown")),
        info=info,
        camera=meta.get("camera"),
        others=others,
        **_read_networks(f, where, device, memory),
    )


_FIELDS = ("robot", "joint_names", "image_size", "joint_low", "joint_high", "gamma", "camera", "cameras")


def load(path: str | os.PathLike, device: str | torch.device = "cpu", frame_memory: str = "auto") -> PerceptModel:
    """Reads a model file (see the module docstring); errors name the file and what is wrong.

    Args:
        path: a model file (``perceptcore export``, :meth:`PerceptModel.save`).
        device: where its networks go.
        frame_memory: the most a reference set's images may take in memory (a size such as
            ``512M``, or ``auto``: half the memory available); a larger set's images are read
            from the file as tracking asks for them.

    Returns:
        The :class:`PerceptModel` it holds, its networks in eval mode.

    Example:
        >>> import perceptcore
        >>> model = perceptcore.load(model_path)  # what PerceptModel's example saves
        >>> model.joint_names, model.image_size
        (['shoulder', 'elbow'], (16, 16))
    """
    path = Path(path)
    where = f"model file {str(path)!r}"
    memory = memory_bytes(frame_memory)
    if not path.is_file():
        raise FileNotFoundError(f"{where} does not exist")
    if not h5py.is_hdf5(path):
        raise ValueError(f"{where} is not a perceptcore model file (not HDF5)")
    try:
        with h5py.File(path, "r") as f:
            file_version = _check_format(f, where)
            try:
                model = _read(f, where, device, memory)
            except (KeyError, ValueError, RuntimeError, TypeError) as err:  # json errors are ValueErrors
                raise ValueError(f"{where} is damaged or incomplete ({type(err).__name__}: {err})") from None
    except OSError as err:
        raise ValueError(f"{where} cannot be read ({err})") from None
    model.format_version = file_version
    return model
