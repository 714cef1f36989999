// The VLM stage (see include/guard/policies/smolvla/vlm_stage.h).
#include "guard/policies/smolvla/vlm_stage.h"

#include <ATen/CPUGeneratorImpl.h>
#include <torch/torch.h>

#include <cctype>
#include <cmath>
#include <map>
#include <set>
#include <stdexcept>
#include <tuple>

#include "guard/sim/grounding.h"
#include "guard/policies/smolvla/preprocess.h"
#include "policies/smolvla/train_batch.h"

namespace guard {
namespace smolvla {

namespace {
constexpr std::int64_t kPos = 0, kDrawerOut = 4, kColourOut = 5, kHeldOut = 9, kKindOut = 10;
static_assert(kKindOut + sim::kNumSubgoalKinds == kVlmHeadOutputs, "head layout");
static_assert(sim::kGroundingSubgoalDims == 8, "grounding layout");
const char* const kColourWords[sim::kNumNamedCubes] = {"red", "green", "blue", "yellow"};

bool word_char(char ch) { return std::isalnum(static_cast<unsigned char>(ch)) || ch == '_'; }
}  // namespace

std::vector<std::string> VlmStageConfig::problems() const {
  std::vector<std::string> out;
  if (steps < 0) out.push_back("vlm stage: steps must be >= 0, got " + std::to_string(steps));
  if (batch_size < 1) out.push_back("vlm stage: batch_size must be >= 1, got " + std::to_string(batch_size));
  if (!(lr > 0) || !std::isfinite(lr)) out.push_back("vlm stage: lr must be a finite value > 0, got " + std::to_string(lr));
  if (warmup_steps < 0) out.push_back("vlm stage: warmup_steps must be >= 0, got " + std::to_string(warmup_steps));
  if (shift_pixels < 0) out.push_back("vlm stage: shift_pixels must be >= 0, got " + std::to_string(shift_pixels));
  for (auto s : camera_shift_pixels)
    if (s < 0) out.push_back("vlm stage: camera_shift_pixels must be >= 0, got " + std::to_string(s));
  if (tasks_per_batch < 1) out.push_back("vlm stage: tasks_per_batch must be >= 1, got " + std::to_string(tasks_per_batch));
  if (threads < 1) out.push_back("vlm stage: threads must be >= 1, got " + std::to_string(threads));
  if (head_input != "cache_values" && head_input != "hidden")
    out.push_back("vlm stage: head_input must be 'cache_values' or 'hidden', got '" + head_input + "'");
  if (log_every < 1) out.push_back("vlm stage: log_every must be >= 1, got " + std::to_string(log_every));
  if (!(xy_weight > 0) || !std::isfinite(xy_weight))
    out.push_back("vlm stage: xy_weight must be a finite value > 0, got " + std::to_string(xy_weight));
  if (!(offset_weight >= 0) || !std::isfinite(offset_weight))
    out.push_back("vlm stage: offset_weight must be a finite value >= 0, got " + std::to_string(offset_weight));
  if (!(colour_swap >= 0 && colour_swap <= 1))
    out.push_back("vlm stage: colour_swap must be a probability in [0, 1], got " + std::to_string(colour_swap));
  return out;
}

double VlmStageConfig::lr_at(std::int64_t step) const {
  if (step < warmup_steps) return lr * static_cast<double>(step + 1) / static_cast<double>(warmup_steps + 1);
  const double span = static_cast<double>(std::max<std::int64_t>(1, steps - warmup_steps));
  const double p = std::min(1.0, static_cast<double>(step - warmup_steps) / span);
  const double floor = lr / 10;
  return floor + 0.5 * (lr - floor) * (1 + std::cos(M_PI * p));
}

std::array<float, 4> grounding_offsets(const float* row, const float* state) {
  const float tx = state[0] / static_cast<float>(sim::kGroundingScale), ty = state[1] / static_cast<float>(sim::kGroundingScale);
  return {row[sim::kGroundTargetX] - tx, row[sim::kGroundTargetY] - ty, row[sim::kGroundPlaceX] - tx, row[sim::kGroundPlaceY] - ty};
}

namespace {
// Mean square of (pred - target) over the entries whose target is finite (0 when none is).
at::Tensor masked_mse(const at::Tensor& pred, const at::Tensor& target) {
  const auto known = target.isfinite();
  if (known.all().item<bool>()) return (pred - target).pow(2).mean();
  return (pred - target.nan_to_num(0.0)).pow(2).masked_fill(~known, 0.0).sum() / known.sum().clamp_min(1).to(pred.scalar_type());
}
}  // namespace

GroundingLoss grounding_loss(const at::Tensor& out, const at::Tensor& targets, double xy_weight, const at::Tensor& offsets,
                             double offset_weight) {
  const std::int64_t n_out = kVlmHeadOutputs + (offset_weight > 0 ? kVlmOffsetOutputs : 0);
  if (out.dim() != 2 || out.size(1) != n_out || targets.dim() != 2 ||
      targets.size(1) < sim::kGroundingSubgoalDims || targets.size(0) != out.size(0))
    throw std::invalid_argument("grounding_loss: expected out (B, " + std::to_string(n_out) + ") and targets (B, >= 8)");
  if (offset_weight > 0 && (!offsets.defined() || offsets.dim() != 2 || offsets.size(0) != out.size(0) ||
                            offsets.size(1) != kVlmOffsetOutputs))
    throw std::invalid_argument("grounding_loss: an offset weight needs offsets (B, 4)");
  namespace F = torch::nn::functional;
  GroundingLoss l;
  // a place the row cannot say is NaN and left out
  l.xy = masked_mse(out.narrow(1, kPos, 4), targets.narrow(1, sim::kGroundTargetX, 4));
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
  l.total = xy_weight * l.xy + l.drawer + l.colour + l.held + l.kind;
  if (offset_weight > 0) {
    l.offset = masked_mse(out.narrow(1, kVlmHeadOutputs, kVlmOffsetOutputs), offsets.to(out.scalar_type()));
    l.total = l.total + offset_weight * l.offset;
  } else {
    l.offset = torch::zeros({}, out.options());
  }
  return l;
}

std::string permute_colour_words(const std::string& text, const std::array<int, sim::kNumNamedCubes>& to) {
  std::string out;
  std::size_t i = 0;
  while (i < text.size()) {
    if (!word_char(text[i])) {
      out += text[i++];
      continue;
    }
    std::size_t j = i;
    while (j < text.size() && word_char(text[j])) ++j;
    const std::string word = text.substr(i, j - i);
    int c = -1;
    for (int k = 0; k < sim::kNumNamedCubes; ++k)
      if (word == kColourWords[k]) c = k;
    out += c >= 0 ? kColourWords[to[static_cast<std::size_t>(c)]] : word;
    i = j;
  }
  return out;
}

void swap_grounding_row(float* row, const std::array<int, sim::kNumNamedCubes>& to) {
  const int c = static_cast<int>(row[sim::kGroundColour]);
  if (c < 0 || c >= sim::kNumNamedCubes) return;  // a drawer / button sub-goal: no cube named
  const int c2 = to[static_cast<std::size_t>(c)];
  const float* cubes = row + sim::kGroundCubesX;
  if (static_cast<int>(row[sim::kGroundKind]) == static_cast<int>(sim::Subgoal::Kind::kStackedOn)) {
    // the place is the base cube: the one whose position it is, renamed as well
    int base = -1;
    for (int k = 0; k < sim::kNumNamedCubes; ++k)
      if (k != c && cubes[2 * k] == row[sim::kGroundPlaceX] && cubes[2 * k + 1] == row[sim::kGroundPlaceY]) base = k;
    const float nan = std::nanf("");
    const int b2 = base >= 0 ? to[static_cast<std::size_t>(base)] : -1;
    row[sim::kGroundPlaceX] = b2 >= 0 ? cubes[2 * b2] : nan;
    row[sim::kGroundPlaceY] = b2 >= 0 ? cubes[2 * b2 + 1] : nan;
  }
  row[sim::kGroundTargetX] = cubes[2 * c2];
  row[sim::kGroundTargetY] = cubes[2 * c2 + 1];
  row[sim::kGroundColour] = static_cast<float>(c2);
  // the expert holds only the object of the current sub-goal: another cube is not held
  if (c2 != c) row[sim::kGroundHeld] = 0.f;
}

struct VlmStage::Impl {
  SmolVLA* policy;
  const std::vector<Demo>* demos;
  VlmStageConfig cfg;
  std::vector<std::int64_t> shifts;  // per camera (camera_shifts)
  std::unique_ptr<FrameSampler> sampler;
  std::map<std::string, TokenizedText> tokens;  // the demos' instructions and the renamed ones met so far
  std::unique_ptr<Tokenizer> tokenizer;
  std::set<std::string> held_out_wordings;       // never produced by a renaming
  std::set<std::string> multi_object;            // instructions of tasks that move two named cubes: never renamed
  torch::nn::Linear head{nullptr};
  OptimizerState opt;  // prefix, then head

