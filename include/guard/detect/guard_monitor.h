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
#include <cstddef>
#include <cstdint>
#include <string>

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

}  // namespace guard
