#include "perceptcore/warp.hpp"

#include <algorithm>
#include <cstdlib>
#include <limits>
#include <stdexcept>
#include <string>
#include <type_traits>
#include <vector>

#include "perceptcore/parallel.hpp"
#include "target_clones.hpp"
#include "warp_simd.hpp"

// Each kernel works a row of W output pixels at a time in two passes. A branch-free "plan" pass
// over the row's flow gives every pixel one base offset whose 2x2 neighbourhood (base, base + 1,
// base + W, base + W + 1) always lies inside the image, and four weights with padding, clamping
// and out-of-image corners folded in. A second pass then reads those four pixels in each
// channel: adjacent loads, no gathers, no bounds checks. Both are compiled per ISA
// (target_clones.hpp), but GCC vectorises the plan only for AVX-512, whose masks it needs: on
// CPUs with AVX-512 or AVX2 the float32 kernels are the intrinsics ones of warp_avx512.cpp and
// warp_avx2.cpp.
namespace perceptcore {

namespace detail {

const SimdWarp* simd_warp() {
  static const SimdWarp* const chosen = [] {
    const char* variable = std::getenv("PERCEPTCORE_WARP_KERNEL");
    const std::string cap = variable == nullptr ? "avx512" : variable;
    if (cap != "avx512" && cap != "avx2" && cap != "portable") {
      throw std::invalid_argument("PERCEPTCORE_WARP_KERNEL must be avx512, avx2 or portable, got '" + cap + "'");
    }
    const SimdWarp* kernels = nullptr;
    if (cap == "avx512") kernels = avx512_warp();
    if (kernels == nullptr && cap != "portable") kernels = avx2_warp();
    return kernels;
  }();
  return chosen;
}

}  // namespace detail

const char* warp_kernel() {
  const detail::SimdWarp* kernels = detail::simd_warp();
  return kernels == nullptr ? "portable" : kernels->name;
}

namespace {

// std::min/max are not inlined into target_clones functions (target mismatch), which blocks
// vectorisation; this is.
template <class T>
[[gnu::always_inline]] inline T clamp(T v, T lo, T hi) {
  const T low = v < lo ? lo : v;
  return low > hi ? hi : low;
}

// Per pixel of one row: the base offset into a channel plane; the weights of the neighbourhood's
// pixels 00, 10, 01, 11 (x then y); and their derivatives with respect to the sample's x and y.
template <class T>
struct RowPlan {
  std::vector<std::int32_t> offset;
  std::vector<T> weight[4];
  std::vector<T> dweight_dx[4];
  std::vector<T> dweight_dy[4];

