"""Trackers: joint state from camera images, frame by frame.

All three share a filterpy-like interface: ``predict()`` then ``update(image)`` per frame, and
readable ``x`` (state [n], radians), ``P`` (covariance [n, n]), ``y`` (the last image residual,
observed minus predicted, flattened; None where there is none) and ``log_likelihood`` (of the
last image under the prediction; None where there is none). States and covariances are float64.

- :class:`InverseTracker`: the inverse model's estimate of each frame; no prior, no dynamics.
- :class:`ForwardEKF`: an extended Kalman filter whose measurement model is a forward model.
  Its Jacobian is exact, by forward-mode AD through the network and the warp (n JVPs); the
  update is :func:`perceptcore.kalman_update` with low-rank plus isotropic pixel noise.
  ``blur`` compares Gaussian-blurred images instead of raw ones, for a wider basin.
- :class:`HybridTracker`: the inverse model starts the filter and enters every frame as a second,
  direct measurement of the state; the forward-model EKF then refines with the image.

With ``robust`` (the degrees of freedom of a Student-t), the EKFs weigh each pixel by how well
the prediction explains it, against the noise the model usually makes there
(:func:`pixel_weights`), so that what the model cannot explain (a hand, a tool, a box in front
of the robot) stops pulling the state. The weights scale the rows
of the Jacobian and the residual: the update is the low-rank Kalman update with the pixel noise
R replaced by W^-1/2 R W^-1/2, at no extra cost. With ``iterations`` > 1 each linearisation
reweighs at its own estimate (iteratively reweighted least squares). ``weights`` holds the last
update's [H, W] map, in (0, 1], and ``kept`` [n] the share of each joint's image information
the weights kept (:func:`kept_information`).

Transition (the paper's): :math:`\\hat x_{t+1} = x_t + (x_t - x_{t-1}) \\Delta t` plus process
noise :math:`Q = \\gamma I`. The filters keep the joint Gaussian of the current and the previous
state, so the covariance follows the transition exactly, velocity included: each measurement of
:math:`x_t` also corrects :math:`x_{t-1}` through their cross-covariance (the Kalman filter on the
stacked state :math:`(x_t, x_{t-1})`). Without that, a filter that takes :math:`P + Q` as the
prediction's covariance is too sure of the velocity it extrapolates, and with an honest pixel
noise it turns each image's correction into velocity and runs away. With ``coast_hidden`` a
robust filter extrapolates each joint's step scaled by the share of its image information the
last update kept (:meth:`ForwardEKF.velocity_share`), so a joint hidden from the image coasts
to rest.
"""

from __future__ import annotations

import math
import time

import numpy as np
import torch
from torch import Tensor

from ..ops import kalman_update
from ..settings import as_image_size, size_text
from .noise import PixelNoise

# The Student-t of a robust image update (``robust=True``): chosen on validation footage over 4,
# 30 and 100 degrees of freedom (docs/results.md, tracking through distractors).
ROBUST_PIXEL_DOF = 30.0
# The least process noise per frame (radians²), and the filters' default: what export gives a
# model file whose val split has no trajectories to measure motion on.
MIN_GAMMA = 1e-6
# The hybrid's least process noise per frame (radians²). Its two measurements, the inverse
# model's estimate and the image, repeat their errors from frame to frame, and a filter that takes
# them as independent grows too sure; more process noise lets it forget them. Chosen on
# validation footage (docs/results.md, the hybrid's process noise); the EKF alone did best with
# the least process noise, and so did the hybrid of several cameras (``Tracker``).
HYBRID_GAMMA = 1e-3
# A pixel a prediction explains: its squared residual over its variance, summed over the three
# channels, within the 99% quantile of chi-squared with 3 degrees of freedom.
EXPLAINED_BOUND = 11.345
# A robust hybrid's Student-t on the inverse estimate: heavier-tailed than the pixels', since a
# distractor moves the whole estimate at once. Chosen on validation footage over 0.25, 1, 4 and
# 30 (docs/results.md).
ROBUST_INVERSE_DOF = 1.0
# And its noise on joint j over kept_j ** this, kept_j the share of that joint's image
# information the pixel weights kept: a distractor that hides the parts moving with a joint
# from the image hides them from the inverse CNN too, in this frame and the next, so its
# estimate of that joint is worth less. Chosen on validation footage (docs/results.md).
ROBUST_INVERSE_POWER = 4.0


def as_image(image: Tensor | np.ndarray, size: tuple[int, int]) -> Tensor:
    """One frame as float32 [3, H, W] in [0, 1], from that or from uint8 [H, W, 3], for a
    model of ``size`` (H, W)."""
    image = torch.as_tensor(image)
    H, W = size
    if image.dtype == torch.uint8:
        if tuple(image.shape) != (H, W, 3):
            raise ValueError(f"a uint8 image must have shape [{H}, {W}, 3] for this model, got {list(image.shape)}")
        image = image.permute(2, 0, 1).float().div(255)
    if tuple(image.shape) != (3, H, W):
        raise ValueError(f"image must have shape [3, {H}, {W}] for this model, got {list(image.shape)}")
    image = image.float()
    if not bool(torch.isfinite(image).all()):
        raise ValueError("image contains NaN or infinite values")
    return image


