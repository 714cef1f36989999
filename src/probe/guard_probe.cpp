#include "guard/probe/guard_probe.h"

#include <torch/torch.h>

#include <cmath>
#include <limits>
#include <vector>

#include "guard/core/flow_sampler.h"
#include "guard/probe/ablation.h"
#include "guard/probe/counterfactual_probe.h"

namespace guard {

std::uint64_t mix_seed(std::uint64_t a, std::uint64_t b) {
  std::uint64_t z = a + 0x9E3779B97F4A7C15ull * (b + 1);
  z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9ull;
  z = (z ^ (z >> 27)) * 0x94D049BB133111EBull;
  return z ^ (z >> 31);
}

GuardProbe::GuardProbe(const ProbeConfig& config) : config_(config), calibration_(config) { reset(0); }

void GuardProbe::reset(std::uint64_t episode_seed) {
  calibration_.reset();
  warnings_ = ProbeWarnings{};
  xi_seed_ = mix_seed(config_.seed, mix_seed(episode_seed, 1));
  rng_.seed(mix_seed(config_.seed, mix_seed(episode_seed, 2)));
  xi_ = at::Tensor();
}

ProbeStep GuardProbe::step(FlowActionHead& head, const KVCache& cache, const at::Tensor& noise,
                           SaliencyPass* pass_out) {
  const auto structural = cache.problems(/*check_finite=*/false);
  if (!structural.empty()) throw std::invalid_argument(structural.front());
  SaliencyPass pass = saliency_pass(head, cache, noise, config_.n_flow_steps, config_.grad_steps(), &warnings_);
  ProbeStep s = observe(head, cache, pass);
  if (pass_out) *pass_out = std::move(pass);
  return s;
}

ProbeStep GuardProbe::failed_step(const std::string& why) {
  const double nan = std::numeric_limits<double>::quiet_NaN();
  ProbeStep s;
  s.t = calibration_.step();
  const auto cal = calibration_.update(nan, nan, &warnings_);
  s.S = s.B = s.E = s.G = nan;
  s.norm_plus = s.diff_vis = s.diff_lang = s.diff_both = nan;
  s.theta = cal.theta;
  s.c = cal.c;
  s.b = 0;
  s.ok = false;
  s.error = why;
  return s;
}

ProbeStep GuardProbe::observe(FlowActionHead& head, const KVCache& cache, const SaliencyPass& pass) {
  const auto structural = cache.problems(/*check_finite=*/false);
  if (!structural.empty()) throw std::invalid_argument(structural.front());
  if (!cache.all_finite()) {
    ++warnings_.nonfinite_cache;
    return failed_step("non-finite (NaN or Inf) entries in the KV cache");
  }
  Selection sel = select_salient(pass.saliency, cache, config_, &rng_);
  KVCache batch4 = counterfactual_batch(cache, sel);
  ProbeResponses r = counterfactual_probe(head, batch4, pass.actions, probe_noise_for(pass.actions), config_.lambda_p);
  return observe_responses(r, std::move(sel));
}

std::vector<ProbeStep> GuardProbe::observe_all(const std::vector<GuardProbe*>& probes, FlowActionHead& head,
                                               const KVCache& cache, const SaliencyPass& pass) {
  std::vector<ProbeStep> out(probes.size());
  if (probes.empty()) return out;
  const auto structural = cache.problems(/*check_finite=*/false);
  if (!structural.empty()) throw std::invalid_argument(structural.front());
  if (!cache.all_finite()) {
    for (std::size_t p = 0; p < probes.size(); ++p) {
      ++probes[p]->warnings_.nonfinite_cache;
      out[p] = probes[p]->failed_step("non-finite (NaN or Inf) entries in the KV cache");
    }
    return out;
  }
  torch::NoGradGuard no_grad;
  const at::Tensor& xi = probes[0]->probe_noise_for(pass.actions);
  const double lambda_p = probes[0]->config_.lambda_p;
  std::vector<std::size_t> batched;
  std::vector<Selection> selections;
  for (std::size_t p = 0; p < probes.size(); ++p) {
    GuardProbe& g = *probes[p];
    const at::Tensor& xp = g.probe_noise_for(pass.actions);
    if (g.config_.lambda_p != lambda_p || !(xp.data_ptr() == xi.data_ptr() || xp.equal(xi))) {
      out[p] = g.observe(head, cache, pass);
      continue;
    }
    selections.push_back(select_salient(pass.saliency, cache, g.config_, &g.rng_));
    batched.push_back(p);
  }
  if (batched.empty()) return out;
  const auto responses =
      counterfactual_probe_many(head, counterfactual_batch_many(cache, selections), pass.actions, xi, lambda_p);
  for (std::size_t j = 0; j < batched.size(); ++j)
    out[batched[j]] = probes[batched[j]]->observe_responses(responses[j], std::move(selections[j]));
  return out;
}

const at::Tensor& GuardProbe::probe_noise_for(const at::Tensor& actions) {
  if (!xi_.defined()) xi_ = gaussian_noise(actions.sizes().vec(), xi_seed_);
  return xi_;
}

ProbeStep GuardProbe::observe_responses(const ProbeResponses& r, Selection sel) {
  if (!std::isfinite(r.norm_plus) || !std::isfinite(r.diff_vis) || !std::isfinite(r.diff_lang) ||
      !std::isfinite(r.diff_both)) {
    ++warnings_.nonfinite_response;
    ProbeStep s = failed_step("non-finite probe response");
    s.selection = std::move(sel);
    return s;
  }
  const Diagnostics d = compute_diagnostics(r, config_.eps, &warnings_);

  ProbeStep s;
  s.t = calibration_.step();
  const auto cal = calibration_.update(d.S, d.E, &warnings_);
  s.S = d.S;
  s.B = d.B;
  s.E = d.E;
  s.G = d.G;
  s.theta = cal.theta;
  s.c = cal.c;
  s.b = cal.b;
  s.norm_plus = r.norm_plus;
  s.diff_vis = r.diff_vis;
  s.diff_lang = r.diff_lang;
  s.diff_both = r.diff_both;
  s.selection = std::move(sel);
  return s;
}

}  // namespace guard
