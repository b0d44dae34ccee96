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

// The part of libgomp's stable ABI that a parallel region needs.
struct OpenMP {
  void (*parallel)(void (*)(void*), void*, unsigned, unsigned) = nullptr;  // GOMP_parallel
  bool found() const { return parallel != nullptr; }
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
  if (found.found()) {
    static std::once_flag once;
    std::call_once(once, [&] { runtime = found; cached.store(true, std::memory_order_release); });
  }
  return found;
}

}  // namespace detail

// Calls fn(begin, end) on disjoint chunks covering [0, n), on at most num_threads threads and
// with at least min_chunk items a chunk. The chunks, up to kChunksPerThread a thread, are fixed
// by n, num_threads and min_chunk alone, and handed out as threads come free: a thread that
// starts late (on a shared virtual machine a core can take milliseconds to come back from idle)
// takes fewer, where a fixed share each would make the call wait for it. The first exception
// thrown by any chunk is rethrown here once every chunk has finished.
inline constexpr std::int64_t kChunksPerThread = 8;

template <class Fn>
void parallel_for(std::int64_t n, int num_threads, std::int64_t min_chunk, Fn&& fn) {
  if (n <= 0) return;
  const std::int64_t grain = std::max<std::int64_t>(min_chunk, 1);
  const std::int64_t most = (n + grain - 1) / grain;
  const std::int64_t threads = std::min<std::int64_t>(std::max(num_threads, 1), most);
  if (threads <= 1) {
    fn(std::int64_t{0}, n);
    return;
  }
  const std::int64_t chunks = std::min(threads * kChunksPerThread, most);
  std::atomic<std::int64_t> next{0};
  std::exception_ptr error;
  std::mutex error_mutex;
  auto run = [&] {
    for (std::int64_t c = next.fetch_add(1); c < chunks; c = next.fetch_add(1)) {
      try {
        fn(n * c / chunks, n * (c + 1) / chunks);
      } catch (...) {
        std::lock_guard<std::mutex> lock(error_mutex);
        if (!error) error = std::current_exception();
      }
    }
  };
  const detail::OpenMP openmp = detail::loaded_openmp();
  if (openmp.found()) {
    // A team may come out smaller than asked (nested regions): its threads share the chunks.
    openmp.parallel([](void* body) { (*static_cast<decltype(run)*>(body))(); }, &run,
                    static_cast<unsigned>(threads), 0);
  } else {
    std::vector<std::thread> workers;
    workers.reserve(static_cast<std::size_t>(threads - 1));
    for (std::int64_t t = 1; t < threads; ++t) workers.emplace_back(run);
    run();
    for (auto& w : workers) w.join();
  }
  if (error) std::rethrow_exception(error);
}

}  // namespace perceptcore