def blur_radius(sigma: float, size: tuple[int, int]) -> int:
    """The kernel radius of a Gaussian blur of ``sigma`` pixels on images of ``size`` (H, W)
    (0 for no blur); raises where sigma is negative or the kernel does not fit the image."""
    if not sigma >= 0:
        raise ValueError(f"blur sigma must be >= 0, got {sigma}")
    radius = max(1, math.ceil(3 * sigma)) if sigma > 0 else 0
    if radius >= min(size):
        raise ValueError(f"blur sigma {sigma} is too wide for {size[1]}x{size[0]} images")
    return radius


def gaussian_blur(images: Tensor, sigma: float) -> Tensor:
    """Images [..., C, H, W] blurred by a separable Gaussian of ``sigma`` pixels (reflected at
    the border); ``sigma`` 0 returns them unchanged. Linear, so it commutes with Jacobians."""
    shape = images.shape
    radius = blur_radius(sigma, tuple(shape[-2:]))
    if radius == 0:
        return images
    taps = torch.arange(-radius, radius + 1, dtype=images.dtype, device=images.device)
    kernel = torch.exp(-0.5 * (taps / sigma) ** 2)
    kernel = kernel / kernel.sum()
    c = shape[-3]
    x = images.reshape(-1, c, *shape[-2:])
    x = torch.nn.functional.pad(x, (radius, radius, radius, radius), mode="reflect")
    x = torch.nn.functional.conv2d(x, kernel.view(1, 1, 1, -1).expand(c, 1, 1, -1), groups=c)
    x = torch.nn.functional.conv2d(x, kernel.view(1, 1, -1, 1).expand(c, 1, -1, 1), groups=c)
    return x.reshape(shape)


def robust_dof(robust: bool | float | None) -> float | None:
    """The Student-t degrees of freedom that ``robust`` asks for: None (or False) for none, True
    for the tuned ``ROBUST_PIXEL_DOF``, or a finite number > 0 as it is."""
    if robust is None or robust is False:
        return None
    if robust is True:
        return ROBUST_PIXEL_DOF
    if not (isinstance(robust, int | float) and math.isfinite(robust) and robust > 0):
        raise ValueError(f"robust (Student-t degrees of freedom) must be a finite number > 0, got {robust}")
    return float(robust)


def pixel_weights(residual: Tensor, variance: Tensor, dof: float) -> Tensor:
    """Student-t weights [H * W] in (0, 1], one per pixel, from the image residual [m] (a
    flattened [3, H, W] image) and each value's noise variance [m]: with e the pixel's squared
    residual over its variance, summed over its three channels, w = (dof + 3) / (dof + e). The
    variance is that of the fitted pixel noise (R's diagonal before calibration): it is large
    where the model's errors are (the robot's edges), so that only what the model does not
    usually get wrong weighs little."""
    e = (residual.square() / variance).view(3, -1).sum(0)
    return ((dof + 3) / (dof + e)).clamp(max=1.0)


def student_t_cost(residual: Tensor, variance: Tensor, dof: float) -> Tensor:
    """The negative log-likelihood, up to a constant, of image residuals [..., m] under the
    Student-t of :func:`pixel_weights`: per pixel (dof + 3) / 2 log(1 + e / dof), summed [...]. A
    pixel the prediction cannot explain costs little more than one it nearly explains, so the
    cost compares states by what of the image they explain, not by the worst pixels."""
    e = (residual.square() / variance).unflatten(-1, (3, -1)).sum(-2)
    return ((dof + 3) / 2 * torch.log1p(e / dof)).sum(-1)


def image_information(J: Tensor, variance: Tensor, weights: Tensor) -> tuple[Tensor, Tensor]:
    """Per joint, (J^T W V^-1 J)_jj and (J^T V^-1 J)_jj [n]: the image's information about it
    that the pixel weights [H * W] keep, and all of it, for the Jacobian J [m, n] and each
    value's noise variance V [m]. Over several cameras, each sums."""
    information = J.square() / variance[:, None]
    return (information * weights.repeat(3)[:, None]).sum(0), information.sum(0)


def kept_share(kept: Tensor, total: Tensor) -> Tensor:
    """kept / total per joint, 1 for a joint the images say nothing about (total 0)."""
    return torch.where(total > 0, kept / total.clamp(min=torch.finfo(total.dtype).tiny), torch.ones_like(total))


def kept_information(J: Tensor, variance: Tensor, weights: Tensor) -> Tensor:
    """Per joint [n], the share of the image's information about it that the pixel weights
    [H * W] keep (:func:`image_information`); 1 for a joint the image says nothing about. Low
    where what the update ignored hides the parts that move with that joint."""
    return kept_share(*image_information(J, variance, weights))


