// A fork-join loop over contiguous chunks. The thread count comes from the caller (Python passes
// torch.get_num_threads()), and the threads are, where the process has one, those of the GNU
// OpenMP runtime already loaded into its global symbol scope: torch loads its libgomp so, and
// its workers spin for a while after every torch operation, so a second set of threads would
// fight them for the cores. The runtime is found by name at run time (dlsym), so the core
// neither links OpenMP nor knows of torch; without one it falls back to std::thread, and so
// does a forked child process, whose copy of libgomp would wait forever for the parent's team.
#pragma once

#include <dlfcn.h>
#include <pthread.h>

#include <algorithm>
#include <atomic>
#include <cstdint>
#include <exception>
#include <mutex>
#include <thread>
#include <vector>

namespace perceptcore {

namespace detail {

// The parts of libgomp's stable ABI that a parallel region needs.
struct OpenMP {
  void (*parallel)(void (*)(void*), void*, unsigned, unsigned) = nullptr;  // GOMP_parallel
  int (*thread_num)() = nullptr;                                            // omp_get_thread_num
  int (*num_threads)() = nullptr;                                           // omp_get_num_threads
  bool found() const { return parallel && thread_num && num_threads; }
};

inline std::atomic<bool> forked_child{false};
inline const bool fork_handler_registered =
    pthread_atfork(nullptr, nullptr, [] { forked_child.store(true); }) == 0;

// Looked up until found (the extension may load before the runtime does), then kept.
inline OpenMP loaded_openmp() {
  if (forked_child.load()) return {};
  static std::atomic<bool> cached{false};
  static OpenMP runtime;
  if (cached.load(std::memory_order_acquire)) return runtime;
  OpenMP found;
  found.parallel = reinterpret_cast<decltype(found.parallel)>(dlsym(RTLD_DEFAULT, "GOMP_parallel"));
  found.thread_num = reinterpret_cast<decltype(found.thread_num)>(dlsym(RTLD_DEFAULT, "omp_get_thread_num"));
  found.num_threads = reinterpret_cast<decltype(found.num_threads)>(dlsym(RTLD_DEFAULT, "omp_get_num_threads"));
  if (found.found()) {
    static std::once_flag once;
    std::call_once(once, [&] { runtime = found; cached.store(true, std::memory_order_release); });
  }
  return found;
}

}  // namespace detail

// Calls fn(begin, end) on disjoint chunks covering [0, n), on at most num_threads threads and
// with at least min_chunk items a chunk. The first exception thrown by any chunk is rethrown
// here once every chunk has finished.
template <class Fn>
void parallel_for(std::int64_t n, int num_threads, std::int64_t min_chunk, Fn&& fn) {
  if (n <= 0) return;
  const std::int64_t grain = std::max<std::int64_t>(min_chunk, 1);
  const std::int64_t chunks = std::min<std::int64_t>(std::max(num_threads, 1), (n + grain - 1) / grain);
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
  const detail::OpenMP openmp = detail::loaded_openmp();
  if (openmp.found()) {
    using Run = decltype(run);
    struct Region {
      Run* body;
      std::int64_t chunks;
      const detail::OpenMP* openmp;
    } region{&run, chunks, &openmp};
    // A team may come out smaller than asked (nested regions): its threads share the chunks.
    openmp.parallel(
        [](void* data) {
          auto* r = static_cast<Region*>(data);
          const int team = r->openmp->num_threads();
          for (std::int64_t c = r->openmp->thread_num(); c < r->chunks; c += team) (*r->body)(c);
        },
        &region, static_cast<unsigned>(chunks), 0);
  } else {
    std::vector<std::thread> workers;
    workers.reserve(static_cast<std::size_t>(chunks - 1));
    for (std::int64_t c = 1; c < chunks; ++c) workers.emplace_back(run, c);
    run(0);
    for (auto& w : workers) w.join();
  }
  if (error) std::rethrow_exception(error);
}

}  // namespace perceptcore