  // The head's outputs (B, kVlmHeadOutputs) on prefix inputs.
  torch::Tensor head_out(const PrefixInputs& in) {
    const PrefixOutput po = policy->prefix().forward(in);
    // real language positions of the prefix: [cameras | language | state]
    const auto n_lang = in.tokens.size(1);
    const auto n_img = po.hidden.size(1) - n_lang - 1;
    const auto mask = in.token_mask.to(torch::kFloat).unsqueeze(2);  // (B, L, 1)
    torch::Tensor per_position;                                       // (B, L, F)
    if (cfg.head_input == "hidden") {
      per_position = po.hidden.narrow(1, n_img, n_lang);
    } else {  // the last layer's values (B, H_kv, N, D) -> (B, N, H_kv D)
      const auto& v = po.cache.values.back();
      per_position = v.permute({0, 2, 1, 3}).reshape({v.size(0), v.size(2), v.size(1) * v.size(3)}).narrow(1, n_img, n_lang);
    }
    const auto f = (per_position * mask).sum(1) / mask.sum(1).clamp_min(1.0);  // (B, F)
    return head->forward(f);
  }

  // A batch's readable scores (before the update): colour accuracy of the rows that name one,
  // RMS target-position error and RMS target-offset error (metres; 0 without offset outputs).
  struct Scores {
    double colour_accuracy = 0, target_error_m = 0, offset_error_m = 0;
  };