def fuse_estimates(estimates: list[tuple[Tensor, Tensor]]) -> tuple[Tensor, Tensor]:
    """One estimate (z [n], R [n, n]) from several independent ones of the same state, each a
    camera's inverse estimate with its covariance: per joint j, each camera c weighs by the
    inverse of its variance, w_cj = R_c,jj^-1 / sum_c' R_c',jj^-1, so z = sum_c W_c z_c with
    W_c = diag(w_c), and R = sum_c W_c R_c W_c is that sum's covariance. Per joint rather than in
    full information form, so that one camera's sure joint does not move the other joints of
    another camera's estimate through the correlations of that camera's covariance: those are a
    val average, not the errors of a given frame, and through them the full form lands outside
    every camera's estimate (docs/results.md, several cameras). Where the covariances are
    diagonal the two forms agree. One estimate is returned as it is."""
    if not estimates:
        raise ValueError("fuse_estimates needs at least one estimate")
    if len(estimates) == 1:
        z, R = estimates[0]
        return z.double(), R.double()
    precision = torch.stack([1 / R.double().diagonal() for _, R in estimates])
    weights = precision / precision.sum(0)
    z = sum(w * z.double() for w, (z, _) in zip(weights, estimates))
    R = sum(w[:, None] * R.double() * w[None, :] for w, (_, R) in zip(weights, estimates))
    return z, 0.5 * (R + R.T)


def linearize(model, x: Tensor, blur: float = 0.0) -> tuple[Tensor, Tensor]:
    """(g(x) [m], J [m, n]) of a forward model at state x [n], its image blurred by ``blur``
    pixels: J exact, by forward mode, one JVP per joint through the network and the warp, with
    a k-NN model's references fixed at x. The model's ``image_jacobian`` where it has one, else
    ``torch.func.jacfwd`` of its measurement function."""
    reference = next(iter(model.buffers()))  # the model's device and dtype
    x = x.to(reference.device, reference.dtype)
    if hasattr(model, "image_jacobian"):
        image, jacobian = model.image_jacobian(x)
        # The blur is linear: blurring each column of J is the Jacobian of the blurred image.
        blurred = gaussian_blur(torch.cat([image.unsqueeze(0), jacobian]), blur).flatten(1)
        return blurred[0].cpu(), blurred[1:].T.contiguous().cpu()
    g = model.measurement_function(x)

    def flat(v: Tensor) -> tuple[Tensor, Tensor]:
        out = gaussian_blur(g(v), blur).reshape(-1)
        return out, out

    with torch.no_grad():  # no reverse-mode graph: forward mode only
        J, out = torch.func.jacfwd(flat, has_aux=True)(x)
    return out.cpu(), J.cpu()


def lowrank_log_likelihood(r: Tensor, J: Tensor, P: Tensor, noise: PixelNoise) -> float:
    """log N(r; 0, J P J^T + R) in O(m n (n + r)), by the matrix determinant lemma and Woodbury:
    with W = [J U] and D = diag(P, s), S = sigma2 I + W D W^T and M = I + W^T W D / sigma2,
    log det S = m log sigma2 + log det M and r^T S^-1 r = (r^T r - (W^T r)^T D M^-1 W^T r / sigma2) / sigma2."""
    m, s2, U = r.numel(), noise.sigma2, noise.U
    JtU = J.T @ U
    # W^T W from its blocks, with U^T U = I (U is orthonormal): no m x (n + r) copy.
    G = torch.cat([torch.cat([J.T @ J, JtU], 1), torch.cat([JtU.T, torch.eye(U.shape[1], dtype=J.dtype)], 1)])
    D = torch.block_diag(P, torch.diag(noise.s))
    M = torch.eye(G.shape[0], dtype=G.dtype) + G @ D / s2
    Wr = torch.cat([J.T @ r, U.T @ r])
    quad = (r @ r - Wr @ (D @ torch.linalg.solve(M, Wr)) / s2) / s2
    logdet = m * math.log(s2) + torch.linalg.slogdet(M)[1]
    return float(-0.5 * (quad + logdet + m * math.log(2 * math.pi)))


