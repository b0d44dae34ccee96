"""Trackers against references: exact Jacobians, the closed-form Kalman filter, dense Gaussians."""

import math
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from torch import nn

from perceptcore.models import Deconv, KNNFlow, ReferenceSet, trunk_preset
from perceptcore.tracking import (
    ForwardEKF,
    HybridTracker,
    InverseTracker,
    PixelNoise,
    fit_pixel_noise,
    fit_state_noise,
    fuse_estimates,
    gaussian_blur,
    image_steps,
    linearize,
    lowrank_log_likelihood,
)
from perceptcore.tracking.filters import kept_information, pixel_weights, student_t_cost


class LinearCamera(nn.Module):
    """A toy forward model g(x) = A x + b with images of 3 x S x S values."""

    def __init__(self, dof: int, size: int) -> None:
        super().__init__()
        self.dof, self.image_size = dof, size
        m = 3 * size * size
        self.register_buffer("A", torch.randn(m, dof, dtype=torch.float64) * 0.05)
        self.register_buffer("b", torch.full((m,), 0.5, dtype=torch.float64))

    def measurement_function(self, x):
        return lambda v: (self.A @ v + self.b).view(3, self.image_size, self.image_size)


def _central_differences(g, x, eps=1e-6):
    columns = [(g(x + eps * e) - g(x - eps * e)).reshape(-1) / (2 * eps) for e in torch.eye(len(x), dtype=x.dtype)]
    return torch.stack(columns, dim=1)


@pytest.mark.parametrize("kind", ["knnflow1", "knnflow2", "deconv"])
def test_jacobian_matches_central_differences(kind):
    trunk = trunk_preset("small", 16)
    if kind == "deconv":
        model = Deconv(4, trunk)
    else:
        model = KNNFlow(4, int(kind[-1]), trunk)
        torch.nn.init.normal_(model.branch.head.weight, std=0.05)  # flows of a few pixels
        model.set_references(
            ReferenceSet(torch.rand(50, 4), torch.randint(0, 256, (50, 16, 16, 3), dtype=torch.uint8), torch.arange(50))
        )
    model = model.double().eval()
    x = torch.rand(4, dtype=torch.float64)
    g, J = linearize(model, x)
    assert J.shape == (3 * 16 * 16, 4) and J.dtype == torch.float64
    numeric = _central_differences(model.measurement_function(x), x)
    assert float(J.abs().max()) > 1e-4, "a zero Jacobian would pass trivially"
    assert torch.allclose(J, numeric, rtol=1e-5, atol=1e-7)
    assert torch.allclose(g, model.measurement_function(x)(x).reshape(-1))


def test_blurred_linearization_by_image_jacobian_matches_jacfwd():
    # linearize blurs g and each column of J after the model's image_jacobian; a model without
    # one goes through torch.func.jacfwd of its blurred measurement function.
    class WithoutImageJacobian(nn.Module):
        def __init__(self, model):
            super().__init__()
            self.model, self.dof, self.image_size = model, model.dof, model.image_size

        def measurement_function(self, x):
            return self.model.measurement_function(x)

    model = KNNFlow(4, 2, trunk_preset("small", 16))
    torch.nn.init.normal_(model.branch.head.weight, std=0.05)
    model.set_references(
        ReferenceSet(torch.rand(50, 4), torch.randint(0, 256, (50, 16, 16, 3), dtype=torch.uint8), torch.arange(50))
    )
    model = model.double().eval()
    x = torch.rand(4, dtype=torch.float64)
    g, J = linearize(model, x, blur=1.0)
    g_ref, J_ref = linearize(WithoutImageJacobian(model), x, blur=1.0)
    assert J.is_contiguous() and J.shape == J_ref.shape
    torch.testing.assert_close(J, J_ref, atol=1e-12, rtol=1e-9)
    torch.testing.assert_close(g, g_ref, atol=1e-12, rtol=1e-9)


def test_nearest_neighbour_has_no_jacobian():
    from perceptcore.models import NearestNeighbor

    with pytest.raises(ValueError, match="piecewise constant"):
        linearize(NearestNeighbor(4, 16), torch.zeros(4))


def _dense_kalman(s, S, A, b, R, Q, z, dt, first):
    """The textbook Kalman filter on the stacked state s = (x_t, x_{t-1}) [2n], covariance S."""
    n = len(A[0])
    eye, zero = np.eye(n), np.zeros((n, n))
    if not first:
        F = np.block([[(1 + dt) * eye, -dt * eye], [eye, zero]])
        s, S = F @ s, F @ S @ F.T + np.block([[Q, zero], [zero, zero]])
    H = np.hstack([A, np.zeros_like(A)])
    innovation = H @ S @ H.T + R
    K = S @ H.T @ np.linalg.inv(innovation)
    r = z - (H @ s + b)
    loglik = -0.5 * (
        r @ np.linalg.solve(innovation, r) + np.linalg.slogdet(innovation)[1] + len(r) * math.log(2 * math.pi)
    )
    return s + K @ r, (np.eye(2 * n) - K @ H) @ S, loglik, r


