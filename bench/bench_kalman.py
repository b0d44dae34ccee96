"""Low-rank EKF measurement update: perceptcore.kalman_update against NumPy.

At an image-sized measurement (m = 3 x 256 x 256 = 196,608, n = 4 joints, r = 32 noise
directions, float32), ours against
  * a NumPy Woodbury update as a researcher would write it: R^-1 J and R^-1 residual through
    U (m x n temporaries), then the n x n information-form update;
  * the memory floor: one pass that reads J, U and the residual (a sum over each);
and, for scale, the dense textbook update (forming and solving the m x m innovation covariance)
at m = 3 x 32 x 32.
"""

from __future__ import annotations

import numpy as np
import torch

import perceptcore
from _harness import parser, report, row, setup


def numpy_woodbury(mean, cov, J, res, U, s, sigma2):
    d = s / (s + sigma2)
    rinv_j = (J - U @ (d[:, None] * (U.T @ J))) / sigma2
    rinv_r = (res - U @ (d * (U.T @ res))) / sigma2
    info = np.linalg.inv(cov) + J.T @ rinv_j
    cov_new = np.linalg.inv(info)
    return mean + cov_new @ (J.T @ rinv_r), cov_new


def dense_textbook(mean, cov, J, res, U, s, sigma2):
    R = (U * s) @ U.T + sigma2 * np.eye(len(res), dtype=res.dtype)
    S = J @ cov @ J.T + R
    K = np.linalg.solve(S, J @ cov).T
    return mean + K @ res, (np.eye(len(mean), dtype=res.dtype) - K @ J) @ cov


def problem(rng, m, n, r, dtype):
    J = rng.normal(size=(m, n)).astype(dtype)
    res = rng.normal(size=m).astype(dtype)
    U = np.linalg.qr(rng.normal(size=(m, r)))[0].astype(dtype)
    s = rng.uniform(0.5, 2.0, r).astype(dtype)
    A = rng.normal(size=(n, n))
    cov = (A @ A.T + np.eye(n)).astype(dtype) * 1e-2
    mean = rng.normal(size=n).astype(dtype)
    return mean, cov, J, res, U, s


def main() -> None:
    p = parser(__doc__)
    p.add_argument("--m", type=int, default=3 * 256 * 256)
    p.add_argument("--n", type=int, default=4)
    p.add_argument("--r", type=int, default=32)
    args = p.parse_args()
    threads = setup(args)
    rng = np.random.default_rng(0)
    sigma2 = 0.01
    arrays = problem(rng, args.m, args.n, args.r, np.float32)
    tensors = [torch.from_numpy(a) for a in arrays]
    ours_mean, ours_cov = perceptcore.kalman_update(*tensors, sigma2)
    ref_mean, ref_cov = numpy_woodbury(*[a.astype(np.float64) for a in arrays], sigma2)
    agreement = float(np.abs(ours_mean.numpy() - ref_mean).max())

    small = problem(rng, 3 * 32 * 32, args.n, args.r, np.float64)
    small_t = [torch.from_numpy(a) for a in small]
    mean, cov, J, res, U, s = arrays

    r = args.repeats
    rows = [
        row(
            f"m={args.m} n={args.n} r={args.r} float32",
            lambda: perceptcore.kalman_update(*tensors, sigma2),
            "NumPy Woodbury",
            lambda: numpy_woodbury(*arrays, sigma2),
            r,
        ),
        row(
            f"m={args.m} n={args.n} r={args.r} float32",
            lambda: perceptcore.kalman_update(*tensors, sigma2),
            "read J, U, residual once (sums)",
            lambda: (J.sum(), U.sum(), res.sum()),
            r,
        ),
        row(
            f"m={3 * 32 * 32} n={args.n} r={args.r} float64",
            lambda: perceptcore.kalman_update(*small_t, sigma2),
            "dense textbook (m x m solve)",
            lambda: dense_textbook(*small, sigma2),
            r,
        ),
    ]
    report(
        f"Kalman update, low-rank + isotropic noise ({threads} threads)",
        rows,
        args,
        {"max_abs_mean_diff_vs_float64_numpy": agreement},
    )
    print(f"\nmax |mean - float64 NumPy| = {agreement:.2e}")


if __name__ == "__main__":
    main()
