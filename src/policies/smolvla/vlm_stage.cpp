// The VLM stage (see include/guard/policies/smolvla/vlm_stage.h).
#include "guard/policies/smolvla/vlm_stage.h"

#include <ATen/CPUGeneratorImpl.h>
#include <torch/torch.h>

#include <cmath>
#include <map>
#include <stdexcept>

#include "guard/sim/grounding.h"
#include "policies/smolvla/train_batch.h"

namespace guard {
namespace smolvla {

namespace {
constexpr std::int64_t kPos = 0, kDrawerOut = 4, kColourOut = 5, kHeldOut = 9, kKindOut = 10;
static_assert(kKindOut + sim::kNumSubgoalKinds == kVlmHeadOutputs, "head layout");
static_assert(sim::kGroundingDims == 8, "grounding layout");
}  // namespace

std::vector<std::string> VlmStageConfig::problems() const {
  std::vector<std::string> out;
  if (steps < 0) out.push_back("vlm stage: steps must be >= 0, got " + std::to_string(steps));
  if (batch_size < 1) out.push_back("vlm stage: batch_size must be >= 1, got " + std::to_string(batch_size));
  if (!(lr > 0) || !std::isfinite(lr)) out.push_back("vlm stage: lr must be a finite value > 0, got " + std::to_string(lr));
  if (warmup_steps < 0) out.push_back("vlm stage: warmup_steps must be >= 0, got " + std::to_string(warmup_steps));
  if (shift_pixels < 0) out.push_back("vlm stage: shift_pixels must be >= 0, got " + std::to_string(shift_pixels));
  if (tasks_per_batch < 1) out.push_back("vlm stage: tasks_per_batch must be >= 1, got " + std::to_string(tasks_per_batch));
  if (head_input != "cache_values" && head_input != "hidden")
    out.push_back("vlm stage: head_input must be 'cache_values' or 'hidden', got '" + head_input + "'");
  if (log_every < 1) out.push_back("vlm stage: log_every must be >= 1, got " + std::to_string(log_every));
  return out;
}

double VlmStageConfig::lr_at(std::int64_t step) const {
  if (step < warmup_steps) return lr * static_cast<double>(step + 1) / static_cast<double>(warmup_steps + 1);
  const double span = static_cast<double>(std::max<std::int64_t>(1, steps - warmup_steps));
  const double p = std::min(1.0, static_cast<double>(step - warmup_steps) / span);
  const double floor = lr / 10;
  return floor + 0.5 * (lr - floor) * (1 + std::cos(M_PI * p));
}

GroundingLoss grounding_loss(const at::Tensor& out, const at::Tensor& targets) {
  if (out.dim() != 2 || out.size(1) != kVlmHeadOutputs || targets.dim() != 2 || targets.size(1) != sim::kGroundingDims ||
      targets.size(0) != out.size(0))
    throw std::invalid_argument("grounding_loss: expected out (B, 20) and targets (B, 8)");
  namespace F = torch::nn::functional;
  GroundingLoss l;
  l.xy = (out.narrow(1, kPos, 4) - targets.narrow(1, sim::kGroundTargetX, 4)).pow(2).mean();
  l.drawer = (out.select(1, kDrawerOut) - targets.select(1, sim::kGroundDrawer)).pow(2).mean();
  const auto colour = targets.select(1, sim::kGroundColour).to(torch::kLong);
  const auto named = colour.ge(0);
  if (named.any().item<bool>()) {
    const auto rows = named.nonzero().squeeze(1);
    l.colour = F::cross_entropy(out.narrow(1, kColourOut, 4).index_select(0, rows), colour.index_select(0, rows));
  } else {
    l.colour = torch::zeros({}, out.options());
  }
  l.held = F::binary_cross_entropy_with_logits(out.select(1, kHeldOut), targets.select(1, sim::kGroundHeld));
  l.kind = F::cross_entropy(out.narrow(1, kKindOut, sim::kNumSubgoalKinds), targets.select(1, sim::kGroundKind).to(torch::kLong));
  l.total = l.xy + l.drawer + l.colour + l.held + l.kind;
  return l;
}

struct VlmStage::Impl {
  SmolVLA* policy;
  const std::vector<Demo>* demos;
  VlmStageConfig cfg;
  std::int64_t step = 0;
  std::unique_ptr<FrameSampler> sampler;
  std::map<std::string, TokenizedText> tokens;
  torch::nn::Linear head{nullptr};
  std::vector<std::pair<std::string, torch::Tensor>> params;  // prefix, then head
  std::vector<torch::Tensor> m, v;