def test_ekf_on_a_linear_gaussian_model_is_the_kalman_filter():
    torch.manual_seed(3)
    camera = LinearCamera(3, 4)
    m = 3 * 4 * 4
    U, _ = torch.linalg.qr(torch.randn(m, 5, dtype=torch.float64))
    noise = PixelNoise(U, torch.tensor([0.3, 0.2, 0.1, 0.05, 0.0], dtype=torch.float64), 0.01)
    R = (U @ torch.diag(noise.s) @ U.T).numpy() + 0.01 * np.eye(m)
    x0, P0 = torch.tensor([0.1, -0.2, 0.3], dtype=torch.float64), 0.04 * torch.eye(3, dtype=torch.float64)
    ekf = ForwardEKF(camera, noise, x0, P0, dt=0.5, gamma=1e-4)
    s, S = np.concatenate([x0.numpy(), x0.numpy()]), np.tile(P0.numpy(), (2, 2))  # at rest: x_{-1} = x_0
    A, b = camera.A.numpy(), camera.b.numpy()
    loglik = None
    for t in range(6):
        truth = np.array([0.05 * t, 0.02 * t, -0.03 * t])
        image = torch.from_numpy(A @ truth + b + 0.02 * np.random.default_rng(t).standard_normal(m)).view(3, 4, 4)
        if t:
            ekf.predict()
            # Worked out when read: after the prediction that followed, still the last update's.
            assert ekf.log_likelihood == pytest.approx(loglik, rel=1e-9)
        ekf.update(image.float())
        z = image.float().double().reshape(-1).numpy()
        s, S, loglik, residual = _dense_kalman(s, S, A, b, R, 1e-4 * np.eye(3), z, 0.5, t == 0)
        assert np.allclose(ekf.x.numpy(), s[:3], atol=1e-9) and np.allclose(ekf.x_prev.numpy(), s[3:], atol=1e-9)
        assert np.allclose(ekf.P.numpy(), S[:3, :3], atol=1e-10)
        assert np.allclose(ekf.P_prev.numpy(), S[3:, 3:], atol=1e-10)
        assert np.allclose(ekf.C.numpy(), S[:3, 3:], atol=1e-10)
        assert np.allclose(ekf.y.numpy(), residual, atol=1e-12)
        if t % 2:  # read every other step, so the next step's check is also its first reading
            assert ekf.log_likelihood == pytest.approx(loglik, rel=1e-9)
    assert not np.allclose(ekf.x.numpy(), ekf.x_prev.numpy()), "the velocity was learned, not left at zero"


def test_ekf_of_two_cameras_is_the_kalman_filter_of_their_stacked_images_and_skips_a_missing_one():
    torch.manual_seed(4)
    cameras = {"front": LinearCamera(3, 4), "side": LinearCamera(3, 3)}
    noises, blocks = {}, {}
    for name, camera in cameras.items():
        m = 3 * camera.image_size**2
        U, _ = torch.linalg.qr(torch.randn(m, 3, dtype=torch.float64))
        noises[name] = PixelNoise(U, torch.tensor([0.2, 0.1, 0.05], dtype=torch.float64), 0.02)
        blocks[name] = (U @ torch.diag(noises[name].s) @ U.T).numpy() + 0.02 * np.eye(m)
    x0, P0 = torch.tensor([0.1, -0.2, 0.3], dtype=torch.float64), 0.04 * torch.eye(3, dtype=torch.float64)
    ekf = ForwardEKF(cameras["front"], noises["front"], x0, P0, gamma=1e-4, camera="front")
    ekf.add_camera("side", cameras["side"], noises["side"])
    s, S = np.concatenate([x0.numpy(), x0.numpy()]), np.tile(P0.numpy(), (2, 2))
    rng = np.random.default_rng(0)
    for t in range(6):
        truth = np.array([0.05 * t, 0.02 * t, -0.03 * t])
        seen = ["front", "side"] if t != 3 else ["side"]  # the front camera misses a frame
        frames = {}
        for name in seen:
            camera = cameras[name]
            z = camera.A.numpy() @ truth + camera.b.numpy() + 0.02 * rng.standard_normal(len(camera.b))
            frames[name] = torch.from_numpy(z).view(3, camera.image_size, camera.image_size).float()
        if t:
            ekf.predict()
        ekf.update(frames)
        A = np.vstack([cameras[name].A.numpy() for name in seen])
        b = np.concatenate([cameras[name].b.numpy() for name in seen])
        R = torch.block_diag(*(torch.from_numpy(blocks[name]) for name in seen)).numpy()
        z = np.concatenate([frames[name].double().reshape(-1).numpy() for name in seen])
        s, S, loglik, residual = _dense_kalman(s, S, A, b, R, 1e-4 * np.eye(3), z, 1.0, t == 0)
        assert np.allclose(ekf.x.numpy(), s[:3], atol=1e-9) and np.allclose(ekf.x_prev.numpy(), s[3:], atol=1e-9)
        assert np.allclose(ekf.P.numpy(), S[:3, :3], atol=1e-10)
        assert np.allclose(ekf.C.numpy(), S[:3, 3:], atol=1e-10)
        assert ekf.log_likelihood == pytest.approx(loglik, rel=1e-9)
        assert ekf.y.shape == residual.shape
    with pytest.raises(ValueError, match="no camera top; its cameras: front, side"):
        ekf.update({"top": frames["side"]})
    with pytest.raises(ValueError, match="at least one camera"):
        ekf.update({})