class _Dynamics:
    """The transition shared by the filters, on the joint Gaussian of (x_t, x_{t-1}): mean x, x_prev,
    covariances P, P_prev and C = Cov(x_t, x_{t-1}). The prior's velocity is zero and certain
    (x_prev = x0, fully correlated); Q then lets it grow."""

    def __init__(self, x0: Tensor, P0: Tensor, dt: float, gamma: float) -> None:
        x0 = torch.as_tensor(x0, dtype=torch.float64).flatten()
        P0 = torch.as_tensor(P0, dtype=torch.float64)
        n = len(x0)
        if tuple(P0.shape) != (n, n):
            raise ValueError(f"P0 must be [{n}, {n}] for a {n}-joint state, got {list(P0.shape)}")
        if not (bool(torch.isfinite(x0).all()) and bool(torch.isfinite(P0).all())):
            raise ValueError("the prior x0, P0 contains NaN or infinite values")
        if not gamma >= 0 or not dt >= 0:
            raise ValueError(f"gamma and dt must be >= 0, got {gamma}, {dt}")
        self.dt, self.Q = dt, gamma * torch.eye(n, dtype=torch.float64)
        self.restart(x0, 0.5 * (P0 + P0.T))
        self.y: Tensor | None = None
        self._likelihood_terms: list[tuple] | None = None  # lowrank_log_likelihood's arguments, by camera
        self._log_likelihood: float | None = None

    @property
    def log_likelihood(self) -> float | None:
        """The log-likelihood of the last image update's frames under the prediction (summed
        over cameras; None before the first), worked out when first read: it takes its own
        products over every pixel, which a tracking loop that never reads it need not pay."""
        if self._log_likelihood is None and self._likelihood_terms is not None:
            self._log_likelihood = sum(lowrank_log_likelihood(*terms) for terms in self._likelihood_terms)
        return self._log_likelihood

    def restart(self, x: Tensor, P: Tensor) -> None:
        """Sets the state to N(x, P) at rest: no velocity, none uncertain."""
        self.x, self.P = x.clone(), P.clone()
        self.x_prev, self.P_prev, self.C = x.clone(), P.clone(), P.clone()

    def velocity_share(self) -> Tensor:
        """[n]: the share of each joint's last step that the transition extrapolates (1: constant
        velocity)."""
        return torch.ones_like(self.x)

    def predict(self) -> None:
        rho = self.velocity_share()
        a, b = 1 + self.dt * rho, -self.dt * rho  # x_{t+1} = a x_t + b x_{t-1}, per joint
        x = a * self.x + b * self.x_prev
        a, b = a[:, None], b[:, None]  # A M B = (a b^T) * M for the diagonal A, B
        P = a * self.P * a.T + b * self.P_prev * b.T + a * self.C * b.T + b * self.C.T * a.T + self.Q
        C = a * self.P + b * self.C.T  # Cov(x_{t+1}, x_t)
        self.x_prev, self.P_prev = self.x, self.P
        self.x, self.P, self.C = x, 0.5 * (P + P.T), C

    def state_nis(self, z: Tensor, R: Tensor) -> float:
        """The normalised innovation squared of a direct measurement z [n] of the state with noise
        covariance R: (z - x)^T (P + R)^-1 (z - x), chi-square with n degrees of freedom where
        the filter and R are right."""
        innovation = z.double() - self.x
        return float(innovation @ torch.linalg.solve(self.P + R, innovation))

    def measure_state(self, z: Tensor, R: Tensor) -> None:
        """The linear Kalman update by a direct measurement z [n] of the state, noise R [n, n]."""
        z = z.double()
        K = torch.linalg.solve(self.P + R, self.P).T  # P (P + R)^-1 (both symmetric)
        I_K = torch.eye(len(z), dtype=torch.float64) - K
        # Joseph form: stays symmetric PSD
        self.condition(self.x + K @ (z - self.x), I_K @ self.P @ I_K.T + K @ R @ K.T)

    def condition(self, x: Tensor, P: Tensor) -> None:
        """Takes (x, P), a measurement update of the current state, and carries it to the previous
        state by their cross-covariance (the measurement does not see x_{t-1} directly)."""
        L = self.C.T @ torch.linalg.pinv(self.P, hermitian=True)  # the regression of x_{t-1} on x_t
        self.x_prev = self.x_prev + L @ (x - self.x)
        P_prev = self.P_prev - L @ (self.P - P) @ L.T
        self.P_prev, self.C = 0.5 * (P_prev + P_prev.T), P @ L.T
        self.x, self.P = x, P


class CameraView:
    """One camera's measurement model in a filter: its forward model, the model's image size
    (H, W), its pixel noise (float64), and the variance [m] of each image value under the noise
    that judges each pixel for a robust update (R's diagonal, before calibration)."""

    def __init__(self, model, noise: PixelNoise, dof: int, outlier_noise: PixelNoise | None = None) -> None:
        if model.dof != dof:
            raise ValueError(f"the prior has {dof} joints but the forward model {model.dof}")
        self.model, self.size = model, as_image_size(model.image_size)
        m = 3 * math.prod(self.size)
        if noise.U.shape[0] != m:
            raise ValueError(f"the pixel noise is for {noise.U.shape[0]} values, the model's images have {m}")
        self.noise = noise.to(torch.float64)
        judge = (outlier_noise or noise).to(torch.float64)
        self.variance = judge.U.square() @ judge.s + judge.sigma2


