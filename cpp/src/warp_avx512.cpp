// The float32 warp and its backward with AVX-512 intrinsics, for CPUs that have it (checked at
// run time). Sixteen pixels at a time: positions, weights and the 2x2 neighbourhood's base
// offset are computed in registers exactly as in warp.cpp's plan; then each channel needs 32
// scalar 64-bit loads, each fetching a pixel's two horizontally adjacent corners at once (half
// the loads of a corner-by-corner kernel such as grid_sample's). Scalar loads, not gather
// instructions: with the microcode mitigation of Gather Data Sampling ("Downfall") that cloud
// CPUs carry, a 16-pixel block's gathers took 1.5x as long as these loads (7.0 ms against
// 4.6 ms for the benchmark's forward warp, one thread).
#include "warp_avx512.hpp"

#if defined(__x86_64__) && defined(__GNUC__)
#include <immintrin.h>

#include <cstdlib>
#include <cstring>
#include <limits>

// GCC 12's own intrinsics headers trip this warning (their `__Y = __Y` placeholders).
#pragma GCC diagnostic ignored "-Wmaybe-uninitialized"

#define PERCEPTCORE_AVX512 __attribute__((target("avx512f")))

namespace perceptcore::detail {

// PERCEPTCORE_DISABLE_AVX512 (any value) forces the portable kernels, e.g. to test them here.
bool warp_avx512_available() {
  static const bool available =
      __builtin_cpu_supports("avx512f") && std::getenv("PERCEPTCORE_DISABLE_AVX512") == nullptr;
  return available;
}

namespace {

// Weights of the neighbourhood's first (p0) and second (p1) pixel along one axis, and their
// derivatives along it (before the clamp's gradient), for zeros padding: c0 = floor(s),
// t = s - c0, base = the clamped neighbourhood start, n = the axis size.
PERCEPTCORE_AVX512 inline void zeros_axis(__m512i c0, __m512 t, __m512i base, __m512i n,
                                          __m512* p0, __m512* p1, __m512* d0, __m512* d1) {
  const __m512i zero = _mm512_setzero_si512(), one = _mm512_set1_epi32(1);
  const __m512i c1 = _mm512_add_epi32(c0, one);
  const __m512 ones = _mm512_set1_ps(1.0f);
  const __mmask16 in0 = _mm512_cmpge_epi32_mask(c0, zero) & _mm512_cmplt_epi32_mask(c0, n);
  const __mmask16 in1 = _mm512_cmpge_epi32_mask(c1, zero) & _mm512_cmplt_epi32_mask(c1, n);
  const __m512 a0 = _mm512_maskz_mov_ps(in0, _mm512_sub_ps(ones, t));
  const __m512 a1 = _mm512_maskz_mov_ps(in1, t);
  const __m512 m0 = _mm512_maskz_mov_ps(in0, ones), m1 = _mm512_maskz_mov_ps(in1, ones);
  const __m512i base1 = _mm512_add_epi32(base, one);
  const __mmask16 e00 = _mm512_cmpeq_epi32_mask(c0, base), e10 = _mm512_cmpeq_epi32_mask(c1, base);
  const __mmask16 e01 = _mm512_cmpeq_epi32_mask(c0, base1), e11 = _mm512_cmpeq_epi32_mask(c1, base1);
  *p0 = _mm512_add_ps(_mm512_maskz_mov_ps(e00, a0), _mm512_maskz_mov_ps(e10, a1));
  *p1 = _mm512_add_ps(_mm512_maskz_mov_ps(e01, a0), _mm512_maskz_mov_ps(e11, a1));
  *d0 = _mm512_sub_ps(_mm512_maskz_mov_ps(e10, m1), _mm512_maskz_mov_ps(e00, m0));
  *d1 = _mm512_sub_ps(_mm512_maskz_mov_ps(e11, m1), _mm512_maskz_mov_ps(e01, m0));
}

// Everything sixteen output pixels x .. x + 15 of row y need, in registers.
struct Block {
  __mmask16 valid;  // lanes inside the row
  __mmask16 live;   // valid lanes with a finite sample position
  __m512 px0, px1, py0, py1;  // axis weights of the neighbourhood's pixels
  __m512 dx0, dx1, dy0, dy1;  // their derivatives along the sample's x and y (with clamp gradient)
  alignas(64) std::int32_t base[16];  // neighbourhood base offsets
};

PERCEPTCORE_AVX512 inline Block make_block(const float* flow_x, const float* flow_y,
                                           std::int64_t x, std::int64_t y, std::int64_t H,
                                           std::int64_t W, bool border) {
  Block k;
  const std::int64_t left = W - x;
  k.valid = left >= 16 ? __mmask16(0xFFFF) : __mmask16((1u << left) - 1);
  const __m512 ones = _mm512_set1_ps(1.0f), zero = _mm512_setzero_ps();
  const __m512 xmax = _mm512_set1_ps(static_cast<float>(W - 1));
  const __m512 ymax = _mm512_set1_ps(static_cast<float>(H - 1));
  const __m512i Wm2 = _mm512_set1_epi32(static_cast<int>(W - 2));
  const __m512i Hm2 = _mm512_set1_epi32(static_cast<int>(H - 2));
  const __m512i lane = _mm512_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15);
  __m512 sx = _mm512_add_ps(
      _mm512_cvtepi32_ps(_mm512_add_epi32(lane, _mm512_set1_epi32(static_cast<int>(x)))),
      _mm512_maskz_loadu_ps(k.valid, flow_x + x));
  __m512 sy = _mm512_add_ps(_mm512_set1_ps(static_cast<float>(y)), _mm512_maskz_loadu_ps(k.valid, flow_y + x));
  // s - s is 0 exactly for finite s (the ordered compare is false for NaN).
  k.live = _mm512_cmp_ps_mask(_mm512_sub_ps(sx, sx), zero, _CMP_EQ_OQ) &
           _mm512_cmp_ps_mask(_mm512_sub_ps(sy, sy), zero, _CMP_EQ_OQ) & k.valid;
  sx = _mm512_maskz_mov_ps(k.live, sx);
  sy = _mm512_maskz_mov_ps(k.live, sy);
  __m512i bx, by;
  if (border) {
    // As grid_sample: the clamp's gradient is zero on and beyond the edge.
    const __m512 gx = _mm512_maskz_mov_ps(_mm512_cmp_ps_mask(sx, zero, _CMP_GT_OQ) &
                                              _mm512_cmp_ps_mask(sx, xmax, _CMP_LT_OQ) & k.live, ones);
    const __m512 gy = _mm512_maskz_mov_ps(_mm512_cmp_ps_mask(sy, zero, _CMP_GT_OQ) &
                                              _mm512_cmp_ps_mask(sy, ymax, _CMP_LT_OQ) & k.live, ones);
    sx = _mm512_min_ps(_mm512_max_ps(sx, zero), xmax);
    sy = _mm512_min_ps(_mm512_max_ps(sy, zero), ymax);
    // s in [0, n - 1]: base min(floor(s), n - 2) with fraction s - base in [0, 1] also covers
    // the last column and row, with no masks.
    bx = _mm512_min_epi32(_mm512_cvttps_epi32(sx), Wm2);
    by = _mm512_min_epi32(_mm512_cvttps_epi32(sy), Hm2);
    k.px1 = _mm512_sub_ps(sx, _mm512_cvtepi32_ps(bx));
    k.py1 = _mm512_sub_ps(sy, _mm512_cvtepi32_ps(by));
    k.px0 = _mm512_sub_ps(ones, k.px1);
    k.py0 = _mm512_sub_ps(ones, k.py1);
    k.dx1 = gx;
    k.dx0 = _mm512_sub_ps(zero, gx);
    k.dy1 = gy;
    k.dy0 = _mm512_sub_ps(zero, gy);
  } else {
    // More than one pixel outside, every corner is outside; clamping keeps the int in range,
    // and truncation of s + 2 >= 0 is floor.
    const __m512 two = _mm512_set1_ps(2.0f);
    const __m512i two_i = _mm512_set1_epi32(2), zero_i = _mm512_setzero_si512();
    sx = _mm512_min_ps(_mm512_max_ps(sx, _mm512_set1_ps(-2.0f)), _mm512_add_ps(xmax, two));
    sy = _mm512_min_ps(_mm512_max_ps(sy, _mm512_set1_ps(-2.0f)), _mm512_add_ps(ymax, two));
    const __m512i x0 = _mm512_sub_epi32(_mm512_cvttps_epi32(_mm512_add_ps(sx, two)), two_i);
    const __m512i y0 = _mm512_sub_epi32(_mm512_cvttps_epi32(_mm512_add_ps(sy, two)), two_i);
    bx = _mm512_min_epi32(_mm512_max_epi32(x0, zero_i), Wm2);
    by = _mm512_min_epi32(_mm512_max_epi32(y0, zero_i), Hm2);
    zeros_axis(x0, _mm512_sub_ps(sx, _mm512_cvtepi32_ps(x0)), bx,
               _mm512_set1_epi32(static_cast<int>(W)), &k.px0, &k.px1, &k.dx0, &k.dx1);
    zeros_axis(y0, _mm512_sub_ps(sy, _mm512_cvtepi32_ps(y0)), by,
               _mm512_set1_epi32(static_cast<int>(H)), &k.py0, &k.py1, &k.dy0, &k.dy1);
    k.dx0 = _mm512_maskz_mov_ps(k.live, k.dx0);
    k.dx1 = _mm512_maskz_mov_ps(k.live, k.dx1);
    k.dy0 = _mm512_maskz_mov_ps(k.live, k.dy0);
    k.dy1 = _mm512_maskz_mov_ps(k.live, k.dy1);
  }
  // Lanes past the row's end or with a non-finite position read pixel 0.
  const __m512i base = _mm512_maskz_mov_epi32(
      k.live, _mm512_add_epi32(_mm512_mullo_epi32(by, _mm512_set1_epi32(static_cast<int>(W))), bx));
  _mm512_store_si512(k.base, base);
  return k;
}

// A block's neighbourhood values v00, v10, v01, v11 in one plane.
struct Values {
  __m512 v00, v10, v01, v11;
};

// Eight lanes' 64-bit pairs (two adjacent floats) at plane + row + b[i], as one vector.
PERCEPTCORE_AVX512 inline long long pair_at(const float* p) {
  std::uint64_t v;
  std::memcpy(&v, p, 8);
  return static_cast<long long>(v);
}

PERCEPTCORE_AVX512 inline __m512 eight_pairs(const float* plane, const std::int32_t* b,
                                             std::int64_t row) {
  const float* p = plane + row;
  return _mm512_castsi512_ps(_mm512_set_epi64(pair_at(p + b[7]), pair_at(p + b[6]),
                                              pair_at(p + b[5]), pair_at(p + b[4]),
                                              pair_at(p + b[3]), pair_at(p + b[2]),
                                              pair_at(p + b[1]), pair_at(p + b[0])));
}

// Loads a block's Values in one plane from its sixteen base offsets.
PERCEPTCORE_AVX512 inline Values load_values(const float* plane, const std::int32_t* base,
                                             std::int64_t W) {
  const __m512i even = _mm512_setr_epi32(0, 2, 4, 6, 8, 10, 12, 14, 16, 18, 20, 22, 24, 26, 28, 30);
  const __m512i odd = _mm512_setr_epi32(1, 3, 5, 7, 9, 11, 13, 15, 17, 19, 21, 23, 25, 27, 29, 31);
  const __m512 top_lo = eight_pairs(plane, base, 0), top_hi = eight_pairs(plane, base + 8, 0);
  const __m512 bot_lo = eight_pairs(plane, base, W), bot_hi = eight_pairs(plane, base + 8, W);
  return {_mm512_permutex2var_ps(top_lo, even, top_hi), _mm512_permutex2var_ps(top_lo, odd, top_hi),
          _mm512_permutex2var_ps(bot_lo, even, bot_hi), _mm512_permutex2var_ps(bot_lo, odd, bot_hi)};
}

}  // namespace

