// Synthetic rollouts carrying every baseline stream, with injected failure anomalies.
#include "guard/testing/synthetic_features.h"

#include <algorithm>
#include <cmath>
#include <random>
#include <stdexcept>

namespace guard::baselines {

std::vector<std::string> SyntheticConfig::problems() const {
  std::vector<std::string> p;
  if (n_rollouts < 1) p.push_back("n_rollouts must be >= 1");
  if (!(fail_fraction >= 0.0 && fail_fraction <= 1.0)) p.push_back("fail_fraction must be in [0, 1]");
  if (n_tasks < 1) p.push_back("n_tasks must be >= 1");
  if (min_steps < 2 || max_steps < min_steps) p.push_back("need 2 <= min_steps <= max_steps");
  if (embed_dim < 1 || flow_steps < 1 || horizon < 2 || width < 1 || samples < 1 || action_dim < 2)
    p.push_back("dimensions must be positive (horizon >= 2, action_dim >= 2)");
  if (execution_horizon < 1 || execution_horizon >= horizon) p.push_back("execution_horizon must be in [1, horizon - 1]");
  if (!(onset_fraction >= 0.0 && onset_fraction < 1.0)) p.push_back("onset_fraction must be in [0, 1)");
  if (calib_steps < 0) p.push_back("calib_steps must be >= 0");
  return p;
}

RolloutSet make_synthetic_rollouts(const SyntheticConfig& cfg) {
  const auto prob = cfg.problems();
  if (!prob.empty()) throw std::invalid_argument("synthetic rollouts: " + prob.front());
  std::mt19937_64 gen(cfg.seed);
  std::normal_distribution<double> N01(0.0, 1.0);
  std::uniform_int_distribution<int> len(cfg.min_steps, cfg.max_steps);
  const int D = cfg.embed_dim, K = cfg.flow_steps, H = cfg.horizon, W = cfg.width, B = cfg.samples,
            A = cfg.action_dim, k = cfg.execution_horizon;
  // fixed anomaly directions (unit norm) and per-task means
  auto unit = [&](int n) {
    std::vector<double> v(static_cast<std::size_t>(n));
    double s = 0.0;
    for (auto& x : v) {
      x = N01(gen);
      s += x * x;
    }
    for (auto& x : v) x /= std::sqrt(s);
    return v;
  };
  const auto dir_e = unit(D), dir_w = unit(W);
  std::vector<std::vector<double>> task_mean;
  for (int t = 0; t < cfg.n_tasks; ++t) {
    auto m = unit(D);
    for (auto& x : m) x *= 0.5;
    task_mean.push_back(m);
  }
  const int n_fail = static_cast<int>(std::lround(cfg.fail_fraction * cfg.n_rollouts));
  RolloutSet set;
  for (int i = 0; i < cfg.n_rollouts; ++i) {
    // interleave labels so any prefix of the set has both classes
    const bool failed = n_fail > 0 && (static_cast<long>(i) * n_fail) / cfg.n_rollouts !=
                                          (static_cast<long>(i + 1) * n_fail) / cfg.n_rollouts;
    RolloutFeatures r;
    r.id = "rollout_" + std::to_string(i);
    r.task_id = i % cfg.n_tasks;
    r.failed = failed;
    const int T = len(gen);
    const int onset = static_cast<int>(std::lround(cfg.onset_fraction * T));
    auto& emb = r.streams[streams::kEmbedding];
    emb.step_shape = {D};
    auto& pv = r.streams[streams::kPreVelocity];
    if (cfg.pool_pre_velocity) pv.step_shape = {K, W};
    else pv.step_shape = {K, H, W};
    auto& as = r.streams[streams::kActionSamples];
    as.step_shape = {B, H, A};
    auto& ee = r.streams[streams::kEeSamples];
    ee.step_shape = {B, H, 3};
    auto& ex = r.streams[streams::kExecutedChunk];
    ex.step_shape = {H, A};
    // a smooth nominal action trajectory a(s) over env steps s = t*k + h
    std::vector<double> phase(static_cast<std::size_t>(A)), freq(static_cast<std::size_t>(A));
    for (int a = 0; a < A; ++a) {
      phase[static_cast<std::size_t>(a)] = N01(gen);
      freq[static_cast<std::size_t>(a)] = 0.05 + 0.02 * std::abs(N01(gen));
    }
    auto nominal = [&](int s, int a) { return std::sin(freq[static_cast<std::size_t>(a)] * s + phase[static_cast<std::size_t>(a)]); };
    for (int t = 0; t < T; ++t) {
      const bool anom = failed && t >= onset;
      for (int d = 0; d < D; ++d)
        emb.data.push_back(static_cast<float>(task_mean[static_cast<std::size_t>(r.task_id)][static_cast<std::size_t>(d)] +
                                              N01(gen) * 0.3 + (anom ? cfg.shift * 0.3 * dir_e[static_cast<std::size_t>(d)] : 0.0)));
      // the horizon mean of H i.i.d. noise terms has std 0.3/sqrt(H): drawn directly when pooled
      const int Hp = cfg.pool_pre_velocity ? 1 : H;
      const double sd_pv = cfg.pool_pre_velocity ? 0.3 / std::sqrt(static_cast<double>(H)) : 0.3;
      for (int kk = 0; kk < K; ++kk)
        for (int h = 0; h < Hp; ++h)
          for (int w = 0; w < W; ++w)
            pv.data.push_back(static_cast<float>(sd_pv * N01(gen) + 0.1 * kk +
                                                 (anom ? cfg.shift * 0.3 * dir_w[static_cast<std::size_t>(w)] : 0.0)));
      // action samples: nominal chunk + noise; failures: a per-call random offset per sample and more noise
      std::vector<double> jump(static_cast<std::size_t>(A), 0.0);
      if (anom)
        for (auto& j : jump) j = cfg.inconsistency * N01(gen);
      for (int b = 0; b < B; ++b) {
        const double spread = anom ? cfg.inconsistency * 0.5 : 0.02;
        std::vector<double> off(static_cast<std::size_t>(A));
        for (auto& o : off) o = anom ? spread * N01(gen) : 0.0;
        for (int h = 0; h < H; ++h)
          for (int a = 0; a < A; ++a)
            as.data.push_back(static_cast<float>(nominal(t * k + h, a) + jump[static_cast<std::size_t>(a)] +
                                                 off[static_cast<std::size_t>(a)] + 0.02 * N01(gen)));
      }
      ex.data.insert(ex.data.end(), as.data.end() - static_cast<std::ptrdiff_t>(B * H * A),
                     as.data.end() - static_cast<std::ptrdiff_t>((B - 1) * H * A));
      // end-effector samples in a ~1 m workspace
      const double sd = anom ? cfg.ee_spread : 0.005;
      for (int b = 0; b < B; ++b) {
        std::array<double, 3> off{sd * N01(gen), sd * N01(gen), sd * N01(gen)};
        for (int h = 0; h < H; ++h)
          for (int a = 0; a < 3; ++a)
            ee.data.push_back(static_cast<float>(0.5 + 0.4 * nominal(t * k + h, a % A) + off[static_cast<std::size_t>(a)] +
                                                 0.002 * N01(gen)));
      }
    }
    if (cfg.with_guard_stream) {
      auto& g = r.streams[streams::kGuard];
      g.step_shape = {7};
      r.calib.assign(static_cast<std::size_t>(T), 0);
      for (int t = 0; t < T; ++t) {
        const bool cal = t < cfg.calib_steps, anom = failed && t >= onset;
        if (cal) r.calib[static_cast<std::size_t>(t)] = 1;
        const double S = 0.2 + 0.05 * N01(gen) + (anom ? 0.5 : 0.0);
        g.data.insert(g.data.end(), {static_cast<float>(S), static_cast<float>(0.1 * N01(gen)),
                                     static_cast<float>(0.3 + 0.05 * N01(gen) + (anom ? 0.3 : 0.0)),
                                     static_cast<float>(0.1 * N01(gen)), static_cast<float>(0.5 + 0.05 * N01(gen)),
                                     cal ? 1.0f : 0.0f, anom ? 1.0f : 0.0f});
      }
    }
    set.rollouts.push_back(std::move(r));
  }
  return set;
}

}  // namespace guard::baselines