def test_fused_inverse_estimates_weigh_each_joint_by_its_variance_and_report_that_sums_covariance():
    """Diagonal covariances: the fusion is the sequential measurement by each estimate. Full
    ones: each joint of the fusion lies between the cameras' estimates of it, and R is the
    covariance of the weighted sum, checked by sampling independent errors."""
    rng = np.random.default_rng(1)
    diagonal = [
        (torch.from_numpy(rng.standard_normal(3)), torch.diag(torch.from_numpy(rng.uniform(0.1, 2, 3))))
        for _ in range(3)
    ]
    z, R = fuse_estimates(diagonal)
    sequential = ForwardEKF(LinearCamera(3, 2), _lowrank_noise(12, [], 0.1), diagonal[0][0], diagonal[0][1])
    for measured in diagonal[1:]:
        sequential.measure_state(*measured)
    assert torch.allclose(z, sequential.x, atol=1e-10) and torch.allclose(R, sequential.P, atol=1e-10)
    full = []
    for _ in range(3):
        L = torch.from_numpy(rng.standard_normal((3, 3)))
        full.append((torch.from_numpy(rng.standard_normal(3)), L @ L.T + 0.1 * torch.eye(3, dtype=torch.float64)))
    z, R = fuse_estimates(full)
    each = torch.stack([z for z, _ in full])
    assert bool(((each.min(0).values <= z) & (z <= each.max(0).values)).all())
    errors = [torch.from_numpy(rng.multivariate_normal(np.zeros(3), C.numpy(), 5000)) for _, C in full]
    fused = torch.stack([fuse_estimates([(e[i], C) for e, (_, C) in zip(errors, full)])[0] for i in range(5000)])
    sampled = torch.cov(fused.T)
    assert torch.allclose(sampled, R, atol=0.08 * float(R.diagonal().max())), (sampled, R)
    one = fuse_estimates(full[:1])
    assert torch.equal(one[0], full[0][0]) and torch.equal(one[1], full[0][1])


def test_lowrank_log_likelihood_matches_a_dense_gaussian():
    m, n = 60, 3
    J = torch.randn(m, n, dtype=torch.float64) * 0.1
    P = torch.tensor([[0.3, 0.1, 0.0], [0.1, 0.2, 0.0], [0.0, 0.0, 1e-12]], dtype=torch.float64)  # near singular
    noise = fit_pixel_noise(torch.randn(40, m, dtype=torch.float64) * 0.2, rank=6)
    r = torch.randn(m, dtype=torch.float64) * 0.3
    S = J @ P @ J.T + noise.U @ torch.diag(noise.s) @ noise.U.T + noise.sigma2 * torch.eye(m, dtype=torch.float64)
    dense = torch.distributions.MultivariateNormal(torch.zeros(m, dtype=torch.float64), S).log_prob(r)
    assert lowrank_log_likelihood(r, J, P, noise) == pytest.approx(float(dense), rel=1e-10)


def test_pixel_noise_is_the_ppca_fit_of_the_residuals():
    m, rank = 40, 3
    basis, _ = torch.linalg.qr(torch.randn(m, rank, dtype=torch.float64))
    residuals = torch.randn(4000, rank, dtype=torch.float64) * torch.tensor([2.0, 1.0, 0.5]) @ basis.T
    residuals += 0.1 * torch.randn(4000, m, dtype=torch.float64)
    noise = fit_pixel_noise(residuals, rank)
    assert noise.U.shape == (m, rank) and torch.allclose(noise.U.T @ noise.U, torch.eye(rank, dtype=torch.float64))
    assert noise.sigma2 == pytest.approx(0.01, rel=0.1)
    assert torch.allclose(noise.s, torch.tensor([4.0, 1.0, 0.25], dtype=torch.float64), rtol=0.1)
    assert torch.allclose(noise.U @ noise.U.T @ basis, basis, atol=0.05), "the top directions are the true ones"
    with pytest.raises(ValueError, match="residuals must be"):
        fit_pixel_noise(torch.zeros(1, m))


def _lowrank_noise(m: int, s: list[float], sigma2: float) -> PixelNoise:
    U, _ = torch.linalg.qr(torch.randn(m, len(s), dtype=torch.float64))
    return PixelNoise(U, torch.tensor(s, dtype=torch.float64), sigma2)