class ForwardEKF(_Dynamics):
    """EKF with a forward model as the measurement model.

    Args:
        model: a trained forward model (k-NN-FLOW, DECONV or GAN; 1-NN has no Jacobian).
        noise: pixel noise fitted on held-out frames (:func:`perceptcore.tracking.fit_pixel_noise`).
        x0, P0: the prior mean [n] and covariance [n, n], radians.
        dt: the transition's time step (1: constant velocity per frame).
        gamma: process noise Q = gamma I.
        iterations: linearisations per update; 1 is the EKF, more the iterated EKF (Gauss-Newton
            on the same prior, relinearised at each new estimate), for priors far from the truth.
        blur: Gaussian sigma in pixels applied to the observed and the predicted image alike (0:
            none). A sharp image's Jacobian only sees a pixel or two around each edge; blurred,
            the linearisation holds over a wider offset. ``noise`` must be fitted on residuals
            blurred the same way.
        bounds: (low [n], high [n]) joint limits, radians, or None. Each estimate is projected
            into them (the projection method for constrained Kalman filters): outside the states
            it was trained on, a forward model extrapolates and its Jacobian means nothing.
        robust: None for the Gaussian image likelihood, or the degrees of freedom of the
            Student-t that weighs each pixel (:func:`pixel_weights`); True for ``ROBUST_PIXEL_DOF``.
        outlier_noise: the pixel noise whose diagonal judges each pixel for ``robust`` (default
            ``noise``; a calibrated noise should pass the fit it was scaled from).
        coast_hidden: with ``robust``, the transition extrapolates each joint's last step by the
            share of its image information the last update kept (:meth:`velocity_share`), for a
            filter that a second measurement of the state anchors (the hybrid): without one the
            slower extrapolation lags the robot.
        camera: the name of the camera ``model`` sees through, for filters of several cameras.

    Several cameras: :meth:`add_camera` gives the filter each further camera's forward model
    and pixel noise, and ``update({name: image, ...})`` takes the frames of a step, any of its
    cameras (a camera without a frame is skipped). Each camera's image updates the state in
    turn, linearised at the estimate the cameras before it left: for independent pixel noise
    that is the update by all residuals stacked, each camera's noise its own block of R.
    ``camera_weights`` then holds each camera's pixel weights, ``y`` the residuals end to end,
    ``log_likelihood`` their sum (that of the stacked images), and ``kept`` the share of each
    joint's information over all the cameras.

    Example:
        >>> import torch
        >>> from perceptcore.models import build_forward
        >>> from perceptcore.tracking import ForwardEKF, PixelNoise
        >>> from perceptcore.training.forward import ForwardSettings
        >>> model = build_forward(ForwardSettings("deconv").resolve(2, 16)).eval()  # untrained, 16 px
        >>> noise = PixelNoise(torch.zeros(3 * 16 * 16, 0), torch.zeros(0), 0.01)  # isotropic
        >>> ekf = ForwardEKF(model, noise, torch.zeros(2), 0.1 * torch.eye(2))
        >>> frame = model.predict(torch.tensor([[0.2, -0.1]]))[0]  # what the model shows there
        >>> ekf.predict()
        >>> ekf.update(frame)
        >>> ekf.x.shape, ekf.P.shape, bool(torch.isfinite(ekf.x).all())
        (torch.Size([2]), torch.Size([2, 2]), True)
    """

    def __init__(
        self,
        model,
        noise: PixelNoise,
        x0,
        P0,
        *,
        dt: float = 1.0,
        gamma: float = MIN_GAMMA,
        iterations: int = 1,
        blur: float = 0.0,
        bounds: tuple | None = None,
        robust: bool | float | None = None,
        outlier_noise: PixelNoise | None = None,
        coast_hidden: bool = False,
        camera: str | None = None,
    ) -> None:
        super().__init__(x0, P0, dt, gamma)
        if iterations < 1:
            raise ValueError(f"iterations must be >= 1, got {iterations}")
        robust = robust_dof(robust)
        self.camera = camera
        self.views = {camera: CameraView(model, noise, len(self.x), outlier_noise)}
        blur_radius(blur, self.size)
        self.iterations, self.blur = iterations, blur
        self.robust, self.kept = robust, None
        self.camera_weights: dict[str | None, Tensor] = {}
        self.coast_hidden = coast_hidden
        self.linearize_seconds = 0.0  # time in the forward model and its Jacobian, for profiles
        self.bounds = None
        if bounds is not None:
            low, high = (torch.as_tensor(b, dtype=torch.float64).flatten() for b in bounds)
            if low.shape != self.x.shape or high.shape != self.x.shape or not bool((low <= high).all()):
                raise ValueError(
                    f"bounds must be (low, high) of {len(self.x)} joints each with low <= high, got "
                    f"{list(low.shape)} and {list(high.shape)}"
                )
            self.bounds = (low, high)

    @property
    def model(self):
        """The first camera's forward model."""
        return self.views[self.camera].model

    @property
    def noise(self) -> PixelNoise:
        """The first camera's pixel noise."""
        return self.views[self.camera].noise

    @property
    def size(self) -> tuple[int, int]:
        """The first camera's image size (H, W)."""
        return self.views[self.camera].size

    @property
    def variance(self) -> Tensor:
        """The first camera's variance [m] of each image value that judges its pixels."""
        return self.views[self.camera].variance

    @property
    def weights(self) -> Tensor | None:
        """The first camera's pixel weights [H, W] of the last update (``robust``), else None."""
        return self.camera_weights.get(self.camera)

    def add_camera(self, name: str, model, noise: PixelNoise, outlier_noise: PixelNoise | None = None) -> None:
        """Another camera's forward model and pixel noise, for ``update({name: image})``."""
        if name in self.views:
            raise ValueError(f"the filter already has camera {name!r}")
        view = CameraView(model, noise, len(self.x), outlier_noise)
        blur_radius(self.blur, view.size)
        self.views[name] = view

    def frames(self, image) -> dict:
        """A step's frames by camera: ``image`` alone is the first camera's; a dict names its cameras."""
        frames = image if isinstance(image, dict) else {self.camera: image}
        if not frames:
            raise ValueError("an update needs the frame of at least one camera")
        unknown = [str(name) for name in frames if name not in self.views]
        if unknown:
            known = ", ".join(str(name) for name in self.views)
            raise ValueError(f"the filter has no camera {', '.join(unknown)}; its cameras: {known}")
        return frames

    def velocity_share(self) -> Tensor:
        """With ``coast_hidden``, each joint's share of its image information the last robust
        update kept: a joint a distractor hides keeps little of its velocity, where constant
        velocity would carry a step the image no longer checks onwards frame after frame."""
        if not self.coast_hidden or self.kept is None:
            return super().velocity_share()
        return self.kept

    def robust_state_noise(self, z: Tensor, R: Tensor) -> Tensor:
        """A robust hybrid's noise for a direct measurement z [n] of the state with noise R
        [n, n], taken after the image: R with joint j's standard deviation over kept_j **
        (``ROBUST_INVERSE_POWER`` / 2), so a joint the image update saw hidden takes little from
        it; then widened as a Student-t measurement (``ROBUST_INVERSE_DOF`` degrees of freedom)
        by its NIS against the image's posterior, (dof + NIS) / (dof + n) where that exceeds 1,
        so an estimate far from what the image shows (a distractor fooled the CNN) pulls little."""
        if self.kept is None:
            raise ValueError("robust_state_noise needs a robust filter after its first image update")
        # A share under 1% counts as 1%: a fully hidden joint still gets a finite noise.
        scale = self.kept.double().clamp(min=0.01) ** (-ROBUST_INVERSE_POWER / 2)
        R = R.double() * scale[:, None] * scale[None, :]
        nis = self.state_nis(z, R)
        return R * max(1.0, (ROBUST_INVERSE_DOF + nis) / (ROBUST_INVERSE_DOF + len(self.x)))

    def _observed(self, image: Tensor | np.ndarray, view: CameraView) -> Tensor:
        """A frame as the update compares it: blurred like the prediction, flat [m], float64."""
        return gaussian_blur(as_image(image, view.size), self.blur).reshape(-1).double()

    def _predictions(self, image, states: Tensor):
        """Per camera of ``image`` (a frame, or a step's frames by camera): the frame as the
        update compares it [m], the forward model's predictions at ``states`` [K, n] as [K, m],
        and the variance [m] that judges each value."""
        for name, frame in self.frames(image).items():
            view = self.views[name]
            reference = next(iter(view.model.buffers()))  # the model's device and dtype
            with torch.no_grad():
                g = view.model.render(states.to(reference.device, reference.dtype))
            yield self._observed(frame, view), gaussian_blur(g, self.blur).flatten(1).cpu().double(), view.variance

    def image_cost(self, image, states: Tensor) -> Tensor:
        """[K]: the Student-t cost (:func:`student_t_cost`) of ``image`` (or of a step's frames
        by camera, summed) under the forward model's prediction at each of ``states`` [K, n];
        lower explains more of it. Robust filters only (the cost needs their degrees of freedom)."""
        if self.robust is None:
            raise ValueError("image_cost needs a robust filter (robust degrees of freedom)")
        return sum(student_t_cost(z - g, variance, self.robust) for z, g, variance in self._predictions(image, states))

    def explained_pixels(self, image, states: Tensor) -> Tensor:
        """[K]: how many pixels of ``image`` (or of a step's frames by camera, summed) the
        forward model's prediction at each of ``states`` [K, n] explains, its squared residual
        over its variance, summed over the three channels, within ``EXPLAINED_BOUND``. A pixel
        counts once however far off, so one that no state explains (a frame blacked out, a
        distractor) counts alike for every state, and the rest of the frames decide."""
        counts = torch.zeros(len(states), dtype=torch.int64)
        for z, g, variance in self._predictions(image, states):
            e = ((z - g).square() / variance).unflatten(-1, (3, -1)).sum(-2)
            counts += (e <= EXPLAINED_BOUND).sum(-1)
        return counts

    def update(self, image) -> None:
        """The image update by a frame, or by a step's frames by camera (see the class docstring)."""
        frames = self.frames(image)
        residuals, likelihood_terms, information = [], [], []
        self.camera_weights = {}
        for name, frame in frames.items():
            y, terms, kept = self._image_update(name, frame)
            residuals.append(y)
            likelihood_terms.append(terms)
            if kept is not None:
                information.append(kept)
        self.y = torch.cat(residuals)
        self._likelihood_terms, self._log_likelihood = likelihood_terms, None
        if information:
            self.kept = kept_share(*(sum(parts) for parts in zip(*information)))

    def _image_update(self, name: str | None, image) -> tuple[Tensor, tuple, tuple[Tensor, Tensor] | None]:
        """One camera's image update of the state: (its residual at the prior, the arguments of
        its log-likelihood, and for a robust filter the image information per joint the weights
        kept, and all of it)."""
        view = self.views[name]
        z = self._observed(image, view)
        prior, P = self.x, self.P
        estimate, posterior = prior, P
        y = likelihood_terms = information = None
        for i in range(self.iterations):
            started = time.perf_counter()
            g, J = linearize(view.model, estimate, self.blur)
            self.linearize_seconds += time.perf_counter() - started
            g, J = g.double(), J.double()
            if i == 0:
                y = z - g
                likelihood_terms = (y, J, P, view.noise)
            # The iterated EKF's residual: the measurement linearised at the estimate, seen from the prior.
            residual = z - g - J @ (prior - estimate)
            if self.robust is not None:
                w = pixel_weights(z - g, view.variance, self.robust)
                self.camera_weights[name] = w.view(*view.size).float()
                information = image_information(J, view.variance, w)
                root = w.sqrt().repeat(3)
                J, residual = J * root[:, None], residual * root
            estimate, posterior = kalman_update(prior, P, J, residual, view.noise.U, view.noise.s, view.noise.sigma2)
            if self.bounds is not None:
                estimate = torch.clamp(estimate, *self.bounds)
        self.condition(estimate, posterior)
        return y, likelihood_terms, information


