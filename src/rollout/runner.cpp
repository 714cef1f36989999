#include "guard/rollout/runner.h"

#include <ATen/Parallel.h>
#include <torch/torch.h>

#include <algorithm>
#include <chrono>
#include <cstdio>
#include <filesystem>
#include <map>
#include <memory>
#include <set>
#include <sstream>
#include <stdexcept>
#include <thread>

#include <unistd.h>

#include <nlohmann/json.hpp>

#include "guard/core/flow_sampler.h"
#include "guard/detect/guard_monitor.h"
#include "guard/io/record_store.h"
#include "guard/probe/guard_probe.h"
#include "guard/rollout/closed_loop.h"
#include "guard/rollout/embedding_target.h"
#include "rollout/episode_pool.h"

namespace guard::rollout {

namespace {

using Clock = std::chrono::steady_clock;

double ms_since(Clock::time_point a) {
  return std::chrono::duration<double, std::milli>(Clock::now() - a).count();
}

void append_step(VariantStream& v, const ProbeStep& s) {
  for (double x : s.features()) v.features.push_back(x);
  for (double x : {s.norm_plus, s.diff_vis, s.diff_lang, s.diff_both}) v.norms.push_back(x);
  if (v.ok.empty()) {
    v.k_vis = static_cast<int>(s.selection.visual.size());
    v.k_lang = static_cast<int>(s.selection.language.size());
  }
  // A failed step may carry no selection: pad with -1 to keep the row width.
  for (int i = 0; i < v.k_vis; ++i)
    v.selected_visual.push_back(i < static_cast<int>(s.selection.visual.size()) ? static_cast<std::int32_t>(s.selection.visual[i]) : -1);
  for (int i = 0; i < v.k_lang; ++i)
    v.selected_language.push_back(i < static_cast<int>(s.selection.language.size()) ? static_cast<std::int32_t>(s.selection.language[i]) : -1);
  v.ok.push_back(s.ok ? 1 : 0);
}

// Commanded end-effector positions of a chunk of simulator actions from tcp.
void chunk_ee(const std::vector<sim::Action>& actions, const sim::Vec3& tcp, std::vector<float>& out) {
  double p[3] = {tcp[0], tcp[1], tcp[2]};
  for (const auto& a : actions) {
    for (int d = 0; d < 3; ++d) {
      p[d] += std::clamp(static_cast<double>(a[d]), -1.0, 1.0) * sim::kActionScale;
      out.push_back(static_cast<float>(p[d]));
    }
  }
}

// "a,b,c" from a list.
std::string joined(const std::vector<std::string>& v) {
  std::string out;
  for (const auto& x : v) out += (out.empty() ? "" : ",") + x;
  return out;
}

// A resumed file must come from the same run: every fingerprint setting, the shard, and
// (for files without a fingerprint) nothing can be trusted.
void check_header(const io::Hdf5File& f, const std::string& fingerprint, const RolloutConfig& cfg,
                  const std::string& path) {
  if (!f.has_attr("fingerprint"))
    throw io::Hdf5Error(path + ": /fingerprint: missing (a file of format version " +
                        (f.has_attr("version") ? std::to_string(f.attr_int64("version")) : std::string("?")) +
                        ", written before run fingerprints): --resume cannot check that it is the same run; "
                        "collect into a new --out");
  const auto diffs = fingerprint_differences(f.attr_string("fingerprint"), fingerprint);
  if (!diffs.empty()) {
    std::string msg;
    for (const auto& d : diffs) msg += (msg.empty() ? "" : "; ") + d;
    throw io::Hdf5Error(path + ": --resume refused, the file was collected with other settings: " + msg +
                        "; resume with the file's settings or collect into a new --out");
  }
  const auto shard = [&](const char* key) { return f.has_attr(key) ? f.attr_int64(key) : -1; };
  if (shard("shard_index") != cfg.shard_index || shard("shard_count") != cfg.shard_count)
    throw io::Hdf5Error(path + ": --resume refused: the file is shard " + std::to_string(shard("shard_index")) + "/" +
                        std::to_string(shard("shard_count")) + ", this run is shard " + std::to_string(cfg.shard_index) +
                        "/" + std::to_string(cfg.shard_count));
}

void write_header(io::Hdf5File& f, const std::string& fingerprint, const RolloutConfig& cfg) {
  f.set_attr("format", "guard-rollouts");
  f.set_attr("version", kRolloutFormatVersion);
  f.set_attr("suite", sim::suite_of(cfg.tasks));
  f.set_attr("seed", static_cast<std::int64_t>(cfg.seed));
  f.set_attr("episodes_per_task", cfg.episodes_per_task);
  f.set_attr("n_tasks", static_cast<std::int64_t>(cfg.tasks.size()));
  f.set_attr("tasks", joined(cfg.tasks));
  f.set_attr("variation", cfg.variation.to_json());
  std::vector<std::string> names;
  for (const auto& v : cfg.variants) names.push_back(v.name);
  f.set_attr("variants", joined(names));
  f.set_attr("n_samples", cfg.n_samples);
  f.set_attr("calib_start", cfg.probe.calib_start);
  f.set_attr("calib_end", cfg.probe.calib_end);
  f.set_attr("fingerprint", fingerprint);
  f.set_attr("shard_index", cfg.shard_index);
  f.set_attr("shard_count", cfg.shard_count);
}

// The probe settings run_episode gives variant v under a policy with K flow steps.
ProbeConfig effective_probe(const RolloutConfig& cfg, const ProbeVariant& v, int K) {
  ProbeConfig pc = variant_probe_config(cfg, v);
  pc.n_flow_steps = K;
  if (pc.saliency_steps > K) pc.saliency_steps = K;
  return pc;
}

// The variant whose stream the detector reads (its probe settings equal the detector's),
// after checking that the detector was fitted on this policy's streams; throws naming
// every difference.
std::size_t monitored_variant(LoopPolicy& policy, const RolloutConfig& cfg) {
  const DetectorBundle& b = *cfg.detector;
  const int K = policy.n_flow_steps();
  ProbeConfig want = b.probe;
  if (want.saliency_steps > K) want.saliency_steps = K;
  const std::string grip = gripper_mode_name(policy.gripper_mode());
  if (!b.gripper.empty() && b.gripper != grip)
    throw std::invalid_argument("--detector: fitted on streams with the " + b.gripper + " grip, this run executes the " + grip +
                                " grip (--gripper " + b.gripper + ")");
  if (!b.policy_identity.empty() && !policy.identity().empty() && b.policy_identity != policy.identity())
    throw std::invalid_argument("--detector: fitted on the streams of policy " + b.policy_identity + ", this run's policy is " +
                                policy.identity() + " (fit a detector on rollouts of this policy)");
  if (b.n_action_steps > 0 && b.n_action_steps != policy.n_action_steps())
    throw std::invalid_argument("--detector: fitted on streams with " + std::to_string(b.n_action_steps) +
                                " actions per chunk, this run executes " + std::to_string(policy.n_action_steps()) +
                                " (--n-action-steps)");
  for (std::size_t v = 0; v < cfg.variants.size(); ++v) {
    if (cfg.variants[v].embedding_target) continue;
    if (probe_differences(want, effective_probe(cfg, cfg.variants[v], K)).empty()) return v;
  }
  const auto d = probe_differences(want, effective_probe(cfg, cfg.variants.front(), K));
  std::string msg;
  for (const auto& x : d) msg += (msg.empty() ? "" : "; ") + x;
  throw std::invalid_argument("--detector: no recorded probe variant has the detector's probe settings (the default " +
                              cfg.variants.front().name + " differs in " + msg + "); record with the settings it was fitted on");
}

}  // namespace

sim::EnvConfig episode_env_config(const RolloutConfig& cfg, int global_index) {
  sim::EnvConfig ec;
  ec.task_id = cfg.tasks.at(static_cast<std::size_t>(global_index / cfg.episodes_per_task));
  ec.image_size = cfg.image_size;
  ec.variation = cfg.variation;
  if (cfg.horizon_scale != 1.0)
    ec.max_steps = std::max(1, static_cast<int>(std::lround(sim::find_task(ec.task_id).max_steps * cfg.horizon_scale)));
  return ec;
}

std::uint64_t chunk_step_seed(std::uint64_t episode_seed, int t) {
  return mix_seed(episode_seed, static_cast<std::uint64_t>(t));
}

at::Tensor chunk_noise(std::uint64_t episode_seed, int t, std::int64_t H, std::int64_t A) {
  return gaussian_noise({1, H, A}, mix_seed(chunk_step_seed(episode_seed, t), 1));
}

EpisodeRecord run_episode(LoopPolicy& policy, const RolloutConfig& config, int global_index) {
  torch::NoGradGuard no_grad;  // the probes switch autograd on where they need it
  RolloutConfig cfg = config;
  cfg.probe.n_flow_steps = policy.n_flow_steps();  // the probes follow the policy's K
  if (cfg.probe.saliency_steps > cfg.probe.n_flow_steps) cfg.probe.saliency_steps = cfg.probe.n_flow_steps;
  const std::string& task_name = cfg.tasks.at(static_cast<std::size_t>(global_index / cfg.episodes_per_task));
  sim::Env env(episode_env_config(cfg, global_index));

  EpisodeRecord r;
  r.global_index = global_index;
  r.task_name = task_name;
  r.task_id = sim::task_index(task_name);
  r.seed = episode_seed(cfg.seed, global_index);
  r.image_size = cfg.image_size;

  std::vector<std::unique_ptr<GuardProbe>> probes;
  for (const auto& v : cfg.variants) {
    probes.push_back(std::make_unique<GuardProbe>(variant_probe_config(cfg, v)));
    probes.back()->reset(r.seed);
    VariantStream vs;
    vs.name = v.name;
    r.variants.push_back(std::move(vs));
  }
  const int K = policy.n_flow_steps();
  const int n_exec = policy.n_action_steps();
  const auto H = policy.chunk_size();
  r.flow_steps = K;
  r.n_action_steps = n_exec;
  r.horizon = static_cast<int>(H);
  r.n_samples = cfg.n_samples;
  const int grad_steps = cfg.probe.grad_steps();
  // the online monitor reads one variant's probe steps
  std::unique_ptr<Monitor> monitor;
  std::size_t monitored = 0;
  if (cfg.detector) {
    monitored = monitored_variant(policy, cfg);
    monitor = std::make_unique<Monitor>(*cfg.detector);
    monitor->reset(r.seed);
  }

  // the closed loop's observer: the chunk from GUARD's saliency pass, every variant's probe,
  // the monitor, the baselines' inputs, frames and stage timings
  struct Recorder : LoopObserver {
    LoopPolicy& policy;
    const RolloutConfig& cfg;
    sim::Env& env;
    EpisodeRecord& r;
    std::vector<std::unique_ptr<GuardProbe>>& probes;
    Monitor* monitor;
    std::size_t monitored;
    int K, grad_steps;
    std::int64_t H, A;
    double sample_ms = 0, probe_ms = 0;
    bool alarm = false;
    Recorder(LoopPolicy& p, const RolloutConfig& c, sim::Env& e, EpisodeRecord& rec, std::vector<std::unique_ptr<GuardProbe>>& pr,
             Monitor* m, std::size_t mv, int k, int g)
        : policy(p), cfg(c), env(e), r(rec), probes(pr), monitor(m), monitored(mv), K(k), grad_steps(g),
          H(p.chunk_size()), A(p.action_dim()) {}

    at::Tensor sample(ChunkStep& step) override {
      const EncodedObservation& enc = *step.enc;
      const int t = step.t;
      if (t == 0) {
        r.n_positions = static_cast<int>(enc.cache.n_positions());
        for (auto k : enc.cache.kinds) r.kinds.push_back(static_cast<std::uint8_t>(k));
        r.embed_dim = static_cast<int>(enc.pooled.size(-1));
      } else if (enc.cache.n_positions() != r.n_positions) {
        throw std::runtime_error("rollout: the cache changed from " + std::to_string(r.n_positions) + " to " +
                                 std::to_string(enc.cache.n_positions()) + " positions within an episode");
      }
      auto t0 = Clock::now();
      ProbeWarnings pass_warnings;
      SaliencyPass pass = saliency_pass(policy.head_for(enc), enc.cache, step.noise, K, grad_steps, &pass_warnings);
      sample_ms = ms_since(t0);

      // every variant observes the same policy call; the KV-target variants share one batched
      // counterfactual call
      t0 = Clock::now();
      std::vector<GuardProbe*> kv_probes;
      std::vector<std::size_t> kv_slots;
      for (std::size_t v = 0; v < cfg.variants.size(); ++v) {
        if (cfg.variants[v].embedding_target) {
          const auto pc = variant_probe_config(cfg, cfg.variants[v]);
          auto ep = embedding_probe(policy, enc, step.noise, pass.actions, probes[v]->probe_noise_for(pass.actions), pc, &pass);
          append_step(r.variants[v], probes[v]->observe_responses(ep.responses, ep.selection));
          if (r.embedding_saliency.size() < static_cast<std::size_t>(t + 1) * r.n_positions) {
            auto g = ep.saliency.to(torch::kFloat).contiguous();
            r.embedding_saliency.insert(r.embedding_saliency.end(), g.data_ptr<float>(), g.data_ptr<float>() + g.numel());
          }
        } else {
          kv_probes.push_back(probes[v].get());
          kv_slots.push_back(v);
        }
      }
      const auto kv_steps = GuardProbe::observe_all(kv_probes, policy.head_for(enc), enc.cache, pass);
      alarm = false;
      for (std::size_t j = 0; j < kv_slots.size(); ++j) {
        append_step(r.variants[kv_slots[j]], kv_steps[j]);
        if (monitor && kv_slots[j] == monitored) {
          const MonitorStep ms = monitor->observe(kv_steps[j]);
          r.monitor_q.push_back(ms.q);
          r.monitor_tau.push_back(ms.tau);
          r.monitor_alarm.push_back(ms.alarm ? 1 : 0);
          alarm = ms.alarm;
        }
      }
      {
        auto g = pass.saliency.to(torch::kFloat).contiguous();
        r.saliency.insert(r.saliency.end(), g.data_ptr<float>(), g.data_ptr<float>() + g.numel());
      }
      probe_ms = ms_since(t0);
      return pass.actions;
    }

    bool before_execute(ChunkStep& step) override {
      const EncodedObservation& enc = *step.enc;
      // baselines: B chunks with independent noise plus the executed noise in slot 0, whose
      // flow-step features are SAFE's pre-velocity
      const auto t0 = Clock::now();
      {
        auto pooled = enc.pooled.to(torch::kFloat).contiguous();
        r.prefix_embedding.insert(r.prefix_embedding.end(), pooled.data_ptr<float>(), pooled.data_ptr<float>() + pooled.numel());
        const std::int64_t Bp = cfg.n_samples + 1;
        auto x = gaussian_noise({Bp, H, A}, mix_seed(chunk_step_seed(step.episode_seed, step.t), 2));
        x[0].copy_(step.noise[0]);
        for (int k = 0; k < K; ++k) {
          auto tt = torch::full({Bp}, flow_step_time(k, K));
          HeadFeatures hf = policy.head_features(x, tt, enc);  // one cache (and state) for the Bp chunks
          auto pv = hf.pre_velocity[0].mean(0).to(torch::kFloat).contiguous();  // (W)
          if (step.t == 0 && k == 0) r.expert_width = static_cast<int>(pv.numel());
          r.pre_velocity.insert(r.pre_velocity.end(), pv.data_ptr<float>(), pv.data_ptr<float>() + pv.numel());
          x = x + (-1.0 / K) * hf.velocity;
        }
        const auto ws = env.world_state();
        for (int d = 0; d < 3; ++d) r.tcp.push_back(static_cast<float>(ws.tcp_pos[d]));
        for (std::int64_t b = 1; b < Bp; ++b) {
          auto acts = policy.to_env_actions(x.narrow(0, b, 1), static_cast<int>(H));
          for (const auto& a : acts) r.sampled_chunks.insert(r.sampled_chunks.end(), a.begin(), a.end());
          chunk_ee(acts, ws.tcp_pos, r.sampled_ee);
        }
      }
      const double baselines_ms = ms_since(t0);
      for (const auto& a : step.actions) r.executed_chunk.insert(r.executed_chunk.end(), a.begin(), a.end());
      if (cfg.record_frames) {
        r.agentview_rgb.insert(r.agentview_rgb.end(), step.obs->agentview_rgb.begin(), step.obs->agentview_rgb.end());
        r.eye_in_hand_rgb.insert(r.eye_in_hand_rgb.end(), step.obs->eye_in_hand_rgb.begin(), step.obs->eye_in_hand_rgb.end());
      }
      const double timing[kNumTimings] = {step.sim_ms, step.encode_ms, sample_ms, probe_ms, baselines_ms};
      r.timing_ms.insert(r.timing_ms.end(), timing, timing + kNumTimings);
      if (alarm && cfg.stop_on_alarm) {  // the chunk is not executed: the episode ends here
        r.stopped_on_alarm = true;
        return false;
      }
      return true;
    }
  };
  Recorder rec(policy, cfg, env, r, probes, monitor.get(), monitored, K, grad_steps);
  const LoopOutcome outcome = run_closed_loop(policy, env, r.seed, {&rec});
  const int t = outcome.n_chunks;
  r.instruction = env.instruction();  // the episode's wording (drawn at reset from the seed)
  r.n_chunks = t;
  r.length = env.steps();
  r.success = env.success();
  for (std::size_t v = 0; v < probes.size(); ++v) r.variants[v].warnings = probes[v]->warnings();
  const auto counters = env.counters();
  r.sim_nonfinite_actions = counters.nonfinite_actions;
  r.sim_physics_warnings = counters.physics_warnings;
  return r;
}

std::string rollout_fingerprint(LoopPolicy& policy, const RolloutConfig& cfg) {
  const ProbeConfig& p = cfg.probe;
  nlohmann::json variants = nlohmann::json::array();
  for (const auto& v : cfg.variants)
    variants.push_back({{"name", v.name}, {"rho", v.rho}, {"selection", selection_mode_name(v.selection)},
                        {"embedding_target", v.embedding_target}});
  const std::string identity = policy.identity();
  nlohmann::json j = {
      {"format_version", kRolloutFormatVersion},
      {"suite", sim::suite_of(cfg.tasks)},
      {"tasks", joined(cfg.tasks)},
      {"episodes_per_task", cfg.episodes_per_task},
      {"seed", cfg.seed},
      {"variation", nlohmann::json::parse(cfg.variation.to_json())},
      {"image_size", cfg.image_size},
      {"record_frames", cfg.record_frames},
      {"n_samples", cfg.n_samples},
      {"variants", variants},
      {"probe",
       {{"lambda_p", p.lambda_p}, {"gamma", p.gamma}, {"mu", p.mu}, {"calib_start", p.calib_start},
        {"calib_end", p.calib_end}, {"eps", p.eps}, {"saliency_steps", p.saliency_steps}, {"seed", p.seed}}},
      {"policy", identity.empty() ? "unidentified" : identity},
      {"n_action_steps", policy.n_action_steps()},
      {"gripper", gripper_mode_name(policy.gripper_mode())},
      {"n_flow_steps", policy.n_flow_steps()},
      {"threads", at::get_num_threads()},
      {"mujoco", sim::mujoco_version()},
      {"detector", cfg.detector ? (cfg.detector->digest.empty() ? std::string("in-memory") : cfg.detector->digest) : "none"},
      {"stop_on_alarm", cfg.stop_on_alarm},
  };
  return j.dump();
}

std::vector<std::string> fingerprint_differences(const std::string& stored, const std::string& wanted) {
  nlohmann::json a, b;
  try {
    a = nlohmann::json::parse(stored);
    b = nlohmann::json::parse(wanted);
  } catch (const nlohmann::json::exception&) {
    return {"fingerprint (the stored one is not JSON)"};
  }
  if (!a.is_object() || !b.is_object()) return {"fingerprint (expected a JSON object)"};
  std::vector<std::string> out;
  std::set<std::string> keys;
  for (auto it = a.begin(); it != a.end(); ++it) keys.insert(it.key());
  for (auto it = b.begin(); it != b.end(); ++it) keys.insert(it.key());
  // Fields added after files were written, with the value every earlier file had.
  const std::map<std::string, nlohmann::json> before_field = {{"gripper", "continuous"}};
  for (const auto& k : keys) {
    const auto d = before_field.find(k);
    const nlohmann::json x = a.contains(k) ? a[k] : d != before_field.end() ? d->second : nlohmann::json("(none)");
    const nlohmann::json y = b.contains(k) ? b[k] : nlohmann::json("(none)");
    if (x != y) out.push_back(k + " (file " + x.dump() + ", this run " + y.dump() + ")");
  }
  return out;
}

std::string progress_line(const Progress& p) {
  const int width = 30;
  const int filled = p.total ? width * p.done / p.total : width;
  const int fresh = p.done - p.resumed;
  const double eta = fresh > 0 ? p.elapsed_s / fresh * (p.total - p.done) : 0;
  char buf[200];
  std::snprintf(buf, sizeof buf, "[%s%s] %d/%d episodes, success %.0f %%, %.0f s, ~%.0f s left",
                std::string(static_cast<std::size_t>(filled), '#').c_str(),
                std::string(static_cast<std::size_t>(width - filled), '.').c_str(), p.done, p.total,
                p.done ? 100.0 * p.successes / p.done : 0.0, p.elapsed_s, eta);
  if (p.unwritten > 0)
    return std::string(buf) + ", " + std::to_string(p.unwritten) +
           " waiting: another process holds the file open (close it to let them in)";
  return buf;
}

EpisodeFrames replay_frames(const EpisodeRecord& r, const sim::VariationConfig& variation) {
  sim::EnvConfig ec;
  ec.task_id = r.task_name;
  ec.image_size = r.image_size;
  ec.variation = variation;
  sim::Env env(ec);
  EpisodeFrames out;
  out.image_size = r.image_size;
  const std::size_t chunk_values = static_cast<std::size_t>(r.horizon) * 4;
  if (r.executed_chunk.size() != chunk_values * static_cast<std::size_t>(r.n_chunks))
    throw std::invalid_argument("replay_frames: episode " + std::to_string(r.global_index) + " has " +
                                std::to_string(r.executed_chunk.size()) + " executed values, expected n_chunks x H x 4 = " +
                                std::to_string(chunk_values * static_cast<std::size_t>(r.n_chunks)));
  sim::Observation obs = env.reset(r.seed);
  for (int t = 0; t < r.n_chunks; ++t) {
    if (env.done())
      throw std::runtime_error("replay_frames: episode " + std::to_string(r.global_index) + " ended at chunk " +
                               std::to_string(t) + " of " + std::to_string(r.n_chunks) +
                               " (another simulator build or variation?)");
    out.agentview.push_back(obs.agentview_rgb);
    out.eye_in_hand.push_back(obs.eye_in_hand_rgb);
    const float* c = r.executed_chunk.data() + chunk_values * static_cast<std::size_t>(t);
    for (int i = 0; i < std::min(r.n_action_steps, r.horizon) && !env.done(); ++i)
      obs = env.step({c[4 * i], c[4 * i + 1], c[4 * i + 2], c[4 * i + 3]});
  }
  return out;
}

CollectionSummary collect_rollouts(LoopPolicy& policy, const RolloutConfig& cfg, const std::string& out_path,
                                   bool resume, const std::function<void(const Progress&)>& on_progress, int jobs) {
  cfg.validate();
  if (cfg.horizon_scale != 1.0)  // the file does not record it; replay and the evaluation assume the task limits
    throw std::invalid_argument("rollout config: horizon_scale = " + std::to_string(cfg.horizon_scale) +
                                ", expected 1 for a rollout file (only eval-policy runs other step limits)");
  if (cfg.detector) monitored_variant(policy, cfg);  // a detector of other streams is refused before any episode
  const auto t_start = Clock::now();
  const std::string fingerprint = rollout_fingerprint(policy, cfg);
  CollectionSummary sum;
  std::set<int> have;
  {
    const bool exists = std::filesystem::exists(out_path);
    if (exists && !resume)
      throw std::invalid_argument(out_path + ": exists; pass --resume to continue it or choose another --out");
    auto f = io::Hdf5File::open(out_path, exists ? io::FileMode::kReadWrite : io::FileMode::kCreate);
    if (exists) {
      check_header(f, fingerprint, cfg, out_path);
    } else {
      write_header(f, fingerprint, cfg);
    }
    {
      auto data = f.require_group("data");
      // what a killed writer left (the file's journal already restored its last committed state)
      sum.dropped_incomplete = static_cast<int>(io::sweep_incomplete(data).removed.size());
      for (const auto& name : io::list_records(data, "ep_")) {
        auto g = data.open_group(name);
        have.insert(static_cast<int>(g.attr_int64("global_index")));
        sum.successes += g.attr_int64("success") != 0;
      }
    }
    f.close();
  }
  std::vector<int> mine;
  for (int i = 0; i < cfg.total_episodes(); ++i)
    if (i % cfg.shard_count == cfg.shard_index) mine.push_back(i);
  std::vector<int> todo;
  for (int i : mine)
    if (!have.count(i)) todo.push_back(i);
  // Finished episodes wait here while another process (a reader such as h5py) holds the
  // file; each is written as soon as the file opens again, so none is lost to the reader.
  std::vector<EpisodeRecord> pending;
  auto try_write = [&](const EpisodeRecord& rec) {
    try {
      auto f = io::Hdf5File::open(out_path, io::FileMode::kReadWrite);
      {
        auto data = f.require_group("data");
        write_episode(data, rec);
      }
      f.close();
      return true;
    } catch (const io::Hdf5BusyError&) {
      return false;
    }
  };
  Progress prog;
  prog.total = static_cast<int>(mine.size());
  prog.done = static_cast<int>(mine.size() - todo.size());
  sum.resumed = prog.resumed = prog.done;
  prog.successes = sum.successes;
  // Finished episodes still waiting for the file are written to a file of their own, on every way out.
  auto spill_pending = [&]() -> std::string {
    const std::string spill = out_path + ".unwritten-" + std::to_string(::getpid()) + ".h5";
    auto f = io::Hdf5File::open(spill, io::FileMode::kCreate);
    write_header(f, fingerprint, cfg);
    {
      auto data = f.require_group("data");
      for (const auto& rec : pending) write_episode(data, rec);
    }
    f.close();
    return spill;
  };
  try {
    detail::run_episode_pool(
        todo, jobs,
        [&, threads = at::get_num_threads()](int i) {
          at::set_num_threads(threads);  // per-thread OpenMP setting: workers use the caller's
          return run_episode(policy, cfg, i);
        },
        [&](int, const EpisodeRecord& rec) {
          pending.push_back(rec);
          while (!pending.empty() && try_write(pending.front())) pending.erase(pending.begin());
          prog.unwritten = static_cast<int>(pending.size());
          ++sum.episodes;
          sum.successes += rec.success;
          sum.chunk_steps += rec.n_chunks;
          for (int t = 0; t < rec.n_chunks; ++t)
            for (int c = 0; c < kNumTimings; ++c)
              sum.stage_ms[c] += rec.timing_ms[static_cast<std::size_t>(t * kNumTimings + c)];
          ++prog.done;
          prog.successes = sum.successes;
          prog.elapsed_s = std::chrono::duration<double>(Clock::now() - t_start).count();
          prog.last = &rec;
          if (on_progress) on_progress(prog);
          prog.last = nullptr;
        });
  } catch (...) {
    if (!pending.empty()) {
      try {
        spill_pending();
      } catch (...) {
      }
    }
    throw;
  }
  // a reader still holding the file: wait for it, then keep what is left in a file of its own
  const auto wait_start = Clock::now();
  while (!pending.empty() && std::chrono::duration<double>(Clock::now() - wait_start).count() < cfg.busy_wait_s) {
    std::this_thread::sleep_for(std::chrono::milliseconds(500));
    while (!pending.empty() && try_write(pending.front())) pending.erase(pending.begin());
  }
  if (!pending.empty()) {
    const std::string spill = spill_pending();
    throw io::Hdf5Error(out_path + ": held by another process for " + std::to_string(static_cast<int>(cfg.busy_wait_s)) +
                        " s after the last episode; its " + std::to_string(pending.size()) +
                        " unwritten episodes are in " + spill + " (guard merge joins them)");
  }
  sum.wall_s = std::chrono::duration<double>(Clock::now() - t_start).count();
  return sum;
}

}  // namespace guard::rollout
