#include "guard/policies/smolvla/train.h"

#include <ATen/CPUGeneratorImpl.h>
#include <nlohmann/json.hpp>
#include <torch/torch.h>

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <iterator>
#include <map>
#include <random>
#include <set>
#include <sstream>
#include <stdexcept>
#include <utility>
#include <vector>

#include "guard/io/hdf5.h"
#include "guard/io/safetensors.h"
#include "guard/policies/smolvla/checkpoint.h"
#include "guard/policies/smolvla/preprocess.h"
#include "guard/policies/smolvla/vlm_stage.h"
#include "guard/policies/tensor_io.h"
#include "policies/smolvla/train_batch.h"

namespace guard {
namespace smolvla {

namespace fs = std::filesystem;
using json = nlohmann::json;

// ---- demos ----

std::vector<Demo> load_demos(const std::string& path) {
  auto file = io::Hdf5File::open(path, io::FileMode::kReadOnly);
  if (!file.has_group("data")) throw std::runtime_error(path + ": no group 'data' (expected data/demo_<i>)");
  auto data = file.open_group("data");
  std::vector<std::pair<long, std::string>> names;
  for (const auto& g : data.list_groups()) {
    if (g.rfind("demo_", 0) != 0) continue;
    const std::string digits = g.substr(5);
    if (digits.empty() || digits.size() > 9 || digits.find_first_not_of("0123456789") != std::string::npos)
      throw std::runtime_error(path + ": data/" + g + ": expected a group name demo_<index>");
    names.emplace_back(std::stol(digits), g);
  }
  std::sort(names.begin(), names.end());
  std::vector<Demo> out;
  for (const auto& n : names) {
    auto g = data.open_group(n.second);
    // a demo without its commit marker is a killed writer's leftover: say so instead of training without it
    if (g.has_attr("complete") && !g.is_complete())
      throw std::runtime_error(path + ": data/" + n.second +
                               ": incomplete (commit marker 'complete' != 1); run collect-demos --resume on the file to remove it");
    const std::string where = path + ": data/" + n.second;
    Demo d;
    d.instruction = g.has_attr("instruction") ? g.attr_string("instruction") : std::string();
    auto actions = g.read<float>("actions");
    if (actions.shape.size() != 2) throw std::runtime_error(where + "/actions: expected (T, action_dim)");
    d.steps = actions.shape[0];
    d.action_dim = actions.shape[1];
    d.actions = std::move(actions.data);
    auto state = g.read<float>("obs/robot_state");
    if (state.shape.size() != 2 || state.shape[0] != d.steps)
      throw std::runtime_error(where + "/obs/robot_state: expected (" + std::to_string(d.steps) + ", state_dim)");
    d.state_dim = state.shape[1];
    d.state = std::move(state.data);
    for (const char* cam : {"obs/agentview_rgb", "obs/eye_in_hand_rgb"}) {
      if (!g.has_dataset(cam)) continue;
      auto img = g.read<std::uint8_t>(cam);
      if (img.shape.size() != 4 || img.shape[0] != d.steps || img.shape[3] != 3)
        throw std::runtime_error(where + "/" + cam + ": expected (" + std::to_string(d.steps) + ", H, W, 3) uint8");
      if (d.cameras.empty()) {
        d.height = img.shape[1];
        d.width = img.shape[2];
      } else if (img.shape[1] != d.height || img.shape[2] != d.width) {
        throw std::runtime_error(where + "/" + cam + ": frame size differs from the first camera's");
      }
      d.cameras.push_back(std::move(img.data));
    }
    if (d.cameras.empty()) throw std::runtime_error(where + ": no camera (obs/agentview_rgb, obs/eye_in_hand_rgb)");
    if (g.has_dataset("obs/grounding")) {
      auto gr = g.read<float>("obs/grounding");
      if (gr.shape.size() != 2 || gr.shape[0] != d.steps)
        throw std::runtime_error(where + "/obs/grounding: expected (" + std::to_string(d.steps) + ", columns) float32");
      d.grounding_dim = gr.shape[1];
      d.grounding = std::move(gr.data);
    }
    if (d.steps == 0) continue;
    out.push_back(std::move(d));
  }
  if (out.empty()) throw std::runtime_error(path + ": no complete demonstrations");
  return out;
}

void keep_state_dims(std::vector<Demo>& demos, std::int64_t n) {
  if (n <= 0) throw std::invalid_argument("keep_state_dims: n must be > 0, got " + std::to_string(n));
  for (auto& d : demos) {
    if (d.state_dim < n)
      throw std::invalid_argument("keep_state_dims: a demo has " + std::to_string(d.state_dim) +
                                  " state components, fewer than the " + std::to_string(n) + " asked for");
    if (d.state_dim == n) continue;
    std::vector<float> kept(static_cast<std::size_t>(d.steps * n));
    for (std::int64_t t = 0; t < d.steps; ++t)
      std::copy_n(d.state.begin() + t * d.state_dim, n, kept.begin() + t * n);
    d.state = std::move(kept);
    d.state_dim = n;
  }
}

Normalizer fit_normalizer(const std::vector<Demo>& demos, const SmolVLAConfig& config) {
  return fit_mean_std(demos, config.state_key, config.action_key);  // train_batch.h, shared with the Pi0 trainer
}

// ---- config ----

std::vector<std::int64_t> camera_shifts(std::int64_t shift_pixels, const std::vector<std::int64_t>& per_camera,
                                        std::int64_t n_cameras) {
  if (per_camera.empty())
    return std::vector<std::int64_t>(static_cast<std::size_t>(std::max<std::int64_t>(n_cameras, 0)), shift_pixels);
  if (static_cast<std::int64_t>(per_camera.size()) != n_cameras)
    throw std::invalid_argument("camera_shift_pixels: " + std::to_string(per_camera.size()) + " values for a policy with " +
                                std::to_string(n_cameras) + " cameras (expected one per camera, in its camera order)");
  for (auto v : per_camera)
    if (v < 0) throw std::invalid_argument("camera_shift_pixels: " + std::to_string(v) + " (expected shifts >= 0)");
  return per_camera;
}

std::vector<std::string> TrainConfig::problems() const {
  std::vector<std::string> out;
  if (steps <= 0) out.push_back("train config: steps must be > 0");
  if (batch_size <= 0) out.push_back("train config: batch_size must be > 0");
  if (!(lr > 0)) out.push_back("train config: lr must be > 0");
  if (!(beta1 >= 0 && beta1 < 1) || !(beta2 >= 0 && beta2 < 1)) out.push_back("train config: betas must be in [0, 1)");
  if (!(adam_eps > 0)) out.push_back("train config: adam_eps must be > 0");
  if (weight_decay < 0) out.push_back("train config: weight_decay must be >= 0");
  if (warmup_steps < 0 || decay_steps < 0) out.push_back("train config: warmup_steps and decay_steps must be >= 0");
  if (!(decay_lr >= 0 && decay_lr <= lr)) out.push_back("train config: decay_lr must be in [0, lr]");
  if (shift_pixels < 0) out.push_back("train config: shift_pixels must be >= 0");
  for (auto v : camera_shift_pixels)
    if (v < 0) out.push_back("train config: camera_shift_pixels must be >= 0, got " + std::to_string(v));
  if (!(state_noise >= 0) || !std::isfinite(state_noise))
    out.push_back("train config: state_noise must be a finite value >= 0, got " + std::to_string(state_noise));
  if (flow_samples < 1) out.push_back("train config: flow_samples must be >= 1, got " + std::to_string(flow_samples));
  if (padding_loss != "balanced" && padding_loss != "all" && padding_loss != "none")
    out.push_back("train config: padding_loss must be 'balanced', 'all' or 'none', got '" + padding_loss + "'");
  if (sampling != "demos" && sampling != "frames")
    out.push_back("train config: sampling must be 'demos' or 'frames', got '" + sampling + "'");
  if (tasks_per_batch < 1) out.push_back("train config: tasks_per_batch must be >= 1, got " + std::to_string(tasks_per_batch));
  if (threads < 1) out.push_back("train config: threads must be >= 1, got " + std::to_string(threads));
  if (freeze != "none" && freeze != "vision" && freeze != "vlm")
    out.push_back("train config: freeze must be 'none', 'vision' or 'vlm', got '" + freeze + "'");
  if (log_every <= 0) out.push_back("train config: log_every must be > 0");
  if (save_every < 0) out.push_back("train config: save_every must be >= 0");
  if (!(ema_decay >= 0 && ema_decay < 1))
    out.push_back("train config: ema_decay must be in [0, 1) (0: no moving average), got " + std::to_string(ema_decay));
  return out;
}

double TrainConfig::lr_at(std::int64_t step) const {
  if (step < warmup_steps) {
    // Linear from lr / (warmup + 1) at step 0 to lr at step = warmup.
    const double w = static_cast<double>(warmup_steps);
    const double start = 1.0 / (w + 1.0);
    return lr * (start + (1.0 - start) * static_cast<double>(step) / w);
  }
  const double total = static_cast<double>(decay_steps > 0 ? decay_steps : steps);
  const double s = std::min(static_cast<double>(step), total);
  const double cosine = 0.5 * (1.0 + std::cos(M_PI * s / total));
  const double alpha = decay_lr / lr;
  return lr * ((1.0 - alpha) * cosine + alpha);
}

// ---- trainer ----

namespace {

using detail::mix;

struct Batch {
  std::string instruction;  // every sample's (the prefix shares one language mask per forward)
  PrefixInputs inputs;
  torch::Tensor actions;  // (B, H, A) normalised, zero-padded
  torch::Tensor valid;    // (B, H, 1) 1 where the step exists
};

}  // namespace

at::Tensor padding_weights(std::int64_t a, std::int64_t A, const std::string& mode) {
  if (a < 1 || a > A) throw std::invalid_argument("padding_weights: action_dim " + std::to_string(a) + " outside 1.." + std::to_string(A));
  auto w = torch::zeros({A});
  if (mode == "all") {
    w.fill_(1.0 / static_cast<double>(A));
  } else if (mode == "none" || mode == "balanced") {
    w.narrow(0, 0, a).fill_(1.0 / static_cast<double>(a));
    if (mode == "balanced" && A > a) w.narrow(0, a, A - a).fill_(1.0 / static_cast<double>(A - a));
  } else {
    throw std::invalid_argument("padding_loss must be 'balanced', 'all' or 'none', got '" + mode + "'");
  }
  return w;
}

void FlowError::add(const FlowError& group) {
  err_sum = err_sum.defined() ? err_sum + group.err_sum : group.err_sum;
  valid_sum = valid_sum.defined() ? valid_sum + group.valid_sum : group.valid_sum;
}

at::Tensor FlowError::mean() const { return err_sum / valid_sum.clamp_min(1.0); }

namespace {
// The expert's velocity on the prefix of `inputs`, encoded once and its cache tiled over the M draws.
VelocityFn expert_velocity(SmolVLA& policy, const PrefixInputs& inputs, std::int64_t M) {
  return [&policy, &inputs, M](const torch::Tensor& x_t, const torch::Tensor& t) {
    const auto cache = policy.encode(inputs).cache.tile_batch(M);
    return policy.expert().velocity(x_t, t, cache, nullptr);
  };
}

// flow_matching_error on a draw made beforehand (draw_flow).
FlowError flow_matching_error(SmolVLA& policy, const PrefixInputs& inputs, const torch::Tensor& actions,
                              const torch::Tensor& valid, std::int64_t M, const FlowDraw& draw,
                              const torch::Tensor& dim_weights) {
  return flow_matching_terms(actions, valid, M, draw, dim_weights, expert_velocity(policy, inputs, M));
}
}  // namespace

FlowError flow_matching_error(SmolVLA& policy, const PrefixInputs& inputs, const torch::Tensor& actions,
                              const torch::Tensor& valid, std::int64_t M, at::Generator& gen,
                              const torch::Tensor& dim_weights) {
  // the draws and the loss are train_batch.h's (shared with the Pi0 trainer); the prefix is
  // encoded once and its cache tiled over the M draws
  return flow_matching_terms(actions, valid, M, gen, dim_weights, expert_velocity(policy, inputs, M));
}

struct Trainer::Impl {
  SmolVLA* policy;
  const Tokenizer* tokenizer;
  const std::vector<Demo>* demos;
  TrainConfig cfg;
  std::vector<std::int64_t> shifts;  // per camera (camera_shifts)
  OptimizerState opt;  // the trained parameters, their AdamW moments, the step count
  std::unique_ptr<FrameSampler> sampler;
  std::map<std::string, TokenizedText> tokens;  // instruction -> tokens