class InverseTracker:
    """Each frame's state is the inverse model's estimate. ``P`` is the inverse model's fitted
    error covariance when given (else None); ``predict()`` does nothing.

    Args:
        model: an inverse CNN.
        covariance: its error covariance [n, n] on held-out frames, radians².

    Example:
        >>> import torch
        >>> from perceptcore.models import InverseCNN, inverse_preset
        >>> from perceptcore.tracking import InverseTracker
        >>> cnn = InverseCNN(2, inverse_preset("small", 16)).eval()  # untrained, 16 px
        >>> tracker = InverseTracker(cnn, 0.01 * torch.eye(2, dtype=torch.float64))
        >>> tracker.update(torch.zeros(16, 16, 3, dtype=torch.uint8))  # an RGB frame
        >>> tracker.x.shape
        torch.Size([2])
    """

    def __init__(self, model, covariance: Tensor | None = None) -> None:
        self.model, self.size = model, as_image_size(model.image_size)
        self.x: Tensor | None = None
        self.P = None if covariance is None else torch.as_tensor(covariance, dtype=torch.float64)
        self.y: Tensor | None = None
        self.log_likelihood: float | None = None

    def predict(self) -> None:
        pass

    def update(self, image: Tensor | np.ndarray) -> None:
        frame = as_image(image, self.size)
        self.x = self.model.predict(frame.unsqueeze(0))[0].double()


