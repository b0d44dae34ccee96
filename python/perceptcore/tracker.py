"""The streaming tracker: camera frames of any size in, joint estimates with their uncertainty
out, from a model file alone (no true state, no dataset).

``Tracker(model, method)`` with ``update(frame, time)`` per frame:

- ``inverse``: the inverse CNN's estimate of each frame; its covariance is the CNN's own
  calibrated error variance where it estimates one, else its error covariance on its val split
  (:meth:`~perceptcore.modelfile.PerceptModel.inverse_estimates`): the inverse measurement noise
  of every method.
- ``ekf``: the forward-model EKF (:class:`~perceptcore.tracking.ForwardEKF`), started from the
  inverse model's estimate of the first frame with that covariance.
- ``hybrid`` (the default): the same EKF, with the inverse model's estimate also a direct
  measurement of the state in every frame.

Losing the robot: each frame, the inverse model's estimate is tested against the filter's
prediction, by its normalised innovation squared (NIS) under P + R_inverse, which is chi-square
with n degrees of freedom while both are right. Above the bound of ``gate_probability`` for
``gate_frames`` frames in a row (or a state that is no longer finite), the filter restarts from
the inverse model's estimate; :attr:`Tracker.reinitialisations` lists where. A robust tracker
asks the image first: it restarts only where the forward model's prediction at the inverse
estimate explains the frame better than its prediction at the track: a distractor that fooled
the CNN leaves the track going, a track that lost a joint while a distractor hid it restarts.

Uncertainty: each estimate's covariance is the filter's scaled per joint by the model file's
``std_scale`` for the method (``export`` measures it on the val split's trajectories, where the
truth is known), so that its std is honest there; the filter, its gate and its restarts run on
its own covariance. A ``robust`` tracker reports the filter's own covariance.

Several cameras: with a model file of several (:attr:`PerceptModel.views`), ``update`` takes a
step's frames by camera, ``{name: frame}``, any of its cameras (one missing is skipped for that
step; a frame alone is the first camera's). The inverse estimates of the cameras present are
fused (:func:`~perceptcore.tracking.filters.fuse_estimates`) into the one inverse estimate of
the step, which the gate, the hybrid's measurement and the ``inverse`` method take; the EKFs
then update by each camera's image in turn. :attr:`Tracker.camera_estimates` keeps each camera's
own inverse estimate of the last step. A camera whose own estimate disagrees with the others'
beyond the gate bound is left out of that step, image and estimate (:attr:`Tracker.left_out`;
of two that disagree, the one whose estimate explains the step's frames worse): a view blacked
out, covered or blind to part of the robot then costs the track that camera's information, not
the track.

Time: the transition extrapolates the last step's velocity over the next interval, so with
frame times the step is scaled by the ratio of the two intervals (1 for even spacing, or when
times are not given); the process noise is per frame.
"""

from __future__ import annotations

import math
import os
import time as _time
from dataclasses import dataclass
from statistics import NormalDist

import numpy as np
import torch

from .data.framing import crop_box, crop_resize
from .modelfile import PerceptModel, load
from .tracking.filters import HYBRID_GAMMA, ForwardEKF, HybridTracker, fuse_estimates, robust_dof

METHODS = ("hybrid", "inverse", "ekf")
ROBUST_LOST = 0.5  # mean pixel weight at or below which a robust track counts as lost
MAX_STEP_RATIO = 4.0  # the transition's interval ratio is clamped to [0, this] (a dropped burst of frames)


def chi2_quantile(dof: int, probability: float) -> float:
    """The chi-square quantile by Wilson and Hilferty's cube-root normal approximation (within
    1% of the exact value for 2 or more degrees of freedom at 0.99 to 0.9999)."""
    z = NormalDist().inv_cdf(probability)
    c = 2.0 / (9.0 * dof)
    return dof * (1.0 - c + z * math.sqrt(c)) ** 3


@dataclass
class Estimate:
    """One frame's joint estimate: mean ``x`` [n] and ``std`` [n] in radians, covariance ``P``
    [n, n]; ``reinitialised`` where the filter restarted from the inverse model at this frame."""

    frame: int
    time: float
    x: np.ndarray
    std: np.ndarray
    P: np.ndarray
    reinitialised: bool = False