  // Loss of step s's batch (all groups pooled: one mean over its rows) and its two scores.
  std::pair<GroundingLoss, std::pair<double, double>> loss_for(std::int64_t s) {
    auto gen = at::detail::createCPUGenerator(detail::mix(cfg.seed ^ 0x7a11, static_cast<std::uint64_t>(s)));
    std::vector<torch::Tensor> outs, targets;
    for (const BatchDraw& draw : sampler->draws_for(s)) {
      const PrefixInputs in = frame_inputs(*policy, *demos, draw, tokens.at(draw.instruction), cfg.shift_pixels, 0.0, gen);
      const PrefixOutput po = policy->prefix().forward(in);
      // real language positions of the prefix: [cameras | language | state]
      const auto n_lang = in.tokens.size(1);
      const auto n_img = po.hidden.size(1) - n_lang - 1;
      const auto mask = in.token_mask.to(torch::kFloat).unsqueeze(2);                 // (B, L, 1)
      torch::Tensor per_position;                                                      // (B, L, F)
      if (cfg.head_input == "hidden") {
        per_position = po.hidden.narrow(1, n_img, n_lang);
      } else {  // the last layer's values (B, H_kv, N, D) -> (B, N, H_kv D)
        const auto& v = po.cache.values.back();
        per_position = v.permute({0, 2, 1, 3}).reshape({v.size(0), v.size(2), v.size(1) * v.size(3)}).narrow(1, n_img, n_lang);
      }
      const auto f = (per_position * mask).sum(1) / mask.sum(1).clamp_min(1.0);  // (B, F)
      outs.push_back(head->forward(f));
      auto t = torch::empty({static_cast<std::int64_t>(draw.samples.size()), sim::kGroundingDims});
      for (std::size_t i = 0; i < draw.samples.size(); ++i) {
        const auto [di, t0] = draw.samples[i];
        const Demo& d = (*demos)[di];
        t[static_cast<std::int64_t>(i)].copy_(torch::from_blob(const_cast<float*>(d.grounding.data()) + t0 * d.grounding_dim,
                                                               {d.grounding_dim}, torch::kFloat));
      }
      targets.push_back(t);
    }
    const auto out = torch::cat(outs), tgt = torch::cat(targets);
    GroundingLoss l = grounding_loss(out, tgt);
    torch::NoGradGuard ng;
    const auto colour = tgt.select(1, sim::kGroundColour);
    const auto named = colour.ge(0);
    const double n_named = named.sum().item<double>();
    const auto pred = out.narrow(1, kColourOut, 4).argmax(1).to(torch::kFloat);
    const double acc = n_named > 0 ? (pred.eq(colour) & named).sum().item<double>() / n_named : 0.0;
    const double err = (out.narrow(1, kPos, 2) - tgt.narrow(1, sim::kGroundTargetX, 2)).pow(2).sum(1).mean().sqrt().item<double>() *
                       sim::kGroundingScale;
    return {l, {acc, err}};
  }

