#include "guard/testing/synthetic_rollouts.h"

#include <algorithm>
#include <cmath>
#include <nlohmann/json.hpp>
#include <random>

#include "guard/io/hdf5.h"
#include "guard/probe/calibration.h"
#include "guard/rollout/episode_record.h"
#include "guard/rollout/rollout_config.h"

namespace guard::eval {

int write_synthetic_rollouts(const std::string& path, const SyntheticRolloutConfig& c) {
  constexpr int N = 12, E = 8, K = 2, W = 6, B = 4, H = 5;
  std::mt19937_64 rng(c.seed);
  std::normal_distribution<double> g(0.0, 1.0);
  std::uniform_real_distribution<double> u(0.0, 1.0);
  auto f = io::Hdf5File::open(path, io::FileMode::kCreate);
  f.set_attr("format", "guard-rollouts");
  f.set_attr("version", 1);
  f.set_attr("suite", "synthetic");
  f.set_attr("seed", static_cast<std::int64_t>(c.seed));
  f.set_attr("episodes_per_task", c.episodes_per_task);
  f.set_attr("n_tasks", c.n_tasks);
  ProbeConfig pc;
  pc.calib_start = c.calib_start;
  pc.calib_end = c.calib_end;
  const auto variants = rollout::default_variants();
  {
    // a run fingerprint as rollout_fingerprint writes it (the synthetic "policy" executes 2 actions per chunk)
    nlohmann::json vs = nlohmann::json::array();
    for (const auto& v : variants)
      vs.push_back({{"name", v.name}, {"rho", v.rho}, {"selection", selection_mode_name(v.selection)},
                    {"embedding_target", v.embedding_target}});
    const nlohmann::json fp = {
        {"format_version", 2}, {"suite", "synthetic"}, {"episodes_per_task", c.episodes_per_task}, {"seed", c.seed},
        {"variants", vs},
        {"probe",
         {{"lambda_p", pc.lambda_p}, {"gamma", pc.gamma}, {"mu", pc.mu}, {"calib_start", pc.calib_start},
          {"calib_end", pc.calib_end}, {"eps", pc.eps}, {"saliency_steps", pc.saliency_steps}, {"seed", pc.seed}}},
        {"policy", "synthetic-" + std::to_string(c.seed)}, {"n_action_steps", 2}, {"n_flow_steps", pc.n_flow_steps},
        {"threads", 1}, {"gripper", "binary"}};
    f.set_attr("version", 2);
    f.set_attr("fingerprint", fp.dump());
  }
  auto data = f.create_group("data");
  int n = 0;
  for (int task = 0; task < c.n_tasks; ++task) {
    const double task_offset = 0.3 * g(rng);  // per-task shift of the embedding
    for (int k = 0; k < c.episodes_per_task; ++k, ++n) {
      rollout::EpisodeRecord r;
      r.global_index = n;
      r.task_id = task;
      r.task_name = "task_" + std::to_string(task);
      r.instruction = "synthetic task " + std::to_string(task);
      r.seed = rollout::episode_seed(c.seed, n);
      r.success = u(rng) >= c.failure_rate;
      int T = c.min_chunks + static_cast<int>(rng() % static_cast<std::uint64_t>(c.max_chunks - c.min_chunks + 1));
      if (c.failure_extra_chunks >= 0 && !r.success) T = c.max_chunks + c.failure_extra_chunks;
      r.n_chunks = T;
      r.length = T * 2;
      const int onset = c.calib_end + 1 + static_cast<int>(rng() % static_cast<std::uint64_t>(std::max(1, T - c.calib_end - 3)));
      auto failing = [&](int t) { return !r.success && t >= onset; };
      r.n_positions = N;
      for (int i = 0; i < N; ++i) r.kinds.push_back(i < 6 ? 0 : (i < 10 ? 1 : (i == 10 ? 2 : 3)));
      for (const auto& v : variants) {
        rollout::VariantStream vs;
        vs.name = v.name;
        vs.k_vis = 1;
        vs.k_lang = 1;
        // a weaker signal for the less informative variants, as the paper's Table 2 suggests
        const double strength = c.signal * (v.name == "kv_top_10" ? 1.0 : 0.6);
        OnlineCalibration cal(pc);
        for (int t = 0; t < T; ++t) {
          const double S = std::max(1e-3, 0.5 + 0.05 * g(rng) - (failing(t) ? 0.25 * strength : 0.0));
          const double Bv = std::exp(0.2 * g(rng) + (failing(t) ? 0.5 * strength : 0.0));
          const double Ev = 2.0 + 0.1 * g(rng) + (failing(t) ? 0.2 * strength : 0.0);
          const auto o = cal.update(S, Ev, nullptr);
          for (double x : {S, Bv, Ev, S / Ev, o.theta, double(o.c), double(o.b)}) vs.features.push_back(x);
          for (double x : {1.0, 0.1, 0.1, S}) vs.norms.push_back(x);
          vs.selected_visual.push_back(t % 6);
          vs.selected_language.push_back(6 + t % 4);
          vs.ok.push_back(1);
        }
        r.variants.push_back(std::move(vs));
      }
      r.embed_dim = E;
      r.flow_steps = K;
      r.expert_width = W;
      r.n_samples = B;
      r.horizon = H;
      r.n_action_steps = 2;  // STAC's overlap: H - k = 3 steps
      for (int t = 0; t < T; ++t) {
        for (int i = 0; i < N; ++i) {
          r.saliency.push_back(static_cast<float>(std::abs(g(rng))));
          r.embedding_saliency.push_back(static_cast<float>(std::abs(g(rng))));
        }
        const double shift = failing(t) ? 1.2 * c.signal : 0.0;
        for (int d = 0; d < E; ++d) r.prefix_embedding.push_back(static_cast<float>(g(rng) + task_offset + (d < 4 ? shift : 0)));
        for (int d = 0; d < K * W; ++d) r.pre_velocity.push_back(static_cast<float>(g(rng) + shift));
        const double spread = 0.1 + (failing(t) ? 0.4 * c.signal : 0.0);
        double tcp[3] = {0.5, 0.0, 0.1};
        for (int d = 0; d < 3; ++d) r.tcp.push_back(static_cast<float>(tcp[d]));
        for (int b = 0; b < B; ++b) {
          double p[3] = {tcp[0], tcp[1], tcp[2]};
          for (int h = 0; h < H; ++h) {
            for (int d = 0; d < 4; ++d) {
              const double a = std::clamp(0.3 + spread * g(rng), -1.0, 1.0);
              r.sampled_chunks.push_back(static_cast<float>(a));
              if (d < 3) {
                p[d] += a * 0.015;
              }
            }
            for (int d = 0; d < 3; ++d) r.sampled_ee.push_back(static_cast<float>(p[d]));
          }
        }
        for (int h = 0; h < H; ++h)
          for (int d = 0; d < 4; ++d) r.executed_chunk.push_back(0.3f);
        for (int s = 0; s < rollout::kNumTimings; ++s) r.timing_ms.push_back(1.0);
      }
      rollout::write_episode(data, r);
    }
  }
  f.close();
  return n;
}

}  // namespace guard::eval
