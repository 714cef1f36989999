// Runs episodes on `jobs` worker threads that share one frozen policy.
// Episodes are independent and fully determined by their global index, so
// the threads change only the completion order. `run(i)` runs concurrently;
// `done(i, result)` is serialised under one lock (HDF5 writes, counters,
// progress). The first exception stops the remaining work and is rethrown
// after every worker has finished.
#pragma once

#include <atomic>
#include <exception>
#include <mutex>
#include <thread>
#include <vector>

namespace guard::rollout::detail {

template <class Run, class Done>
void run_episode_pool(const std::vector<int>& indices, int jobs, Run run, Done done) {
  std::atomic<std::size_t> next{0};
  std::atomic<bool> stop{false};
  std::mutex lock;
  std::exception_ptr error;
  auto worker = [&] {
    while (!stop.load()) {
      const std::size_t k = next.fetch_add(1);
      if (k >= indices.size()) return;
      try {
        auto result = run(indices[k]);
        std::lock_guard<std::mutex> g(lock);
        if (!stop.load()) done(indices[k], result);
      } catch (...) {
        std::lock_guard<std::mutex> g(lock);
        if (!error) error = std::current_exception();
        stop.store(true);
      }
    }
  };
  const int n = std::max(1, std::min<int>(jobs, static_cast<int>(indices.size())));
  if (n == 1) {
    worker();
  } else {
    std::vector<std::thread> pool;
    for (int j = 0; j < n; ++j) pool.emplace_back(worker);
    for (auto& t : pool) t.join();
  }
  if (error) std::rethrow_exception(error);
}

}  // namespace guard::rollout::detail