def test_pixel_noise_solve_is_the_dense_inverse():
    noise = _lowrank_noise(30, [2.0, 0.5], 0.1)
    R = noise.U @ torch.diag(noise.s) @ noise.U.T + noise.sigma2 * torch.eye(30, dtype=torch.float64)
    v = torch.randn(30, 5, dtype=torch.float64)
    assert torch.allclose(noise.solve(v), torch.linalg.solve(R, v))
    assert torch.allclose(noise.solve(v[:, 0]), torch.linalg.solve(R, v[:, 0]))
    assert torch.allclose(noise.scaled(3.0).solve(v), torch.linalg.solve(3 * R, v))
    with pytest.raises(ValueError, match="noise scale"):
        noise.scaled(0.0)


def test_image_steps_recover_a_state_error_and_the_noise_scale():
    m, n, frames = 60, 3, 3000
    J = torch.randn(m, n, dtype=torch.float64)
    truth = _lowrank_noise(m, [4.0, 1.0], 0.04)
    error = torch.tensor([0.1, -0.2, 0.3], dtype=torch.float64)
    steps, sizes = image_steps([J], [J @ error], truth)
    assert torch.allclose(steps[0], error), "a noiseless residual of a state error steps back to the truth"
    # Residuals drawn from the true R: a noise model that says R / 4 is 4 times short.
    draws = (truth.U * truth.s.sqrt()) @ torch.randn(2, frames, dtype=torch.float64)
    draws += truth.sigma2**0.5 * torch.randn(m, frames, dtype=torch.float64)
    _, right = image_steps([J] * frames, draws.T, truth)
    _, short = image_steps([J] * frames, draws.T, truth.scaled(0.25))
    assert float(right.mean()) / n == pytest.approx(1.0, abs=0.08)
    assert float(short.mean()) / n == pytest.approx(4.0, rel=0.08)
    with pytest.raises(ValueError, match="at least one frame"):
        image_steps([], [], truth)


def test_state_noise_is_the_second_moment():
    errors = torch.tensor([[1.0, 0.0], [0.0, 2.0], [1.0, 2.0]])
    assert torch.allclose(fit_state_noise(errors), torch.tensor([[2.0, 2.0], [2.0, 8.0]], dtype=torch.float64) / 3)


class _Oracle(nn.Module):
    """An inverse model that reads the state off a LinearCamera image exactly (least squares)."""

    def __init__(self, camera: LinearCamera) -> None:
        super().__init__()
        self.camera, self.dof, self.image_size = camera, camera.dof, camera.image_size

    def predict(self, images):
        flat = images.reshape(len(images), -1).double() - self.camera.b
        return torch.linalg.lstsq(self.camera.A, flat.T).solution.T


def test_hybrid_and_inverse_trackers_follow_the_state():
    camera = LinearCamera(2, 4)
    noise = PixelNoise(torch.zeros(48, 0, dtype=torch.float64), torch.zeros(0, dtype=torch.float64), 1e-4)
    inverse = _Oracle(camera)
    hybrid = HybridTracker(inverse, camera, noise, 1e-4 * torch.eye(2), gamma=1.0)  # loose dynamics: the data lead
    plain = InverseTracker(inverse)
    for t in range(5):
        truth = torch.tensor([0.1 * t, -0.05 * t], dtype=torch.float64)
        image = camera.measurement_function(truth)(truth).float()
        for tracker in (hybrid, plain):
            if t:
                tracker.predict()
            tracker.update(image)
            assert torch.allclose(tracker.x, truth, atol=1e-3)
    assert plain.P is None and plain.y is None
    assert hybrid.log_likelihood is not None and hybrid.y.shape == (48,)


def test_trackers_reject_bad_input():
    camera = LinearCamera(2, 4)
    noise = PixelNoise(torch.zeros(48, 0, dtype=torch.float64), torch.zeros(0, dtype=torch.float64), 1e-2)
    with pytest.raises(ValueError, match="P0 must be"):
        ForwardEKF(camera, noise, torch.zeros(2), torch.eye(3))
    with pytest.raises(ValueError, match="the prior has 3 joints but the forward model 2"):
        ForwardEKF(camera, noise, torch.zeros(3), torch.eye(3))
    with pytest.raises(ValueError, match="NaN"):
        ForwardEKF(camera, noise, torch.tensor([0.0, float("nan")]), torch.eye(2))
    wrong = PixelNoise(torch.zeros(12, 0, dtype=torch.float64), torch.zeros(0, dtype=torch.float64), 1e-2)
    with pytest.raises(ValueError, match="pixel noise is for 12 values"):
        ForwardEKF(camera, wrong, torch.zeros(2), torch.eye(2))
    ekf = ForwardEKF(camera, noise, torch.zeros(2), torch.eye(2))
    with pytest.raises(ValueError, match=r"\[3, 4, 4\]"):
        ekf.update(torch.zeros(3, 8, 8))
    with pytest.raises(ValueError, match=r"uint8 image must have shape \[4, 4, 3\]"):
        ekf.update(torch.zeros(8, 8, 3, dtype=torch.uint8))
    with pytest.raises(ValueError, match="NaN"):
        ekf.update(torch.full((3, 4, 4), float("nan")))


