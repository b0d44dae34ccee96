// The extended Kalman filter's measurement update for an image-sized measurement whose noise is
// low rank plus isotropic: R = U diag(s) U^T + sigma2 I, with U [m, r] orthonormal columns.
#pragma once

#include <cstdint>

namespace perceptcore {

// Exact update  K = P J^T (J P J^T + R)^-1,  mean' = mean + K residual,  cov' = (I - K J) P,
// evaluated without any m x m matrix: one pass over J [m, n], residual [m] and U [m, r] gathers
// J^T J, J^T residual, U^T J and U^T residual; the rest is n x n algebra. Sums are kept in double.
// cov' is returned symmetric. Throws std::invalid_argument if the gathered sums are not finite.
template <class T>
void kalman_update_lowrank(const T* mean, const T* cov, const T* jacobian, const T* residual,
                           const T* U, const T* s, double sigma2, std::int64_t n, std::int64_t m,
                           std::int64_t r, T* mean_out, T* cov_out, int num_threads);

}  // namespace perceptcore
