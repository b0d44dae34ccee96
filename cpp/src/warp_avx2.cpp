// The float32 warp, its backward and its forward-mode derivative along flow tangents with AVX2 and
// FMA intrinsics, for CPUs without AVX-512 (checked at run time). As in warp_avx512.cpp, samples
// are read from a copy of the image with a pixel's four channels side by side ([groups, H, W, 4],
// made a row at a time as the samples reach it): a corner is then one 16-byte load in all
// channels and its weights broadcasts, where the planar layout needs a load per corner and
// channel. Vectors of samples are 128 bits, one pixel's channels: a 256-bit vector of two
// pixels' corners would need shuffles to place two pixels' weights, and on CPUs whose AVX2 units
// are 128 bits wide (AMD Zen 1) it is two operations anyway. A row is planned first, eight pixels
// at a time in 256-bit registers (GCC does not vectorise warp.cpp's portable plan for AVX2);
// four pixels' results go back to planes by a 4x4 transpose.
#include "warp_simd.hpp"

#if defined(__x86_64__) && defined(__GNUC__)
#include <immintrin.h>

#include <algorithm>
#include <limits>
#include <type_traits>
#include <utility>
#include <vector>

#include "warp_interleaved.hpp"

#define PERCEPTCORE_AVX2 __attribute__((target("avx2,fma")))

