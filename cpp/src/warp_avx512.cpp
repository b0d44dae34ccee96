// The float32 warp, its backward and its forward-mode derivative along flow tangents with AVX-512
// intrinsics, for CPUs that have it (checked at run time; warp_avx2.cpp has the AVX2 set). The
// image is first copied, a row at a time as the kernel's reads reach it, into a per-thread buffer
// laid out [H, W, 4]: a pixel's four channels side by side (channels past C are zero, more than
// four channels take several such groups). One row of a sample's neighbourhood, its left and
// right corner in all channels, is then one 32-byte load, and two lanes' rows fill a vector. With
// planar images, the previous kernel needed a 64-bit load per corner pair, lane and channel, and
// the shuffles that put sixteen lanes' loads into vectors. Gather instructions are no way out:
// with the microcode mitigation of Gather Data Sampling ("Downfall") that cloud CPUs carry, they
// were slower still. Positions, weights and base offsets are computed sixteen pixels at a time in
// registers, as in warp.cpp's plan, for a whole output row before any sample is read (plan_row);
// results go back to planes by in-register transposes.
#include "warp_simd.hpp"

#if defined(__x86_64__) && defined(__GNUC__)
#include <immintrin.h>

#include <algorithm>
#include <limits>
#include <utility>
#include <vector>

#include "warp_interleaved.hpp"

// GCC 12's own intrinsics headers trip these warnings (their `__Y = __Y` placeholders).
#pragma GCC diagnostic ignored "-Wmaybe-uninitialized"
#pragma GCC diagnostic ignored "-Wuninitialized"

#define PERCEPTCORE_AVX512 __attribute__((target("avx512f,fma")))