  std::vector<BatchDraw> draws_for(std::int64_t s) const { return sampler->draws_for(s); }

  // The batch of step s, one Batch per group of draws_for(s).
  std::vector<Batch> batch_for(std::int64_t s) {
    const auto& c = policy->config();
    const auto H = c.expert.chunk_size, A = c.expert.max_action_dim;
    auto gen = at::detail::createCPUGenerator(mix(cfg.seed ^ 0x5eed, static_cast<std::uint64_t>(s)));
    std::vector<Batch> out;
    for (const BatchDraw& draw : draws_for(s)) {
      Batch b;
      b.instruction = draw.instruction;
      b.inputs = frame_inputs(*policy, *demos, draw, tokens.at(draw.instruction), shifts, cfg.state_noise, gen);
      auto chunks = group_action_chunks(*demos, draw, H, A, c.action_dim, [&](const torch::Tensor& chunk) {
        return policy->normalizer().normalize(c.action_key, chunk);
      });
      b.actions = std::move(chunks.actions);
      b.valid = std::move(chunks.valid);
      out.push_back(std::move(b));
    }
    return out;
  }

  // The same loss as loss_for(s) and its gradients over the trained parameters, the groups
  // run as units on cfg.threads workers (train_batch.h): every group's noise and times drawn
  // in group order first, as loss_for draws them.
  UnitGradients gradients_for(std::int64_t s) {
    const auto& c = policy->config();
    const auto dim_weights = padding_weights(c.action_dim, c.expert.max_action_dim, cfg.padding_loss);
    auto gen = at::detail::createCPUGenerator(mix(cfg.seed ^ 0xf10f, static_cast<std::uint64_t>(s)));
    const auto batch = batch_for(s);
    std::vector<FlowDraw> flow;
    torch::Tensor valid_sum = torch::zeros({});
    for (const auto& b : batch) {
      flow.push_back(draw_flow(b.actions, cfg.flow_samples, gen));
      valid_sum = valid_sum + b.valid.sum() * static_cast<double>(cfg.flow_samples);
    }
    const auto outs = run_units(batch.size(), cfg.threads, [&](std::size_t u) {
      return flow_matching_error(*policy, batch[u].inputs, batch[u].actions, batch[u].valid, cfg.flow_samples, flow[u],
                                 dim_weights)
          .err_sum;
    });
    std::vector<torch::Tensor> params;
    for (auto& kv : opt.params) params.push_back(kv.second);
    return unit_gradients(
        outs,
        [&](const std::vector<torch::Tensor>& leaves) {
          torch::Tensor sum = leaves[0];
          for (std::size_t u = 1; u < leaves.size(); ++u) sum = sum + leaves[u];
          return sum / valid_sum.clamp_min(1.0);
        },
        params, cfg.threads);
  }

