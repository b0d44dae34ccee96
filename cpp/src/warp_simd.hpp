// Private to the core: the float32 warp kernels written with intrinsics (AVX-512 in
// warp_avx512.cpp, AVX2 and FMA in warp_avx2.cpp), and which of them this process runs.
#pragma once

#include <cstddef>
#include <cstdint>

namespace perceptcore::detail {

// Both sets keep a copy of the image with a pixel's channels side by side, per thread (the
// backward a second one for its gradient); images whose copy would be larger than this take the
// portable kernels.
inline constexpr std::size_t kInterleavedBytesMax = std::size_t{64} << 20;

// Floats of the interleaved copy of a [C, H, W] image: groups of four channels, 16 bytes a pixel.
inline std::size_t interleaved_floats(std::int64_t C, std::int64_t H, std::int64_t W) {
  return static_cast<std::size_t>((C + 3) / 4 * H * W * 4);
}

struct SimdWarp {
  const char* name;
  // Output rows [y_begin, y_end) of one batch item: image_b [C, H, W], flow_b [2, H, W],
  // out_b [C, H, W].
  void (*forward_rows)(const float* image_b, const float* flow_b, float* out_b, std::int64_t y_begin,
                       std::int64_t y_end, std::int64_t C, std::int64_t H, std::int64_t W, bool border);
  // The backward of one batch item: grad_image_b [C, H, W] and grad_flow_b [2, H, W] are
  // overwritten.
  void (*backward_item)(const float* grad_b, const float* image_b, const float* flow_b, float* grad_image_b,
                        float* grad_flow_b, std::int64_t C, std::int64_t H, std::int64_t W, bool border);
  // The forward-mode derivative along V flow tangents (no image tangent) of output rows
  // [y_begin, y_end) of one batch item: out_v = d out / d flow . flow_tangent_v, with
  // flow_tangent_b + v * flow_stride the item's tangent v [2, H, W] and out_b + v * out_stride its
  // output [C, H, W].
  void (*flow_jvp_rows)(const float* image_b, const float* flow_b, const float* flow_tangent_b,
                        std::int64_t flow_stride, float* out_b, std::int64_t out_stride, std::int64_t V,
                        std::int64_t y_begin, std::int64_t y_end, std::int64_t C, std::int64_t H,
                        std::int64_t W, bool border);
};

// Each set where this build has it and the CPU runs it, else null.
const SimdWarp* avx512_warp();
const SimdWarp* avx2_warp();

// The set the float32 kernels use: the widest one the CPU runs, at most the one the environment
// variable PERCEPTCORE_WARP_KERNEL names ("avx512", "avx2" or "portable"; tests use it to reach
// every set on one machine). Null: the portable kernels. Throws std::invalid_argument for
// another value of the variable.
const SimdWarp* simd_warp();

}  // namespace perceptcore::detail