namespace perceptcore::detail {
namespace {

// Lanes 0 .. n - 1 (n from 1 to 4) as a mask for the masked loads and stores of row tails
// (slow on Zen 1, so only where n < 4). No memcpy through the stack: GCC then keeps whole
// blocks' vectors in memory.
PERCEPTCORE_AVX2 inline __m128i first_lanes(std::int64_t n) {
  return _mm_cmpgt_epi32(_mm_set1_epi32(static_cast<int>(n)), _mm_setr_epi32(0, 1, 2, 3));
}

// The first n floats at p, zero beyond.
PERCEPTCORE_AVX2 inline __m128 load_partial(const float* p, std::int64_t n) {
  return n == 4 ? _mm_loadu_ps(p) : _mm_maskload_ps(p, first_lanes(n));
}

PERCEPTCORE_AVX2 inline void store_partial(float* p, __m128 v, std::int64_t n) {
  if (n == 4) {
    _mm_storeu_ps(p, v);
  } else {
    _mm_maskstore_ps(p, first_lanes(n), v);
  }
}

PERCEPTCORE_AVX2 inline void transpose(__m128 (&v)[4]) { _MM_TRANSPOSE4_PS(v[0], v[1], v[2], v[3]); }

// Stores channel vectors c (four pixels each) of group g, those below C, at the first n pixels
// from row in each plane.
PERCEPTCORE_AVX2 inline void store_channels(const __m128 (&c)[4], std::int64_t g, std::int64_t C,
                                            std::int64_t plane, float* row, std::int64_t n) {
  for (int i = 0; i < 4 && 4 * g + i < C; ++i) store_partial(row + (4 * g + i) * plane, c[i], n);
}

// Four pixels' channels of group g of a [C, H, W] tensor, from pixel `at` of each plane (the first
// n pixels; zero beyond, and in channels past C): v[j] holds pixel j's four channels.
PERCEPTCORE_AVX2 inline void load_pixels(const float* tensor, std::int64_t g, std::int64_t C, std::int64_t plane,
                                         std::int64_t at, std::int64_t n, __m128 (&v)[4]) {
  for (int i = 0; i < 4; ++i) {
    const std::int64_t ch = 4 * g + i;
    v[i] = ch < C ? load_partial(tensor + ch * plane + at, n) : _mm_setzero_ps();
  }
  transpose(v);
}

// Interleaved's fill: rows [begin, end) of every group, eight pixels at a time in 256-bit
// registers and the row's last few four at a time.
struct Fill {
  PERCEPTCORE_AVX2 static void rows(const float* image, std::int64_t C, std::int64_t H, std::int64_t W,
                                    float* data, std::int64_t begin, std::int64_t end) {
    const std::int64_t plane = H * W;
    for (std::int64_t g = 0; g < (C + 3) / 4; ++g) {
      const std::int64_t channels = std::min<std::int64_t>(C - 4 * g, 4);
      for (std::int64_t r = begin; r < end; ++r) {
        float* to = data + (g * plane + r * W) * 4;
        const float* from = image + 4 * g * plane + r * W;
        std::int64_t x = 0;
        for (; x + 8 <= W; x += 8) {
          __m256 c[4];
          // Two rows ahead too: the image comes from memory, and the hardware's prefetch alone
          // trails the fill's short runs of rows.
          for (int i = 0; i < 4; ++i) {
            c[i] = i < channels ? _mm256_loadu_ps(from + i * plane + x) : _mm256_setzero_ps();
            if (i < channels) _mm_prefetch(reinterpret_cast<const char*>(from + i * plane + x + 2 * W), _MM_HINT_T0);
          }
          const __m256 t0 = _mm256_unpacklo_ps(c[0], c[1]), t1 = _mm256_unpackhi_ps(c[0], c[1]);
          const __m256 t2 = _mm256_unpacklo_ps(c[2], c[3]), t3 = _mm256_unpackhi_ps(c[2], c[3]);
          // Pixels j and j + 4 of the eight, each with its four channels.
          const __m256 p0 = _mm256_shuffle_ps(t0, t2, 0x44), p1 = _mm256_shuffle_ps(t0, t2, 0xEE);
          const __m256 p2 = _mm256_shuffle_ps(t1, t3, 0x44), p3 = _mm256_shuffle_ps(t1, t3, 0xEE);
          float* at = to + 4 * x;
          _mm256_storeu_ps(at, _mm256_permute2f128_ps(p0, p1, 0x20));
          _mm256_storeu_ps(at + 8, _mm256_permute2f128_ps(p2, p3, 0x20));
          _mm256_storeu_ps(at + 16, _mm256_permute2f128_ps(p0, p1, 0x31));
          _mm256_storeu_ps(at + 24, _mm256_permute2f128_ps(p2, p3, 0x31));
        }
        for (; x < W; x += 4) {
          const std::int64_t n = std::min<std::int64_t>(W - x, 4);
          __m128 p[4];
          load_pixels(image, g, C, plane, r * W + x, n, p);
          // Constant indices: as a loop to n, GCC makes this a memcpy from the stack.
          _mm_storeu_ps(to + 4 * x, p[0]);
          if (n > 1) _mm_storeu_ps(to + 4 * x + 4, p[1]);
          if (n > 2) _mm_storeu_ps(to + 4 * x + 8, p[2]);
          if (n > 3) _mm_storeu_ps(to + 4 * x + 12, p[3]);
        }
      }
    }
  }
};

using Source = Interleaved<Fill>;

// floor(s) for s >= -2: truncation of s + 2, less one where s + 2 rounded up to an integer.
PERCEPTCORE_AVX2 inline __m256i floor_from_minus_two(__m256 s) {
  const __m256i f = _mm256_sub_epi32(_mm256_cvttps_epi32(_mm256_add_ps(s, _mm256_set1_ps(2.0f))), _mm256_set1_epi32(2));
  // The compare's all-ones lanes are -1 as integers.
  return _mm256_add_epi32(f, _mm256_castps_si256(_mm256_cmp_ps(_mm256_cvtepi32_ps(f), s, _CMP_GT_OQ)));
}

PERCEPTCORE_AVX2 inline __m256 mask_ps(__m256i mask) { return _mm256_castsi256_ps(mask); }

// Weights of the neighbourhood's first (p0) and second (p1) pixel along one axis, and their
// derivatives along it, for zeros padding: c0 = floor(s), t = s - c0, base = the clamped
// neighbourhood start, n = the axis size.
PERCEPTCORE_AVX2 inline void zeros_axis(__m256i c0, __m256 t, __m256i base, __m256i n, __m256* p0, __m256* p1,
                                        __m256* d0, __m256* d1) {
  const __m256i one = _mm256_set1_epi32(1), minus_one = _mm256_set1_epi32(-1);
  const __m256i c1 = _mm256_add_epi32(c0, one), base1 = _mm256_add_epi32(base, one);
  const __m256 ones = _mm256_set1_ps(1.0f);
  const __m256 in0 = mask_ps(_mm256_and_si256(_mm256_cmpgt_epi32(c0, minus_one), _mm256_cmpgt_epi32(n, c0)));
  const __m256 in1 = mask_ps(_mm256_and_si256(_mm256_cmpgt_epi32(c1, minus_one), _mm256_cmpgt_epi32(n, c1)));
  const __m256 a0 = _mm256_and_ps(in0, _mm256_sub_ps(ones, t)), a1 = _mm256_and_ps(in1, t);
  const __m256 m0 = _mm256_and_ps(in0, ones), m1 = _mm256_and_ps(in1, ones);
  const __m256 e00 = mask_ps(_mm256_cmpeq_epi32(c0, base)), e10 = mask_ps(_mm256_cmpeq_epi32(c1, base));
  const __m256 e01 = mask_ps(_mm256_cmpeq_epi32(c0, base1)), e11 = mask_ps(_mm256_cmpeq_epi32(c1, base1));
  *p0 = _mm256_add_ps(_mm256_and_ps(e00, a0), _mm256_and_ps(e10, a1));
  *p1 = _mm256_add_ps(_mm256_and_ps(e01, a0), _mm256_and_ps(e11, a1));
  *d0 = _mm256_sub_ps(_mm256_and_ps(e10, m1), _mm256_and_ps(e00, m0));
  *d1 = _mm256_sub_ps(_mm256_and_ps(e11, m1), _mm256_and_ps(e01, m0));
}

// What eight output pixels x .. x + 7 of a row need: base offsets (pixels) of their
// neighbourhoods; for the forward, the weights of each axis's two pixels (x0, x1, y0, y1, a
// corner's weight being the product of its two), NaN for a non-finite sample position; for the
// derivatives, corner weights, 0 for a non-finite position, and d sample / d sx (ax) and d sy
// (ay) per unit of each corner's value. Lanes past the row read their own row's start, with zero
// weights in the derivatives' plan. Corners 00, 10, 01, 11 are rows of eight lanes
// (corner-major), as are the axis weights (x1 and y1 alone with border padding, whose x0 and y0
// are their complements): the forward broadcasts a lane's weight from there, the backward reads
// ax and ay four lanes at a time. The backward's scatter reads its weights lane-major
// (w_by_lane, a lane's four corners side by side): one load and four in-register broadcasts.
// Each was the faster where it is used on Zen 1, whose sampling waits on the shuffle units and
// its two load ports, and whose scatter on loads and stores.
struct alignas(32) BlockPlan {
  std::int32_t base[8];
  float axis[4][8];       // forward
  float w_by_lane[8][4];  // derivatives
  float ax[4][8], ay[4][8];
};

// Stores four vectors of eight lanes' corner values (corner-major) lane-major into to.
PERCEPTCORE_AVX2 inline void store_by_lane(__m256 c0, __m256 c1, __m256 c2, __m256 c3, float (&to)[8][4]) {
  const __m256 t0 = _mm256_unpacklo_ps(c0, c1), t1 = _mm256_unpackhi_ps(c0, c1);
  const __m256 t2 = _mm256_unpacklo_ps(c2, c3), t3 = _mm256_unpackhi_ps(c2, c3);
  // Lanes j and j + 4 of each, by the in-lane unpacks and shuffles.
  const __m256 lanes[4] = {_mm256_shuffle_ps(t0, t2, 0x44), _mm256_shuffle_ps(t0, t2, 0xEE),
                           _mm256_shuffle_ps(t1, t3, 0x44), _mm256_shuffle_ps(t1, t3, 0xEE)};
  for (int j = 0; j < 4; ++j) {
    _mm_store_ps(to[j], _mm256_castps256_ps128(lanes[j]));
    _mm_store_ps(to[j + 4], _mm256_extractf128_ps(lanes[j], 1));
  }
}

// Plans row y into plans[0 .. ceil(W / 8)); returns the first image row the samples touch and one
// past the last.
template <bool kDerivatives>
PERCEPTCORE_AVX2 std::pair<std::int64_t, std::int64_t> plan_row(const float* flow_b, std::int64_t y, std::int64_t H,
                                                                 std::int64_t W, bool border, BlockPlan* plans) {
  const float* flow_x = flow_b + y * W;
  const float* flow_y = flow_b + H * W + y * W;
  const __m256 ones = _mm256_set1_ps(1.0f), zero = _mm256_setzero_ps();
  const __m256 xmax = _mm256_set1_ps(static_cast<float>(W - 1)), ymax = _mm256_set1_ps(static_cast<float>(H - 1));
  const __m256i Wm2 = _mm256_set1_epi32(static_cast<int>(W - 2)), Hm2 = _mm256_set1_epi32(static_cast<int>(H - 2));
  const __m256i own_row = _mm256_min_epi32(_mm256_set1_epi32(static_cast<int>(y)), Hm2);
  const __m256i lane = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
  __m256i low = _mm256_set1_epi32(static_cast<int>(H)), high = _mm256_setzero_si256();
  for (std::int64_t x = 0; x < W; x += 8) {
    const __m256i x_lane = _mm256_add_epi32(lane, _mm256_set1_epi32(static_cast<int>(x)));
    const __m256i inside = _mm256_cmpgt_epi32(_mm256_set1_epi32(static_cast<int>(W)), x_lane);
    // A masked load only for the row's last block: on Zen 1 it is far slower than a plain one.
    const bool whole = x + 8 <= W;
    const __m256 fx = whole ? _mm256_loadu_ps(flow_x + x) : _mm256_maskload_ps(flow_x + x, inside);
    const __m256 fy = whole ? _mm256_loadu_ps(flow_y + x) : _mm256_maskload_ps(flow_y + x, inside);
    // The next row's flow, which comes from memory.
    _mm_prefetch(reinterpret_cast<const char*>(flow_x + x + W), _MM_HINT_T0);
    _mm_prefetch(reinterpret_cast<const char*>(flow_y + x + W), _MM_HINT_T0);
    __m256 sx = _mm256_add_ps(_mm256_cvtepi32_ps(x_lane), fx);
    __m256 sy = _mm256_add_ps(_mm256_set1_ps(static_cast<float>(y)), fy);
    // s - s is 0 exactly for finite s (the ordered compare is false for NaN).
    const __m256 finite = _mm256_and_ps(_mm256_cmp_ps(_mm256_sub_ps(sx, sx), zero, _CMP_EQ_OQ),
                                        _mm256_cmp_ps(_mm256_sub_ps(sy, sy), zero, _CMP_EQ_OQ));
    const __m256 live = _mm256_and_ps(finite, mask_ps(inside));
    sx = _mm256_and_ps(live, sx);
    sy = _mm256_and_ps(live, sy);
    __m256i bx, by;
    __m256 px0, px1, py0, py1, dx0, dx1, dy0, dy1;
    if (border) {
      // As grid_sample: the clamp's gradient is zero on and beyond the edge.
      const __m256 gx = _mm256_and_ps(
          _mm256_and_ps(_mm256_cmp_ps(sx, zero, _CMP_GT_OQ), _mm256_cmp_ps(sx, xmax, _CMP_LT_OQ)), live);
      const __m256 gy = _mm256_and_ps(
          _mm256_and_ps(_mm256_cmp_ps(sy, zero, _CMP_GT_OQ), _mm256_cmp_ps(sy, ymax, _CMP_LT_OQ)), live);
      sx = _mm256_min_ps(_mm256_max_ps(sx, zero), xmax);
      sy = _mm256_min_ps(_mm256_max_ps(sy, zero), ymax);
      // s in [0, n - 1]: base min(floor(s), n - 2) with fraction s - base in [0, 1] also covers
      // the last column and row.
      bx = _mm256_min_epi32(_mm256_cvttps_epi32(sx), Wm2);
      by = _mm256_min_epi32(_mm256_cvttps_epi32(sy), Hm2);
      px1 = _mm256_sub_ps(sx, _mm256_cvtepi32_ps(bx));
      py1 = _mm256_sub_ps(sy, _mm256_cvtepi32_ps(by));
      px0 = _mm256_sub_ps(ones, px1);
      py0 = _mm256_sub_ps(ones, py1);
      dx1 = _mm256_and_ps(gx, ones);
      dx0 = _mm256_sub_ps(zero, dx1);
      dy1 = _mm256_and_ps(gy, ones);
      dy0 = _mm256_sub_ps(zero, dy1);
    } else {
      // More than one pixel outside, every corner is outside; clamping keeps the int in range.
      const __m256 two = _mm256_set1_ps(2.0f);
      sx = _mm256_min_ps(_mm256_max_ps(sx, _mm256_set1_ps(-2.0f)), _mm256_add_ps(xmax, two));
      sy = _mm256_min_ps(_mm256_max_ps(sy, _mm256_set1_ps(-2.0f)), _mm256_add_ps(ymax, two));
      const __m256i x0 = floor_from_minus_two(sx), y0 = floor_from_minus_two(sy);
      bx = _mm256_min_epi32(_mm256_max_epi32(x0, _mm256_setzero_si256()), Wm2);
      by = _mm256_min_epi32(_mm256_max_epi32(y0, _mm256_setzero_si256()), Hm2);
      zeros_axis(x0, _mm256_sub_ps(sx, _mm256_cvtepi32_ps(x0)), bx, _mm256_set1_epi32(static_cast<int>(W)), &px0,
                 &px1, &dx0, &dx1);
      zeros_axis(y0, _mm256_sub_ps(sy, _mm256_cvtepi32_ps(y0)), by, _mm256_set1_epi32(static_cast<int>(H)), &py0,
                 &py1, &dy0, &dy1);
      dx0 = _mm256_and_ps(live, dx0);
      dx1 = _mm256_and_ps(live, dx1);
      dy0 = _mm256_and_ps(live, dy0);
      dy1 = _mm256_and_ps(live, dy1);
    }
    // Lanes past the row's end or with a non-finite position read the start of their own row,
    // which keeps the rows the row's samples touch together.
    const __m256i live_i = _mm256_castps_si256(live);
    bx = _mm256_and_si256(live_i, bx);
    by = _mm256_blendv_epi8(own_row, by, live_i);
    low = _mm256_min_epi32(low, by);
    high = _mm256_max_epi32(high, by);
    BlockPlan& plan = plans[x / 8];
    _mm256_store_si256(reinterpret_cast<__m256i*>(plan.base),
                       _mm256_add_epi32(_mm256_mullo_epi32(by, _mm256_set1_epi32(static_cast<int>(W))), bx));
    if (kDerivatives) {
      const __m256 w[4] = {_mm256_mul_ps(px0, py0), _mm256_mul_ps(px1, py0), _mm256_mul_ps(px0, py1),
                           _mm256_mul_ps(px1, py1)};
      store_by_lane(_mm256_and_ps(live, w[0]), _mm256_and_ps(live, w[1]), _mm256_and_ps(live, w[2]),
                    _mm256_and_ps(live, w[3]), plan.w_by_lane);
      _mm256_store_ps(plan.ax[0], _mm256_mul_ps(dx0, py0));
      _mm256_store_ps(plan.ax[1], _mm256_mul_ps(dx1, py0));
      _mm256_store_ps(plan.ax[2], _mm256_mul_ps(dx0, py1));
      _mm256_store_ps(plan.ax[3], _mm256_mul_ps(dx1, py1));
      _mm256_store_ps(plan.ay[0], _mm256_mul_ps(px0, dy0));
      _mm256_store_ps(plan.ay[1], _mm256_mul_ps(px1, dy0));
      _mm256_store_ps(plan.ay[2], _mm256_mul_ps(px0, dy1));
      _mm256_store_ps(plan.ay[3], _mm256_mul_ps(px1, dy1));
    } else {
      const __m256 bad = _mm256_andnot_ps(finite, mask_ps(inside));
      const __m256 nan = _mm256_set1_ps(std::numeric_limits<float>::quiet_NaN());
      // With border padding the sampling needs x1 and y1 alone.
      __m256 axis[4] = {px0, px1, py0, py1};
      if (_mm256_movemask_ps(bad) != 0) {
        for (__m256& a : axis) a = _mm256_blendv_ps(a, nan, bad);
      }
      _mm256_store_ps(plan.axis[1], axis[1]);
      _mm256_store_ps(plan.axis[3], axis[3]);
      if (!border) {
        _mm256_store_ps(plan.axis[0], axis[0]);
        _mm256_store_ps(plan.axis[2], axis[2]);
      }
    }
  }
  alignas(32) std::int32_t lows[8], highs[8];
  _mm256_store_si256(reinterpret_cast<__m256i*>(lows), low);
  _mm256_store_si256(reinterpret_cast<__m256i*>(highs), high);
  return {*std::min_element(lows, lows + 8), *std::max_element(highs, highs + 8) + 2};
}

std::vector<BlockPlan>& row_plans(std::int64_t W) {
  thread_local std::vector<BlockPlan> plans;
  plans.resize(static_cast<std::size_t>((W + 7) / 8));
  return plans;
}

// Pixel `lane` of a block: its neighbourhood in all four channels of a group.
struct Corners {
  __m128 v00, v10, v01, v11;
  PERCEPTCORE_AVX2 Corners(const float* values, const BlockPlan& plan, int lane, std::int64_t W) {
    const float* p = values + 4 * std::int64_t{plan.base[lane]};
    v00 = _mm_loadu_ps(p);
    v10 = _mm_loadu_ps(p + 4);
    v01 = _mm_loadu_ps(p + 4 * W);
    v11 = _mm_loadu_ps(p + 4 * W + 4);
  }
};

// The four corners' weights of a lane, each broadcast: from a plan's corner-major ax or ay, or
// from its lane-major w_by_lane.
struct Weights {
  __m128 w00, w10, w01, w11;
  PERCEPTCORE_AVX2 Weights(const float (&weight)[4][8], int lane)
      : w00(_mm_broadcast_ss(&weight[0][lane])),
        w10(_mm_broadcast_ss(&weight[1][lane])),
        w01(_mm_broadcast_ss(&weight[2][lane])),
        w11(_mm_broadcast_ss(&weight[3][lane])) {}
  PERCEPTCORE_AVX2 explicit Weights(const float (&by_lane)[4]) {
    const __m128 q = _mm_load_ps(by_lane);
    w00 = _mm_permute_ps(q, 0x00);
    w10 = _mm_permute_ps(q, 0x55);
    w01 = _mm_permute_ps(q, 0xAA);
    w11 = _mm_permute_ps(q, 0xFF);
  }
};

// The forward's sample of a lane: the x weights blend each row's two corners, the y weights the
// two rows. With border padding the weights of an axis sum to one, so two broadcasts give all
// four: the sampling is bound by its loads on Zen 1 (four corners, the weights, the base).
template <bool kBorder>
PERCEPTCORE_AVX2 inline __m128 sample(const Corners& n, const BlockPlan& plan, int lane) {
  const __m128 x1 = _mm_broadcast_ss(&plan.axis[1][lane]), y1 = _mm_broadcast_ss(&plan.axis[3][lane]);
  const __m128 ones = _mm_set1_ps(1.0f);
  const __m128 x0 = kBorder ? _mm_sub_ps(ones, x1) : _mm_broadcast_ss(&plan.axis[0][lane]);
  const __m128 y0 = kBorder ? _mm_sub_ps(ones, y1) : _mm_broadcast_ss(&plan.axis[2][lane]);
  const __m128 top = _mm_fmadd_ps(x1, n.v10, _mm_mul_ps(x0, n.v00));
  const __m128 bottom = _mm_fmadd_ps(x1, n.v11, _mm_mul_ps(x0, n.v01));
  return _mm_fmadd_ps(y1, bottom, _mm_mul_ps(y0, top));
}

// Sum over the four corners of the weight times the corner's values.
PERCEPTCORE_AVX2 inline __m128 weighted(const Corners& n, const Weights& w) {
  const __m128 top = _mm_fmadd_ps(w.w10, n.v10, _mm_mul_ps(w.w00, n.v00));
  const __m128 bottom = _mm_fmadd_ps(w.w11, n.v11, _mm_mul_ps(w.w01, n.v01));
  return _mm_add_ps(top, bottom);
}

// Calls four(plan, lane, x, n) for each four pixels x .. x + 3 of a planned row (n of them inside
// the row): lanes lane .. lane + 3 of plan, lane 0 or 4 as a std::integral_constant. With the
// lane a constant, the weights' addresses are fixed offsets into the plan; GCC otherwise keeps
// sixteen pointers to them, and spills them.
template <class Four>
PERCEPTCORE_AVX2 inline void for_each_four(const std::vector<BlockPlan>& plans, std::int64_t W, Four&& four) {
  for (std::int64_t x = 0; x < W; x += 8) {
    const BlockPlan& plan = plans[static_cast<std::size_t>(x / 8)];
    four(plan, std::integral_constant<int, 0>{}, x, std::min<std::int64_t>(W - x, 4));
    if (x + 4 < W) four(plan, std::integral_constant<int, 4>{}, x + 4, std::min<std::int64_t>(W - x - 4, 4));
  }
}

// For output rows [y_begin, y_end): plans each row, makes the rows its samples touch available in
// source, then, group by group (the group loop outside, for the same reason), calls
// block(plan, lane, x, y, n, g) for each four pixels of the row.
template <bool kDerivatives, class Block>
PERCEPTCORE_AVX2 inline void for_each_planned_block(Source& source, const float* flow_b, std::int64_t y_begin,
                                                    std::int64_t y_end, std::int64_t H, std::int64_t W, bool border,
                                                    Block&& block) {
  std::vector<BlockPlan>& plans = row_plans(W);
  for (std::int64_t y = y_begin; y < y_end; ++y) {
    const auto [first, last] = plan_row<kDerivatives>(flow_b, y, H, W, border, plans.data());
    source.cover(first, last);
    for (std::int64_t g = 0; g < source.groups(); ++g) {
      for_each_four(plans, W, [&](const BlockPlan& plan, auto lane, std::int64_t x, std::int64_t n)
                                  PERCEPTCORE_AVX2 { block(plan, lane, x, y, n, g); });
    }
  }
}

template <bool kBorder>
PERCEPTCORE_AVX2 void forward_rows_padded(const float* image_b, const float* flow_b, float* out_b,
                                          std::int64_t y_begin, std::int64_t y_end, std::int64_t C, std::int64_t H,
                                          std::int64_t W) {
  const std::int64_t plane = H * W;
  const Scratch copy(0, interleaved_floats(C, H, W));
  Source source(image_b, C, H, W, copy.data());
  for_each_planned_block<false>(
      source, flow_b, y_begin, y_end, H, W, kBorder,
      [&](const BlockPlan& plan, auto lane, std::int64_t x, std::int64_t y, std::int64_t n,
          std::int64_t g) PERCEPTCORE_AVX2 {
        const float* values = source.group(g);
        __m128 p[4];
        for (int j = 0; j < 4; ++j) p[j] = sample<kBorder>(Corners(values, plan, lane + j, W), plan, lane + j);
        transpose(p);
        store_channels(p, g, C, plane, out_b + y * W + x, n);
      });
}

PERCEPTCORE_AVX2 void forward_rows(const float* image_b, const float* flow_b, float* out_b, std::int64_t y_begin,
                                   std::int64_t y_end, std::int64_t C, std::int64_t H, std::int64_t W, bool border) {
  if (border) {
    forward_rows_padded<true>(image_b, flow_b, out_b, y_begin, y_end, C, H, W);
  } else {
    forward_rows_padded<false>(image_b, flow_b, out_b, y_begin, y_end, C, H, W);
  }
}

PERCEPTCORE_AVX2 void backward_item(const float* grad_b, const float* image_b, const float* flow_b,
                                    float* grad_image_b, float* grad_flow_b, std::int64_t C, std::int64_t H,
                                    std::int64_t W, bool border) {
  const std::int64_t plane = H * W;
  const std::size_t floats = interleaved_floats(C, H, W);
  const Scratch copy(0, floats), gradient(1, floats);
  Source source(image_b, C, H, W, copy.data());
  // grad_image accumulates interleaved too, so that each corner's update is one 16-byte add.
  float* accumulated = gradient.data();
  std::fill(accumulated, accumulated + floats, 0.0f);
  // The row's grad_out, interleaved (zero past W), for the scatter.
  std::vector<float> grad_row(static_cast<std::size_t>((W + 7) / 8 * 8 * 4));
  std::vector<BlockPlan>& plans = row_plans(W);
  for (std::int64_t y = 0; y < H; ++y) {
    const auto [first, last] = plan_row<true>(flow_b, y, H, W, border, plans.data());
    source.cover(first, last);
    for (std::int64_t g = 0; g < source.groups(); ++g) {
      const float* values = source.group(g);
      // d loss / d flow: the sample's derivatives along x and y times grad_out, summed over
      // channels (and groups, into the first group's sums).
      auto flow_gradient = [&](const BlockPlan& plan, auto lane, std::int64_t x, std::int64_t n) PERCEPTCORE_AVX2 {
        __m128 grad[4], dots[4];
        load_pixels(grad_b, g, C, plane, y * W + x, n, grad);
        for (int j = 0; j < 4; ++j) {
          const Corners c(values, plan, lane + j, W);
          const __m128 top = _mm_hadd_ps(_mm_mul_ps(grad[j], c.v00), _mm_mul_ps(grad[j], c.v10));
          const __m128 bottom = _mm_hadd_ps(_mm_mul_ps(grad[j], c.v01), _mm_mul_ps(grad[j], c.v11));
          dots[j] = _mm_hadd_ps(top, bottom);
          _mm_store_ps(&grad_row[static_cast<std::size_t>(4 * (x + j))], grad[j]);
        }
        transpose(dots);
        __m128 sum_x = _mm_mul_ps(_mm_load_ps(&plan.ax[0][lane]), dots[0]);
        __m128 sum_y = _mm_mul_ps(_mm_load_ps(&plan.ay[0][lane]), dots[0]);
        for (int k = 1; k < 4; ++k) {
          sum_x = _mm_fmadd_ps(_mm_load_ps(&plan.ax[k][lane]), dots[k], sum_x);
          sum_y = _mm_fmadd_ps(_mm_load_ps(&plan.ay[k][lane]), dots[k], sum_y);
        }
        float* gfx = grad_flow_b + y * W + x;
        float* gfy = gfx + plane;
        if (g > 0) {
          sum_x = _mm_add_ps(sum_x, load_partial(gfx, n));
          sum_y = _mm_add_ps(sum_y, load_partial(gfy, n));
        }
        store_partial(gfx, sum_x, n);
        store_partial(gfy, sum_y, n);
      };
      for_each_four(plans, W, flow_gradient);
      // d loss / d image: each sample's weights times grad_out, added into its four corners.
      // Neighbouring pixels often share a corner, and an add that reads what the add just
      // before it wrote waits for it: even lanes go before odd ones. Lanes past the row have
      // zero weights and zero gradient, and add zero.
      float* grads = accumulated + g * plane * 4;
      for (std::int64_t x = 0; x < W; x += 8) {
        const BlockPlan& plan = plans[static_cast<std::size_t>(x / 8)];
        for (const int lane : {0, 2, 4, 6, 1, 3, 5, 7}) {
          const __m128 grad = _mm_load_ps(&grad_row[static_cast<std::size_t>(4 * (x + lane))]);
          float* q = grads + 4 * std::int64_t{plan.base[lane]};
          float* corner[4] = {q, q + 4, q + 4 * W, q + 4 * W + 4};
          const Weights w(plan.w_by_lane[lane]);
          _mm_storeu_ps(corner[0], _mm_fmadd_ps(w.w00, grad, _mm_loadu_ps(corner[0])));
          _mm_storeu_ps(corner[1], _mm_fmadd_ps(w.w10, grad, _mm_loadu_ps(corner[1])));
          _mm_storeu_ps(corner[2], _mm_fmadd_ps(w.w01, grad, _mm_loadu_ps(corner[2])));
          _mm_storeu_ps(corner[3], _mm_fmadd_ps(w.w11, grad, _mm_loadu_ps(corner[3])));
        }
      }
    }
  }
  // Back to planes.
  for (std::int64_t g = 0; g < (C + 3) / 4; ++g) {
    const float* from = accumulated + g * plane * 4;
    for (std::int64_t at = 0; at < plane; at += 4) {
      const std::int64_t n = std::min<std::int64_t>(plane - at, 4);
      __m128 c[4];
      for (int j = 0; j < 4; ++j) c[j] = j < n ? _mm_loadu_ps(from + 4 * (at + j)) : _mm_setzero_ps();
      transpose(c);
      store_channels(c, g, C, plane, grad_image_b + at, n);
    }
  }
}

PERCEPTCORE_AVX2 void flow_jvp_rows(const float* image_b, const float* flow_b, const float* flow_tangent_b,
                                    std::int64_t flow_stride, float* out_b, std::int64_t out_stride, std::int64_t V,
                                    std::int64_t y_begin, std::int64_t y_end, std::int64_t C, std::int64_t H,
                                    std::int64_t W, bool border) {
  const std::int64_t plane = H * W;
  const Scratch copy(0, interleaved_floats(C, H, W));
  Source source(image_b, C, H, W, copy.data());
  for_each_planned_block<true>(
      source, flow_b, y_begin, y_end, H, W, border,
      [&](const BlockPlan& plan, auto lane, std::int64_t x, std::int64_t y, std::int64_t n,
          std::int64_t g) PERCEPTCORE_AVX2 {
        const float* values = source.group(g);
        // d out / d sx and d sy, then transposed: per channel, four pixels a vector.
        __m128 dx[4], dy[4];
        for (int j = 0; j < 4; ++j) {
          const Corners corners(values, plan, lane + j, W);
          dx[j] = weighted(corners, Weights(plan.ax, lane + j));
          dy[j] = weighted(corners, Weights(plan.ay, lane + j));
        }
        transpose(dx);
        transpose(dy);
        for (std::int64_t v = 0; v < V; ++v) {
          const float* tangent = flow_tangent_b + v * flow_stride + y * W + x;
          const __m128 tx = load_partial(tangent, n), ty = load_partial(tangent + plane, n);
          __m128 c[4];
          for (int i = 0; i < 4; ++i) c[i] = _mm_fmadd_ps(dx[i], tx, _mm_mul_ps(dy[i], ty));
          store_channels(c, g, C, plane, out_b + v * out_stride + y * W + x, n);
        }
      });
}

}  // namespace

const SimdWarp* avx2_warp() {
  static const SimdWarp kernels{"avx2", forward_rows, backward_item, flow_jvp_rows};
  static const bool runs = __builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma");
  return runs ? &kernels : nullptr;
}

}  // namespace perceptcore::detail

#else

namespace perceptcore::detail {
const SimdWarp* avx2_warp() { return nullptr; }
}  // namespace perceptcore::detail

#endif