class BlobCamera(nn.Module):
    """A nonlinear toy forward model: a Gaussian blob whose centre is the 2-D state."""

    dof, image_size = 2, 16

    def __init__(self, spread: float = 8.0) -> None:
        super().__init__()
        self.spread = spread  # twice the blob's variance, pixels squared
        self.register_buffer("grid", torch.stack(torch.meshgrid(torch.arange(16.0), torch.arange(16.0), indexing="xy")))

    def render(self, x):
        centre = 7.5 + 5 * x.view(-1, 2, 1, 1)
        g = torch.exp(-((self.grid - centre) ** 2).sum(1) / self.spread)
        return torch.stack([g, 0.5 * g, 1 - g], 1)

    def measurement_function(self, x):
        return lambda v: self.render(v)[0]


@pytest.mark.parametrize("offset", [0.2, 0.4])
def test_ekf_on_a_nonlinear_model_converges_from_a_bad_prior(offset):
    camera = BlobCamera()
    truth = torch.tensor([0.3, -0.2])
    frame = camera.render(truth)[0] + 0.01 * torch.randn(3, 16, 16)
    noise = PixelNoise(torch.zeros(768, 0, dtype=torch.float64), torch.zeros(0, dtype=torch.float64), 1e-4)
    ekf = ForwardEKF(camera, noise, truth + offset, offset**2 * torch.eye(2), dt=0.0, gamma=1e-4)
    errors = []
    for t in range(10):
        if t:
            ekf.predict()
        ekf.update(frame)
        errors.append(float((ekf.x - truth).norm()))
    assert errors[-1] < 0.05 * offset and errors[-1] < errors[0]
    assert float(torch.linalg.eigvalsh(ekf.P).max()) < 1e-3, "the filter is confident once it has converged"


def test_iterated_ekf_is_the_ekf_on_a_linear_model_and_better_far_from_the_truth():
    camera = LinearCamera(3, 4)
    noise = PixelNoise(torch.zeros(48, 0, dtype=torch.float64), torch.zeros(0, dtype=torch.float64), 1e-3)
    image = camera.measurement_function(None)(torch.tensor([0.2, -0.1, 0.3], dtype=torch.float64)).float()
    one, three = (ForwardEKF(camera, noise, torch.zeros(3), 0.1 * torch.eye(3), iterations=i) for i in (1, 3))
    one.update(image)
    three.update(image)
    assert torch.allclose(one.x, three.x, atol=1e-12) and torch.allclose(one.P, three.P, atol=1e-12)
    blob, truth = BlobCamera(), torch.tensor([0.3, -0.2])
    frame = blob.render(truth)[0]
    pixel = PixelNoise(torch.zeros(768, 0, dtype=torch.float64), torch.zeros(0, dtype=torch.float64), 1e-4)
    errors = []
    for iterations in (1, 5):
        ekf = ForwardEKF(blob, pixel, truth + 0.5, 0.25 * torch.eye(2), iterations=iterations)
        ekf.update(frame)
        errors.append(float((ekf.x - truth).norm()))
    assert errors[1] < 0.1 * errors[0], "relinearising reaches what one linearisation cannot"
    with pytest.raises(ValueError, match="iterations must be >= 1"):
        ForwardEKF(camera, noise, torch.zeros(3), torch.eye(3), iterations=0)


def test_gaussian_blur_is_a_normalised_separable_gaussian():
    delta = torch.zeros(2, 3, 9, 9, dtype=torch.float64)
    delta[..., 4, 4] = 1
    taps = torch.exp(-0.5 * torch.arange(-3.0, 4.0, dtype=torch.float64) ** 2)
    taps /= taps.sum()
    blurred = gaussian_blur(delta, 1.0)
    assert torch.allclose(blurred[1, 2, 1:8, 1:8], torch.outer(taps, taps), atol=1e-12)
    assert torch.allclose(gaussian_blur(torch.full((3, 9, 9), 0.3), 1.5), torch.full((3, 9, 9), 0.3))
    assert gaussian_blur(delta, 0.0) is delta
    with pytest.raises(ValueError, match="sigma must be >= 0"):
        gaussian_blur(delta, -1.0)
    with pytest.raises(ValueError, match="too wide"):
        gaussian_blur(delta, 3.0)