class HybridTracker(ForwardEKF):
    """The inverse model's estimate, with its fitted error covariance ``inverse_noise`` [n, n],
    is the prior of the first frame and a direct measurement of the state in every later frame
    (a linear Kalman update); the image then updates the state through the forward model. With
    ``robust`` the image comes first and the estimate after it, its noise widened where the image
    update saw the joints hidden or the estimate far off (:meth:`ForwardEKF.robust_state_noise`),
    and each hidden joint coasts (``coast_hidden``).

    ``update(image, estimate=(z, R))`` takes the frame's inverse estimate z [n] and its noise R
    [n, n] from the caller (a CNN that estimates its own variance per frame, an estimate the
    caller already made) in place of ``inverse`` and ``inverse_noise``; ``restart=True`` starts
    afresh from it at this frame, as on the first.

    Several cameras (:meth:`add_camera`, each with its own inverse CNN): ``update({name: image})``
    fuses the inverse estimates of the cameras that have a frame (:func:`fuse_estimates`), the
    one direct measurement of the step, then updates by each camera's image.

    Args:
        inverse: the inverse CNN whose estimate of each frame is a measurement.
        forward, noise: the forward model and its pixel noise, as :class:`ForwardEKF` takes them.
        inverse_noise: the inverse CNN's error covariance [n, n], radians².
        dt, gamma, iterations, blur, bounds, robust, outlier_noise: as :class:`ForwardEKF`'s.

    Example:
        >>> import torch
        >>> from perceptcore.models import InverseCNN, build_forward, inverse_preset
        >>> from perceptcore.tracking import HybridTracker, PixelNoise
        >>> from perceptcore.training.forward import ForwardSettings
        >>> forward = build_forward(ForwardSettings("deconv").resolve(2, 16)).eval()  # untrained
        >>> inverse = InverseCNN(2, inverse_preset("small", 16)).eval()
        >>> noise = PixelNoise(torch.zeros(3 * 16 * 16, 0), torch.zeros(0), 0.01)
        >>> hybrid = HybridTracker(inverse, forward, noise, 0.01 * torch.eye(2, dtype=torch.float64))
        >>> hybrid.update(forward.predict(torch.tensor([[0.2, -0.1]]))[0])  # starts at the CNN's estimate
        >>> hybrid.predict()
        >>> hybrid.update(forward.predict(torch.tensor([[0.21, -0.1]]))[0])
        >>> hybrid.x.shape
        torch.Size([2])
    """

    def __init__(
        self,
        inverse,
        forward,
        noise: PixelNoise,
        inverse_noise: Tensor,
        *,
        dt: float = 1.0,
        gamma: float = MIN_GAMMA,
        iterations: int = 1,
        blur: float = 0.0,
        bounds: tuple | None = None,
        robust: bool | float | None = None,
        outlier_noise: PixelNoise | None = None,
        camera: str | None = None,
    ) -> None:
        n = forward.dof
        super().__init__(
            forward,
            noise,
            torch.zeros(n),
            torch.eye(n),
            dt=dt,
            gamma=gamma,
            iterations=iterations,
            blur=blur,
            bounds=bounds,
            robust=robust,
            outlier_noise=outlier_noise,
            coast_hidden=robust_dof(robust) is not None,
            camera=camera,
        )
        self.inverses: dict[str | None, tuple] = {}
        self._add_inverse(camera, inverse, inverse_noise)
        self.started = False

    def _add_inverse(self, name: str | None, inverse, inverse_noise: Tensor) -> None:
        n, size, forward_size = len(self.x), as_image_size(inverse.image_size), self.views[name].size
        if inverse.dof != n or size != forward_size:
            raise ValueError(
                f"the inverse model ({inverse.dof} joints, {size_text(size)}) and "
                f"the forward model ({n} joints, {size_text(forward_size)}) do not match"
            )
        R = torch.as_tensor(inverse_noise, dtype=torch.float64)
        if tuple(R.shape) != (n, n):
            raise ValueError(f"inverse_noise must be [{n}, {n}], got {list(R.shape)}")
        self.inverses[name] = (inverse, R)

    @property
    def inverse(self):
        """The first camera's inverse CNN."""
        return self.inverses[self.camera][0]

    @property
    def R_inverse(self) -> Tensor:
        """The first camera's inverse error covariance [n, n]."""
        return self.inverses[self.camera][1]

    def add_camera(
        self,
        name: str,
        model,
        noise: PixelNoise,
        outlier_noise: PixelNoise | None = None,
        *,
        inverse=None,
        inverse_noise: Tensor | None = None,
    ) -> None:
        """Another camera's forward model and pixel noise, and its inverse CNN with its error
        covariance (needed where ``update`` is not given the step's estimate)."""
        super().add_camera(name, model, noise, outlier_noise)
        if inverse is not None:
            self._add_inverse(name, inverse, inverse_noise)

    def _estimate(self, frames: dict) -> tuple[Tensor, Tensor]:
        """The fused inverse estimate of a step's frames (float [3, H, W] by camera)."""
        missing = [str(name) for name in frames if name not in self.inverses]
        if missing:
            raise ValueError(f"camera {', '.join(missing)} has no inverse CNN: give update its estimate")
        estimates = []
        for name, frame in frames.items():
            inverse, R = self.inverses[name]
            estimates.append((inverse.predict(frame.unsqueeze(0))[0].double(), R))
        return fuse_estimates(estimates)

    def update(self, image, estimate: tuple[Tensor, Tensor] | None = None, *, restart: bool = False) -> None:
        frames = {name: as_image(frame, self.views[name].size) for name, frame in self.frames(image).items()}
        if estimate is None:
            z, R = self._estimate(frames)
        else:
            z, R = (torch.as_tensor(v, dtype=torch.float64) for v in estimate)
        first, self.started = restart or not self.started, True
        if first:
            self.restart(z, R)
        elif self.robust is None:
            self.measure_state(z, R)
        super().update(frames)
        finite = bool(torch.isfinite(self.x).all() and torch.isfinite(self.P).all())
        if not first and self.robust is not None and finite:  # after the image, so it judges the estimate
            self.measure_state(z, self.robust_state_noise(z, R))
