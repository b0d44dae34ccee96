// Private to warp.cpp: the AVX-512 float32 row kernels and their run-time availability.
#pragma once

#include <cstdint>

namespace perceptcore::detail {

bool warp_avx512_available();

// Output row y of one batch item: image_b [C, H, W]; flow_x, flow_y point at the row in the
// flow's two planes; out_row at the row in channel 0 of the output.
void warp_forward_row_avx512(const float* image_b, const float* flow_x, const float* flow_y,
                             float* out_row, std::int64_t y, std::int64_t C, std::int64_t H,
                             std::int64_t W, bool border);

// Row y's share of the backward: grad_row points at the row in channel 0 of grad_out;
// grad_image_b [C, H, W] is accumulated into; grad_flow_x/_y (the row) are overwritten.
void warp_backward_row_avx512(const float* grad_row, const float* image_b, const float* flow_x,
                              const float* flow_y, float* grad_image_b, float* grad_flow_x,
                              float* grad_flow_y, std::int64_t y, std::int64_t C, std::int64_t H,
                              std::int64_t W, bool border);

}  // namespace perceptcore::detail