  // One batch group of step s: its prefix inputs, the instruction it reads and its rows.
  struct Group {
    PrefixInputs in;
    std::string text;
    std::vector<std::pair<std::size_t, std::int64_t>> samples;  // (demo, frame) of each row
    torch::Tensor targets;  // (n, kGroundingSubgoalDims)
    torch::Tensor offsets;  // (n, kVlmOffsetOutputs): grounding_offsets of the rows as answered
  };

  // The groups step s sees (deterministic given the seed and s).
  std::vector<Group> groups_for(std::int64_t s) {
    auto gen = at::detail::createCPUGenerator(detail::mix(cfg.seed ^ 0x7a11, static_cast<std::uint64_t>(s)));
    std::vector<Group> out;
    for (const BatchDraw& draw : sampler->draws_for(s)) {
      Group g;
      g.in = frame_inputs(*policy, *demos, draw, tokens.at(draw.instruction), shifts, 0.0, gen);
      g.text = draw.instruction;
      g.samples = draw.samples;
      // The colour swap: the group's instruction with its colour words renamed by a uniform
      // permutation, and the rows' cube named accordingly (drawn after the frames, so that a
      // stage without swaps draws what it always drew).
      std::array<int, sim::kNumNamedCubes> to{0, 1, 2, 3};
      bool swapped = false;
      if (cfg.colour_swap > 0 && !multi_object.count(draw.instruction) &&
          torch::rand({1}, gen).item<double>() < cfg.colour_swap) {
        const auto perm = torch::randperm(sim::kNumNamedCubes, gen);
        for (int k = 0; k < sim::kNumNamedCubes; ++k) to[static_cast<std::size_t>(k)] = static_cast<int>(perm[k].item<std::int64_t>());
        const std::string text = permute_colour_words(draw.instruction, to);
        if (text != draw.instruction && !held_out_wordings.count(text)) {
          auto it = tokens.find(text);
          if (it == tokens.end())
            it = tokens.emplace(text, tokenizer->encode_task(text, policy->config().tokenizer_max_length)).first;
          auto lang = language_tensors(it->second, static_cast<std::int64_t>(draw.samples.size()));
          g.in.tokens = std::move(lang.tokens);
          g.in.token_mask = std::move(lang.mask);
          g.text = text;
          swapped = true;
        }
      }
      g.targets = torch::empty({static_cast<std::int64_t>(draw.samples.size()), sim::kGroundingSubgoalDims});
      g.offsets = torch::empty({static_cast<std::int64_t>(draw.samples.size()), kVlmOffsetOutputs});
      for (std::size_t i = 0; i < draw.samples.size(); ++i) {
        const auto [di, t0] = draw.samples[i];
        const Demo& d = (*demos)[di];
        std::vector<float> row(d.grounding.begin() + t0 * d.grounding_dim, d.grounding.begin() + (t0 + 1) * d.grounding_dim);
        if (swapped) swap_grounding_row(row.data(), to);
        g.targets[static_cast<std::int64_t>(i)].copy_(torch::from_blob(row.data(), {sim::kGroundingSubgoalDims}, torch::kFloat));
        auto off = grounding_offsets(row.data(), d.state.data() + t0 * d.state_dim);
        g.offsets[static_cast<std::int64_t>(i)].copy_(torch::from_blob(off.data(), {kVlmOffsetOutputs}, torch::kFloat));
      }
      out.push_back(std::move(g));
    }
    return out;
  }