def test_blurred_ekf_converges_where_a_sharp_image_is_too_far_to_linearise():
    camera, truth, offset = BlobCamera(spread=1.0), torch.tensor([0.3, -0.2]), 0.4
    frame = camera.render(truth)[0]
    noise = PixelNoise(torch.zeros(768, 0, dtype=torch.float64), torch.zeros(0, dtype=torch.float64), 1e-4)
    errors = []
    for blur in (0.0, 1.0):
        ekf = ForwardEKF(camera, noise, truth + offset, offset**2 * torch.eye(2), dt=0.0, gamma=1e-4, blur=blur)
        for t in range(10):
            if t:
                ekf.predict()
            ekf.update(frame)
        errors.append(float((ekf.x - truth).norm()))
    assert errors[0] > 0.1 and errors[1] < 1e-3, errors
    g, J = linearize(camera, truth.double(), blur=1.0)
    assert torch.allclose(
        J, gaussian_blur(linearize(camera, truth.double())[1].T.reshape(2, 3, 16, 16), 1.0).reshape(2, -1).T, atol=1e-10
    ), "blurring commutes with the Jacobian"


def test_bounds_keep_the_estimate_within_the_joint_limits():
    camera, truth = BlobCamera(), torch.tensor([0.3, -0.2])
    frame = camera.render(truth)[0]
    noise = PixelNoise(torch.zeros(768, 0, dtype=torch.float64), torch.zeros(0, dtype=torch.float64), 1e-4)
    prior = dict(x0=truth + 0.1, P0=0.01 * torch.eye(2), dt=0.0, gamma=1e-4)
    free = ForwardEKF(camera, noise, **prior)
    wide = ForwardEKF(camera, noise, **prior, bounds=([-1.0, -1.0], [1.0, 1.0]))
    tight = ForwardEKF(camera, noise, **prior, bounds=([-1.0, -1.0], [0.2, 1.0]))
    for t in range(5):
        for ekf in (free, wide, tight):
            if t:
                ekf.predict()
            ekf.update(frame)
        assert float(tight.x[0]) <= 0.2
    assert torch.equal(free.x, wide.x), "bounds that are not reached change nothing"
    assert float(tight.x[0]) == 0.2 and abs(float(free.x[0]) - 0.3) < 1e-3
    with pytest.raises(ValueError, match="bounds must be"):
        ForwardEKF(camera, noise, **prior, bounds=([0.0, 0.0], [-1.0, 1.0]))
    with pytest.raises(ValueError, match="bounds must be"):
        ForwardEKF(camera, noise, **prior, bounds=([0.0], [1.0]))


def test_pixel_weights_are_one_where_the_residual_is_typical_and_small_where_it_is_not():
    residual = 0.01 * torch.randn(3 * 256, dtype=torch.float64)
    residual.view(3, 256)[:, :20] = 0.5  # 20 pixels the model cannot explain
    w = pixel_weights(residual, torch.full((768,), 1e-4, dtype=torch.float64), 4.0)
    assert w.shape == (256,) and float(w.max()) <= 1.0 and float(w.min()) > 0
    assert float(w[:20].max()) < 0.01 and float(w[20:].median()) > 0.9
    usual = torch.full((768,), 1e-4, dtype=torch.float64)
    usual.view(3, 256)[:, :20] = 0.25  # where the model's errors usually are this large
    assert float(pixel_weights(residual, usual, 4.0)[:20].min()) > 0.9, "an error the model usually makes weighs fully"


def test_kept_information_is_the_share_of_each_joints_image_information_the_weights_keep():
    """Joint 0 moves pixels 0 to 19 alone, joint 1 every pixel, joint 2 none: weighing
    pixels 0 to 9 down halves joint 0's information, takes a tenth of joint 1's at most and
    leaves joint 2 (which the image does not see) at 1."""
    J = torch.zeros(3 * 100, 3, dtype=torch.float64)
    J.view(3, 100, 3)[:, :20, 0] = 1.0
    J[:, 1] = torch.rand(300, dtype=torch.float64) + 0.5
    variance = torch.full((300,), 1e-3, dtype=torch.float64)
    weights = torch.ones(100, dtype=torch.float64)
    assert torch.allclose(kept_information(J, variance, weights), torch.ones(3, dtype=torch.float64))
    weights[:10] = 0.0
    kept = kept_information(J, variance, weights)
    assert abs(float(kept[0]) - 0.5) < 1e-12 and 0.8 < float(kept[1]) < 1.0 and float(kept[2]) == 1.0
    louder = variance.clone()
    louder.view(3, 100)[:, 10:20] = 1.0  # where the model's noise is large, its information is small
    assert float(kept_information(J, louder, weights)[0]) < 0.01


