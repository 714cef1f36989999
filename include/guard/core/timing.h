// Small timing helpers shared by the benchmarks (ratios are measured side by
// side in one process, never asserted by tests).
#pragma once

#include <algorithm>
#include <chrono>
#include <string>
#include <vector>

namespace guard {

// Median wall time in milliseconds of reps calls of f, after one warm-up call.
template <typename F>
double median_ms(int reps, F&& f) {
  std::vector<double> t;
  f();  // warm-up
  for (int r = 0; r < reps; ++r) {
    const auto a = std::chrono::steady_clock::now();
    f();
    t.push_back(std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - a).count());
  }
  std::sort(t.begin(), t.end());
  return t.empty() ? 0.0 : t[t.size() / 2];
}

// The BLAS libblas.so.3 resolved to in this process: "openblas-openmp",
// "openblas-pthread", "openblas", "reference", "blis" or "unknown" (read
// from /proc/self/maps).
std::string active_blas();

}  // namespace guard