namespace perceptcore::detail {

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

// floor(s) for s >= -2: truncation of s + 2, less one where s + 2 rounded up to an integer.
PERCEPTCORE_AVX512 inline __m512i floor_from_minus_two(__m512 s, __m512 two, __m512i two_i) {
  const __m512i f = _mm512_sub_epi32(_mm512_cvttps_epi32(_mm512_add_ps(s, two)), two_i);
  const __mmask16 above = _mm512_cmp_ps_mask(_mm512_cvtepi32_ps(f), s, _CMP_GT_OQ);
  return _mm512_mask_sub_epi32(f, above, f, _mm512_set1_epi32(1));
}

// Everything sixteen output pixels x .. x + 15 of row y need, in registers.
struct Block {
  __mmask16 valid;  // lanes inside the row
  __mmask16 live;   // valid lanes with a finite sample position
  __m512 px0, px1, py0, py1;  // axis weights of the neighbourhood's pixels
  __m512 dx0, dx1, dy0, dy1;  // their derivatives along the sample's x and y (with clamp gradient)
  __m512i rows;  // the neighbourhoods' top rows
  __m512i base;  // neighbourhood base offsets, in pixels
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
    // More than one pixel outside, every corner is outside; clamping keeps the int in range.
    const __m512 two = _mm512_set1_ps(2.0f);
    const __m512i two_i = _mm512_set1_epi32(2), zero_i = _mm512_setzero_si512();
    sx = _mm512_min_ps(_mm512_max_ps(sx, _mm512_set1_ps(-2.0f)), _mm512_add_ps(xmax, two));
    sy = _mm512_min_ps(_mm512_max_ps(sy, _mm512_set1_ps(-2.0f)), _mm512_add_ps(ymax, two));
    const __m512i x0 = floor_from_minus_two(sx, two, two_i);
    const __m512i y0 = floor_from_minus_two(sy, two, two_i);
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
  // Lanes past the row's end or with a non-finite position read the start of their own row,
  // which keeps the rows the block touches together.
  bx = _mm512_maskz_mov_epi32(k.live, bx);
  by = _mm512_mask_mov_epi32(Hm2, k.live, by);
  by = _mm512_mask_min_epi32(by, static_cast<__mmask16>(~k.live), by,
                             _mm512_set1_epi32(static_cast<int>(y)));
  k.rows = by;
  k.base = _mm512_add_epi32(_mm512_mullo_epi32(by, _mm512_set1_epi32(static_cast<int>(W))), bx);
  return k;
}

// Four channel vectors of sixteen pixels <-> four vectors of four pixels' four channels each.
PERCEPTCORE_AVX512 inline void interleave(const __m512 (&c)[4], __m512 (&p)[4]) {
  const __m512i lo = _mm512_setr_epi32(0, 16, 1, 17, 2, 18, 3, 19, 4, 20, 5, 21, 6, 22, 7, 23);
  const __m512i hi = _mm512_setr_epi32(8, 24, 9, 25, 10, 26, 11, 27, 12, 28, 13, 29, 14, 30, 15, 31);
  const __m512i first = _mm512_setr_epi32(0, 1, 16, 17, 2, 3, 18, 19, 4, 5, 20, 21, 6, 7, 22, 23);
  const __m512i second = _mm512_setr_epi32(8, 9, 24, 25, 10, 11, 26, 27, 12, 13, 28, 29, 14, 15, 30, 31);
  const __m512 c01_lo = _mm512_permutex2var_ps(c[0], lo, c[1]), c01_hi = _mm512_permutex2var_ps(c[0], hi, c[1]);
  const __m512 c23_lo = _mm512_permutex2var_ps(c[2], lo, c[3]), c23_hi = _mm512_permutex2var_ps(c[2], hi, c[3]);
  p[0] = _mm512_permutex2var_ps(c01_lo, first, c23_lo);
  p[1] = _mm512_permutex2var_ps(c01_lo, second, c23_lo);
  p[2] = _mm512_permutex2var_ps(c01_hi, first, c23_hi);
  p[3] = _mm512_permutex2var_ps(c01_hi, second, c23_hi);
}

PERCEPTCORE_AVX512 inline void deinterleave(const __m512 (&p)[4], __m512 (&c)[4]) {
  const __m512i pair01 = _mm512_setr_epi32(0, 1, 4, 5, 8, 9, 12, 13, 16, 17, 20, 21, 24, 25, 28, 29);
  const __m512i pair23 = _mm512_setr_epi32(2, 3, 6, 7, 10, 11, 14, 15, 18, 19, 22, 23, 26, 27, 30, 31);
  const __m512i even = _mm512_setr_epi32(0, 2, 4, 6, 8, 10, 12, 14, 16, 18, 20, 22, 24, 26, 28, 30);
  const __m512i odd = _mm512_setr_epi32(1, 3, 5, 7, 9, 11, 13, 15, 17, 19, 21, 23, 25, 27, 29, 31);
  const __m512 c01_lo = _mm512_permutex2var_ps(p[0], pair01, p[1]), c01_hi = _mm512_permutex2var_ps(p[2], pair01, p[3]);
  const __m512 c23_lo = _mm512_permutex2var_ps(p[0], pair23, p[1]), c23_hi = _mm512_permutex2var_ps(p[2], pair23, p[3]);
  c[0] = _mm512_permutex2var_ps(c01_lo, even, c01_hi);
  c[1] = _mm512_permutex2var_ps(c01_lo, odd, c01_hi);
  c[2] = _mm512_permutex2var_ps(c23_lo, even, c23_hi);
  c[3] = _mm512_permutex2var_ps(c23_lo, odd, c23_hi);
}

// Mask of the floats of pixel vector j (pixels 4j .. 4j + 3) among the first `pixels` pixels.
inline __mmask16 pixel_vector_mask(std::int64_t pixels, int j) {
  const std::int64_t n = std::clamp<std::int64_t>(pixels - 4 * j, 0, 4);
  return static_cast<__mmask16>((1u << (4 * n)) - 1);
}

// Interleaved's fill: rows [begin, end) of every group, sixteen pixels at a time.
struct Fill {
  PERCEPTCORE_AVX512 static void rows(const float* image, std::int64_t C, std::int64_t H, std::int64_t W,
                                      float* data, std::int64_t begin, std::int64_t end) {
    const std::int64_t plane = H * W;
    for (std::int64_t g = 0; g < (C + 3) / 4; ++g) {
      for (std::int64_t r = begin; r < end; ++r) {
        float* to = data + (g * plane + r * W) * 4;
        for (std::int64_t x = 0; x < W; x += 16) {
          const std::int64_t pixels = std::min<std::int64_t>(W - x, 16);
          const __mmask16 valid = static_cast<__mmask16>((1u << pixels) - 1);
          __m512 c[4], p[4];
          for (int i = 0; i < 4; ++i) {
            const std::int64_t ch = 4 * g + i;
            c[i] = ch < C ? _mm512_maskz_loadu_ps(valid, image + ch * plane + r * W + x) : _mm512_setzero_ps();
          }
          interleave(c, p);
          for (int j = 0; j < 4; ++j) {
            _mm512_mask_storeu_ps(to + 4 * x + 16 * j, pixel_vector_mask(pixels, j), p[j]);
          }
        }
      }
    }
  }
};

using Source = Interleaved<Fill>;

// Stores channel vectors c of group g, those below C, at x in the planes starting at row.
PERCEPTCORE_AVX512 inline void store_channels(const __m512 (&c)[4], std::int64_t g, std::int64_t C,
                                              std::int64_t plane, float* row, __mmask16 valid) {
  for (int i = 0; i < 4 && 4 * g + i < C; ++i) _mm512_mask_storeu_ps(row + (4 * g + i) * plane, valid, c[i]);
}

// Two lanes' neighbourhoods, one row of them (left and right corner, four channels each) from a
// lane's base pixel at a and the other's at b: a load of 32 bytes each.
PERCEPTCORE_AVX512 inline __m512 two_lanes(const float* a, const float* b) {
  const __m512d low = _mm512_castpd256_pd512(_mm256_castps_pd(_mm256_loadu_ps(a)));
  return _mm512_castpd_ps(_mm512_insertf64x4(low, _mm256_castps_pd(_mm256_loadu_ps(b)), 1));
}

// One kind of a block's corner vectors (weights or derivatives: a plan's w, ax or ay) in registers.
struct Corners {
  __m512 v[4];
  PERCEPTCORE_AVX512 explicit Corners(const float (&corners)[4][16]) {
    for (int c = 0; c < 4; ++c) v[c] = _mm512_load_ps(corners[c]);
  }
};

// Sum over the four corners of weight[corner] times the corner's values, for lanes i and i + 1,
// with top and bottom from two_lanes; the left and right corners' shares are still apart (fold).
PERCEPTCORE_AVX512 inline __m512 combine_two_lanes(__m512 top, __m512 bottom, const Corners& weight, int i) {
  // Lane i's left weight four times, its right weight four times, then lane i + 1's.
  const __m512i pattern = _mm512_setr_epi32(0, 0, 0, 0, 16, 16, 16, 16, 1, 1, 1, 1, 17, 17, 17, 17);
  const __m512i at = _mm512_add_epi32(_mm512_set1_epi32(i), pattern);
  return _mm512_fmadd_ps(_mm512_permutex2var_ps(weight.v[0], at, weight.v[1]), top,
                         _mm512_mul_ps(_mm512_permutex2var_ps(weight.v[2], at, weight.v[3]), bottom));
}

// Four lanes' combine_two_lanes results (lanes i, i + 1 and i + 2, i + 3) folded into the layout
// of interleave: a vector of four pixels' four channels.
PERCEPTCORE_AVX512 inline __m512 fold(__m512 first, __m512 second) {
  return _mm512_add_ps(_mm512_shuffle_f32x4(first, second, 0x88), _mm512_shuffle_f32x4(first, second, 0xDD));
}

// Lanes i and i + 1's neighbourhood rows: top (the base row) and bottom.
struct TwoLanes {
  __m512 top, bottom;
  PERCEPTCORE_AVX512 TwoLanes(const float* values, const std::int32_t* base, int i, std::int64_t W) {
    const float* a = values + 4 * std::int64_t{base[i]};
    const float* b = values + 4 * std::int64_t{base[i + 1]};
    top = two_lanes(a, b);
    bottom = two_lanes(a + 4 * W, b + 4 * W);
  }
};

// A block's sixteen samples, the sum over corners of weight times value, in interleave's layout:
// p[j] holds lanes 4j .. 4j + 3, four channels each.
PERCEPTCORE_AVX512 inline void sample_block(const float* values, const std::int32_t* base, const Corners& weight,
                                            std::int64_t W, __m512 (&p)[4]) {
  for (int j = 0; j < 4; ++j) {
    const TwoLanes first(values, base, 4 * j, W), second(values, base, 4 * j + 2, W);
    p[j] = fold(combine_two_lanes(first.top, first.bottom, weight, 4 * j),
                combine_two_lanes(second.top, second.bottom, weight, 4 * j + 2));
  }
}

// The samples' derivatives along x (from ax) and y (from ay), from one set of loads.
PERCEPTCORE_AVX512 inline void sample_block_derivatives(const float* values, const std::int32_t* base,
                                                        const Corners& ax, const Corners& ay, std::int64_t W,
                                                        __m512 (&qx)[4], __m512 (&qy)[4]) {
  for (int j = 0; j < 4; ++j) {
    const TwoLanes first(values, base, 4 * j, W), second(values, base, 4 * j + 2, W);
    qx[j] = fold(combine_two_lanes(first.top, first.bottom, ax, 4 * j),
                 combine_two_lanes(second.top, second.bottom, ax, 4 * j + 2));
    qy[j] = fold(combine_two_lanes(first.top, first.bottom, ay, 4 * j),
                 combine_two_lanes(second.top, second.bottom, ay, 4 * j + 2));
  }
}

// Pass one over an output row: what each block of sixteen pixels needs, computed in registers and
// kept for pass two, which samples. Apart, each pass has short dependency chains and the CPU
// overlaps many blocks; per block, the chain from flow to output was as long as the block's work.
struct alignas(64) BlockPlan {
  std::int32_t base[16];
  float w[4][16];           // corner weights; NaN (forward) or 0 (backward) for non-finite samples
  float ax[4][16], ay[4][16];  // backward: d sample / d sx and d sy per unit of each corner's value
  __mmask16 valid;
};

// Plans row y into plans[0 .. ceil(W / 16)); returns the first image row the samples touch and
// one past the last.
template <bool kBackward>
PERCEPTCORE_AVX512 std::pair<std::int64_t, std::int64_t> plan_row(const float* flow_b, std::int64_t y,
                                                                   std::int64_t H, std::int64_t W, bool border,
                                                                   BlockPlan* plans) {
  const std::int64_t plane = H * W;
  const __m512 nan = _mm512_set1_ps(std::numeric_limits<float>::quiet_NaN());
  __m512i low = _mm512_set1_epi32(static_cast<int>(H)), high = _mm512_setzero_si512();
  for (std::int64_t x = 0; x < W; x += 16) {
    const Block k = make_block(flow_b + y * W, flow_b + plane + y * W, x, y, H, W, border);
    low = _mm512_min_epi32(low, k.rows);
    high = _mm512_max_epi32(high, k.rows);
    BlockPlan& plan = plans[x / 16];
    plan.valid = k.valid;
    _mm512_store_si512(plan.base, k.base);
    const __m512 w[4] = {_mm512_mul_ps(k.px0, k.py0), _mm512_mul_ps(k.px1, k.py0), _mm512_mul_ps(k.px0, k.py1),
                         _mm512_mul_ps(k.px1, k.py1)};
    if (kBackward) {
      for (int corner = 0; corner < 4; ++corner) _mm512_store_ps(plan.w[corner], _mm512_maskz_mov_ps(k.live, w[corner]));
      _mm512_store_ps(plan.ax[0], _mm512_mul_ps(k.dx0, k.py0));
      _mm512_store_ps(plan.ax[1], _mm512_mul_ps(k.dx1, k.py0));
      _mm512_store_ps(plan.ax[2], _mm512_mul_ps(k.dx0, k.py1));
      _mm512_store_ps(plan.ax[3], _mm512_mul_ps(k.dx1, k.py1));
      _mm512_store_ps(plan.ay[0], _mm512_mul_ps(k.px0, k.dy0));
      _mm512_store_ps(plan.ay[1], _mm512_mul_ps(k.px1, k.dy0));
      _mm512_store_ps(plan.ay[2], _mm512_mul_ps(k.px0, k.dy1));
      _mm512_store_ps(plan.ay[3], _mm512_mul_ps(k.px1, k.dy1));
    } else {
      const __mmask16 bad = static_cast<__mmask16>(~k.live & k.valid);
      for (int corner = 0; corner < 4; ++corner) _mm512_store_ps(plan.w[corner], _mm512_mask_mov_ps(w[corner], bad, nan));
    }
  }
  return {_mm512_reduce_min_epi32(low), _mm512_reduce_max_epi32(high) + 2};
}

std::vector<BlockPlan>& row_plans(std::int64_t W) {
  thread_local std::vector<BlockPlan> plans;
  plans.resize(static_cast<std::size_t>((W + 15) / 16));
  return plans;
}

// For output rows [y_begin, y_end): plans each row, makes the rows its samples touch available in
// source, then calls block(plan, x, y) for each block of sixteen pixels.
template <bool kBackward, class Block>
PERCEPTCORE_AVX512 inline void for_each_planned_block(Source& source, const float* flow_b, std::int64_t y_begin,
                                                      std::int64_t y_end, std::int64_t H, std::int64_t W,
                                                      bool border, Block&& block) {
  std::vector<BlockPlan>& plans = row_plans(W);
  for (std::int64_t y = y_begin; y < y_end; ++y) {
    const auto [first, last] = plan_row<kBackward>(flow_b, y, H, W, border, plans.data());
    source.cover(first, last);
    for (std::int64_t x = 0; x < W; x += 16) block(plans[static_cast<std::size_t>(x / 16)], x, y);
  }
}

PERCEPTCORE_AVX512 void forward_rows(const float* image_b, const float* flow_b, float* out_b, std::int64_t y_begin,
                                     std::int64_t y_end, std::int64_t C, std::int64_t H, std::int64_t W, bool border) {
  const std::int64_t plane = H * W;
  const Scratch copy(0, interleaved_floats(C, H, W));
  Source source(image_b, C, H, W, copy.data());
  for_each_planned_block<false>(
      source, flow_b, y_begin, y_end, H, W, border,
      [&](const BlockPlan& plan, std::int64_t x, std::int64_t y) PERCEPTCORE_AVX512 {
        const Corners w(plan.w);
        for (std::int64_t g = 0; g < source.groups(); ++g) {
          __m512 p[4], c[4];
          sample_block(source.group(g), plan.base, w, W, p);
          deinterleave(p, c);
          store_channels(c, g, C, plane, out_b + y * W + x, plan.valid);
        }
      });
}

PERCEPTCORE_AVX512 void backward_item(const float* grad_b, const float* image_b, const float* flow_b,
                                      float* grad_image_b, float* grad_flow_b, std::int64_t C, std::int64_t H,
                                      std::int64_t W, bool border) {
  const std::int64_t plane = H * W;
  const std::size_t floats = interleaved_floats(C, H, W);
  const Scratch copy(0, floats), gradient(1, floats);
  Source source(image_b, C, H, W, copy.data());
  // grad_image accumulates interleaved too, so that each corner's update is one 16-byte add.
  float* accumulated = gradient.data();
  std::fill(accumulated, accumulated + floats, 0.0f);
  alignas(64) float grad_pixels[64];  // the block's grad_out, interleaved, for the scatter
  for_each_planned_block<true>(
      source, flow_b, 0, H, H, W, border,
      [&](const BlockPlan& plan, std::int64_t x, std::int64_t y) PERCEPTCORE_AVX512 {
        const Corners ax(plan.ax), ay(plan.ay);
        __m512 sum_x = _mm512_setzero_ps(), sum_y = _mm512_setzero_ps();
        for (std::int64_t g = 0; g < source.groups(); ++g) {
          const float* values = source.group(g);
          float* grads = accumulated + g * plane * 4;
          __m512 c[4], p[4];
          for (int i = 0; i < 4; ++i) {
            const std::int64_t ch = 4 * g + i;
            c[i] = ch < C ? _mm512_maskz_loadu_ps(plan.valid, grad_b + ch * plane + y * W + x) : _mm512_setzero_ps();
          }
          interleave(c, p);
          for (int j = 0; j < 4; ++j) _mm512_store_ps(grad_pixels + 16 * j, p[j]);
          // d out / d sx and d sy, channel by channel, for four lanes at a time.
          __m512 qx[4], qy[4];
          sample_block_derivatives(values, plan.base, ax, ay, W, qx, qy);
          for (int j = 0; j < 4; ++j) {
            qx[j] = _mm512_mul_ps(qx[j], p[j]);
            qy[j] = _mm512_mul_ps(qy[j], p[j]);
          }
          deinterleave(qx, c);
          sum_x = _mm512_add_ps(sum_x, _mm512_add_ps(_mm512_add_ps(c[0], c[1]), _mm512_add_ps(c[2], c[3])));
          deinterleave(qy, c);
          sum_y = _mm512_add_ps(sum_y, _mm512_add_ps(_mm512_add_ps(c[0], c[1]), _mm512_add_ps(c[2], c[3])));
          // The scatter can hit one pixel from several lanes, so it is in order. Neighbouring
          // lanes often share a corner pixel; even lanes go before odd ones so that an add does
          // not wait on the store just before it.
          for (int parity = 0; parity < 2; ++parity) {
            for (int i = parity; i < 16; i += 2) {
              const __m128 g4 = _mm_load_ps(grad_pixels + 4 * i);
              float* q = grads + 4 * std::int64_t{plan.base[i]};
              _mm_storeu_ps(q, _mm_fmadd_ps(_mm_broadcast_ss(&plan.w[0][i]), g4, _mm_loadu_ps(q)));
              _mm_storeu_ps(q + 4, _mm_fmadd_ps(_mm_broadcast_ss(&plan.w[1][i]), g4, _mm_loadu_ps(q + 4)));
              _mm_storeu_ps(q + 4 * W, _mm_fmadd_ps(_mm_broadcast_ss(&plan.w[2][i]), g4, _mm_loadu_ps(q + 4 * W)));
              _mm_storeu_ps(q + 4 * W + 4,
                            _mm_fmadd_ps(_mm_broadcast_ss(&plan.w[3][i]), g4, _mm_loadu_ps(q + 4 * W + 4)));
            }
          }
        }
        _mm512_mask_storeu_ps(grad_flow_b + y * W + x, plan.valid, sum_x);
        _mm512_mask_storeu_ps(grad_flow_b + plane + y * W + x, plan.valid, sum_y);
      });
  // Back to planes.
  for (std::int64_t g = 0; g < (C + 3) / 4; ++g) {
    const float* from = accumulated + g * plane * 4;
    for (std::int64_t at = 0; at < plane; at += 16) {
      const std::int64_t pixels = std::min<std::int64_t>(plane - at, 16);
      __m512 p[4], c[4];
      for (int j = 0; j < 4; ++j) p[j] = _mm512_maskz_loadu_ps(pixel_vector_mask(pixels, j), from + 4 * at + 16 * j);
      deinterleave(p, c);
      store_channels(c, g, C, plane, grad_image_b + at, static_cast<__mmask16>((1u << pixels) - 1));
    }
  }
}

PERCEPTCORE_AVX512 void flow_jvp_rows(const float* image_b, const float* flow_b, const float* flow_tangent_b,
                                      std::int64_t flow_stride, float* out_b, std::int64_t out_stride, std::int64_t V,
                                      std::int64_t y_begin, std::int64_t y_end, std::int64_t C, std::int64_t H,
                                      std::int64_t W, bool border) {
  const std::int64_t plane = H * W;
  const Scratch copy(0, interleaved_floats(C, H, W));
  Source source(image_b, C, H, W, copy.data());
  for_each_planned_block<true>(
      source, flow_b, y_begin, y_end, H, W, border,
      [&](const BlockPlan& plan, std::int64_t x, std::int64_t y) PERCEPTCORE_AVX512 {
        const Corners ax(plan.ax), ay(plan.ay);
        for (std::int64_t g = 0; g < source.groups(); ++g) {
          // d out / d sx and d sy per channel, sixteen lanes a vector.
          __m512 qx[4], qy[4], dx[4], dy[4];
          sample_block_derivatives(source.group(g), plan.base, ax, ay, W, qx, qy);
          deinterleave(qx, dx);
          deinterleave(qy, dy);
          for (std::int64_t v = 0; v < V; ++v) {
            const float* tangent = flow_tangent_b + v * flow_stride + y * W + x;
            const __m512 tx = _mm512_maskz_loadu_ps(plan.valid, tangent);
            const __m512 ty = _mm512_maskz_loadu_ps(plan.valid, tangent + plane);
            __m512 c[4];
            for (int i = 0; i < 4; ++i) c[i] = _mm512_fmadd_ps(dx[i], tx, _mm512_mul_ps(dy[i], ty));
            store_channels(c, g, C, plane, out_b + v * out_stride + y * W + x, plan.valid);
          }
        }
      });
}

}  // namespace

const SimdWarp* avx512_warp() {
  static const SimdWarp kernels{"avx512", forward_rows, backward_item, flow_jvp_rows};
  static const bool runs = __builtin_cpu_supports("avx512f") && __builtin_cpu_supports("fma");
  return runs ? &kernels : nullptr;
}

}  // namespace perceptcore::detail

#else

namespace perceptcore::detail {
const SimdWarp* avx512_warp() { return nullptr; }
}  // namespace perceptcore::detail

#endif