  static VlmStageStep record(std::int64_t step, const GroundingLoss& l, std::pair<double, double> scores) {
    VlmStageStep r;
    r.step = step;
    r.loss = l.total.item<double>();
    r.xy = l.xy.item<double>();
    r.drawer = l.drawer.item<double>();
    r.colour = l.colour.item<double>();
    r.held = l.held.item<double>();
    r.kind = l.kind.item<double>();
    r.colour_accuracy = scores.first;
    r.target_error_m = scores.second;
    return r;
  }
};

VlmStage::VlmStage(SmolVLA& policy, const Tokenizer& tokenizer, const std::vector<Demo>& demos, const VlmStageConfig& config)
    : impl_(std::make_unique<Impl>()) {
  const auto p = config.problems();
  if (!p.empty()) throw std::invalid_argument(p[0]);
  if (demos.empty()) throw std::invalid_argument("vlm stage: no demonstrations");
  for (std::size_t i = 0; i < demos.size(); ++i)
    if (demos[i].grounding_dim != sim::kGroundingDims ||
        demos[i].grounding.size() != static_cast<std::size_t>(demos[i].steps * sim::kGroundingDims))
      throw std::invalid_argument("vlm stage: demo " + std::to_string(i) + " has no obs/grounding rows of " +
                                  std::to_string(sim::kGroundingDims) + " columns (collect the demonstrations with this "
                                  "version of guard collect-demos)");
  auto& I = *impl_;
  I.policy = &policy;
  I.demos = &demos;
  I.cfg = config;
  I.sampler = std::make_unique<FrameSampler>(demos, "demos", config.batch_size, config.tasks_per_batch, config.seed);
  I.tokens = encode_instructions(tokenizer, demos, policy.config().tokenizer_max_length);
  // the head's initial weights: PyTorch's Linear default, U(-1/sqrt(E), 1/sqrt(E)), from the stage's seed
  const auto& text = policy.config().prefix.text;
  const auto E = config.head_input == "hidden" ? text.width : text.n_kv_heads * text.head_dim;
  I.head = torch::nn::Linear(E, kVlmHeadOutputs);
  {
    torch::NoGradGuard ng;
    auto gen = at::detail::createCPUGenerator(detail::mix(config.seed, 0x4ead));
    const double bound = 1.0 / std::sqrt(static_cast<double>(E));
    I.head->weight.copy_(torch::rand({kVlmHeadOutputs, E}, gen) * (2 * bound) - bound);
    I.head->bias.copy_(torch::rand({kVlmHeadOutputs}, gen) * (2 * bound) - bound);
  }
  policy.prefix().set_trainable(true);
  I.params = policy.prefix().named_parameters();
  I.params.emplace_back("head.weight", I.head->weight);
  I.params.emplace_back("head.bias", I.head->bias);
  for (auto& kv : I.params) {
    I.m.push_back(torch::zeros_like(kv.second));
    I.v.push_back(torch::zeros_like(kv.second));
  }
}

VlmStage::~VlmStage() = default;

std::int64_t VlmStage::steps_done() const { return impl_->step; }

std::vector<std::pair<std::string, at::Tensor>> VlmStage::head_parameters() const {
  return {{"head.weight", impl_->head->weight}, {"head.bias", impl_->head->bias}};
}

VlmStageStep VlmStage::evaluate(std::int64_t s) {
  torch::NoGradGuard ng;
  const auto [l, scores] = impl_->loss_for(s);
  return Impl::record(s, l, scores);
}

VlmStageStep VlmStage::step() {
  auto& I = *impl_;
  const auto& cfg = I.cfg;
  for (auto& kv : I.params) kv.second.mutable_grad() = torch::Tensor();
  auto [l, scores] = I.loss_for(I.step);
  l.total.backward();
  const double lr = cfg.lr_at(I.step);
  const double norm = adamw_update(I.params, I.m, I.v, I.step, lr, AdamW{0.9, 0.95, 1e-8, 0.0, cfg.grad_clip_norm});
  ++I.step;
  VlmStageStep r = Impl::record(I.step, l, scores);
  r.lr = lr;
  r.grad_norm = norm;
  return r;
}

}  // namespace smolvla
}  // namespace guard
