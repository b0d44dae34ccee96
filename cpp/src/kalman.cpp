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

// Adds rows [begin, end) of J^T [J | residual] into acc_j [n + 1, n]: acc_j[j][k] += a_ij J_ik.
template <class T>
[[gnu::always_inline]] inline void accumulate_jacobian(const T* jacobian, const T* residual, std::int64_t n,
                                                       std::int64_t begin, std::int64_t end, T* acc_j) {
  for (std::int64_t i = begin; i < end; ++i) {
    for (std::int64_t j = 0; j <= n; ++j) {
      const T a = j < n ? jacobian[i * n + j] : residual[i];
      for (std::int64_t k = 0; k < n; ++k) acc_j[j * n + k] += a * jacobian[i * n + k];
    }
  }
}

// GCC's generic vectors of Bytes bytes, lowered to each clone's ISA. At most 32: GCC lowers a
// 64-byte vector to AVX2 through the stack, which more than doubled the update's time on an
// AVX2-only CPU, while 32 bytes are one AVX2 or AVX-512 register.
template <class T, int Bytes = 32>
struct Wide {
  typedef T type __attribute__((vector_size(Bytes)));
};

// accumulate_jacobian for a fixed n + 1 = N1, in registers: J's row in the fewest vectors of 16
// or 32 bytes that hold it, times each of a_ij. The compiler's own vectorisation of the loops
// over j and k took more time than the tiles. A row is loaded straight from J, with the next
// row's first values in the lanes past n (their products are never read), except in J's last
// rows, which are copied into zeroed lanes so as not to read past its end. That copy goes
// through the stack, where a vector load of two stores' bytes waits for both to be written (no
// store forwarding): done for every row, it took half of the update's time.
template <class T, int N1>
[[gnu::always_inline]] inline void accumulate_jacobian_fixed(const T* __restrict jacobian,
                                                             const T* __restrict residual, std::int64_t rows,
                                                             std::int64_t begin, std::int64_t end,
                                                             T* __restrict acc_j) {
  constexpr int n = N1 - 1;
  using Vector = typename Wide<T, n * sizeof(T) <= 16 ? 16 : 32>::type;
  constexpr int kLanes = sizeof(Vector) / sizeof(T), kVectors = (n + kLanes - 1) / kLanes;
  // Rows before `direct` can be read kVectors * kLanes values wide without leaving J.
  constexpr std::int64_t kPast = kVectors * kLanes - n, kLastRows = (kPast + n - 1) / n;
  const std::int64_t direct = std::max(begin, std::min(end, rows - kLastRows));
  Vector acc[N1][kVectors] = {};
  for (std::int64_t i = begin; i < end; ++i) {
    Vector row[kVectors];
    if (i < direct) {
      for (int v = 0; v < kVectors; ++v) std::memcpy(&row[v], jacobian + i * n + v * kLanes, sizeof(Vector));
    } else {
      T lanes[kVectors * kLanes] = {};
      std::memcpy(lanes, jacobian + i * n, n * sizeof(T));
      std::memcpy(row, lanes, sizeof(row));
    }
    for (int j = 0; j < N1; ++j) {
      const T a = j < n ? jacobian[i * n + j] : residual[i];
      for (int v = 0; v < kVectors; ++v) acc[j][v] += row[v] * a;
    }
  }
  for (int j = 0; j < N1; ++j) {
    T lanes[kVectors * kLanes];
    std::memcpy(lanes, acc[j], sizeof(lanes));
    for (int k = 0; k < n; ++k) acc_j[j * n + k] += lanes[k];
  }
}