  // Loss of step s's batch (all groups pooled: one mean over its rows) and its two scores.
  std::pair<GroundingLoss, Scores> loss_for(std::int64_t s) {
    std::vector<torch::Tensor> outs, targets, offsets;
    for (const Group& g : groups_for(s)) {
      outs.push_back(head_out(g.in));
      targets.push_back(g.targets);
      offsets.push_back(g.offsets);
    }
    return pooled_loss(torch::cat(outs), torch::cat(targets), torch::cat(offsets));
  }

  // The same loss and its gradients over the trained parameters, the groups run as units on
  // cfg.threads workers (train_batch.h).
  struct StepResult {
    GroundingLoss loss;
    Scores scores;
    std::vector<torch::Tensor> grads;
  };
  StepResult gradients_for(std::int64_t s) {
    const auto groups = groups_for(s);
    std::vector<torch::Tensor> targets, offsets;
    for (const Group& g : groups) {
      targets.push_back(g.targets);
      offsets.push_back(g.offsets);
    }
    const auto tgt = torch::cat(targets), off = torch::cat(offsets);
    const auto outs = run_units(groups.size(), cfg.threads, [&](std::size_t u) { return head_out(groups[u].in); });
    std::vector<torch::Tensor> params;
    for (auto& kv : opt.params) params.push_back(kv.second);
    StepResult r;
    auto g = unit_gradients(
        outs,
        [&](const std::vector<torch::Tensor>& leaves) {
          std::tie(r.loss, r.scores) = pooled_loss(torch::cat(leaves), tgt, off);
          return r.loss.total;
        },
        params, cfg.threads);
    r.grads = std::move(g.grads);
    return r;
  }

  // The loss of the pooled head outputs `out` against their rows `tgt` and offsets `off`, and its scores.
  std::pair<GroundingLoss, Scores> pooled_loss(const torch::Tensor& out, const torch::Tensor& tgt,
                                                                  const torch::Tensor& off) {
    GroundingLoss l = grounding_loss(out, tgt, cfg.xy_weight, off, cfg.offset_weight);
    torch::NoGradGuard ng;
    const auto colour = tgt.select(1, sim::kGroundColour);
    const auto named = colour.ge(0);
    const double n_named = named.sum().item<double>();
    const auto pred = out.narrow(1, kColourOut, 4).argmax(1).to(torch::kFloat);
    const double acc = n_named > 0 ? (pred.eq(colour) & named).sum().item<double>() / n_named : 0.0;
    const double err = (out.narrow(1, kPos, 2) - tgt.narrow(1, sim::kGroundTargetX, 2)).pow(2).sum(1).mean().sqrt().item<double>() *
                       sim::kGroundingScale;
    const double off_err =
        cfg.offset_weight > 0
            ? (out.narrow(1, kVlmHeadOutputs, 2) - off.narrow(1, 0, 2)).pow(2).sum(1).mean().sqrt().item<double>() * sim::kGroundingScale
            : 0.0;
    return {l, {acc, err, off_err}};
  }