  explicit RowPlan(std::int64_t W) : offset(W) {
    for (int i = 0; i < 4; ++i) {
      weight[i].resize(W);
      dweight_dx[i].resize(W);
      dweight_dy[i].resize(W);
    }
  }
};

// What a non-finite sample position turns into: NaN values (forward), zero weights (derivatives).
enum class NonFinite { NaNWeights, ZeroWeights };

// Not inlined: GCC vectorises this loop only as a function of its own, whose __restrict
// parameters tell it that the thirteen streams never overlap. Masks are kept as T, never bool,
// and the loop counter is int32: both are needed for GCC to vectorise it. Needs H, W >= 2.
template <class T, bool kDerivatives, bool kBorder>
PERCEPTCORE_CLONES [[gnu::noinline]] void plan_row_for(
    const T* __restrict flow_x, const T* __restrict flow_y, std::int64_t y, std::int64_t H,
    std::int64_t W, T bad_weight, std::int32_t* __restrict offset, T* __restrict w00,
    T* __restrict w10, T* __restrict w01, T* __restrict w11, T* __restrict dx00,
    T* __restrict dx10, T* __restrict dx01, T* __restrict dx11, T* __restrict dy00,
    T* __restrict dy10, T* __restrict dy01, T* __restrict dy11) {
  const T xmax = static_cast<T>(W - 1), ymax = static_cast<T>(H - 1);
  const auto Wi = static_cast<std::int32_t>(W), Hi = static_cast<std::int32_t>(H);
  for (std::int32_t x = 0; x < Wi; ++x) {
    T sx = static_cast<T>(x) + flow_x[x];
    T sy = static_cast<T>(y) + flow_y[x];
    const T live = T(sx - sx == T(0)) * T(sy - sy == T(0));  // 0 for NaN or inf
    sx = live != T(0) ? sx : T(0);
    sy = live != T(0) ? sy : T(0);
    T gx = 1, gy = 1;
    if (kBorder) {
      // As grid_sample: the clamp's gradient is zero on and beyond the edge.
      gx = T(sx > 0) * T(sx < xmax);
      gy = T(sy > 0) * T(sy < ymax);
      sx = clamp(sx, T(0), xmax);
      sy = clamp(sy, T(0), ymax);
    } else {
      // More than one pixel outside, every corner is outside; clamping keeps the int in range.
      sx = clamp(sx, T(-2), xmax + 2);
      sy = clamp(sy, T(-2), ymax + 2);
    }
    // Positions are now >= -2, where truncation of (s + 2) is floor but for the rounding of
    // s + 2 up to the next integer just below one, which the last term takes back: no libm call.
    std::int32_t x0 = static_cast<std::int32_t>(sx + 2) - 2;
    std::int32_t y0 = static_cast<std::int32_t>(sy + 2) - 2;
    x0 -= static_cast<std::int32_t>(static_cast<T>(x0) > sx);
    y0 -= static_cast<std::int32_t>(static_cast<T>(y0) > sy);
    const T tx = sx - static_cast<T>(x0), ty = sy - static_cast<T>(y0);
    // Corner weights along each axis, zero for corners outside the image. With border padding
    // the only such corner is x0 + 1 = W (or y0 + 1 = H), whose weight tx (ty) is then 0.
    const T mx0 = T(x0 >= 0) * T(x0 < Wi), mx1 = T(x0 + 1 >= 0) * T(x0 + 1 < Wi);
    const T my0 = T(y0 >= 0) * T(y0 < Hi), my1 = T(y0 + 1 >= 0) * T(y0 + 1 < Hi);
    const T ax0 = (1 - tx) * mx0, ax1 = tx * mx1, ay0 = (1 - ty) * my0, ay1 = ty * my1;
    // Move the corners onto a base that keeps the 2x2 neighbourhood inside the image.
    const std::int32_t bx = clamp(x0, 0, Wi - 2), by = clamp(y0, 0, Hi - 2);
    const T ex00 = T(x0 == bx), ex10 = T(x0 + 1 == bx), ex01 = T(x0 == bx + 1), ex11 = T(x0 + 1 == bx + 1);
    const T ey00 = T(y0 == by), ey10 = T(y0 + 1 == by), ey01 = T(y0 == by + 1), ey11 = T(y0 + 1 == by + 1);
    const T px0 = ex00 * ax0 + ex10 * ax1, px1 = ex01 * ax0 + ex11 * ax1;
    const T py0 = ey00 * ay0 + ey10 * ay1, py1 = ey01 * ay0 + ey11 * ay1;
    offset[x] = by * Wi + bx;
    const T bad = live != T(0) ? T(0) : bad_weight;
    w00[x] = px0 * py0 * live + bad;
    w10[x] = px1 * py0 * live + bad;
    w01[x] = px0 * py1 * live + bad;
    w11[x] = px1 * py1 * live + bad;
    if (kDerivatives) {
      // d(ax0)/dsx = -mx0, d(ax1)/dsx = mx1, times the clamp's gradient.
      const T kx = gx * live, ky = gy * live;
      const T qx0 = (ex10 * mx1 - ex00 * mx0) * kx, qx1 = (ex11 * mx1 - ex01 * mx0) * kx;
      const T qy0 = (ey10 * my1 - ey00 * my0) * ky, qy1 = (ey11 * my1 - ey01 * my0) * ky;
      dx00[x] = qx0 * py0;
      dx10[x] = qx1 * py0;
      dx01[x] = qx0 * py1;
      dx11[x] = qx1 * py1;
      dy00[x] = px0 * qy0;
      dy10[x] = px1 * qy0;
      dy01[x] = px0 * qy1;
      dy11[x] = px1 * qy1;
    }
  }
}

template <class T, bool kDerivatives>
void plan_row(const T* flow_b, std::int64_t y, std::int64_t H, std::int64_t W, Padding padding,
              NonFinite non_finite, RowPlan<T>& plan) {
  const T bad_weight =
      non_finite == NonFinite::NaNWeights ? std::numeric_limits<T>::quiet_NaN() : T(0);
  auto* w = plan.weight;
  auto* dx = plan.dweight_dx;
  auto* dy = plan.dweight_dy;
  auto run = [&](auto border) {
    plan_row_for<T, kDerivatives, decltype(border)::value>(
        flow_b + y * W, flow_b + H * W + y * W, y, H, W, bad_weight, plan.offset.data(),
        w[0].data(), w[1].data(), w[2].data(), w[3].data(), dx[0].data(), dx[1].data(),
        dx[2].data(), dx[3].data(), dy[0].data(), dy[1].data(), dy[2].data(), dy[3].data());
  };
  if (padding == Padding::Border) {
    run(std::true_type{});
  } else {
    run(std::false_type{});
  }
}

// The four neighbourhood values of pixel x of a plan in one channel plane.
template <class T>
struct Neighbourhood {
  T v00, v10, v01, v11;
  Neighbourhood(const T* plane, std::int32_t base, std::int64_t W)
      : v00(plane[base]), v10(plane[base + 1]), v01(plane[base + W]), v11(plane[base + W + 1]) {}
};

// out[x] = the plan's bilinear sample of one channel plane, for the row's W pixels.
template <class T>
PERCEPTCORE_CLONES [[gnu::noinline]] void gather_row_for(const T* __restrict plane,
                                                         const std::int32_t* __restrict offset,
                                                         const T* __restrict w00, const T* __restrict w10,
                                                         const T* __restrict w01, const T* __restrict w11,
                                                         std::int64_t W, T* __restrict out) {
  const auto Wi = static_cast<std::int32_t>(W);
  for (std::int32_t x = 0; x < Wi; ++x) {
    const std::int32_t base = offset[x];
    out[x] = w00[x] * plane[base] + w10[x] * plane[base + 1] + w01[x] * plane[base + Wi] +
             w11[x] * plane[base + Wi + 1];
  }
}

template <class T>
void gather_row(const T* plane, const RowPlan<T>& plan, std::int64_t W, T* out) {
  gather_row_for<T>(plane, plan.offset.data(), plan.weight[0].data(), plan.weight[1].data(),
                    plan.weight[2].data(), plan.weight[3].data(), W, out);
}

// Calls fn(b, y_begin, y_end) for each batch item's share [y_begin, y_end) of the rows
// [begin, end) of a B * H row range.
template <class Fn>
void for_each_item_rows(std::int64_t begin, std::int64_t end, std::int64_t H, Fn&& fn) {
  for (std::int64_t row = begin; row < end;) {
    const std::int64_t b = row / H, y_end = std::min(end - b * H, H);
    fn(b, row - b * H, y_end);
    row = b * H + y_end;
  }
}

// The intrinsics kernels for float32 images whose interleaved copy fits, on a CPU that has them.
const detail::SimdWarp* simd_kernels(std::int64_t C, std::int64_t H, std::int64_t W) {
  if (detail::interleaved_floats(C, H, W) * sizeof(float) > detail::kInterleavedBytesMax) return nullptr;
  return detail::simd_warp();
}

void check_plane(std::int64_t H, std::int64_t W) {
  if (H < 2 || W < 2) throw std::invalid_argument("warp: image height and width must be >= 2");
  if (H * W >= (std::int64_t{1} << 31)) throw std::invalid_argument("warp: H * W must be < 2^31");
}

}  // namespace

template <class T>
void warp_bilinear(const T* image, const T* flow, T* out, std::int64_t B, std::int64_t C,
                   std::int64_t H, std::int64_t W, Padding padding, int num_threads) {
  check_plane(H, W);
  const std::int64_t plane = H * W;
  if constexpr (std::is_same_v<T, float>) {
    if (const detail::SimdWarp* kernels = simd_kernels(C, H, W)) {
      parallel_for(B * H, num_threads, 8, [&](std::int64_t begin, std::int64_t end) {
        for_each_item_rows(begin, end, H, [&](std::int64_t b, std::int64_t y_begin, std::int64_t y_end) {
          kernels->forward_rows(image + b * C * plane, flow + b * 2 * plane, out + b * C * plane, y_begin,
                                y_end, C, H, W, padding == Padding::Border);
        });
      });
      return;
    }
  }
  parallel_for(B * H, num_threads, 8, [&](std::int64_t begin, std::int64_t end) {
    RowPlan<T> plan(W);
    for (std::int64_t row = begin; row < end; ++row) {
      const std::int64_t b = row / H, y = row % H;
      const T* image_b = image + b * C * plane;
      T* out_row = out + b * C * plane + y * W;
      plan_row<T, false>(flow + b * 2 * plane, y, H, W, padding, NonFinite::NaNWeights, plan);
      for (std::int64_t ch = 0; ch < C; ++ch) {
        gather_row(image_b + ch * plane, plan, W, out_row + ch * plane);
      }
    }
  });
}

template <class T>
void warp_bilinear_backward(const T* grad_out, const T* image, const T* flow, T* grad_image,
                            T* grad_flow, std::int64_t B, std::int64_t C, std::int64_t H,
                            std::int64_t W, Padding padding, int num_threads) {
  check_plane(H, W);
  const std::int64_t plane = H * W;
  const detail::SimdWarp* kernels = std::is_same_v<T, float> ? simd_kernels(C, H, W) : nullptr;
  // One batch item a task: the scatter into grad_image then needs no synchronisation.
  parallel_for(B, num_threads, 1, [&](std::int64_t begin, std::int64_t end) {
    RowPlan<T> plan(kernels != nullptr ? 0 : W);
    for (std::int64_t b = begin; b < end; ++b) {
      const T* image_b = image + b * C * plane;
      const T* grad_b = grad_out + b * C * plane;
      const T* flow_b = flow + b * 2 * plane;
      T* grad_image_b = grad_image + b * C * plane;
      if constexpr (std::is_same_v<T, float>) {
        if (kernels != nullptr) {
          kernels->backward_item(grad_b, image_b, flow_b, grad_image_b, grad_flow + b * 2 * plane, C, H, W,
                                 padding == Padding::Border);
          continue;
        }
      }
      std::fill(grad_image_b, grad_image_b + C * plane, T(0));
      for (std::int64_t y = 0; y < H; ++y) {
        T* gfx = grad_flow + b * 2 * plane + y * W;
        T* gfy = gfx + plane;
        plan_row<T, true>(flow_b, y, H, W, padding, NonFinite::ZeroWeights, plan);
        for (std::int64_t x = 0; x < W; ++x) {
          const std::int32_t base = plan.offset[x];
          T sum_x = 0, sum_y = 0;
          for (std::int64_t ch = 0; ch < C; ++ch) {
            const T g = grad_b[ch * plane + y * W + x];
            const Neighbourhood<T> n(image_b + ch * plane, base, W);
            sum_x += g * (plan.dweight_dx[0][x] * n.v00 + plan.dweight_dx[1][x] * n.v10 +
                          plan.dweight_dx[2][x] * n.v01 + plan.dweight_dx[3][x] * n.v11);
            sum_y += g * (plan.dweight_dy[0][x] * n.v00 + plan.dweight_dy[1][x] * n.v10 +
                          plan.dweight_dy[2][x] * n.v01 + plan.dweight_dy[3][x] * n.v11);
            T* gi = grad_image_b + ch * plane + base;
            gi[0] += plan.weight[0][x] * g;
            gi[1] += plan.weight[1][x] * g;
            gi[W] += plan.weight[2][x] * g;
            gi[W + 1] += plan.weight[3][x] * g;
          }
          gfx[x] = sum_x;
          gfy[x] = sum_y;
        }
      }
    }
  });
}

template <class T>
void warp_bilinear_jvp(const T* image, const T* flow, const T* image_tangent,
                       const T* flow_tangent, T* out, std::int64_t V, std::int64_t B,
                       std::int64_t C, std::int64_t H, std::int64_t W, Padding padding,
                       int num_threads) {
  check_plane(H, W);
  const std::int64_t plane = H * W;
  const std::int64_t image_size = B * C * plane, flow_size = B * 2 * plane;
  if constexpr (std::is_same_v<T, float>) {
    const detail::SimdWarp* kernels = simd_kernels(C, H, W);
    if (kernels != nullptr && image_tangent == nullptr && flow_tangent != nullptr) {
      parallel_for(B * H, num_threads, 8, [&](std::int64_t begin, std::int64_t end) {
        for_each_item_rows(begin, end, H, [&](std::int64_t b, std::int64_t y_begin, std::int64_t y_end) {
          kernels->flow_jvp_rows(image + b * C * plane, flow + b * 2 * plane, flow_tangent + b * 2 * plane,
                                 flow_size, out + b * C * plane, image_size, V, y_begin, y_end, C, H, W,
                                 padding == Padding::Border);
        });
      });
      return;
    }
  }
  parallel_for(B * H, num_threads, 8, [&](std::int64_t begin, std::int64_t end) {
    RowPlan<T> plan(W);
    for (std::int64_t row = begin; row < end; ++row) {
      const std::int64_t b = row / H, y = row % H;
      plan_row<T, true>(flow + b * 2 * plane, y, H, W, padding, NonFinite::ZeroWeights, plan);
      for (std::int64_t x = 0; x < W; ++x) {
        const std::int32_t base = plan.offset[x];
        const std::int64_t pixel = y * W + x;
        for (std::int64_t ch = 0; ch < C; ++ch) {
          const std::int64_t plane_at = (b * C + ch) * plane;
          T ddx = 0, ddy = 0;
          if (flow_tangent != nullptr) {
            const Neighbourhood<T> n(image + plane_at, base, W);
            ddx = plan.dweight_dx[0][x] * n.v00 + plan.dweight_dx[1][x] * n.v10 +
                  plan.dweight_dx[2][x] * n.v01 + plan.dweight_dx[3][x] * n.v11;
            ddy = plan.dweight_dy[0][x] * n.v00 + plan.dweight_dy[1][x] * n.v10 +
                  plan.dweight_dy[2][x] * n.v01 + plan.dweight_dy[3][x] * n.v11;
          }
          for (std::int64_t v = 0; v < V; ++v) {
            T value = 0;
            if (image_tangent != nullptr) {
              const Neighbourhood<T> t(image_tangent + v * image_size + plane_at, base, W);
              value = plan.weight[0][x] * t.v00 + plan.weight[1][x] * t.v10 +
                      plan.weight[2][x] * t.v01 + plan.weight[3][x] * t.v11;
            }
            if (flow_tangent != nullptr) {
              const T* tf = flow_tangent + v * flow_size + b * 2 * plane;
              value += ddx * tf[pixel] + ddy * tf[plane + pixel];
            }
            out[v * image_size + plane_at + pixel] = value;
          }
        }
      }
    }
  });
}

#define PERCEPTCORE_INSTANTIATE_WARP(T)                                                          \
  template void warp_bilinear<T>(const T*, const T*, T*, std::int64_t, std::int64_t,             \
                                 std::int64_t, std::int64_t, Padding, int);                      \
  template void warp_bilinear_backward<T>(const T*, const T*, const T*, T*, T*, std::int64_t,    \
                                          std::int64_t, std::int64_t, std::int64_t, Padding,     \
                                          int);                                                  \
  template void warp_bilinear_jvp<T>(const T*, const T*, const T*, const T*, T*, std::int64_t,   \
                                     std::int64_t, std::int64_t, std::int64_t, std::int64_t,     \
                                     Padding, int);

PERCEPTCORE_INSTANTIATE_WARP(float)
PERCEPTCORE_INSTANTIATE_WARP(double)

}  // namespace perceptcore
