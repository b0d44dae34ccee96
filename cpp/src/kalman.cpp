#include "perceptcore/kalman.hpp"

#include <Eigen/Dense>

#include <cstring>
#include <stdexcept>
#include <vector>

#include "perceptcore/parallel.hpp"
#include "target_clones.hpp"

namespace perceptcore {
namespace {

using MatrixD = Eigen::MatrixXd;
using VectorD = Eigen::VectorXd;

// Sufficient statistics of one pass over the measurement rows.
struct Moments {
  MatrixD jtj;  // J^T J        [n, n]
  VectorD jtr;  // J^T residual [n]
  MatrixD utj;  // U^T J        [r, n]
  VectorD utr;  // U^T residual [r]

  Moments(std::int64_t n, std::int64_t r)
      : jtj(MatrixD::Zero(n, n)), jtr(VectorD::Zero(n)), utj(MatrixD::Zero(r, n)),
        utr(VectorD::Zero(r)) {}

  void add(const Moments& o) {
    jtj += o.jtj;
    jtr += o.jtr;
    utj += o.utj;
    utr += o.utr;
  }
};

// Adds rows [begin, end) of U^T [J | residual], for U's columns [t0, r), into acc_u [n + 1, r],
// as outer products one row at a time: acc_u[j][t] += U[i, t] * a_ij with a_i = [J_i,
// residual_i].
template <class T>
[[gnu::always_inline]] inline void accumulate_columns(const T* jacobian, const T* residual,
                                                      const T* U, std::int64_t n, std::int64_t r,
                                                      std::int64_t begin, std::int64_t end,
                                                      std::int64_t t0, T* acc_u) {
  for (std::int64_t i = begin; i < end; ++i) {
    const T* u = U + i * r;
    for (std::int64_t j = 0; j <= n; ++j) {
      const T a = j < n ? jacobian[i * n + j] : residual[i];
      T* acc = acc_u + j * r;
      for (std::int64_t t = t0; t < r; ++t) acc[t] += u[t] * a;
    }
  }
}

// GCC's generic 64-byte vectors, lowered to each clone's ISA.
template <class T>
struct Wide;
template <>
struct Wide<float> {
  typedef float type __attribute__((vector_size(64)));
};
template <>
struct Wide<double> {
  typedef double type __attribute__((vector_size(64)));
};

// The same for all of U's columns and a fixed n + 1 = N1: a tile of one 512-bit vector's width
// of columns at a time, whose N1 accumulators stay in registers over all the rows (summing
// straight into acc_u would store and reload every accumulator at every row). U, the largest
// input, is still read once.
template <class T, int N1>
[[gnu::always_inline]] inline void accumulate_tiles(const T* __restrict jacobian,
                                                    const T* __restrict residual,
                                                    const T* __restrict U, std::int64_t r,
                                                    std::int64_t begin, std::int64_t end,
                                                    T* __restrict acc_u) {
  constexpr int kWidth = 64 / sizeof(T);
  using Vector = typename Wide<T>::type;
  constexpr int n = N1 - 1;
  std::int64_t t0 = 0;
  for (; t0 + kWidth <= r; t0 += kWidth) {
    Vector acc[N1] = {};
    for (std::int64_t i = begin; i < end; ++i) {
      Vector u;
      std::memcpy(&u, U + i * r + t0, sizeof(u));
      for (int j = 0; j < n; ++j) acc[j] += u * jacobian[i * n + j];
      acc[n] += u * residual[i];
    }
    for (int j = 0; j < N1; ++j) {
      for (int t = 0; t < kWidth; ++t) acc_u[j * r + t0 + t] += acc[j][t];
    }
  }
  if (t0 < r) accumulate_columns(jacobian, residual, U, n, r, begin, end, t0, acc_u);
}

// Compiled per ISA: the tiles vectorise.
template <class T>
PERCEPTCORE_CLONES void accumulate_rows(const T* jacobian, const T* residual, const T* U,
                                        std::int64_t n, std::int64_t r, std::int64_t begin,
                                        std::int64_t end, T* acc_u) {
  switch (n) {
    case 1: return accumulate_tiles<T, 2>(jacobian, residual, U, r, begin, end, acc_u);
    case 2: return accumulate_tiles<T, 3>(jacobian, residual, U, r, begin, end, acc_u);
    case 3: return accumulate_tiles<T, 4>(jacobian, residual, U, r, begin, end, acc_u);
    case 4: return accumulate_tiles<T, 5>(jacobian, residual, U, r, begin, end, acc_u);
    case 5: return accumulate_tiles<T, 6>(jacobian, residual, U, r, begin, end, acc_u);
    case 6: return accumulate_tiles<T, 7>(jacobian, residual, U, r, begin, end, acc_u);
    case 7: return accumulate_tiles<T, 8>(jacobian, residual, U, r, begin, end, acc_u);
    case 8: return accumulate_tiles<T, 9>(jacobian, residual, U, r, begin, end, acc_u);
    default: return accumulate_columns(jacobian, residual, U, n, r, begin, end, 0, acc_u);
  }
}

// Rows [begin, end) in blocks: each block is summed in T (vectorised), then added to the double
// accumulators, so float32 inputs do not lose precision over m ~ 2e5 rows.
template <class T>
Moments gather_moments(const T* jacobian, const T* residual, const T* U, std::int64_t n,
                       std::int64_t r, std::int64_t begin, std::int64_t end) {
  using RowMatrix = Eigen::Matrix<T, Eigen::Dynamic, Eigen::Dynamic, Eigen::RowMajor>;
  using Vector = Eigen::Matrix<T, Eigen::Dynamic, 1>;
  constexpr std::int64_t kBlock = 256;
  Moments total(n, r);
  std::vector<T> acc_u((n + 1) * r);
  for (std::int64_t row = begin; row < end; row += kBlock) {
    const std::int64_t rows = std::min(kBlock, end - row);
    std::fill(acc_u.begin(), acc_u.end(), T(0));
    accumulate_rows<T>(jacobian, residual, U, n, r, row, row + rows, acc_u.data());
    for (std::int64_t j = 0; j < n; ++j) {
      for (std::int64_t t = 0; t < r; ++t) total.utj(t, j) += acc_u[j * r + t];
    }
    for (std::int64_t t = 0; t < r; ++t) total.utr[t] += acc_u[n * r + t];
    // J is narrow (n columns): Eigen's products do its n x n moments well.
    Eigen::Map<const RowMatrix> J(jacobian + row * n, rows, n);
    Eigen::Map<const Vector> res(residual + row, rows);
    total.jtj += (J.transpose() * J).template cast<double>();
    total.jtr += (J.transpose() * res).template cast<double>();
  }
  return total;
}

}  // namespace

template <class T>
void kalman_update_lowrank(const T* mean, const T* cov, const T* jacobian, const T* residual,
                           const T* U, const T* s, double sigma2, std::int64_t n, std::int64_t m,
                           std::int64_t r, T* mean_out, T* cov_out, int num_threads) {
  if (!(sigma2 > 0)) throw std::invalid_argument("sigma2 must be > 0");
  // Partial moments over fixed row ranges, summed in order: the result does not depend on which
  // thread took which range.
  const std::int64_t chunks = std::max(1, num_threads) * kChunksPerThread;
  std::vector<Moments> partial(static_cast<std::size_t>(chunks), Moments(n, r));
  parallel_for(chunks, num_threads, 1, [&](std::int64_t c0, std::int64_t c1) {
    for (std::int64_t c = c0; c < c1; ++c) {
      partial[c] = gather_moments(jacobian, residual, U, n, r, m * c / chunks,
                                  m * (c + 1) / chunks);
    }
  });
  Moments mom(n, r);
  for (const auto& p : partial) mom.add(p);
  if (!mom.jtj.allFinite() || !mom.jtr.allFinite() || !mom.utj.allFinite() ||
      !mom.utr.allFinite()) {
    throw std::invalid_argument("jacobian, residual or U contains non-finite values");
  }

  // R^-1 = (I - U D U^T) / sigma2 with D = s / (s + sigma2), as U has orthonormal columns.
  VectorD d(r);
  for (std::int64_t i = 0; i < r; ++i) d[i] = s[i] / (s[i] + sigma2);
  const MatrixD C = (mom.jtj - mom.utj.transpose() * d.asDiagonal() * mom.utj) / sigma2;
  const VectorD b = (mom.jtr - mom.utj.transpose() * d.asDiagonal() * mom.utr) / sigma2;

  // J^T (J P J^T + R)^-1 = (I + C P)^-1 J^T R^-1, which needs no inverse of P.
  using RowMatrixD = Eigen::Matrix<double, Eigen::Dynamic, Eigen::Dynamic, Eigen::RowMajor>;
  const RowMatrixD P = Eigen::Map<const Eigen::Matrix<T, Eigen::Dynamic, Eigen::Dynamic,
                                                      Eigen::RowMajor>>(cov, n, n)
                           .template cast<double>();
  const Eigen::PartialPivLU<MatrixD> lu(MatrixD::Identity(n, n) + C * P);
  const VectorD delta = P * lu.solve(b);
  MatrixD updated = P - P * lu.solve(C * P);
  updated = (0.5 * (updated + updated.transpose())).eval();
  if (!delta.allFinite() || !updated.allFinite()) {
    throw std::invalid_argument("the update is not finite: check cov, s and sigma2");
  }
  for (std::int64_t i = 0; i < n; ++i) {
    mean_out[i] = static_cast<T>(mean[i] + delta[i]);
    for (std::int64_t j = 0; j < n; ++j) cov_out[i * n + j] = static_cast<T>(updated(i, j));
  }
}

template void kalman_update_lowrank<float>(const float*, const float*, const float*, const float*,
                                           const float*, const float*, double, std::int64_t,
                                           std::int64_t, std::int64_t, float*, float*, int);
template void kalman_update_lowrank<double>(const double*, const double*, const double*,
                                            const double*, const double*, const double*, double,
                                            std::int64_t, std::int64_t, std::int64_t, double*,
                                            double*, int);

}  // namespace perceptcore