PERCEPTCORE_AVX512 void warp_forward_row_avx512(const float* image_b, const float* flow_x,
                                                const float* flow_y, float* out_row,
                                                std::int64_t y, std::int64_t C, std::int64_t H,
                                                std::int64_t W, bool border) {
  const std::int64_t plane = H * W;
  const __m512 nan = _mm512_set1_ps(std::numeric_limits<float>::quiet_NaN());
  for (std::int64_t x = 0; x < W; x += 16) {
    const Block k = make_block(flow_x, flow_y, x, y, H, W, border);
    const __mmask16 bad = static_cast<__mmask16>(~k.live & k.valid);  // non-finite: NaN
    const __m512 w00 = _mm512_mask_mov_ps(_mm512_mul_ps(k.px0, k.py0), bad, nan);
    const __m512 w10 = _mm512_mask_mov_ps(_mm512_mul_ps(k.px1, k.py0), bad, nan);
    const __m512 w01 = _mm512_mask_mov_ps(_mm512_mul_ps(k.px0, k.py1), bad, nan);
    const __m512 w11 = _mm512_mask_mov_ps(_mm512_mul_ps(k.px1, k.py1), bad, nan);
    for (std::int64_t c = 0; c < C; ++c) {
      const Values v = load_values(image_b + c * plane, k.base, W);
      __m512 out = _mm512_mul_ps(w00, v.v00);
      out = _mm512_fmadd_ps(w10, v.v10, out);
      out = _mm512_fmadd_ps(w01, v.v01, out);
      out = _mm512_fmadd_ps(w11, v.v11, out);
      _mm512_mask_storeu_ps(out_row + c * plane + x, k.valid, out);
    }
  }
}