// accumulate_columns for all of U's columns and a fixed n + 1 = N1: a tile of 64 bytes' width of
// columns (two vectors) at a time, whose 2 N1 accumulators stay in registers over all the rows
// (summing straight into acc_u would store and reload every accumulator at every row). U, the
// largest input, is still read once.
template <class T, int N1>
[[gnu::always_inline]] inline void accumulate_tiles(const T* __restrict jacobian,
                                                    const T* __restrict residual,
                                                    const T* __restrict U, std::int64_t r, std::int64_t rows,
                                                    std::int64_t begin, std::int64_t end,
                                                    T* __restrict acc_u, T* __restrict acc_j) {
  using Vector = typename Wide<T>::type;
  constexpr int kLanes = sizeof(Vector) / sizeof(T), kWidth = 2 * kLanes;
  constexpr int n = N1 - 1;
  std::int64_t t0 = 0;
  for (; t0 + kWidth <= r; t0 += kWidth) {
    // Two arrays of single vectors, not one of pairs, and vectors copied out only at the end:
    // otherwise GCC keeps the accumulators in memory.
    Vector low[N1] = {}, high[N1] = {};
    for (std::int64_t i = begin; i < end; ++i) {
      Vector u_low, u_high;
      std::memcpy(&u_low, U + i * r + t0, sizeof(Vector));
      std::memcpy(&u_high, U + i * r + t0 + kLanes, sizeof(Vector));
      for (int j = 0; j <= n; ++j) {
        const T a = j < n ? jacobian[i * n + j] : residual[i];
        low[j] += u_low * a;
        high[j] += u_high * a;
      }
    }
    for (int j = 0; j < N1; ++j) {
      T lanes[kWidth];
      std::memcpy(lanes, &low[j], sizeof(Vector));
      std::memcpy(lanes + kLanes, &high[j], sizeof(Vector));
      for (int t = 0; t < kWidth; ++t) acc_u[j * r + t0 + t] += lanes[t];
    }
  }
  if (t0 < r) accumulate_columns(jacobian, residual, U, n, r, begin, end, t0, acc_u);
  // J and the residual are in the cache now: J's own moments cost little more.
  accumulate_jacobian_fixed<T, N1>(jacobian, residual, rows, begin, end, acc_j);
}

// Compiled per ISA: the tiles vectorise. Adds rows [begin, end) of U^T [J | residual] into acc_u
// and of J^T [J | residual] into acc_j.
template <class T>
PERCEPTCORE_CLONES void accumulate_rows(const T* jacobian, const T* residual, const T* U,
                                        std::int64_t n, std::int64_t r, std::int64_t rows,
                                        std::int64_t begin, std::int64_t end, T* acc_u, T* acc_j) {
  switch (n) {
    case 1: return accumulate_tiles<T, 2>(jacobian, residual, U, r, rows, begin, end, acc_u, acc_j);
    case 2: return accumulate_tiles<T, 3>(jacobian, residual, U, r, rows, begin, end, acc_u, acc_j);
    case 3: return accumulate_tiles<T, 4>(jacobian, residual, U, r, rows, begin, end, acc_u, acc_j);
    case 4: return accumulate_tiles<T, 5>(jacobian, residual, U, r, rows, begin, end, acc_u, acc_j);
    case 5: return accumulate_tiles<T, 6>(jacobian, residual, U, r, rows, begin, end, acc_u, acc_j);
    case 6: return accumulate_tiles<T, 7>(jacobian, residual, U, r, rows, begin, end, acc_u, acc_j);
    case 7: return accumulate_tiles<T, 8>(jacobian, residual, U, r, rows, begin, end, acc_u, acc_j);
    case 8: return accumulate_tiles<T, 9>(jacobian, residual, U, r, rows, begin, end, acc_u, acc_j);
    default:
      accumulate_columns(jacobian, residual, U, n, r, begin, end, 0, acc_u);
      accumulate_jacobian(jacobian, residual, n, begin, end, acc_j);
  }
}

// Rows [begin, end) in blocks: each block is summed in T (vectorised), then added to the double
// accumulators, so float32 inputs do not lose precision over m ~ 2e5 rows.
template <class T>
Moments gather_moments(const T* jacobian, const T* residual, const T* U, std::int64_t n,
                       std::int64_t r, std::int64_t rows, std::int64_t begin, std::int64_t end) {
  constexpr std::int64_t kBlock = 256;
  Moments total(n, r);
  std::vector<T> acc_u((n + 1) * r), acc_j((n + 1) * n);
  for (std::int64_t row = begin; row < end; row += kBlock) {
    const std::int64_t block = std::min(kBlock, end - row);
    std::fill(acc_u.begin(), acc_u.end(), T(0));
    std::fill(acc_j.begin(), acc_j.end(), T(0));
    accumulate_rows<T>(jacobian, residual, U, n, r, rows, row, row + block, acc_u.data(), acc_j.data());
    for (std::int64_t j = 0; j <= n; ++j) {
      for (std::int64_t t = 0; t < r; ++t) (j < n ? total.utj(t, j) : total.utr[t]) += acc_u[j * r + t];
      for (std::int64_t k = 0; k < n; ++k) (j < n ? total.jtj(j, k) : total.jtr[k]) += acc_j[j * n + k];
    }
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
      partial[c] = gather_moments(jacobian, residual, U, n, r, m, m * c / chunks,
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