@pytest.mark.parametrize("iterations", [1, 3])
def test_robust_ekf_ignores_a_distractor_that_pulls_the_gaussian_one(iterations):
    """The blob camera's frame with a bright box over a quarter of it: the Gaussian update is
    pulled towards the box, the robust one stays near the truth and weighs the box down."""
    camera, truth = BlobCamera(spread=16.0), torch.tensor([0.1, -0.1])
    frame = camera.render(truth)[0].clone()
    frame[:, 9:15, 9:15] = torch.tensor([1.0, 0.5, 0.0]).view(3, 1, 1)  # blob-coloured, off to one side
    noise = PixelNoise(torch.zeros(768, 0, dtype=torch.float64), torch.zeros(0, dtype=torch.float64), 1e-3)
    errors, weights = {}, None
    for robust in (None, 4.0):
        ekf = ForwardEKF(camera, noise, truth, 0.01 * torch.eye(2), iterations=iterations, robust=robust)
        for t in range(5):
            if t:
                ekf.predict()
            ekf.update(frame)
        errors[robust] = float((ekf.x - truth).norm())
        weights = ekf.weights
    assert errors[4.0] < 0.3 * errors[None] and errors[4.0] < 0.02, errors
    assert weights.shape == (16, 16) and float(weights[10:14, 10:14].max()) < 0.1 < float(weights[:6, :6].min())
    assert ekf.kept.shape == (2,) and bool(((ekf.kept > 0) & (ekf.kept < 1)).all()), ekf.kept
    with pytest.raises(ValueError, match="robust"):
        ForwardEKF(camera, noise, truth, torch.eye(2), robust=0.0)


def test_the_image_cost_prefers_the_state_that_explains_most_of_the_image_not_the_least_squares_one():
    """The blob camera's frame with a box over part of it: the Student-t cost is least at the
    truth, though a state that moves the blob towards the box has the smaller squared residual,
    and it is the sum of the per-pixel costs; the truth explains every pixel but the box's."""
    camera, truth = BlobCamera(spread=16.0), torch.tensor([0.1, -0.1], dtype=torch.float64)
    frame = camera.render(truth)[0].clone()
    frame[:, 9:15, 9:15] = torch.tensor([1.0, 0.5, 0.0]).view(3, 1, 1)
    noise = PixelNoise(torch.zeros(768, 0, dtype=torch.float64), torch.zeros(0, dtype=torch.float64), 1e-3)
    ekf = ForwardEKF(camera, noise, truth, 0.01 * torch.eye(2), robust=4.0)
    towards = truth + torch.tensor([0.35, 0.35], dtype=torch.float64)
    states = torch.stack([truth, towards])
    cost = ekf.image_cost(frame, states)
    squared = (frame.reshape(1, -1).double() - camera.render(states).flatten(1).double()).square().sum(1)
    assert float(cost[0]) < float(cost[1]) and float(squared[1]) < float(squared[0]), (cost, squared)
    residual = frame.reshape(-1).double() - camera.render(truth)[0].reshape(-1).double()
    e = (residual.square() / ekf.variance).view(3, -1).sum(0)
    assert math.isclose(float(cost[0]), float((3.5 * torch.log1p(e / 4.0)).sum()), rel_tol=1e-9)
    assert math.isclose(float(student_t_cost(residual, ekf.variance, 4.0)), float(cost[0]), rel_tol=1e-6)
    with pytest.raises(ValueError, match="robust"):
        ForwardEKF(camera, noise, truth, 0.01 * torch.eye(2)).image_cost(frame, states)
    explained = ekf.explained_pixels(frame, states)
    assert 256 - 36 <= int(explained[0]) < 256 and int(explained[1]) < int(explained[0]), explained
    assert ekf.explained_pixels(torch.full_like(frame, 5.0), states).tolist() == [0, 0]  # nothing explains it


def test_a_robust_tracker_restarts_only_where_the_image_sides_with_the_inverse_estimate():
    """The blob camera's frames, tracked with an inverse model that reads each frame's true
    state. A robust EKF knocked so far off that its prediction misses the blob restarts from the
    inverse estimates once they leave its gate, though the background keeps its mean pixel
    weight above ROBUST_LOST: the prediction at the inverse estimate explains the frame better.
    Where the inverse model is fooled instead, the prediction at the track explains the frame
    better and the robust track goes on, while a Gaussian one restarts (and again, each
    time the image pulls it back)."""
    from perceptcore import PerceptModel, Tracker
    from perceptcore.tracker import ROBUST_LOST

    camera = BlobCamera()
    truth = torch.stack([torch.linspace(-0.3, 0.3, 16), torch.full((16,), 0.1)], 1)
    frames = (camera.render(truth).permute(0, 2, 3, 1) * 255).round().byte().numpy()
    push = torch.zeros(2)

    class Oracle:  # an inverse model that reads the state of the frame it is shown, pushed
        dof, image_size, config = 2, 16, SimpleNamespace(variance=False)

        def predict(self, images):
            return (truth[tracker.frames] + push)[None]

    noise = PixelNoise(torch.zeros(768, 0, dtype=torch.float64), torch.zeros(0, dtype=torch.float64), 1e-3)
    model = PerceptModel(
        ["x", "y"],
        16,
        [-1.4, -1.4],
        [1.4, 1.4],
        forward=camera,
        forward_config={},
        pixel_noise=noise,
        inverse=Oracle(),
        inverse_config={},
        inverse_covariance=0.02**2 * torch.eye(2),
        gamma=1e-4,
    )

    def tracked(robust, knock, fooled):
        nonlocal tracker
        tracker = Tracker(model, method="ekf", robust=robust, gate_frames=2)
        push.zero_()
        for frame in frames[:4]:
            tracker.update(frame)
        tracker.filter.restart(tracker.filter.x + torch.tensor(knock, dtype=torch.float64), tracker.filter.P)
        push.add_(torch.tensor(fooled))
        weights = []
        for frame in frames[4:]:
            tracker.update(frame)
            weights.append(float(tracker.weights.mean()) if robust else 1.0)
        return tracker.reinitialisations, min(weights[:2])

    tracker = None
    restarts, weight = tracked(30.0, [1.0, 0.0], [0.0, 0.0])
    assert restarts == [5] and weight > ROBUST_LOST, (restarts, weight)
    assert tracked(30.0, [0.0, 0.0], [0.8, 0.0])[0] == [], "the image sides with the track"
    assert tracked(None, [0.0, 0.0], [0.8, 0.0])[0][:1] == [5], "the Gaussian EKF restarts from the fooled estimate"


