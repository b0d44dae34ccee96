// Private to warp.cpp: the AVX-512 float32 kernels and their run-time availability.
#pragma once

#include <cstddef>
#include <cstdint>

namespace perceptcore::detail {

bool warp_avx512_available();

// The kernels keep a copy of the image, interleaved, per thread (the backward a second one for
// its gradient); images whose copy would be larger than this take the portable kernels.
inline constexpr std::size_t kInterleavedBytesMax = std::size_t{64} << 20;
bool warp_avx512_fits(std::int64_t C, std::int64_t H, std::int64_t W);

// Output rows [y_begin, y_end) of one batch item: image_b [C, H, W], flow_b [2, H, W],
// out_b [C, H, W].
void warp_forward_rows_avx512(const float* image_b, const float* flow_b, float* out_b,
                              std::int64_t y_begin, std::int64_t y_end, std::int64_t C,
                              std::int64_t H, std::int64_t W, bool border);

// The backward of one batch item: grad_image_b [C, H, W] and grad_flow_b [2, H, W] are
// overwritten.
void warp_backward_item_avx512(const float* grad_b, const float* image_b, const float* flow_b,
                               float* grad_image_b, float* grad_flow_b, std::int64_t C,
                               std::int64_t H, std::int64_t W, bool border);

// The forward-mode derivative along V flow tangents (no image tangent) of output rows
// [y_begin, y_end) of one batch item: out_v = d out / d flow . flow_tangent_v, with
// flow_tangent_b + v * flow_stride the item's tangent v [2, H, W] and out_b + v * out_stride its
// output [C, H, W].
void warp_flow_jvp_rows_avx512(const float* image_b, const float* flow_b, const float* flow_tangent_b,
                               std::int64_t flow_stride, float* out_b, std::int64_t out_stride,
                               std::int64_t V, std::int64_t y_begin, std::int64_t y_end, std::int64_t C,
                               std::int64_t H, std::int64_t W, bool border);

}  // namespace perceptcore::detail
