// Batch composition and prefix inputs shared by the training stages (train_batch.h).
#include "policies/smolvla/train_batch.h"

#include <torch/torch.h>

#include <algorithm>
#include <cmath>
#include <set>

#include "guard/policies/smolvla/preprocess.h"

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

PrefixInputs frame_inputs(SmolVLA& policy, const std::vector<Demo>& demos, const BatchDraw& draw,
                          const TokenizedText& tokens, std::int64_t shift_pixels, double state_noise, at::Generator& gen) {
  const auto& c = policy.config();
  const auto S = c.prefix.vision.image_size, C = c.prefix.n_cameras;
  const auto n_g = static_cast<std::int64_t>(draw.samples.size());
  PrefixInputs in;
  in.images = torch::empty({n_g, C, 3, S, S});
  auto state = torch::empty({n_g, c.state_dim});
  for (std::int64_t i = 0; i < n_g; ++i) {
    const auto [demo_index, t0] = draw.samples[static_cast<std::size_t>(i)];
    const Demo& d = demos[demo_index];
    for (std::int64_t cam = 0; cam < C; ++cam) {
      const auto& frames = d.cameras[static_cast<std::size_t>(cam)];
      auto f = torch::from_blob(const_cast<std::uint8_t*>(frames.data()) + t0 * d.height * d.width * 3,
                                {1, d.height, d.width, 3}, torch::kUInt8);
      auto img = preprocess_frames_u8(f, S);  // (1, 3, S, S)
      if (shift_pixels > 0) {
        const auto p = shift_pixels;
        auto padded =
            torch::nn::functional::pad(img, torch::nn::functional::PadFuncOptions({p, p, p, p}).mode(torch::kReplicate));
        auto off = torch::randint(2 * p + 1, {2}, gen, torch::kLong);
        img = padded.narrow(2, off[0].item<std::int64_t>(), S).narrow(3, off[1].item<std::int64_t>(), S);
      }
      in.images[i][cam].copy_(img[0]);
    }
    state[i].copy_(torch::from_blob(const_cast<float*>(d.state.data()) + t0 * d.state_dim, {d.state_dim}, torch::kFloat));
  }
  in.state = policy.normalize_state(state);
  if (state_noise > 0) {
    // only the policy's own components; the zero padding up to max_state_dim stays zero
    auto noise = torch::randn({n_g, c.state_dim}, gen, torch::kFloat) * state_noise;
    in.state.narrow(1, 0, c.state_dim).add_(noise);
  }
  auto lang = language_tensors(tokens, n_g);
  in.tokens = std::move(lang.tokens);
  in.token_mask = std::move(lang.mask);
  return in;
}

}  // namespace smolvla
}  // namespace guard