PERCEPTCORE_AVX512 void warp_backward_row_avx512(const float* grad_row, const float* image_b,
                                                 const float* flow_x, const float* flow_y,
                                                 float* grad_image_b, float* grad_flow_x,
                                                 float* grad_flow_y, std::int64_t y,
                                                 std::int64_t C, std::int64_t H, std::int64_t W,
                                                 bool border) {
  const std::int64_t plane = H * W;
  // Each lane's contributions as (left, right) pairs, for the neighbourhood's top and bottom rows.
  alignas(64) float pairs[2][32];
  const __m512i pair_lo = _mm512_setr_epi32(0, 16, 1, 17, 2, 18, 3, 19, 4, 20, 5, 21, 6, 22, 7, 23);
  const __m512i pair_hi = _mm512_setr_epi32(8, 24, 9, 25, 10, 26, 11, 27, 12, 28, 13, 29, 14, 30, 15, 31);
  for (std::int64_t x = 0; x < W; x += 16) {
    const Block k = make_block(flow_x, flow_y, x, y, H, W, border);
    // Non-finite positions have zero weights and zero derivatives.
    const __m512 w00 = _mm512_maskz_mul_ps(k.live, k.px0, k.py0);
    const __m512 w10 = _mm512_maskz_mul_ps(k.live, k.px1, k.py0);
    const __m512 w01 = _mm512_maskz_mul_ps(k.live, k.px0, k.py1);
    const __m512 w11 = _mm512_maskz_mul_ps(k.live, k.px1, k.py1);
    const int lanes = static_cast<int>(W - x < 16 ? W - x : 16);
    __m512 sum_x = _mm512_setzero_ps(), sum_y = _mm512_setzero_ps();
    for (std::int64_t c = 0; c < C; ++c) {
      const __m512 g = _mm512_maskz_loadu_ps(k.valid, grad_row + c * plane + x);
      const Values v = load_values(image_b + c * plane, k.base, W);
      // d out / d sx = dx0 (py0 v00 + py1 v01) + dx1 (py0 v10 + py1 v11), likewise for y.
      const __m512 left = _mm512_fmadd_ps(k.py1, v.v01, _mm512_mul_ps(k.py0, v.v00));
      const __m512 right = _mm512_fmadd_ps(k.py1, v.v11, _mm512_mul_ps(k.py0, v.v10));
      const __m512 upper = _mm512_fmadd_ps(k.px1, v.v10, _mm512_mul_ps(k.px0, v.v00));
      const __m512 lower = _mm512_fmadd_ps(k.px1, v.v11, _mm512_mul_ps(k.px0, v.v01));
      sum_x = _mm512_fmadd_ps(g, _mm512_fmadd_ps(k.dx1, right, _mm512_mul_ps(k.dx0, left)), sum_x);
      sum_y = _mm512_fmadd_ps(g, _mm512_fmadd_ps(k.dy1, lower, _mm512_mul_ps(k.dy0, upper)), sum_y);
      const __m512 c00 = _mm512_mul_ps(w00, g), c10 = _mm512_mul_ps(w10, g);
      const __m512 c01 = _mm512_mul_ps(w01, g), c11 = _mm512_mul_ps(w11, g);
      _mm512_store_ps(pairs[0], _mm512_permutex2var_ps(c00, pair_lo, c10));
      _mm512_store_ps(pairs[0] + 16, _mm512_permutex2var_ps(c00, pair_hi, c10));
      _mm512_store_ps(pairs[1], _mm512_permutex2var_ps(c01, pair_lo, c11));
      _mm512_store_ps(pairs[1] + 16, _mm512_permutex2var_ps(c01, pair_hi, c11));
      // The scatter can hit one pixel from several lanes, so it is scalar and in order, two
      // adjacent floats (one 64-bit load, add, store) at a time. Neighbouring lanes' pairs often
      // overlap by one float; even lanes go before odd ones so that no add waits on a store
      // it half overlaps, which the CPU cannot forward.
      float* gi = grad_image_b + c * plane;
      for (int row = 0; row < 2; ++row) {
        float* at = gi + row * W;
        for (int parity = 0; parity < 2; ++parity) {
          for (int i = parity; i < lanes; i += 2) {
            // __m64 may alias float, so these 64-bit accesses are well defined.
            auto* p = reinterpret_cast<__m64*>(at + k.base[i]);
            const auto* add = reinterpret_cast<const __m64*>(pairs[row] + 2 * i);
            const __m128 zero = _mm_setzero_ps();
            _mm_storel_pi(p, _mm_add_ps(_mm_loadl_pi(zero, p), _mm_loadl_pi(zero, add)));
          }
        }
      }
    }
    _mm512_mask_storeu_ps(grad_flow_x + x, k.valid, sum_x);
    _mm512_mask_storeu_ps(grad_flow_y + x, k.valid, sum_y);
  }
}

}  // namespace perceptcore::detail

#else

namespace perceptcore::detail {
bool warp_avx512_available() { return false; }
void warp_forward_row_avx512(const float*, const float*, const float*, float*, std::int64_t,
                             std::int64_t, std::int64_t, std::int64_t, bool) {}
void warp_backward_row_avx512(const float*, const float*, const float*, const float*, float*,
                              float*, float*, std::int64_t, std::int64_t, std::int64_t,
                              std::int64_t, bool) {}
}  // namespace perceptcore::detail

#endif
