// Private to the intrinsics warp kernels (warp_avx512.cpp, warp_avx2.cpp): their working buffers
// and the interleaved copy of the image, [groups, H, W, 4], that both read their samples from.
#pragma once

#include <cstddef>
#include <cstdint>
#include <memory>
#include <vector>

#include "warp_simd.hpp"

namespace perceptcore::detail {

// A kernel's working buffer. Up to kKeptBytes it is the thread's own, kept across calls (the
// OpenMP workers live on) so that it is not paged in afresh each time; a larger one, for a large
// image, lives for the call only, so that no thread holds on to it. slot tells apart the
// buffers one kernel needs at once.
class Scratch {
 public:
  static constexpr std::size_t kKeptBytes = std::size_t{8} << 20;

  Scratch(int slot, std::size_t floats) {
    if (floats * sizeof(float) > kKeptBytes) {
      own_.reset(new float[floats]);  // uninitialised: a forward call touches only the rows it samples
      data_ = own_.get();
      return;
    }
    thread_local std::vector<float> kept[2];
    std::vector<float>& buffer = kept[slot];
    if (buffer.size() < floats) buffer.resize(floats);
    data_ = buffer.data();
  }
  float* data() const { return data_; }

 private:
  std::unique_ptr<float[]> own_;
  float* data_;
};

// Image channels in groups of four, [groups, H, W, 4], filled a row at a time on demand by
// fill(image, C, H, W, data, begin, end), which writes rows [begin, end) of every group.
template <class Fill>
class Interleaved {
 public:
  Interleaved(const float* image, std::int64_t C, std::int64_t H, std::int64_t W, float* data)
      : image_(image), C_(C), H_(H), W_(W), data_(data) {}

  std::int64_t groups() const { return (C_ + 3) / 4; }
  const float* group(std::int64_t g) const { return data_ + g * H_ * W_ * 4; }

  // Makes rows [begin, end) available; the filled rows stay one contiguous range.
  void cover(std::int64_t begin, std::int64_t end) {
    if (begin_ == end_) {
      Fill::rows(image_, C_, H_, W_, data_, begin, end);
      begin_ = begin;
      end_ = end;
      return;
    }
    if (begin < begin_) {
      Fill::rows(image_, C_, H_, W_, data_, begin, begin_);
      begin_ = begin;
    }
    if (end > end_) {
      Fill::rows(image_, C_, H_, W_, data_, end_, end);
      end_ = end;
    }
  }

 private:
  const float* image_;
  std::int64_t C_, H_, W_;
  float* data_;
  std::int64_t begin_ = 0, end_ = 0;
};

}  // namespace perceptcore::detail
