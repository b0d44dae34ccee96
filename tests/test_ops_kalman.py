"""perceptcore.kalman_update against the dense float64 textbook EKF update."""

import numpy as np
import pytest
import torch

import perceptcore
from perceptcore import _pure_torch
from perceptcore.ops import _kalman_update_lowrank


def make_problem(m, n, r, dtype=torch.float64, seed=0):
    g = torch.Generator().manual_seed(seed)
    J = torch.randn(m, n, generator=g, dtype=torch.float64)
    residual = torch.randn(m, generator=g, dtype=torch.float64)
    U = torch.linalg.qr(torch.randn(m, max(r, 1), generator=g, dtype=torch.float64))[0][:, :r]
    s = torch.rand(r, generator=g, dtype=torch.float64) * 3
    A = torch.randn(n, n, generator=g, dtype=torch.float64)
    cov = A @ A.T + 0.1 * torch.eye(n, dtype=torch.float64)
    mean = torch.randn(n, generator=g, dtype=torch.float64)
    return [t.to(dtype).contiguous() for t in (mean, cov, J, residual, U, s)]


def reference_update(mean, cov, J, residual, U, s, sigma2):
    """K = P J^T (J P J^T + R)^-1 with R formed densely, in float64."""
    mean, cov, J, residual, U, s = (t.double() for t in (mean, cov, J, residual, U, s))
    R = U @ torch.diag(s) @ U.T + sigma2 * torch.eye(len(residual), dtype=torch.float64)
    K = torch.linalg.solve(J @ cov @ J.T + R, J @ cov).T
    return mean + K @ residual, (torch.eye(len(mean), dtype=torch.float64) - K @ J) @ cov


SIZES = [
    (1, 1, 0),
    (5, 2, 1),
    (40, 3, 0),
    (120, 4, 8),
    (300, 6, 32),
    (257, 5, 13),
    (2000, 4, 32),
    (500, 8, 40),
    (150, 9, 20),
]


@pytest.mark.parametrize(("m", "n", "r"), SIZES)
@pytest.mark.parametrize("sigma2", [0.01, 1.0])
def test_matches_dense_textbook_update(m, n, r, sigma2):
    problem = make_problem(m, n, r)
    mean, cov = perceptcore.kalman_update(*problem, sigma2)
    ref_mean, ref_cov = reference_update(*problem, sigma2)
    torch.testing.assert_close(mean, ref_mean, atol=1e-9, rtol=1e-8)
    torch.testing.assert_close(cov, ref_cov, atol=1e-9, rtol=1e-7)
    assert torch.equal(cov, cov.T)


@pytest.mark.parametrize(("n", "r"), [(4, 32), (3, 20), (9, 5), (1, 3), (6, 32), (8, 7)])
def test_float32_close_to_float64(n, r):
    # An odd row count: J's last rows take another path than the rest (see kalman.cpp).
    problem = make_problem(196_608 // 16 + 3, n, r)
    mean64, cov64 = perceptcore.kalman_update(*problem, 0.05)
    mean32, cov32 = perceptcore.kalman_update(*(t.float() for t in problem), 0.05)
    assert mean32.dtype == torch.float32 and cov32.dtype == torch.float32
    torch.testing.assert_close(mean32.double(), mean64, atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(cov32.double(), cov64, atol=1e-6, rtol=1e-4)


def test_singular_prior_covariance_is_fine():
    # The update never inverts P: a prior that is certain along one axis stays so.
    mean, cov, J, residual, U, s = make_problem(50, 3, 4)
    cov = torch.diag(torch.tensor([1.0, 0.5, 0.0], dtype=torch.float64))
    new_mean, new_cov = perceptcore.kalman_update(mean, cov, J, residual, U, s, 0.1)
    ref_mean, ref_cov = reference_update(mean, cov, J, residual, U, s, 0.1)
    torch.testing.assert_close(new_mean, ref_mean)
    torch.testing.assert_close(new_cov, ref_cov, atol=1e-12, rtol=1e-9)
    assert new_mean[2] == mean[2]


def test_pure_torch_path_matches_cpp():
    for m, n, r in SIZES:
        problem = make_problem(m, n, r, seed=1)
        for a, b in zip(perceptcore.kalman_update(*problem, 0.3), _pure_torch.kalman_update_lowrank(*problem, 0.3)):
            torch.testing.assert_close(a, b, atol=1e-10, rtol=1e-9)


def test_opcheck():
    for m, n, r in SIZES[1:4]:
        torch.library.opcheck(_kalman_update_lowrank, (*make_problem(m, n, r), 0.5))


def _bad(**changes):
    args = dict(zip(["mean", "cov", "jacobian", "residual", "U", "s"], make_problem(20, 3, 2)), sigma2=0.5)
    args.update(changes)
    return args


@pytest.mark.parametrize(
    ("args", "error", "match"),
    [
        (
            _bad(mean=torch.zeros(3, 1, dtype=torch.float64)),
            ValueError,
            r"mean must have shape \[\*\], got shape \[3, 1\]",
        ),
        (_bad(cov=torch.eye(4, dtype=torch.float64)), ValueError, r"cov must have shape \[3, 3\], got shape \[4, 4\]"),
        (
            _bad(jacobian=torch.zeros(20, 4, dtype=torch.float64)),
            ValueError,
            r"jacobian must have shape \[\*, 3\], got shape \[20, 4\]",
        ),
        (
            _bad(residual=torch.zeros(19, dtype=torch.float64)),
            ValueError,
            r"residual must have shape \[20\], got shape \[19\]",
        ),
        (
            _bad(U=torch.zeros(21, 2, dtype=torch.float64)),
            ValueError,
            r"U must have shape \[20, \*\], got shape \[21, 2\]",
        ),
        (_bad(s=torch.ones(3, dtype=torch.float64)), ValueError, r"s must have shape \[2\], got shape \[3\]"),
        (_bad(s=-torch.ones(2, dtype=torch.float64)), ValueError, r"s must be >= 0"),
        (_bad(sigma2=0.0), ValueError, r"sigma2 must be finite and > 0, got 0.0"),
        (_bad(sigma2=-1.0), ValueError, r"sigma2 must be finite and > 0"),
        (_bad(sigma2=float("nan")), ValueError, r"sigma2 must be finite and > 0"),
        (_bad(sigma2="1"), TypeError, r"sigma2 must be a number"),
        (_bad(cov=torch.eye(3)), TypeError, r"cov has dtype torch.float32 but mean has torch.float64"),
        (_bad(mean=torch.tensor([0.0, float("nan"), 0.0], dtype=torch.float64)), ValueError, r"mean contains NaN"),
        (_bad(cov=torch.full((3, 3), float("inf"), dtype=torch.float64)), ValueError, r"cov contains NaN"),
        (
            _bad(jacobian=torch.full((20, 3), float("nan"), dtype=torch.float64)),
            ValueError,
            r"jacobian, residual or U contains non-finite values",
        ),
        (_bad(residual=np.zeros(20)), TypeError, r"residual must be a torch.Tensor"),
    ],
)
def test_bad_input(args, error, match):
    with pytest.raises(error, match=match):
        perceptcore.kalman_update(**args)