  // Mean over every valid (sample, step) of the step's batch, whatever its grouping, of the
  // squared flow-matching error summed over the dims with padding_weights(cfg.padding_loss).
  torch::Tensor loss_for(std::int64_t s) {
    const auto& c = policy->config();
    const auto dim_weights = padding_weights(c.action_dim, c.expert.max_action_dim, cfg.padding_loss);
    auto gen = at::detail::createCPUGenerator(mix(cfg.seed ^ 0xf10f, static_cast<std::uint64_t>(s)));
    FlowError pooled;
    for (auto& b : batch_for(s))
      pooled.add(flow_matching_error(*policy, b.inputs, b.actions, b.valid, cfg.flow_samples, gen, dim_weights));
    return pooled.mean();
  }
};

namespace {
// A pretrained_model folder: the LeRobot layout with the tokenizer (WordLevel or the in-project
// BPE) in LeRobot's place (tokenizer/tokenizer.json) and at the top (what older readers open).
void save_model_folder(const SmolVLA& policy, const Tokenizer& tok, const fs::path& model_dir) {
  fs::create_directories(model_dir);
  SaveOptions save_options;
  save_options.tokenizer_json = tok.to_json();
  save_smolvla(policy, model_dir.string(), save_options);
  std::ofstream out(model_dir / "tokenizer.json");
  out << tok.to_json() << "\n";
  if (!out) throw std::runtime_error((model_dir / "tokenizer.json").string() + ": cannot write the tokenizer");
}
}  // namespace

bool frozen_under(const std::string& name, const std::string& mode) {
  static const std::string vlm = "model.vlm_with_expert.vlm.";
  static const std::string vision = vlm + "model.vision_model.";
  if (mode == "none") return false;
  if (mode == "vision") return name.compare(0, vision.size(), vision) == 0;
  if (mode == "vlm") return name.compare(0, vlm.size(), vlm) == 0;
  throw std::invalid_argument("frozen_under: freeze must be 'none', 'vision' or 'vlm', got '" + mode + "'");
}

Trainer::Trainer(SmolVLA& policy, const Tokenizer& tokenizer, const std::vector<Demo>& demos, const TrainConfig& config)
    : impl_(std::make_unique<Impl>()) {
  auto p = config.problems();
  if (!p.empty()) throw std::invalid_argument(p[0]);
  if (demos.empty()) throw std::invalid_argument("trainer: no demonstrations");
  const auto& c = policy.config();
  check_demos_fit(demos, c.prefix.n_cameras, c.state_dim, c.action_dim, "trainer");
  impl_->policy = &policy;
  impl_->tokenizer = &tokenizer;
  impl_->demos = &demos;
  impl_->cfg = config;
  impl_->shifts = camera_shifts(config.shift_pixels, config.camera_shift_pixels, c.prefix.n_cameras);
  impl_->sampler = std::make_unique<FrameSampler>(demos, config.sampling, config.batch_size, config.tasks_per_batch, config.seed);
  impl_->tokens = encode_instructions(tokenizer, demos, c.tokenizer_max_length);
  policy.set_trainable(true);
  std::vector<std::pair<std::string, torch::Tensor>> trained;
  for (auto& kv : policy.named_parameters()) {
    if (frozen_under(kv.first, config.freeze))
      kv.second.requires_grad_(false);  // no gradient: autograd skips a frozen vision tower entirely
    else
      trained.push_back(kv);
  }
  impl_->opt = OptimizerState(std::move(trained));
  if (config.ema_decay > 0) impl_->opt.enable_ema(config.ema_decay);
}

Trainer::~Trainer() = default;

std::int64_t Trainer::steps_done() const { return impl_->opt.step; }

double Trainer::loss_of_step(std::int64_t s) {
  torch::NoGradGuard ng;
  return impl_->loss_for(s).item<double>();
}

std::vector<std::pair<std::string, std::int64_t>> Trainer::batch_tasks(std::int64_t s) const {
  std::vector<std::pair<std::string, std::int64_t>> out;
  for (const auto& d : impl_->draws_for(s)) out.emplace_back(d.instruction, static_cast<std::int64_t>(d.samples.size()));
  return out;
}

std::vector<BatchDraw> Trainer::batch_draws(std::int64_t s) const { return impl_->draws_for(s); }

TrainStep Trainer::step() {
  auto& I = *impl_;
  const auto& cfg = I.cfg;
  const std::int64_t s = I.opt.step;
  auto g = I.gradients_for(s);
  const double lr = cfg.lr_at(s);
  const double norm =
      I.opt.apply_gradients(g.grads, lr, AdamW{cfg.beta1, cfg.beta2, cfg.adam_eps, cfg.weight_decay, cfg.grad_clip_norm});
  return {I.opt.step, g.loss.item<double>(), lr, norm};
}

std::string Trainer::save_checkpoint(const std::string& dir) {
  auto& I = *impl_;
  char name[32];
  std::snprintf(name, sizeof(name), "%06lld", static_cast<long long>(I.opt.step));
  const fs::path step_dir = fs::path(dir) / "checkpoints" / name;
  const fs::path model_dir = step_dir / "pretrained_model";
  const fs::path state_dir = step_dir / "training_state";
  fs::create_directories(state_dir);
  if (!I.opt.ema.empty()) {
    save_model_folder(*I.policy, *I.tokenizer, state_dir / "raw_model");
    I.opt.swap_ema();  // pretrained_model/ is the average
    try {
      save_model_folder(*I.policy, *I.tokenizer, model_dir);
    } catch (...) {
      I.opt.swap_ema();
      throw;
    }
    I.opt.swap_ema();
  } else {
    fs::remove_all(state_dir / "raw_model");  // an averaged run's, when one used the folder before
    save_model_folder(*I.policy, *I.tokenizer, model_dir);
  }
  I.opt.save(state_dir, I.cfg.seed);  // train_batch.h, shared with the Pi0 trainer and the VLM stage
  point_last_at(dir, name);
  return step_dir.string();
}

void Trainer::resume(const std::string& step_dir) {
  auto& I = *impl_;
  const fs::path sd(step_dir);
  const fs::path state_dir = sd / "training_state";
  const fs::path raw = state_dir / "raw_model" / "model.safetensors";
  if (I.opt.ema.empty() && fs::exists(raw))
    throw std::invalid_argument(raw.string() + ": the run kept a moving average of its weights; resume it with its " +
                                "ema_decay (--ema-decay)");
  if (!I.opt.ema.empty() && !fs::exists(raw))
    throw std::invalid_argument(raw.string() + ": missing; the run kept no moving average (resume without --ema-decay)");
  const auto st = io::read_safetensors((sd / "pretrained_model" / "model.safetensors").string());
  {
    torch::NoGradGuard ng;
    load_parameters(*I.policy, to_tensors(st));
    if (!I.opt.ema.empty()) {  // pretrained_model/ is the average; the optimised weights are raw_model/'s
      for (std::size_t i = 0; i < I.opt.ema.size(); ++i) I.opt.ema[i].copy_(I.opt.params[i].second);
      load_parameters(*I.policy, to_tensors(io::read_safetensors(raw.string())));
    }
  }
  I.opt.restore(state_dir);
}

// ---- job ----

SmolVLAConfig training_config(const std::string& name, const std::vector<Demo>& demos, std::int64_t vocab_size,
                              const VisionSize& vision, const TextSize& text) {
  if (demos.empty()) throw std::invalid_argument("training_config: no demonstrations");
  const Demo& d = demos[0];
  SmolVLAConfig c;
  if (name == "tiny") {
    c = SmolVLAConfig::tiny();
  } else if (name == "small") {
    c = SmolVLAConfig::tiny();
    auto& v = c.prefix.vision;
    v.image_size = 64; v.patch_size = 8; v.width = 64; v.n_layers = 2; v.n_heads = 2; v.mlp_dim = 128; v.scale_factor = 2;
    auto& t = c.prefix.text;
    t.width = 128; t.n_layers = 4; t.n_heads = 4; t.n_kv_heads = 2; t.head_dim = 32; t.mlp_dim = 256;
    auto& e = c.expert;
    e.width = 96; e.n_layers = 4; e.n_heads = 4; e.n_kv_heads = 2; e.head_dim = 32; e.mlp_dim = 192;
    e.chunk_size = 10; e.max_action_dim = 32;
    c.prefix.max_state_dim = 32;
    c.n_action_steps = 8;  // executed per chunk of 10 (< chunk, as STAC needs)
    c.tokenizer_max_length = 16;
  } else {
    throw std::invalid_argument("training_config: unknown config '" + name + "', expected small or tiny");
  }
  auto& v = c.prefix.vision;
  if (vision.width < 0 || vision.n_layers < 0 || vision.scale_factor < 0)
    throw std::invalid_argument("training_config: vision width, layers and scale factor must be >= 0 (0: the config's)");
  if (vision.width > 0) {
    v.width = vision.width;
    v.mlp_dim = 2 * vision.width;
    v.n_heads = std::max<std::int64_t>(2, vision.width / 32);
    if (v.width % v.n_heads != 0)
      throw std::invalid_argument("training_config: vision width " + std::to_string(v.width) + " is not a multiple of its " +
                                  std::to_string(v.n_heads) + " heads");
  }
  if (vision.n_layers > 0) v.n_layers = vision.n_layers;
  if (vision.scale_factor > 0) {
    const std::int64_t side = v.image_size / v.patch_size;
    if (side % vision.scale_factor != 0)
      throw std::invalid_argument("training_config: vision scale factor " + std::to_string(vision.scale_factor) +
                                  " does not divide the " + std::to_string(side) + " patches per side");
    v.scale_factor = vision.scale_factor;
  }
  if (text.width < 0 || text.n_layers < 0)
    throw std::invalid_argument("training_config: text width and layers must be >= 0 (0: the config's)");
  if (text.width > 0) {
    if (text.width % 64 != 0)
      throw std::invalid_argument("training_config: text width " + std::to_string(text.width) +
                                  " is not a multiple of 64 (one query head per 32 channels, half as many KV heads)");
    auto& t = c.prefix.text;
    auto& e = c.expert;
    t.width = text.width;
    t.mlp_dim = 2 * text.width;
    t.head_dim = 32;
    t.n_heads = text.width / 32;
    t.n_kv_heads = t.n_heads / 2;
    e.width = text.width * 3 / 4;
    e.mlp_dim = 2 * e.width;
    e.head_dim = t.head_dim;
    e.n_heads = t.n_heads;
    e.n_kv_heads = t.n_kv_heads;
  }
  if (text.n_layers > 0) {
    c.prefix.text.n_layers = text.n_layers;
    c.expert.n_layers = text.n_layers;
  }
  c.prefix.text.vocab_size = vocab_size;
  c.prefix.n_cameras = static_cast<std::int64_t>(d.cameras.size());
  c.camera_keys.clear();
  const char* names[] = {"observation.images.agentview", "observation.images.eye_in_hand"};
  for (std::int64_t i = 0; i < c.prefix.n_cameras; ++i)
    c.camera_keys.push_back(i < 2 ? names[i] : "observation.images.camera" + std::to_string(i + 1));
  c.state_dim = d.state_dim;
  c.action_dim = d.action_dim;
  c.prefix.max_state_dim = std::max(c.prefix.max_state_dim, d.state_dim);
  c.expert.max_action_dim = std::max(c.expert.max_action_dim, d.action_dim);
  c.validate();
  return c;
}

namespace {

// The records of a loss.jsonl (each line with its parsed object), skipping empty lines and
// anything that is not an object with an integer "step" (a torn last line of a killed run).
std::vector<std::pair<std::string, json>> read_loss_log(const std::string& path) {
  std::vector<std::pair<std::string, json>> out;
  std::ifstream in(path);
  for (std::string line; std::getline(in, line);) {
    if (line.empty()) continue;
    json r = json::parse(line, nullptr, false);
    if (r.is_object() && r.contains("step") && r["step"].is_number_integer()) out.emplace_back(line, std::move(r));
  }
  return out;
}

}  // namespace

double trim_loss_log(const std::string& path, std::int64_t steps_done) {
  if (!fs::exists(path)) return 0.0;
  std::vector<std::string> kept;
  double seconds = 0.0;
  for (const auto& [line, r] : read_loss_log(path)) {
    if (r["step"].get<std::int64_t>() > steps_done) continue;
    if (r.contains("seconds") && r["seconds"].is_number()) seconds = r["seconds"].get<double>();
    kept.push_back(line);
  }
  const std::string tmp = path + ".tmp";
  {
    std::ofstream out(tmp, std::ios::trunc);
    for (const auto& line : kept) out << line << "\n";
    if (!out) throw std::runtime_error(tmp + ": cannot write the trimmed loss log");
  }
  fs::rename(tmp, path);
  return seconds;
}

nlohmann::json train_config_fields(const TrainConfig& t) {
  nlohmann::json out = {
      {"seed", t.seed},
      {"steps", t.steps},
      {"batch_size", t.batch_size},
      {"log_freq", t.log_every},
      {"save_freq", t.save_every},
      {"optimizer",
       {{"type", "adamw"},
        {"lr", t.lr},
        {"betas", {t.beta1, t.beta2}},
        {"eps", t.adam_eps},
        {"weight_decay", t.weight_decay},
        {"grad_clip_norm", t.grad_clip_norm}}},
      {"scheduler",
       {{"type", "cosine_decay_with_warmup"},
        {"peak_lr", t.lr},
        {"decay_lr", t.decay_lr},
        {"num_warmup_steps", t.warmup_steps},
        {"num_decay_steps", t.decay_steps > 0 ? t.decay_steps : t.steps}}},
      {"augmentation",
       {{"shift_pixels", t.shift_pixels}, {"camera_shift_pixels", t.camera_shift_pixels}, {"state_noise", t.state_noise}}},
      {"tasks_per_batch", t.tasks_per_batch},
      {"sampling", t.sampling},
      {"flow_samples", t.flow_samples},
      {"padding_loss", t.padding_loss}};
  if (t.ema_decay > 0) out["ema_decay"] = t.ema_decay;  // only then: a run without one records what it did before
  return out;
}

std::string train_config_json(const TrainJob& job) {
  const TrainConfig& t = job.train;
  const json j = {
      {"dataset", {{"demos", job.demos_path}, {"extra_demos", job.extra_demos_paths}, {"state_dims", job.state_dims}}},
      {"threads", t.threads},
      {"policy",
       {{"type", "smolvla"},
        {"config", job.config_name},
        {"vision", {{"width", job.vision.width}, {"n_layers", job.vision.n_layers}, {"scale_factor", job.vision.scale_factor}}},
        {"text", {{"width", job.text.width}, {"n_layers", job.text.n_layers}}},
        {"freeze", t.freeze},
        {"freeze_vision_encoder", t.freeze != "none"},
        {"train_expert_only", t.freeze == "vlm"},
        {"init_from", job.init_from}}},
      {"output_dir", job.out_dir},
      {"resume", job.resume}};
  json out = j;
  out.update(train_config_fields(t));
  out["tokenizer"] = job.tokenizer == "bpe" ? json{{"type", "bpe"}, {"vocab_size", job.bpe_vocab}} : json{{"type", "word"}};
  const VlmStageConfig& v = job.vlm;
  out["vlm_stage"] = {{"steps", v.steps},         {"batch_size", v.batch_size},       {"lr", v.lr},
                      {"warmup_steps", v.warmup_steps}, {"grad_clip_norm", v.grad_clip_norm}, {"shift_pixels", v.shift_pixels},
                      {"camera_shift_pixels", v.camera_shift_pixels}, {"tasks_per_batch", v.tasks_per_batch},
                      {"seed", v.seed}, {"head_input", v.head_input},
                      {"colour_swap", v.colour_swap}, {"xy_weight", v.xy_weight}, {"offset_weight", v.offset_weight}};
  return out.dump(2);
}

namespace {
// The VLM stage of a job: its steps, one JSON line per log_every steps in out_dir/vlm_stage.jsonl.
void run_vlm_stage(SmolVLA& policy, const Tokenizer& tok, const std::vector<Demo>& demos, const VlmStageConfig& cfg,
                   const std::string& out_dir, const VlmStageReport& report) {
  fs::create_directories(out_dir);
  const fs::path path = fs::path(out_dir) / "vlm_stage.jsonl";
  std::ofstream log(path, std::ios::trunc);
  VlmStage stage(policy, tok, demos, cfg);
  const auto t0 = std::chrono::steady_clock::now();
  while (stage.steps_done() < cfg.steps) {
    const VlmStageStep r = stage.step();
    if (!std::isfinite(r.loss)) throw std::runtime_error("vlm stage diverged: loss is not finite at step " + std::to_string(r.step));
    if (r.step % cfg.log_every == 0 || r.step == cfg.steps) {
      json line = {{"step", r.step}, {"loss", r.loss}, {"xy", r.xy}, {"drawer", r.drawer}, {"colour", r.colour},
                   {"held", r.held}, {"kind", r.kind}, {"colour_accuracy", r.colour_accuracy},
                   {"target_error_m", r.target_error_m}, {"lr", r.lr}, {"grad_norm", r.grad_norm},
                   {"seconds", std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count()}};
      if (cfg.offset_weight > 0) {  // only then: the lines of a stage without it stay as they were
        line["offset"] = r.offset;
        line["offset_error_m"] = r.offset_error_m;
      }
      log << line.dump() << "\n";
      log.flush();
      if (report.step) report.step(r, cfg.steps);
    }
  }
  // Where only the words can say which cube: the first frames (the log's last line).
  const VlmStageFirstFrames ff = stage.first_frames();
  log << json({{"first_frames", {{"frames", ff.frames}, {"target_error_m", ff.target_error_m},
                                 {"centroid_error_m", std::isnan(ff.centroid_error_m) ? json(nullptr) : json(ff.centroid_error_m)},
                                 {"colour_accuracy", ff.colour_accuracy}, {"localised", first_frames_localise(ff)}}}})
             .dump()
      << "\n";
  if (report.first_frames) report.first_frames(ff);
  if (!log) throw std::runtime_error(path.string() + ": cannot write the VLM stage log");
  // The prefix as the stage left it, expert untouched: a later job can start from it (init_from).
  save_model_folder(policy, tok, fs::path(out_dir) / "vlm_stage" / "pretrained_model");
}
}  // namespace

TrainStep run_train_job(const TrainJob& job, const std::function<void(std::int64_t, std::int64_t, double)>& progress,
                        const VlmStageReport& stage_report) {
  auto demos = load_demos(job.demos_path);
  if (job.state_dims < 0) throw std::invalid_argument("train job: state_dims must be >= 0 (0: all), got " + std::to_string(job.state_dims));
  std::unique_ptr<SmolVLA> policy;
  std::unique_ptr<Tokenizer> tok;
  const fs::path last = fs::path(job.out_dir) / "checkpoints" / "last";
  if (job.resume) {
    if (!fs::exists(last)) throw std::runtime_error(last.string() + ": no checkpoint to resume from");
    policy = load_smolvla((last / "pretrained_model").string());
    tok = std::make_unique<Tokenizer>(Tokenizer::from_file((last / "pretrained_model" / "tokenizer.json").string()));
    keep_state_dims(demos, policy->config().state_dim);  // the checkpoint says what it was trained on
  } else if (!job.init_from.empty()) {
    const fs::path from(job.init_from);
    for (const char* f : {"config.json", "model.safetensors", "tokenizer.json"})
      if (!fs::exists(from / f))
        throw std::runtime_error((from / f).string() + ": missing, init_from expects a pretrained_model folder");
    // a VLM stage on top writes OUT/vlm_stage/pretrained_model: never the folder it starts from
    const fs::path stage_out = fs::path(job.out_dir) / "vlm_stage" / "pretrained_model";
    std::error_code ec;
    if (job.vlm.steps > 0 && fs::exists(stage_out) && fs::equivalent(from, stage_out, ec))
      throw std::invalid_argument("train job: init_from " + from.string() + " is the folder this job's VLM stage would " +
                                  "overwrite (" + stage_out.string() + "): give another --out or --vlm-steps 0");
    policy = load_smolvla(from.string());
    tok = std::make_unique<Tokenizer>(Tokenizer::from_file((from / "tokenizer.json").string()));
    if (job.state_dims > 0 && job.state_dims != policy->config().state_dim)
      throw std::invalid_argument("train job: state_dims " + std::to_string(job.state_dims) + " but " + from.string() +
                                  " has state_dim " + std::to_string(policy->config().state_dim));
    keep_state_dims(demos, policy->config().state_dim);
    policy->normalizer() = fit_normalizer(demos, policy->config());
    if (job.vlm.steps > 0) run_vlm_stage(*policy, *tok, demos, job.vlm, job.out_dir, stage_report);
  } else {
    if (job.state_dims > 0) keep_state_dims(demos, job.state_dims);
    std::vector<std::string> texts;
    for (const auto& d : demos) texts.push_back(d.instruction);
    if (job.tokenizer == "word") {
      tok = std::make_unique<Tokenizer>(Tokenizer::build_word_level(texts));
    } else if (job.tokenizer == "bpe") {
      // trained on the distinct wordings, so a sentence's weight does not depend on its number of demos
      std::sort(texts.begin(), texts.end());
      texts.erase(std::unique(texts.begin(), texts.end()), texts.end());
      tok = std::make_unique<Tokenizer>(Tokenizer::train_byte_level_bpe(texts, job.bpe_vocab));
    } else {
      throw std::invalid_argument("train job: tokenizer must be 'word' or 'bpe', got '" + job.tokenizer + "'");
    }
    policy = std::make_unique<SmolVLA>(training_config(job.config_name, demos, tok->vocab_size(), job.vision, job.text), job.train.seed);
    policy->normalizer() = fit_normalizer(demos, policy->config());
    if (job.vlm.steps > 0) run_vlm_stage(*policy, *tok, demos, job.vlm, job.out_dir, stage_report);
  }
  for (const std::string& path : job.extra_demos_paths) {  // the action training's extra data
    auto extra = load_demos(path);
    keep_state_dims(extra, policy->config().state_dim);
    demos.insert(demos.end(), std::make_move_iterator(extra.begin()), std::make_move_iterator(extra.end()));
  }
  Trainer trainer(*policy, *tok, demos, job.train);
  if (job.resume) trainer.resume(fs::canonical(last).string());
  // recorded with the state components the policy sees (a resumed run's checkpoint fixes them,
  // whatever --state-dims says; 0 = all is written as the count)
  TrainJob recorded = job;
  recorded.state_dims = policy->config().state_dim;
  if (!job.init_from.empty() && !job.resume) {
    // the architecture and tokenizer are the folder's, not the job's flags (init_from names it)
    recorded.config_name = "init_from";
    recorded.vision = {};
    recorded.text = {};
    recorded.tokenizer = tok->model_type() == "BPE" ? "bpe" : "word";
    recorded.bpe_vocab = tok->vocab_size();
  }
  const std::string config_text = train_config_json(recorded);
  TrainLoop loop;
  loop.step = [&] { return trainer.step(); };
  loop.steps_done = [&] { return trainer.steps_done(); };
  loop.save = [&] {
    const fs::path step_dir(trainer.save_checkpoint(job.out_dir));
    write_train_config(step_dir / "pretrained_model", config_text);
    if (fs::exists(step_dir / "training_state" / "raw_model"))
      write_train_config(step_dir / "training_state" / "raw_model", config_text);
  };
  return run_training_loop(job.out_dir, job.train, job.resume, loop, progress);
}

void write_train_config(const fs::path& model_dir, const std::string& config_text) {
  const fs::path file = model_dir / "train_config.json";
  std::ofstream out(file);
  out << config_text << "\n";
  if (!out) throw std::runtime_error(file.string() + ": cannot write the training config");
}

TrainStep run_training_loop(const std::string& out_dir, const TrainConfig& cfg, bool resume, const TrainLoop& loop,
                            const std::function<void(std::int64_t, std::int64_t, double)>& progress) {
  fs::create_directories(out_dir);
  const fs::path log_path = fs::path(out_dir) / "loss.jsonl";
  // A resumed run continues the log: the lines a killed run wrote after its last checkpoint
  // are dropped (those steps run again) and the clock goes on from the last kept line.
  const double seconds_before = resume ? trim_loss_log(log_path.string(), loop.steps_done()) : 0.0;
  std::ofstream log(log_path, resume ? std::ios::app : std::ios::trunc);
  const auto t0 = std::chrono::steady_clock::now();
  TrainStep last_step;
  while (loop.steps_done() < cfg.steps) {
    last_step = loop.step();
    if (!std::isfinite(last_step.loss))
      throw std::runtime_error("training diverged: loss is not finite at step " + std::to_string(last_step.step));
    const double secs = seconds_before + std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
    if (last_step.step % cfg.log_every == 0 || last_step.step == cfg.steps) {
      log << json({{"step", last_step.step}, {"loss", last_step.loss}, {"lr", last_step.lr},
                   {"grad_norm", last_step.grad_norm}, {"seconds", secs}}).dump() << "\n";
      log.flush();
    }
    if (cfg.save_every > 0 && last_step.step % cfg.save_every == 0) loop.save();
    if (progress) progress(last_step.step, cfg.steps, last_step.loss);
  }
  loop.save();  // also when a finished run is resumed again (its checkpoint then records the resumed job)
  if (!log) throw std::runtime_error(log_path.string() + ": cannot write the loss log");
  log.close();
  if (loop.steps_done() > 0 && last_step.step == 0) {
    // a resumed run that had already finished: no step ran here, so report its last logged one
    last_step.step = loop.steps_done();
    const auto lines = read_loss_log(log_path.string());
    if (!lines.empty()) {
      const json& r = lines.back().second;
      last_step.loss = r.value("loss", 0.0);
      last_step.lr = r.value("lr", 0.0);
      last_step.grad_norm = r.value("grad_norm", 0.0);
    }
  }
  // Plot with gnuplot when it is installed (scripts/setup.sh installs gnuplot-nox).
  if (std::system("command -v gnuplot > /dev/null 2>&1") == 0) {
    // step/loss columns from the whole log (a resumed run appends to it).
    const fs::path dat = fs::path(out_dir) / "loss.dat";
    {
      std::ofstream out(dat);
      for (const auto& [line, r] : read_loss_log(log_path.string()))
        if (r.contains("loss")) out << r["step"].get<long long>() << " " << r["loss"].get<double>() << "\n";
    }
    const fs::path png = fs::path(out_dir) / "loss.png";
    const std::string cmd = "gnuplot -e \"set terminal png size 800,500; set output '" + png.string() +
                            "'; set xlabel 'step'; set ylabel 'flow-matching loss'; set logscale y; plot '" +
                            dat.string() + "' using 1:2 with lines title 'loss'\" > /dev/null 2>&1";
    if (std::system(cmd.c_str()) != 0) std::fprintf(stderr, "train-policy: gnuplot failed, %s not written\n", png.c_str());
    std::error_code ec;
    fs::remove(dat, ec);
  }
  return last_step;
}

}  // namespace smolvla
}  // namespace guard
