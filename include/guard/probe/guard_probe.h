// The GUARD probe of one episode (paper sections 3.2-3.5 end to end): at each
// chunk-generation step, saliency over the KV cache, modality-balanced
// selection, mean-ablated caches, one batched counterfactual denoising step,
// and the diagnostic vector x_t = [S, B, E, G, theta, c, b].
//
// What is fixed (config) is separate from per-episode state (probe noise xi,
// random-selection stream, calibration, warnings), renewed by reset().
// Several probes (e.g. different rho or modes) can observe one SaliencyPass,
// so every variant sees the same rollout.
#pragma once

#include <ATen/core/Tensor.h>

#include <array>
#include <cstdint>
#include <random>
#include <string>
#include <vector>

#include "guard/core/action_head.h"
#include "guard/probe/calibration.h"
#include "guard/probe/config.h"
#include "guard/probe/diagnostics.h"
#include "guard/probe/saliency.h"
#include "guard/probe/selection.h"
#include "guard/probe/warnings.h"

namespace guard {

// Names of the seven features, in order.
constexpr std::array<const char*, 7> kGuardFeatureNames = {"S", "B", "E", "G", "theta", "c", "b"};
// Index of each feature in x_t: sensitivity S, modality bias B, attention entropy E,
// grounding efficiency G, the threshold theta, the calibration flag c and the
// low-sensitivity event b (kGuardFeatureB is b, the event; the bias is kGuardFeatureBias).
constexpr int kGuardFeatureS = 0;
constexpr int kGuardFeatureBias = 1;
constexpr int kGuardFeatureE = 2;
constexpr int kGuardFeatureG = 3;
constexpr int kGuardFeatureTheta = 4;
constexpr int kGuardFeatureC = 5;
constexpr int kGuardFeatureB = 6;

struct ProbeStep {
  std::int64_t t = 0;  // chunk-generation step within the episode
  double S = 0, B = 0, E = 0, G = 0, theta = 0;
  int c = 1, b = 0;
  // Raw probe outputs.
  double norm_plus = 0, diff_vis = 0, diff_lang = 0, diff_both = 0;
  Selection selection;  // the ablated positions, in rank order
  bool ok = true;       // false when the input or a response was not finite
  std::string error;    // why ok is false

  // x_t = [S, B, E, G, theta, c, b].
  std::array<double, 7> features() const { return {S, B, E, G, theta, double(c), double(b)}; }
};

class GuardProbe {
 public:
  // Validates config (throws std::invalid_argument listing every problem).
  explicit GuardProbe(const ProbeConfig& config);

  // Starts an episode: probe noise xi and the random-selection stream are
  // drawn from (config.seed, episode_seed); calibration and warnings restart.
  void reset(std::uint64_t episode_seed);

  // One chunk-generation step: samples A_t from noise (1, H, A) with the
  // saliency pass, then observes it. The chunk to execute is pass_out->actions.
  ProbeStep step(FlowActionHead& head, const KVCache& cache, const at::Tensor& noise,
                 SaliencyPass* pass_out = nullptr);

  // Probes a saliency pass computed elsewhere (shared by several probes).
  // Structural problems of the cache (shapes, labels, an empty modality)
  // throw std::invalid_argument; non-finite cache entries or responses give a
  // step with ok = false, NaN diagnostics and b = 0, counted in warnings().
  ProbeStep observe(FlowActionHead& head, const KVCache& cache, const SaliencyPass& pass);

  // observe() of several probes (e.g. rho or selection variants) in one
  // velocity call of batch 1 + 3P: [Z, then Z^-vis, Z^-lang, Z^-both of each
  // probe]; the original response is shared. Equals each probe's observe() up
  // to float rounding of the larger batch. Probes whose lambda_p or probe
  // noise differ from the first one's are observed one by one.
  static std::vector<ProbeStep> observe_all(const std::vector<GuardProbe*>& probes, FlowActionHead& head,
                                            const KVCache& cache, const SaliencyPass& pass);

  // Diagnostics and calibration of responses computed elsewhere (e.g. the
  // token-embedding target, whose counterfactual caches come from re-running
  // the VLM), with the selection that produced them.
  ProbeStep observe_responses(const ProbeResponses& responses, Selection selection);

  // The episode's probe noise xi, drawn on first use with the chunk's shape.
  const at::Tensor& probe_noise_for(const at::Tensor& actions);

  const ProbeConfig& config() const { return config_; }
  const ProbeWarnings& warnings() const { return warnings_; }
  const OnlineCalibration& calibration() const { return calibration_; }
  // The episode's probe noise xi (1, H, A); undefined before the first step.
  const at::Tensor& probe_noise() const { return xi_; }

 private:
  ProbeStep failed_step(const std::string& why);

  ProbeConfig config_;
  OnlineCalibration calibration_;
  ProbeWarnings warnings_;
  std::uint64_t xi_seed_ = 0;
  std::mt19937_64 rng_;
  at::Tensor xi_;
};

// Mixes two seeds into one (splitmix64 finaliser), for deriving streams.
std::uint64_t mix_seed(std::uint64_t a, std::uint64_t b);

}  // namespace guard
