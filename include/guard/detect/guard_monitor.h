// GUARD online, per chunk: the probe (saliency, counterfactual caches, the
// diagnostic vector x_t) feeding the fitted detector (score q_t, band tau_t,
// alarm). The fixed part is a const DetectorBundle, loaded once and shared;
// a Monitor is the per-episode state over it (reset() at every episode), as
// llama.cpp's model / context or LeRobot's policy.reset() / select_action().
//
//   const auto bundle = guard::load_detector_bundle("my_detector");
//   guard::Monitor monitor(bundle);
//   monitor.reset(episode_seed);
//   for (each chunk step) {
//     guard::MonitorStep s = monitor.step(head, cache, noise);  // s.actions: the chunk to execute
//     if (s.alarm) stop_robot();
//   }
#pragma once

#include <ATen/core/Tensor.h>

#include <array>
#include <condition_variable>
#include <cstddef>
#include <cstdint>
#include <exception>
#include <memory>
#include <mutex>
#include <string>
#include <thread>

#include "guard/detect/detector_bundle.h"
#include "guard/detect/monitor.h"
#include "guard/probe/guard_probe.h"

namespace guard {

// What one chunk step gives.
struct MonitorStep {
  std::size_t t = 0;              // chunk step since reset()
  at::Tensor actions;             // (1, H, A) the chunk to execute, in the policy's space (undefined from observe())
  std::array<double, 7> x{};      // [S, B, E, G, theta, c, b] (NaN where the probe failed)
  double q = 0.0;                 // score q_t (mean classifier probability over the causal window)
  double tau = 0.0;               // band tau_t; NaN while calibrating
  bool calibrating = false;       // c_t = 1: no alarm
  bool alarm = false;             // q_t > tau_t at this step
  bool alarmed = false;           // some step since reset() alarmed
  bool ok = true;                 // false when the probe met non-finite values (counted, the loop goes on)
  std::string warning;            // why ok is false
};

class Monitor {
 public:
  // Per-episode state over bundle (which must outlive it); options as MonitorState's.
  explicit Monitor(const DetectorBundle& bundle, const MonitorOptions& options = {});
  // Starts an episode: probe noise and streams from (probe seed, episode_seed), an empty window.
  void reset(std::uint64_t episode_seed);
  // One chunk step: samples the chunk from noise (1, H, A) with GUARD's saliency
  // pass under cache, probes it, and scores x_t. Same numbers as the offline
  // evaluation of the recorded stream (Detector::score_curve / alarm).
  MonitorStep step(FlowActionHead& head, const KVCache& cache, const at::Tensor& noise);
  // Scores a probe step computed elsewhere (e.g. by the rollout runner, which
  // shares one saliency pass between probe variants).
  MonitorStep observe(const ProbeStep& probe_step);

  // The bundle it reads.
  const DetectorBundle& bundle() const { return *bundle_; }
  // The probe (its warnings count non-finite steps).
  const GuardProbe& probe() const { return probe_; }
  // The detector's per-episode state (steps, first alarm).
  const MonitorState& state() const { return state_; }

 private:
  const DetectorBundle* bundle_;
  GuardProbe probe_;
  MonitorState state_;
};

// GUARD off the control path: the loop samples and executes chunk t itself
// (plain sampling, no autograd) while a worker thread runs chunk t's saliency
// pass, probe and detector step on the same cache and noise (so on the same
// chunk: the worker's saliency pass samples it again, bit for bit). The loop
// collects the result before it generates chunk t + 1 (result()); when the
// worker is not done yet, result() blocks and reports how long it waited.
//
//   guard::AsyncMonitor monitor(bundle);
//   monitor.reset(seed);
//   for (t = 0; !done; ++t) {
//     if (t > 0 && monitor.result().alarm) stop();   // chunk t-1's alarm, before chunk t
//     cache = encode(obs);  chunk = sample(head, cache, noise_t);   // the loop's own call
//     monitor.submit(head, cache, noise_t);                         // returns at once
//     execute(chunk);
//   }
// The head must allow concurrent forward calls (SmolVLA's expert does: it holds
// no per-call state). The worker uses one libtorch thread.
class AsyncMonitor {
 public:
  explicit AsyncMonitor(const DetectorBundle& bundle, const MonitorOptions& options = {});
  ~AsyncMonitor();
  AsyncMonitor(const AsyncMonitor&) = delete;
  AsyncMonitor& operator=(const AsyncMonitor&) = delete;

  // Starts an episode (waits for a step in flight first).
  void reset(std::uint64_t episode_seed);
  // Hands chunk t (cache and noise (1, H, A)) to the worker and returns; the
  // previous step's result must have been collected. Throws std::logic_error otherwise.
  void submit(FlowActionHead& head, const KVCache& cache, const at::Tensor& noise);
  // The submitted step's result (blocks until the worker has it; rethrows its error).
  MonitorStep result();
  // True when a submitted step's result is ready (or nothing is in flight).
  bool ready() const;
  // Milliseconds result() spent blocked since construction, and how many calls blocked.
  double waited_ms() const { return waited_ms_; }
  int waits() const { return waits_; }

 private:
  void work();

  Monitor monitor_;
  mutable std::mutex mu_;
  std::condition_variable cv_;
  bool stop_ = false, has_job_ = false, has_result_ = false, collected_ = true;
  FlowActionHead* head_ = nullptr;
  KVCache cache_;
  at::Tensor noise_;
  MonitorStep result_;
  std::exception_ptr error_;
  double waited_ms_ = 0.0;
  int waits_ = 0;
  std::thread worker_;  // last: started in the constructor, it reads every member above
};

}  // namespace guard
