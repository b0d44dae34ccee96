// Bilinear warping of images by a dense pixel flow, with its reverse- and forward-mode derivatives.
//
// out[b, c, y, x] = bilinear(image[b, c], y + flow[b, 1, y, x], x + flow[b, 0, y, x]), with the same
// values as torch's grid_sample(align_corners=True) on the equivalent grid. A sample whose position
// is not finite gives NaN in every channel (and NaN derivatives), so a bad flow never passes silently.
// Layouts are C-contiguous: image [B, C, H, W], flow [B, 2, H, W].
#pragma once

#include <cstdint>

namespace perceptcore {

enum class Padding : int {
  Border = 0,  // positions are clamped into the image (gradient zero where clamped)
  Zeros = 1,   // corners outside the image read as zero
};

// The float32 kernels this process uses: "avx512", "avx2" (intrinsics, by the CPU's features and
// at most what PERCEPTCORE_WARP_KERNEL names) or "portable". float64 always takes the portable ones.
const char* warp_kernel();

template <class T>
void warp_bilinear(const T* image, const T* flow, T* out, std::int64_t B, std::int64_t C,
                   std::int64_t H, std::int64_t W, Padding padding, int num_threads);

// Vector-Jacobian product. grad_image [B, C, H, W] is overwritten (not accumulated into);
// grad_flow [B, 2, H, W] likewise.
template <class T>
void warp_bilinear_backward(const T* grad_out, const T* image, const T* flow, T* grad_image,
                            T* grad_flow, std::int64_t B, std::int64_t C, std::int64_t H,
                            std::int64_t W, Padding padding, int num_threads);

// Jacobian-vector products for V tangents at once, sharing the sampling weights:
// out [V, B, C, H, W] = d warp(image, flow) along (image_tangent [V, B, C, H, W],
// flow_tangent [V, B, 2, H, W]). Either tangent may be null, meaning zero.
template <class T>
void warp_bilinear_jvp(const T* image, const T* flow, const T* image_tangent,
                       const T* flow_tangent, T* out, std::int64_t V, std::int64_t B,
                       std::int64_t C, std::int64_t H, std::int64_t W, Padding padding,
                       int num_threads);

}  // namespace perceptcore
