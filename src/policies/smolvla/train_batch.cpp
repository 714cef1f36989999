// Batch composition and prefix inputs shared by the training stages (train_batch.h).
#include "policies/smolvla/train_batch.h"

#include <torch/torch.h>

#include <nlohmann/json.hpp>

#include <algorithm>
#include <cmath>
#include <fstream>
#include <set>
#include <sstream>
#include <stdexcept>
#include <thread>

#include "guard/io/safetensors.h"
#include "guard/policies/smolvla/preprocess.h"
#include "guard/policies/tensor_io.h"

namespace guard {
namespace smolvla {

FrameSampler::FrameSampler(const std::vector<Demo>& demos, std::string sampling, std::int64_t batch_size,
                           std::int64_t tasks_per_batch, std::uint64_t seed)
    : demos_(&demos), sampling_(std::move(sampling)), batch_size_(batch_size), tasks_per_batch_(tasks_per_batch), seed_(seed) {
  for (std::size_t i = 0; i < demos.size(); ++i) {
    by_task_[demos[i].instruction].push_back(i);
    frames_end_.push_back((i ? frames_end_.back() : 0) + demos[i].steps);
    auto& ends = task_frames_end_[demos[i].instruction];
    ends.push_back((ends.empty() ? 0 : ends.back()) + demos[i].steps);
  }
}

// A frame drawn uniformly from demos whose frames end at `ends` (running counts): the demo's
// position in `ends` and the frame within it.
std::pair<std::size_t, std::int64_t> FrameSampler::draw_frame(const std::vector<std::int64_t>& ends, std::mt19937_64& rng) {
  const auto u = static_cast<std::int64_t>(rng() % static_cast<std::uint64_t>(ends.back()));
  const auto k = static_cast<std::size_t>(std::upper_bound(ends.begin(), ends.end(), u) - ends.begin());
  return {k, u - (k ? ends[k - 1] : 0)};
}

// A (demo, start frame) pair of the task: uniform over its demos and then their frames
// ("demos"), or uniform over all its frames ("frames").
std::pair<std::size_t, std::int64_t> FrameSampler::draw_start(const std::string& instruction, std::mt19937_64& rng) const {
  const auto& pool = by_task_.at(instruction);
  if (sampling_ == "frames") {
    const auto [k, t0] = draw_frame(task_frames_end_.at(instruction), rng);
    return {pool[k], t0};
  }
  const std::size_t i = pool[rng() % pool.size()];
  return {i, static_cast<std::int64_t>(rng() % static_cast<std::uint64_t>((*demos_)[i].steps))};
}

// The task of a draw: a demo uniformly ("demos") or a frame uniformly ("frames").
const std::string& FrameSampler::draw_task(std::mt19937_64& rng) const {
  const std::size_t i = sampling_ == "frames" ? draw_frame(frames_end_, rng).first : rng() % demos_->size();
  return (*demos_)[i].instruction;
}

std::vector<BatchDraw> FrameSampler::draws_for(std::int64_t s) const {
  std::mt19937_64 rng(detail::mix(seed_, static_cast<std::uint64_t>(s)));
  const auto B = batch_size_;
  const auto G = std::min<std::int64_t>({tasks_per_batch_, static_cast<std::int64_t>(by_task_.size()), B});
  std::vector<BatchDraw> out;
  std::set<std::string> used;
  for (std::int64_t g = 0; g < G; ++g) {
    // a demo (or frame) drawn uniformly among those of tasks not used yet = a task weighted
    // by its demos (frames)
    BatchDraw d;
    do {
      d.instruction = draw_task(rng);
    } while (used.count(d.instruction));
    used.insert(d.instruction);
    const auto n_g = B / G + (g < B % G ? 1 : 0);
    for (std::int64_t i = 0; i < n_g; ++i) d.samples.push_back(draw_start(d.instruction, rng));
    out.push_back(std::move(d));
  }
  return out;
}

double adamw_update(std::vector<std::pair<std::string, at::Tensor>>& params, std::vector<at::Tensor>& m,
                    std::vector<at::Tensor>& v, std::int64_t step, double lr, const AdamW& opt) {
  torch::NoGradGuard ng;
  double sq = 0;
  for (auto& kv : params)
    if (kv.second.grad().defined()) sq += kv.second.grad().pow(2).sum().item<double>();
  const double norm = std::sqrt(sq);
  const double clip = (opt.grad_clip_norm > 0 && norm > opt.grad_clip_norm) ? opt.grad_clip_norm / (norm + 1e-6) : 1.0;
  const double t = static_cast<double>(step + 1);
  const double bc1 = 1 - std::pow(opt.beta1, t), bc2 = 1 - std::pow(opt.beta2, t);
  for (std::size_t i = 0; i < params.size(); ++i) {
    auto& p = params[i].second;
    if (!p.grad().defined()) continue;
    auto g = p.grad() * clip;
    m[i].mul_(opt.beta1).add_(g, 1 - opt.beta1);
    v[i].mul_(opt.beta2).addcmul_(g, g, 1 - opt.beta2);
    if (opt.weight_decay != 0) p.mul_(1 - lr * opt.weight_decay);  // decoupled weight decay
    p.addcdiv_(m[i] / bc1, (v[i] / bc2).sqrt_().add_(opt.eps), -lr);
  }
  return norm;
}

std::map<std::string, TokenizedText> encode_instructions(const Tokenizer& tokenizer, const std::vector<Demo>& demos,
                                                         std::int64_t max_length) {
  std::map<std::string, TokenizedText> out;
  for (const auto& d : demos)
    if (!out.count(d.instruction)) out[d.instruction] = tokenizer.encode_task(d.instruction, max_length);
  return out;
}

at::Tensor group_images(const std::vector<Demo>& demos, const BatchDraw& draw, std::int64_t C, std::int64_t S,
                        const FramePreprocess& preprocess, const std::vector<std::int64_t>& shifts, at::Generator& gen) {
  if (static_cast<std::int64_t>(shifts.size()) != C)
    throw std::invalid_argument("group_images: " + std::to_string(shifts.size()) + " shifts for " + std::to_string(C) +
                                " cameras");
  const auto n_g = static_cast<std::int64_t>(draw.samples.size());
  auto images = torch::empty({n_g, C, 3, S, S});
  for (std::int64_t i = 0; i < n_g; ++i) {
    const auto [demo_index, t0] = draw.samples[static_cast<std::size_t>(i)];
    const Demo& d = demos[demo_index];
    for (std::int64_t cam = 0; cam < C; ++cam) {
      const auto& frames = d.cameras[static_cast<std::size_t>(cam)];
      auto f = torch::from_blob(const_cast<std::uint8_t*>(frames.data()) + t0 * d.height * d.width * 3,
                                {1, d.height, d.width, 3}, torch::kUInt8);
      auto img = preprocess(f, S);  // (1, 3, S, S)
      const auto p = shifts[static_cast<std::size_t>(cam)];
      if (p > 0) {
        auto padded =
            torch::nn::functional::pad(img, torch::nn::functional::PadFuncOptions({p, p, p, p}).mode(torch::kReplicate));
        auto off = torch::randint(2 * p + 1, {2}, gen, torch::kLong);
        img = padded.narrow(2, off[0].item<std::int64_t>(), S).narrow(3, off[1].item<std::int64_t>(), S);
      }
      images[i][cam].copy_(img[0]);
    }
  }
  return images;
}

at::Tensor group_states(const std::vector<Demo>& demos, const BatchDraw& draw, std::int64_t state_dim) {
  const auto n_g = static_cast<std::int64_t>(draw.samples.size());
  auto state = torch::empty({n_g, state_dim});
  for (std::int64_t i = 0; i < n_g; ++i) {
    const auto [demo_index, t0] = draw.samples[static_cast<std::size_t>(i)];
    const Demo& d = demos[demo_index];
    if (d.state_dim != state_dim)
      throw std::invalid_argument("group_states: demo " + std::to_string(demo_index) + " has state_dim " +
                                  std::to_string(d.state_dim) + ", expected " + std::to_string(state_dim));
    state[i].copy_(torch::from_blob(const_cast<float*>(d.state.data()) + t0 * d.state_dim, {d.state_dim}, torch::kFloat));
  }
  return state;
}

void add_state_noise(at::Tensor& state, std::int64_t state_dim, double sd, at::Generator& gen) {
  if (!(sd > 0)) return;
  // only the policy's own components; the zero padding up to max_state_dim stays zero
  auto noise = torch::randn({state.size(0), state_dim}, gen, torch::kFloat) * sd;
  state.narrow(1, 0, state_dim).add_(noise);
}

ActionChunks group_action_chunks(const std::vector<Demo>& demos, const BatchDraw& draw, std::int64_t H, std::int64_t A,
                                 std::int64_t action_dim, const std::function<at::Tensor(const at::Tensor&)>& normalize) {
  const auto n_g = static_cast<std::int64_t>(draw.samples.size());
  ActionChunks out;
  out.actions = torch::zeros({n_g, H, A});
  out.valid = torch::zeros({n_g, H, 1});
  for (std::int64_t i = 0; i < n_g; ++i) {
    const auto [demo_index, t0] = draw.samples[static_cast<std::size_t>(i)];
    const Demo& d = demos[demo_index];
    const auto n = std::min<std::int64_t>(H, d.steps - t0);
    auto chunk = torch::from_blob(const_cast<float*>(d.actions.data()) + t0 * d.action_dim, {n, d.action_dim}, torch::kFloat);
    out.actions[i].narrow(0, 0, n).narrow(1, 0, action_dim).copy_(normalize(chunk));
    out.valid[i].narrow(0, 0, n).fill_(1.0);
  }
  return out;
}

FlowDraw draw_flow(const at::Tensor& actions, std::int64_t M, at::Generator& gen) {
  if (M < 1) throw std::invalid_argument("flow_matching_error: flow_samples must be >= 1, got " + std::to_string(M));
  const auto n = actions.size(0) * M;
  FlowDraw d;
  d.noise = torch::randn({n, actions.size(1), actions.size(2)}, gen, torch::kFloat);
  // Beta(1.5, 1) by inversion: CDF x^1.5 -> u^(1/1.5).
  auto u = torch::rand({n}, gen, torch::kFloat);
  d.t = torch::pow(u, 1.0 / 1.5) * 0.999 + 0.001;
  return d;
}

FlowError flow_matching_terms(const at::Tensor& actions_in, const at::Tensor& valid_in, std::int64_t M, const FlowDraw& draw,
                              const at::Tensor& dim_weights, const VelocityFn& velocity) {
  if (M < 1) throw std::invalid_argument("flow_matching_error: flow_samples must be >= 1, got " + std::to_string(M));
  if (valid_in.dim() != 3 || valid_in.size(2) != 1) {
    std::ostringstream os;
    os << "flow_matching_error: valid has shape " << valid_in.sizes() << ", expected (B, H, 1)";
    throw std::invalid_argument(os.str());
  }
  auto actions = M > 1 ? actions_in.repeat({M, 1, 1}) : actions_in;
  auto valid = M > 1 ? valid_in.repeat({M, 1, 1}) : valid_in;
  const auto n = actions.size(0);
  if (draw.noise.sizes() != actions.sizes() || draw.t.dim() != 1 || draw.t.size(0) != n)
    throw std::invalid_argument("flow_matching_error: the draw does not match the tiled batch");
  const auto& noise = draw.noise;
  auto tt = draw.t.view({n, 1, 1});
  auto x_t = tt * noise + (1 - tt) * actions;
  auto target = noise - actions;
  auto v = velocity(x_t, draw.t);
  // Every dimension, weighted: with the padding's weight > 0 the zero-padded targets train it
  // toward 0 (LeRobot/openpi), so the padded inputs at low t look as they did in training.
  if (dim_weights.dim() != 1 || dim_weights.size(0) != v.size(2))
    throw std::invalid_argument("flow_matching_error: dim_weights must have " + std::to_string(v.size(2)) + " entries");
  return {((v - target).pow(2) * valid * dim_weights.view({1, 1, -1})).sum(), valid.sum()};
}

FlowError flow_matching_terms(const at::Tensor& actions, const at::Tensor& valid, std::int64_t M, at::Generator& gen,
                              const at::Tensor& dim_weights, const VelocityFn& velocity) {
  if (valid.dim() != 3 || valid.size(2) != 1) return flow_matching_terms(actions, valid, M, FlowDraw{}, dim_weights, velocity);
  return flow_matching_terms(actions, valid, M, draw_flow(actions, M, gen), dim_weights, velocity);
}

Normalizer fit_mean_std(const std::vector<Demo>& demos, const std::string& state_key, const std::string& action_key) {
  Normalizer n;
  auto fit = [&](bool state) {
    std::vector<double> s, s2;
    double count = 0;
    for (const auto& d : demos) {
      const auto dim = state ? d.state_dim : d.action_dim;
      const auto& v = state ? d.state : d.actions;
      if (s.empty()) s.assign(dim, 0.0), s2.assign(dim, 0.0);
      for (std::int64_t t = 0; t < d.steps; ++t)
        for (std::int64_t k = 0; k < dim; ++k) {
          const double x = v[t * dim + k];
          s[k] += x;
          s2[k] += x * x;
        }
      count += static_cast<double>(d.steps);
    }
    FeatureStats f;
    f.mode = NormMode::kMeanStd;
    for (std::size_t k = 0; k < s.size(); ++k) {
      const double mean = s[k] / count;
      const double var = std::max(0.0, s2[k] / count - mean * mean);
      // A component constant over the demos gets std 1, not 0 (or rounding
      // noise): dividing by eps alone would blow up any deviation at run time,
      // and the loaders refuse a std <= 0.
      double sd = std::sqrt(var);
      if (!(sd > 1e-6 * std::max(1.0, std::abs(mean)))) sd = 1.0;
      f.stats["mean"].push_back(static_cast<float>(mean));
      f.stats["std"].push_back(static_cast<float>(sd));
    }
    return f;
  };
  n.features[state_key] = fit(true);
  n.features[action_key] = fit(false);
  return n;
}

namespace {
void update_ema(OptimizerState& o) {
  if (o.ema.empty()) return;
  const double d = OptimizerState::ema_decay_at(o.ema_decay, o.step);
  torch::NoGradGuard no_grad;
  // as a lerp, ema + (1 - d) (param - ema): a weight that did not move stays exact
  for (std::size_t i = 0; i < o.params.size(); ++i) o.ema[i].lerp_(o.params[i].second.detach(), 1.0 - d);
}
}  // namespace

double OptimizerState::ema_decay_at(double decay, std::int64_t n) {
  return std::min(decay, (1.0 + static_cast<double>(n)) / (10.0 + static_cast<double>(n)));
}

void OptimizerState::enable_ema(double decay) {
  if (!(decay > 0 && decay < 1))
    throw std::invalid_argument("enable_ema: decay must be in (0, 1), got " + std::to_string(decay));
  ema_decay = decay;
  ema.clear();
  torch::NoGradGuard no_grad;
  for (auto& kv : params) ema.push_back(kv.second.detach().clone());
}

void OptimizerState::swap_ema() {
  torch::NoGradGuard no_grad;
  for (std::size_t i = 0; i < ema.size(); ++i) {
    at::Tensor held = params[i].second.detach().clone();
    params[i].second.copy_(ema[i]);
    ema[i].copy_(held);
  }
}

OptimizerState::OptimizerState(std::vector<std::pair<std::string, at::Tensor>> trained) : params(std::move(trained)) {
  for (auto& kv : params) {
    m.push_back(torch::zeros_like(kv.second));
    v.push_back(torch::zeros_like(kv.second));
  }
}

double OptimizerState::apply(const at::Tensor& loss, double lr, const AdamW& opt) {
  for (auto& kv : params) kv.second.mutable_grad() = torch::Tensor();
  loss.backward();
  const double norm = adamw_update(params, m, v, step, lr, opt);
  ++step;
  update_ema(*this);
  return norm;
}

double OptimizerState::apply_gradients(const std::vector<at::Tensor>& grads, double lr, const AdamW& opt) {
  if (grads.size() != params.size())
    throw std::invalid_argument("apply_gradients: " + std::to_string(grads.size()) + " gradients for " +
                                std::to_string(params.size()) + " parameters");
  for (std::size_t i = 0; i < params.size(); ++i) params[i].second.mutable_grad() = grads[i];
  const double norm = adamw_update(params, m, v, step, lr, opt);
  ++step;
  update_ema(*this);
  return norm;
}

std::vector<at::Tensor> run_units(std::size_t n, int threads, const std::function<at::Tensor(std::size_t)>& forward) {
  if (threads < 1) throw std::invalid_argument("run_units: threads must be >= 1, got " + std::to_string(threads));
  std::vector<at::Tensor> out(n);
  const auto workers = std::min<std::size_t>(static_cast<std::size_t>(threads), n);
  if (workers <= 1) {
    for (std::size_t u = 0; u < n; ++u) out[u] = forward(u);
    return out;
  }
  const bool grad = at::GradMode::is_enabled();
  const int caller_threads = at::get_num_threads();
  std::vector<std::exception_ptr> errors(workers);
  std::vector<std::thread> pool;
  for (std::size_t w = 0; w < workers; ++w)
    pool.emplace_back([&, w] {
      try {
        at::set_num_threads(1);  // this thread's OpenMP team (a new thread starts at the core count)
        at::AutoGradMode mode(grad);
        for (std::size_t u = w; u < n; u += workers) out[u] = forward(u);
      } catch (...) {
        errors[w] = std::current_exception();
      }
    });
  for (auto& t : pool) t.join();
  // the workers' set_num_threads also wrote libtorch's process-wide count: give the caller its own back
  at::set_num_threads(caller_threads);
  for (auto& e : errors)
    if (e) std::rethrow_exception(e);
  return out;
}

UnitGradients unit_gradients(const std::vector<at::Tensor>& outs,
                             const std::function<at::Tensor(const std::vector<at::Tensor>& leaves)>& combine,
                             const std::vector<at::Tensor>& params, int threads) {
  std::vector<at::Tensor> leaves;
  for (const auto& o : outs) leaves.push_back(o.detach().requires_grad_(true));
  UnitGradients r;
  r.loss = combine(leaves);
  const auto d_outs = torch::autograd::grad({r.loss}, leaves, {}, /*retain_graph=*/false, /*create_graph=*/false,
                                            /*allow_unused=*/true);
  std::vector<std::vector<at::Tensor>> per_unit(outs.size());
  run_units(outs.size(), threads, [&](std::size_t u) {
    if (d_outs[u].defined() && outs[u].requires_grad())
      per_unit[u] = torch::autograd::grad({outs[u]}, params, {d_outs[u]}, /*retain_graph=*/false,
                                             /*create_graph=*/false, /*allow_unused=*/true);
    return at::Tensor();
  });
  r.grads.assign(params.size(), at::Tensor());
  for (const auto& g : per_unit)
    for (std::size_t i = 0; i < g.size(); ++i)
      if (g[i].defined()) r.grads[i] = r.grads[i].defined() ? r.grads[i] + g[i] : g[i];
  r.loss = r.loss.detach();
  return r;
}

void OptimizerState::save(const std::filesystem::path& state_dir, std::uint64_t seed) const {
  std::filesystem::create_directories(state_dir);
  std::map<std::string, io::StTensor> opt;
  for (std::size_t i = 0; i < params.size(); ++i) {
    opt[params[i].first + ".exp_avg"] = from_tensor(m[i]);
    opt[params[i].first + ".exp_avg_sq"] = from_tensor(v[i]);
  }
  io::write_safetensors((state_dir / "optimizer_state.safetensors").string(), opt, {{"step", std::to_string(step)}});
  nlohmann::json j{{"step", step}, {"seed", seed}};
  if (!ema.empty()) j["ema_decay"] = ema_decay;
  std::ofstream(state_dir / "training_step.json") << j.dump() << "\n";
}

void OptimizerState::restore(const std::filesystem::path& state_dir) {
  std::ifstream f(state_dir / "training_step.json");
  if (!f) throw std::runtime_error((state_dir / "training_step.json").string() + ": cannot open the file");
  const nlohmann::json j = nlohmann::json::parse(f);
  const auto saved_step = j.at("step").get<std::int64_t>();
  const double saved_decay = j.value("ema_decay", 0.0);
  if (saved_decay != (ema.empty() ? 0.0 : ema_decay))
    throw std::invalid_argument((state_dir / "training_step.json").string() + ": the run kept " +
                                (saved_decay > 0 ? "a moving average with ema_decay " + std::to_string(saved_decay)
                                                 : std::string("no moving average")) +
                                "; resume it with the same --ema-decay");
  const auto opt = io::read_safetensors((state_dir / "optimizer_state.safetensors").string());
  for (std::size_t i = 0; i < params.size(); ++i) {
    if (!opt.contains(params[i].first + ".exp_avg") || !opt.contains(params[i].first + ".exp_avg_sq"))
      throw std::runtime_error((state_dir / "optimizer_state.safetensors").string() + ": no optimizer state for '" +
                               params[i].first + "' (the run froze it: resume with the run's own --freeze)");
    m[i] = to_tensor(opt.at(params[i].first + ".exp_avg"));
    v[i] = to_tensor(opt.at(params[i].first + ".exp_avg_sq"));
    if (m[i].sizes() != params[i].second.sizes())
      throw std::runtime_error(state_dir.string() + ": optimizer state of '" + params[i].first + "' has the wrong shape");
  }
  step = saved_step;
}

void point_last_at(const std::string& dir, const std::string& name) {
  const auto last = std::filesystem::path(dir) / "checkpoints" / "last";
  std::error_code ec;
  std::filesystem::remove(last, ec);
  std::filesystem::create_directory_symlink(name, last);
}

void check_demos_fit(const std::vector<Demo>& demos, std::int64_t n_cameras, std::int64_t state_dim,
                     std::int64_t action_dim, const std::string& who) {
  for (std::size_t i = 0; i < demos.size(); ++i) {
    const auto& d = demos[i];
    std::ostringstream why;
    if (static_cast<std::int64_t>(d.cameras.size()) < n_cameras)
      why << d.cameras.size() << " cameras, the policy needs " << n_cameras;
    else if (d.state_dim != state_dim)
      why << "state_dim " << d.state_dim << ", the policy has " << state_dim;
    else if (d.action_dim != action_dim)
      why << "action_dim " << d.action_dim << ", the policy has " << action_dim;
    if (!why.str().empty()) throw std::invalid_argument(who + ": demo " + std::to_string(i) + " has " + why.str());
  }
}

PrefixInputs frame_inputs(SmolVLA& policy, const std::vector<Demo>& demos, const BatchDraw& draw,
                          const TokenizedText& tokens, const std::vector<std::int64_t>& shifts, double state_noise,
                          at::Generator& gen) {
  const auto& c = policy.config();
  const auto n_g = static_cast<std::int64_t>(draw.samples.size());
  PrefixInputs in;
  in.images = group_images(demos, draw, c.prefix.n_cameras, c.prefix.vision.image_size,
                           [](const at::Tensor& f, std::int64_t side) { return preprocess_frames_u8(f, side); }, shifts, gen);
  in.state = policy.normalize_state(group_states(demos, draw, c.state_dim));
  add_state_noise(in.state, c.state_dim, state_noise, gen);
  auto lang = language_tensors(tokens, n_g);
  in.tokens = std::move(lang.tokens);
  in.token_mask = std::move(lang.mask);
  return in;
}

}  // namespace smolvla
}  // namespace guard