  static VlmStageStep record(std::int64_t step, const GroundingLoss& l, const Scores& scores) {
    VlmStageStep r;
    r.step = step;
    r.loss = l.total.item<double>();
    r.xy = l.xy.item<double>();
    r.drawer = l.drawer.item<double>();
    r.colour = l.colour.item<double>();
    r.held = l.held.item<double>();
    r.kind = l.kind.item<double>();
    r.colour_accuracy = scores.colour_accuracy;
    r.target_error_m = scores.target_error_m;
    r.offset = l.offset.item<double>();
    r.offset_error_m = scores.offset_error_m;
    return r;
  }
};

VlmStage::VlmStage(SmolVLA& policy, const Tokenizer& tokenizer, const std::vector<Demo>& demos, const VlmStageConfig& config)
    : impl_(std::make_unique<Impl>()) {
  const auto p = config.problems();
  if (!p.empty()) throw std::invalid_argument(p[0]);
  if (demos.empty()) throw std::invalid_argument("vlm stage: no demonstrations");
  // The sub-goal columns suffice without swaps (files from before the cube columns); a swap
  // needs every cube's position.
  const std::int64_t need = config.colour_swap > 0 ? sim::kGroundingDims : sim::kGroundingSubgoalDims;
  for (std::size_t i = 0; i < demos.size(); ++i)
    if (demos[i].grounding_dim < need ||
        demos[i].grounding.size() != static_cast<std::size_t>(demos[i].steps * demos[i].grounding_dim))
      throw std::invalid_argument("vlm stage: demo " + std::to_string(i) + " has no obs/grounding rows of " +
                                  std::to_string(need) + " columns" +
                                  (config.colour_swap > 0 ? " (the colour swap needs every cube's position)" : "") +
                                  " (collect the demonstrations with this version of guard collect-demos)");
  if (config.offset_weight > 0)
    for (std::size_t i = 0; i < demos.size(); ++i)
      if (demos[i].state_dim < 2)
        throw std::invalid_argument("vlm stage: demo " + std::to_string(i) + " has a state of " + std::to_string(demos[i].state_dim) +
                                    " dims; the offset term needs the tcp's x, y (its first two)");
  auto& I = *impl_;
  I.policy = &policy;
  I.demos = &demos;
  I.cfg = config;
  I.shifts = camera_shifts(config.shift_pixels, config.camera_shift_pixels, policy.config().prefix.n_cameras);
  I.sampler = std::make_unique<FrameSampler>(demos, "demos", config.batch_size, config.tasks_per_batch, config.seed);
  I.tokens = encode_instructions(tokenizer, demos, policy.config().tokenizer_max_length);
  I.tokenizer = std::make_unique<Tokenizer>(tokenizer);
  I.held_out_wordings.insert(config.swap_never_to.begin(), config.swap_never_to.end());
  I.multi_object.insert(config.swap_never_from.begin(), config.swap_never_from.end());
  // the head's initial weights: PyTorch's Linear default, U(-1/sqrt(E), 1/sqrt(E)), from the stage's seed
  const auto& text = policy.config().prefix.text;
  const auto E = config.head_input == "hidden" ? text.width : text.n_kv_heads * text.head_dim;
  const std::int64_t n_out = kVlmHeadOutputs + (config.offset_weight > 0 ? kVlmOffsetOutputs : 0);
  I.head = torch::nn::Linear(E, n_out);
  {
    torch::NoGradGuard ng;
    auto gen = at::detail::createCPUGenerator(detail::mix(config.seed, 0x4ead));
    const double bound = 1.0 / std::sqrt(static_cast<double>(E));
    // the first 20 rows drawn as they always were; the offset rows after them
    I.head->weight.narrow(0, 0, kVlmHeadOutputs).copy_(torch::rand({kVlmHeadOutputs, E}, gen) * (2 * bound) - bound);
    I.head->bias.narrow(0, 0, kVlmHeadOutputs).copy_(torch::rand({kVlmHeadOutputs}, gen) * (2 * bound) - bound);
    if (n_out > kVlmHeadOutputs) {
      I.head->weight.narrow(0, kVlmHeadOutputs, kVlmOffsetOutputs).copy_(torch::rand({kVlmOffsetOutputs, E}, gen) * (2 * bound) - bound);
      I.head->bias.narrow(0, kVlmHeadOutputs, kVlmOffsetOutputs).copy_(torch::rand({kVlmOffsetOutputs}, gen) * (2 * bound) - bound);
    }
  }
  policy.prefix().set_trainable(true);
  auto trained = policy.prefix().named_parameters();
  trained.emplace_back("head.weight", I.head->weight);
  trained.emplace_back("head.bias", I.head->bias);
  I.opt = OptimizerState(std::move(trained));
}

VlmStage::~VlmStage() = default;

std::int64_t VlmStage::steps_done() const { return impl_->opt.step; }

std::vector<std::pair<std::string, at::Tensor>> VlmStage::head_parameters() const {
  return {{"head.weight", impl_->head->weight}, {"head.bias", impl_->head->bias}};
}

VlmStageBatch VlmStage::batch(std::int64_t s) {
  torch::NoGradGuard ng;
  VlmStageBatch b;
  std::vector<torch::Tensor> t, o;
  for (const auto& g : impl_->groups_for(s)) {
    b.instructions.insert(b.instructions.end(), static_cast<std::size_t>(g.targets.size(0)), g.text);
    t.push_back(g.targets);
    o.push_back(g.offsets);
    b.samples.insert(b.samples.end(), g.samples.begin(), g.samples.end());
  }
  b.targets = torch::cat(t);
  b.offsets = torch::cat(o);
  return b;
}

bool first_frames_localise(const VlmStageFirstFrames& ff) {
  return ff.frames > 0 && std::isfinite(ff.centroid_error_m) && ff.centroid_error_m > 0 && std::isfinite(ff.target_error_m) &&
         ff.target_error_m <= kFirstFramesLocalisedRatio * ff.centroid_error_m;
}

VlmStageFirstFrames VlmStage::first_frames(std::int64_t batch) {
  auto& I = *impl_;
  torch::NoGradGuard ng;
  // the demos whose first row names a cube, grouped by instruction (one forward per group)
  std::map<std::string, std::vector<std::size_t>> by_text;
  for (std::size_t i = 0; i < I.demos->size(); ++i) {
    const Demo& d = (*I.demos)[i];
    if (d.steps > 0 && d.grounding[sim::kGroundColour] >= 0) by_text[d.instruction].push_back(i);
  }
  VlmStageFirstFrames r;
  double err = 0, base = 0;
  std::int64_t hits = 0, n_base = 0;
  auto gen = at::detail::createCPUGenerator(0);  // unused: no augmentation here
  const std::vector<std::int64_t> no_shift(I.shifts.size(), 0);
  for (const auto& [text, idx] : by_text)
    for (std::size_t from = 0; from < idx.size(); from += static_cast<std::size_t>(batch)) {
      BatchDraw draw;
      draw.instruction = text;
      for (std::size_t j = from; j < std::min(idx.size(), from + static_cast<std::size_t>(batch)); ++j) draw.samples.emplace_back(idx[j], 0);
      const auto out = I.head_out(frame_inputs(*I.policy, *I.demos, draw, I.tokens.at(text), no_shift, 0.0, gen));
      for (std::size_t j = 0; j < draw.samples.size(); ++j) {
        const Demo& d = (*I.demos)[draw.samples[j].first];
        const float* row = d.grounding.data();
        const auto o = out[static_cast<std::int64_t>(j)];
        err += std::hypot(o[kPos].item<double>() - row[sim::kGroundTargetX], o[kPos + 1].item<double>() - row[sim::kGroundTargetY]);
        hits += o.narrow(0, kColourOut, 4).argmax().item<std::int64_t>() == static_cast<std::int64_t>(row[sim::kGroundColour]);
        if (d.grounding_dim >= sim::kGroundingDims) {  // the centroid of the four cubes: knows the scene, not the word
          double cx = 0, cy = 0;
          for (int k = 0; k < sim::kNumNamedCubes; ++k) {
            cx += row[sim::kGroundCubesX + 2 * k] / sim::kNumNamedCubes;
            cy += row[sim::kGroundCubesX + 2 * k + 1] / sim::kNumNamedCubes;
          }
          base += std::hypot(cx - row[sim::kGroundTargetX], cy - row[sim::kGroundTargetY]);
          ++n_base;
        }
        ++r.frames;
      }
    }
  if (r.frames > 0) {
    r.target_error_m = err / static_cast<double>(r.frames) * sim::kGroundingScale;
    r.colour_accuracy = static_cast<double>(hits) / static_cast<double>(r.frames);
  }
  r.centroid_error_m = n_base > 0 ? base / static_cast<double>(n_base) * sim::kGroundingScale : std::nan("");
  return r;
}

VlmStageStep VlmStage::evaluate(std::int64_t s) {
  torch::NoGradGuard ng;
  const auto [l, scores] = impl_->loss_for(s);
  return Impl::record(s, l, scores);
}

VlmStageStep VlmStage::step() {
  auto& I = *impl_;
  const auto& cfg = I.cfg;
  const std::int64_t s = I.opt.step;
  auto g = I.gradients_for(s);
  const double lr = cfg.lr_at(s);
  const double norm = I.opt.apply_gradients(g.grads, lr, AdamW{0.9, 0.95, 1e-8, 0.0, cfg.grad_clip_norm});
  VlmStageStep r = Impl::record(I.opt.step, g.loss, g.scores);
  r.lr = lr;
  r.grad_norm = norm;
  return r;
}

}  // namespace smolvla
}  // namespace guard