def test_a_coasting_robust_filter_extrapolates_each_joints_step_by_the_image_information_it_kept():
    """With coast_hidden, the transition on the stacked state (x_t, x_{t-1}) with A = diag(1 +
    kept), B = diag(-kept): a joint the image still shows keeps its velocity, one it hides keeps
    a quarter; without, every joint keeps all of it."""
    camera = BlobCamera()
    noise = PixelNoise(torch.zeros(768, 0, dtype=torch.float64), torch.zeros(0, dtype=torch.float64), 1e-3)
    ekf = ForwardEKF(camera, noise, torch.zeros(2), 0.01 * torch.eye(2), robust=30.0, gamma=1e-2, coast_hidden=True)
    ekf.predict()  # at rest, x_{t-1} moves with x_t; after a transition the update takes a step
    ekf.update(camera.render(torch.tensor([0.2, -0.1]))[0])
    assert ekf.kept is not None and float((ekf.x - ekf.x_prev).abs().min()) > 0.01, ekf.x - ekf.x_prev
    kept = torch.tensor([1.0, 0.25], dtype=torch.float64)
    ekf.kept = kept
    A, B = torch.diag(1 + kept), torch.diag(-kept)
    T = torch.cat([torch.cat([A, B], 1), torch.cat([torch.eye(2), torch.zeros(2, 2)], 1)]).double()
    joint = torch.cat([torch.cat([ekf.P, ekf.C], 1), torch.cat([ekf.C.T, ekf.P_prev], 1)])
    mean, cov = T @ torch.cat([ekf.x, ekf.x_prev]), T @ joint @ T.T
    ekf.predict()
    torch.testing.assert_close(ekf.x, mean[:2])
    torch.testing.assert_close(ekf.P, cov[:2, :2] + 1e-2 * torch.eye(2, dtype=torch.float64))
    torch.testing.assert_close(ekf.C, cov[:2, 2:])
    ekf.coast_hidden, step = False, ekf.x - ekf.x_prev
    x = ekf.x.clone()
    ekf.predict()
    torch.testing.assert_close(ekf.x, x + step)


def test_a_robust_hybrid_tracker_takes_the_inverse_estimate_after_the_image_and_little_of_a_far_one():
    """The blob camera's clean frames of a resting state, with an inverse model pushed 0.3 off on
    joint 1 from frame 3: the Gaussian hybrid follows the push by its fixed gain, the robust one
    judges the estimate against the image's posterior and takes little of it; it coasts."""
    camera, truth = BlobCamera(), torch.tensor([0.1, -0.1], dtype=torch.float64)
    frame = camera.render(truth)[0].float()
    noise = PixelNoise(torch.zeros(768, 0, dtype=torch.float64), torch.zeros(0, dtype=torch.float64), 1e-2)
    push = torch.zeros(2, dtype=torch.float64)

    class Pushed:  # reads the true state, pushed
        dof, image_size = 2, 16

        def predict(self, images):
            return (truth + push)[None]

    errors = {}
    for robust in (None, 30.0):
        hybrid = HybridTracker(Pushed(), camera, noise, 0.02**2 * torch.eye(2), gamma=1e-4, robust=robust)
        assert hybrid.coast_hidden is (robust is not None)
        push.zero_()
        for t in range(8):
            if t == 3:
                push[0] = 0.3
            if t:
                hybrid.predict()
            hybrid.update(frame)
        errors[robust] = float((hybrid.x - truth).abs().max())
    assert errors[30.0] < 0.3 * errors[None] and errors[30.0] < 0.02, errors
    fresh = ForwardEKF(camera, noise, truth, 0.01 * torch.eye(2), robust=30.0)
    with pytest.raises(ValueError, match="first image update"):
        fresh.robust_state_noise(truth, 0.01 * torch.eye(2))
