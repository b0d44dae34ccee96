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
from .tracking.filters import HYBRID_GAMMA, ForwardEKF, HybridTracker, robust_dof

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
    ``HYBRID_GAMMA`` for the hybrid). ``robust`` (True for the tuned Student-t, its degrees of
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
            gamma = max(model.gamma, HYBRID_GAMMA) if method == "hybrid" else model.gamma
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

    def _fitted_noise(self):
        """The pixel noise as fitted, before the model file's calibration scaled it."""
        alpha = float(self.model.info.get("calibration", {}).get("pixel_noise", {}).get("alpha", 1.0))
        return self.model.pixel_noise.scaled(1 / alpha)

    @property
    def weights(self) -> np.ndarray | None:
        """The last image update's pixel weights [H, W] in (0, 1] (``robust`` trackers), else None."""
        if self.method == "inverse" or self.filter is None or self.filter.weights is None:
            return None
        return self.filter.weights.numpy()

    def box(self, frame: np.ndarray) -> tuple[int, int, int, int]:
        """The crop box (x, y, w, h) of a frame."""
        return crop_box(frame.shape[0], frame.shape[1], self.crop, self.model.image_size)

    def prepare(self, frame: np.ndarray) -> np.ndarray:
        """A camera frame as the model's input: uint8 [H, W, 3] for the model's (H, W)."""
        frame = np.asarray(frame)
        if frame.dtype != np.uint8 or frame.ndim != 3 or frame.shape[2] != 3:
            raise ValueError(
                f"a frame must be RGB uint8 [H, W, 3], got shape {list(frame.shape)} and dtype {frame.dtype}"
            )
        size = self.model.image_size
        return frame if frame.shape[:2] == size and self.crop is None else crop_resize(frame, self.box(frame), size)

    def _make_filter(self, z: torch.Tensor, R: torch.Tensor) -> ForwardEKF:
        """The method's filter, at the first frame's inverse estimate z and its covariance R."""
        settings = dict(
            gamma=self.gamma,
            iterations=self.iterations,
            bounds=self.model.bounds,
            robust=self.robust,
            outlier_noise=self._fitted_noise(),
        )
        forward, noise = self.model.forward, self.model.pixel_noise
        if self.method == "hybrid":
            return HybridTracker(self.model.inverse, forward, noise, self.model.inverse_covariance, **settings)
        return ForwardEKF(forward, noise, z, R, **settings)

    def _explained(self, image: np.ndarray, z: torch.Tensor) -> bool:
        """Whether a robust track still explains the image better than the inverse estimate z
        that left its gate: its last update's pixels weighed more than ROBUST_LOST on average,
        and the forward model's prediction at the track's state costs no more on ``image``
        (:meth:`ForwardEKF.image_cost`) than its prediction at z. Then a distractor fooled the
        CNN and the track goes on; otherwise the track is lost, if only on the joints a
        distractor hid, and restarts from z."""
        weights = self.filter.weights if self.robust is not None else None
        if weights is None or float(weights.mean()) <= ROBUST_LOST:
            return False
        track, inverse = self.filter.image_cost(image, torch.stack([self.filter.x, z.double()]))
        return bool(track <= inverse)

    def _step_ratio(self, t: float) -> float:
        if len(self._times) < 2:
            return 1.0
        before, last = self._times[-2], self._times[-1]
        if not (last > before and t >= last):
            return 1.0
        return min((t - last) / (last - before), MAX_STEP_RATIO)

    def update(self, frame: np.ndarray, time: float | None = None) -> Estimate:
        """Takes the next frame (RGB uint8 [H, W, 3]) and its time in seconds (None: the frame
        count); returns the estimate after it."""
        image = self.image = self.prepare(frame)
        t = float(self.frames if time is None else time)  # without times, the frame count
        if not math.isfinite(t):
            raise ValueError(f"frame time must be finite, got {time}")
        started = _time.perf_counter()
        z, R = (v[0] for v in self.model.inverse_estimates(torch.from_numpy(image).unsqueeze(0)))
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
