// A minimal fork-join loop over contiguous chunks. The thread count comes from the caller
// (Python passes torch.get_num_threads()), so the core never owns a thread pool of its own.
#pragma once

#include <algorithm>
#include <cstdint>
#include <exception>
#include <mutex>
#include <thread>
#include <vector>

namespace perceptcore {

// Calls fn(begin, end) on disjoint chunks covering [0, n), on at most num_threads threads and
// with at least min_chunk items a chunk. The calling thread runs the first chunk. The first
// exception thrown by any chunk is rethrown here after every thread has joined.
template <class Fn>
void parallel_for(std::int64_t n, int num_threads, std::int64_t min_chunk, Fn&& fn) {
  if (n <= 0) return;
  const std::int64_t by_size = (n + std::max<std::int64_t>(min_chunk, 1) - 1) /
                               std::max<std::int64_t>(min_chunk, 1);
  const std::int64_t chunks = std::min<std::int64_t>(std::max(num_threads, 1), by_size);
  if (chunks <= 1) {
    fn(std::int64_t{0}, n);
    return;
  }
  std::exception_ptr error;
  std::mutex error_mutex;
  auto run = [&](std::int64_t c) {
    try {
      fn(n * c / chunks, n * (c + 1) / chunks);
    } catch (...) {
      std::lock_guard<std::mutex> lock(error_mutex);
      if (!error) error = std::current_exception();
    }
  };
  std::vector<std::thread> workers;
  workers.reserve(static_cast<std::size_t>(chunks - 1));
  for (std::int64_t c = 1; c < chunks; ++c) workers.emplace_back(run, c);
  run(0);
  for (auto& w : workers) w.join();
  if (error) std::rethrow_exception(error);
}

}  // namespace perceptcore