class Tracker:
    """Tracks a robot through camera frames with a :class:`perceptcore.modelfile.PerceptModel`
    (or the path of a model file). Frames are RGB uint8 [H, W, 3] of any size: ``crop``
    (x, y, w, h) is cut out (default: the largest centred box of the model's aspect ratio, as
    the importers cut frames) and resized to the model's size.
    ``gamma`` is the process noise per frame (default: the model file's, at least
    ``HYBRID_GAMMA`` for the hybrid of one camera). ``robust`` (True for the tuned Student-t, its degrees of
    freedom, or None) weighs each pixel of the image update by how well the prediction explains it
    (:func:`perceptcore.tracking.filters.pixel_weights`); ``weights`` is then the last frame's
    [H, W] map. ``x`` and ``P`` read like filterpy's (the last estimate, float64 arrays). The
    steps are those of :class:`~perceptcore.tracking.ForwardEKF` (``ekf``) and
    :class:`~perceptcore.tracking.HybridTracker` (``hybrid``), each frame's inverse estimate and
    its covariance from the model file; the tracker adds the crop, the frame times, the gate and
    the calibrated std.

    Args:
        model: a :class:`~perceptcore.modelfile.PerceptModel` or a model file's path.
        method: ``hybrid``, ``ekf`` or ``inverse``.
        crop: (x, y, w, h) of each frame that the model sees.
        gamma: the process noise per frame, radians².
        gate_probability, gate_frames: a frame whose innovation lies beyond this chi-square
            quantile is gated; after ``gate_frames`` gated frames in a row the filter restarts
            from the inverse model.
        iterations: linearisations per image update (1: the EKF).
        robust: the Student-t pixel weights (True: the tuned degrees of freedom).
        device: where the networks run.

    Example:
        >>> import numpy as np
        >>> import perceptcore
        >>> tracker = perceptcore.Tracker(model_path, "inverse")  # what PerceptModel's example saves
        >>> estimate = tracker.update(np.zeros((48, 64, 3), np.uint8), time=0.0)  # any frame size
        >>> estimate.x.shape, estimate.std.shape, estimate.time
        ((2,), (2,), 0.0)
    """

    def __init__(
        self,
        model,
        method: str = "hybrid",
        *,
        crop: tuple[int, int, int, int] | None = None,
        gamma: float | None = None,
        gate_probability: float = 0.999,
        gate_frames: int = 5,
        iterations: int = 1,
        robust: bool | float | None = None,
        device: str | torch.device = "cpu",
    ) -> None:
        if isinstance(model, str | os.PathLike):
            model = load(model, device=device)
        if not isinstance(model, PerceptModel):
            raise TypeError(f"model must be a PerceptModel or a model file path, got {type(model).__name__}")
        if method not in METHODS:
            raise ValueError(f"unknown method {method!r}; choose one of {', '.join(METHODS)}")
        if model.inverse is None:
            raise ValueError(
                f"method {method!r} needs an inverse model to start from; this model file has only a "
                "forward model (export it with --inverse RUN)"
            )
        if method != "inverse" and model.forward is None:
            raise ValueError(
                f"method {method!r} needs a forward model; this model file has only an inverse model "
                "(use --method inverse, or export it with --forward RUN)"
            )
        if not 0.5 < gate_probability < 1:
            raise ValueError(f"gate_probability must be in (0.5, 1), got {gate_probability}")
        if gamma is None:
            # Several cameras' images outweigh the inverse estimate: with more process noise
            # they ran the hybrid away (docs/results.md, several cameras).
            gamma = max(model.gamma, HYBRID_GAMMA) if method == "hybrid" and not model.others else model.gamma
        self.gamma = float(gamma)
        if not (math.isfinite(self.gamma) and self.gamma > 0):
            raise ValueError(f"gamma (process noise) must be a finite number > 0, got {gamma}")
        robust = robust_dof(robust)  # here, not when the filter starts at the first frame
        if gate_frames < 1 or iterations < 1:
            raise ValueError(f"gate_frames and iterations must be >= 1, got {gate_frames} and {iterations}")
        self.model, self.method, self.crop = model, method, crop
        # A robust tracker keeps the filter's std: its pixel weights were not part of the calibration.
        scale = None if robust is not None else model.info.get("calibration", {}).get("std_scale", {}).get(method)
        self.std_scale = np.ones(model.dof) if scale is None else np.asarray(scale, dtype=np.float64)
        if self.std_scale.shape != (model.dof,) or not bool(np.all(np.isfinite(self.std_scale) & (self.std_scale > 0))):
            raise ValueError(f"the model file's std_scale for {method} is not {model.dof} numbers > 0: {scale}")
        self.gate_frames, self.iterations, self.robust = gate_frames, iterations, robust
        self.gate_bound = chi2_quantile(model.dof, gate_probability)
        self.seconds = {"inverse": 0.0, "forward": 0.0, "filter": 0.0}
        self.reinitialisations: list[int] = []  # frame numbers
        self.frames = 0  # frames taken, over resets
        self.filter: ForwardEKF | None = None
        self.reset()

    def reset(self) -> None:
        """Forgets the track: the next frame starts it afresh from the inverse model."""
        self._started = False
        self._times: list[float] = []
        self._misses = 0
        self.x: np.ndarray | None = None
        self.P: np.ndarray | None = None
        self.nis: float | None = None
        self.image: np.ndarray | None = None  # the last frame as the model saw it, uint8 [H, W, 3]
        self.images: dict = {}  # the last step's frames by camera, as each model saw them
        self.camera_estimates: dict = {}  # the last step's inverse estimate (z, R) by camera
        self.left_out: list = []  # the cameras the last step left out (:meth:`_consistent_cameras`)

    @staticmethod
    def _fitted_noise(view: PerceptModel):
        """A camera's pixel noise as fitted, before the model file's calibration scaled it."""
        alpha = float(view.info.get("calibration", {}).get("pixel_noise", {}).get("alpha", 1.0))
        return view.pixel_noise.scaled(1 / alpha)

    @property
    def weights(self) -> np.ndarray | None:
        """The last image update's pixel weights [H, W] in (0, 1] (``robust`` trackers), else
        None: the first camera's, where the model has several."""
        return self.camera_weights.get(self.model.camera)

    @property
    def camera_weights(self) -> dict:
        """The last image update's pixel weights [H, W] by camera (``robust`` trackers)."""
        if self.method == "inverse" or self.filter is None:
            return {}
        return {name: w.numpy() for name, w in self.filter.camera_weights.items()}

    def box(self, frame: np.ndarray, camera: str | None = None) -> tuple[int, int, int, int]:
        """The crop box (x, y, w, h) of a frame of ``camera`` (None: the first)."""
        return crop_box(frame.shape[0], frame.shape[1], self.crop, self.model.view(camera).image_size)

    def prepare(self, frame: np.ndarray, camera: str | None = None) -> np.ndarray:
        """A frame of ``camera`` (None: the first) as its model's input: uint8 [H, W, 3] for
        that model's (H, W)."""
        frame = np.asarray(frame)
        if frame.dtype != np.uint8 or frame.ndim != 3 or frame.shape[2] != 3:
            raise ValueError(
                f"a frame must be RGB uint8 [H, W, 3], got shape {list(frame.shape)} and dtype {frame.dtype}"
            )
        size = self.model.view(camera).image_size
        if frame.shape[:2] == size and self.crop is None:
            return frame
        return crop_resize(frame, self.box(frame, camera), size)

    def _prepared(self, frame) -> dict:
        """A step's frames by camera, each as its model's input (see the module docstring)."""
        frames = frame if isinstance(frame, dict) else {self.model.camera: frame}
        if not frames:
            raise ValueError("a step needs the frame of at least one camera")
        return {name: self.prepare(image, name) for name, image in frames.items()}

    def _inverse_estimate(self, images: dict) -> tuple[torch.Tensor, torch.Tensor]:
        """The fused inverse estimate (z [n], R [n, n]) of a step's prepared frames; each
        camera's own is kept in :attr:`camera_estimates`."""
        self.camera_estimates = {
            name: tuple(v[0] for v in self.model.view(name).inverse_estimates(torch.from_numpy(image).unsqueeze(0)))
            for name, image in images.items()
        }
        return fuse_estimates(list(self.camera_estimates.values()))

    def _make_filter(self, z: torch.Tensor, R: torch.Tensor) -> ForwardEKF:
        """The method's filter, at the first frame's inverse estimate z and its covariance R."""
        settings = dict(
            gamma=self.gamma,
            iterations=self.iterations,
            bounds=self.model.bounds,
            robust=self.robust,
            outlier_noise=self._fitted_noise(self.model),
            camera=self.model.camera,
        )
        forward, noise = self.model.forward, self.model.pixel_noise
        if self.method == "hybrid":
            ekf = HybridTracker(self.model.inverse, forward, noise, self.model.inverse_covariance, **settings)
        else:
            ekf = ForwardEKF(forward, noise, z, R, **settings)
        for view in self.model.others:
            ekf.add_camera(view.camera, view.forward, view.pixel_noise, self._fitted_noise(view))
        return ekf

    def _explained(self, image: np.ndarray, z: torch.Tensor) -> bool:
        """Whether a robust track still explains the image better than the inverse estimate z
        that left its gate: its last update's pixels weighed more than ROBUST_LOST on average,
        and the forward model's prediction at the track's state costs no more on ``image``
        (:meth:`ForwardEKF.image_cost`) than its prediction at z. Then a distractor fooled the
        CNN and the track goes on; otherwise the track is lost, if only on the joints a
        distractor hid, and restarts from z."""
        weights = list(self.filter.camera_weights.values()) if self.robust is not None else []
        if not weights or float(torch.cat([w.flatten() for w in weights]).mean()) <= ROBUST_LOST:
            return False
        track, inverse = self.filter.image_cost(image, torch.stack([self.filter.x, z.double()]))
        return bool(track <= inverse)

    def _consistent_cameras(self, images: dict, z: torch.Tensor, R: torch.Tensor) -> tuple:
        """A step's frames and fused inverse estimate without the cameras whose own estimate
        disagrees with the others' (a camera blacked out, covered, knocked askew or blind to a
        part of the robot): while some camera's estimate lies beyond the gate bound of the
        fusion of the others' (normalised by the sum of their covariances), one of those is left
        out, image too, and listed in :attr:`left_out`, as long as two cameras remain to
        compare. Which one the images decide: the one whose own estimate explains the fewest
        pixels of the step's frames (:meth:`ForwardEKF.explained_pixels`, over the cameras not
        yet left out), not the filter's prediction, which the wrong camera may already have
        pulled, nor a fusion of the others, which blends a wrong estimate in."""
        estimates = dict(self.camera_estimates)
        while len(estimates) > 1:
            suspects = [name for name in estimates if self._disagreement(name, estimates) > self.gate_bound]
            if not suspects:
                break
            worst = suspects[0]
            if len(suspects) > 1:
                kept, own = {name: images[name] for name in estimates}, [estimates[name][0] for name in suspects]
                worst = suspects[int(torch.argmin(self.filter.explained_pixels(kept, torch.stack(own))))]
            self.left_out.append(worst)
            del estimates[worst]
        if not self.left_out:
            return images, z, R
        z, R = fuse_estimates(list(estimates.values()))
        return {name: images[name] for name in estimates}, z, R

    @staticmethod
    def _disagreement(name, estimates: dict) -> float:
        """The NIS of camera ``name``'s estimate against the fusion of the others'."""
        z, R = estimates[name]
        others = fuse_estimates([estimate for other, estimate in estimates.items() if other != name])
        difference = z - others[0]
        return float(difference @ torch.linalg.solve(R + others[1], difference))

    def _step_ratio(self, t: float) -> float:
        if len(self._times) < 2:
            return 1.0
        before, last = self._times[-2], self._times[-1]
        if not (last > before and t >= last):
            return 1.0
        return min((t - last) / (last - before), MAX_STEP_RATIO)

    def update(self, frame, time: float | None = None) -> Estimate:
        """Takes the next frame (RGB uint8 [H, W, 3]), or a step's frames by camera
        (``{name: frame}``), and its time in seconds (None: the frame count); returns the
        estimate after it."""
        image = self.images = self._prepared(frame)
        self.image, self.left_out = next(iter(image.values())), []
        t = float(self.frames if time is None else time)  # without times, the frame count
        if not math.isfinite(t):
            raise ValueError(f"frame time must be finite, got {time}")
        started = _time.perf_counter()
        z, R = self._inverse_estimate(image)
        self.seconds["inverse"] += _time.perf_counter() - started
        started = _time.perf_counter()
        forward_seconds = 0.0
        reinitialised = False
        if self.method == "inverse":
            x, P = z, R
        else:
            restart = not self._started
            if self.filter is None:
                self.filter = self._make_filter(z, R)
            ekf, self._started = self.filter, True
            if not restart:
                ekf.dt = self._step_ratio(t)
                ekf.predict()
                image, z, R = self._consistent_cameras(image, z, R)
                self.nis = ekf.state_nis(z, R) if bool(torch.isfinite(ekf.x).all()) else math.inf
                self._misses = self._misses + 1 if not self.nis <= self.gate_bound else 0
                restart = reinitialised = self._misses >= self.gate_frames and not self._explained(image, z)
            if restart:
                self._misses = 0
            linearized = ekf.linearize_seconds
            if self.method == "hybrid":
                ekf.update(image, (z, R), restart=restart)
            else:
                if restart:
                    ekf.restart(z, R)
                ekf.update(image)
            forward_seconds = ekf.linearize_seconds - linearized
            if not bool(torch.isfinite(ekf.x).all() and torch.isfinite(ekf.P).all()):
                ekf.restart(z, R)
                self._misses, reinitialised = 0, True
            x, P = ekf.x, ekf.P
        self.seconds["forward"] += forward_seconds
        self.seconds["filter"] += _time.perf_counter() - started - forward_seconds
        if reinitialised:
            self.reinitialisations.append(self.frames)
        # The filter keeps its own P; the estimate's is scaled to what the val trajectories showed.
        self.x, self.P = x.numpy().copy(), P.numpy() * np.outer(self.std_scale, self.std_scale)
        self._times = [*self._times[-1:], t]
        estimate = Estimate(self.frames, t, self.x, np.sqrt(np.clip(np.diag(self.P), 0.0, None)), self.P, reinitialised)
        self.frames += 1
        return estimate
