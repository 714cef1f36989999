// Tests of the VLM stage: the grounding objective's closed form and an
// independent computation of it, learning on a tiny model (only the prefix and
// the head move), determinism, the missing-labels error, and a train job that
// runs the stage before action training with the in-project BPE tokenizer.
#include <gtest/gtest.h>
#include <nlohmann/json.hpp>
#include <torch/torch.h>

#include <cmath>
#include <filesystem>
#include <fstream>
#include <random>

#include "guard/io/hdf5.h"
#include "guard/policies/smolvla/checkpoint.h"
#include "guard/policies/smolvla/train.h"
#include "guard/policies/smolvla/vlm_stage.h"
#include "guard/sim/grounding.h"
#include "guard/sim/world_state.h"
#include "guard_test_config.h"
#include "policies/train_fixtures.h"

using namespace guard::smolvla;
namespace fs = std::filesystem;
namespace gs = guard::sim;

namespace {

// Demos whose instruction names a colour (0 red .. 3 yellow) and whose frames show a bright
// square at a position that is the named object's (x, y); the grounding rows say both, so the
// objective is learnable only by reading the words and looking at the frames.
std::vector<Demo> grounded_demos(int n, int T, std::uint64_t seed) {
  const char* colours[4] = {"red", "green", "blue", "yellow"};
  std::mt19937_64 rng(seed);
  std::uniform_real_distribution<float> u(-0.8f, 0.8f);
  std::vector<Demo> out;
  for (int i = 0; i < n; ++i) {
    Demo d;
    const int c = i % 4;
    d.instruction = std::string("put the ") + colours[c] + " cube in the bowl";
    d.steps = T;
    d.height = d.width = 16;
    d.state_dim = 4;
    d.action_dim = 4;
    d.grounding_dim = gs::kGroundingDims;
    d.cameras.assign(2, std::vector<std::uint8_t>(static_cast<std::size_t>(T) * 16 * 16 * 3, 40));
    for (int t = 0; t < T; ++t) {
      const float x = u(rng), y = u(rng);
      const int r = static_cast<int>((y + 1) * 6), col = static_cast<int>((x + 1) * 6);
      for (int dr = 0; dr < 3; ++dr)
        for (int dc = 0; dc < 3; ++dc)
          for (int ch = 0; ch < 3; ++ch)
            d.cameras[0][static_cast<std::size_t>(((t * 16 + r + dr) * 16 + col + dc) * 3 + ch)] = 230;
      for (int k = 0; k < 4; ++k) d.state.push_back(0.1f * static_cast<float>(k));
      for (int k = 0; k < 4; ++k) d.actions.push_back(0.f);
      const float row[gs::kGroundingDims] = {x, y, 0.f, 0.3f, 0.f, static_cast<float>(c), 0.f,
                                             static_cast<float>(static_cast<int>(gs::Subgoal::Kind::kInBowl))};
      d.grounding.insert(d.grounding.end(), row, row + gs::kGroundingDims);
    }
    out.push_back(std::move(d));
  }
  return out;
}

VlmStageConfig quick_stage(std::int64_t steps) {
  VlmStageConfig v;
  v.steps = steps;
  v.batch_size = 8;
  v.lr = 3e-3;
  v.warmup_steps = 5;
  v.tasks_per_batch = 4;
  v.seed = 3;
  return v;
}

std::unique_ptr<SmolVLA> tiny_policy(const std::vector<Demo>& demos, const Tokenizer& tok, std::uint64_t seed) {
  auto c = training_config("tiny", demos, tok.vocab_size());
  auto p = std::make_unique<SmolVLA>(c, seed);
  p->normalizer() = fit_normalizer(demos, c);
  return p;
}

std::vector<std::string> instructions_of(const std::vector<Demo>& demos) {
  std::vector<std::string> t;
  for (const auto& d : demos) t.push_back(d.instruction);
  return t;
}

}  // namespace

// With every output 0: L_xy and L_drawer are the mean squares of the targets, each
// cross-entropy is the log of its class count (ln 4 + ln 10), the logistic loss ln 2.
// A row naming no colour (-1) leaves the colour term to the others; none naming one makes it 0.
TEST(VlmStage, GroundingLossClosedFormAtZeroOutput) {
  auto t = torch::tensor({{0.2f, -0.4f, 0.6f, 0.1f, 0.5f, 2.f, 1.f, 3.f},
                          {-0.3f, 0.1f, 0.0f, 0.8f, 0.0f, -1.f, 0.f, 9.f}});
  const auto out = torch::zeros({2, kVlmHeadOutputs});
  const auto l = grounding_loss(out, t);
  const double xy = (0.04 + 0.16 + 0.36 + 0.01 + 0.09 + 0.01 + 0.0 + 0.64) / 8;
  EXPECT_NEAR(l.xy.item<double>(), xy, 1e-6);
  EXPECT_NEAR(l.drawer.item<double>(), 0.25 / 2, 1e-6);
  EXPECT_NEAR(l.colour.item<double>(), std::log(4.0), 1e-6);
  EXPECT_NEAR(l.held.item<double>(), std::log(2.0), 1e-6);
  EXPECT_NEAR(l.kind.item<double>(), std::log(10.0), 1e-6);
  EXPECT_NEAR(l.total.item<double>(), xy + 0.125 + std::log(4.0) + std::log(2.0) + std::log(10.0), 1e-5);
  // the position term's weight scales it alone
  EXPECT_NEAR(grounding_loss(out, t, 10.0).total.item<double>(), 10 * xy + 0.125 + std::log(4.0) + std::log(2.0) + std::log(10.0),
              1e-5);
  auto none = t.clone();
  none.select(1, gs::kGroundColour).fill_(-1.f);
  EXPECT_EQ(grounding_loss(out, none).colour.item<double>(), 0.0);
  EXPECT_THROW(grounding_loss(torch::zeros({2, 19}), t), std::invalid_argument);
}

// Random outputs: every term recomputed in double precision from its definition
// (log-sum-exp, logistic loss) agrees with the tensor code to 1e-5.
TEST(VlmStage, GroundingLossMatchesAnIndependentComputation) {
  auto g = at::detail::createCPUGenerator(11);
  const int B = 5;
  const auto out = torch::randn({B, kVlmHeadOutputs}, g);
  auto t = torch::rand({B, gs::kGroundingDims}, g);
  const float colour[B] = {0, 3, -1, 1, 2}, held[B] = {1, 0, 0, 1, 1}, kind[B] = {0, 9, 6, 2, 5};
  for (int b = 0; b < B; ++b) {
    t[b][gs::kGroundColour] = colour[b];
    t[b][gs::kGroundHeld] = held[b];
    t[b][gs::kGroundKind] = kind[b];
  }
  auto O = [&](int b, int k) { return static_cast<double>(out[b][k].item<float>()); };
  auto T = [&](int b, int k) { return static_cast<double>(t[b][k].item<float>()); };
  auto ce = [&](int b, int from, int n, int cls) {
    double m = -1e300, s = 0;
    for (int k = 0; k < n; ++k) m = std::max(m, O(b, from + k));
    for (int k = 0; k < n; ++k) s += std::exp(O(b, from + k) - m);
    return m + std::log(s) - O(b, from + cls);
  };
  double xy = 0, dr = 0, col = 0, hl = 0, kd = 0;
  int named = 0;
  for (int b = 0; b < B; ++b) {
    for (int k = 0; k < 4; ++k) xy += std::pow(O(b, k) - T(b, k), 2) / (4.0 * B);
    dr += std::pow(O(b, 4) - T(b, 4), 2) / B;
    if (colour[b] >= 0) {
      col += ce(b, 5, 4, static_cast<int>(colour[b]));
      ++named;
    }
    const double z = O(b, 9);
    hl += (std::log1p(std::exp(-std::abs(z))) + std::max(z, 0.0) - z * held[b]) / B;
    kd += ce(b, 10, 10, static_cast<int>(kind[b])) / B;
  }
  col /= named;
  const auto l = grounding_loss(out, t);
  EXPECT_NEAR(l.xy.item<double>(), xy, 1e-5);
  EXPECT_NEAR(l.drawer.item<double>(), dr, 1e-5);
  EXPECT_NEAR(l.colour.item<double>(), col, 1e-5);
  EXPECT_NEAR(l.held.item<double>(), hl, 1e-5);
  EXPECT_NEAR(l.kind.item<double>(), kd, 1e-5);
  EXPECT_NEAR(l.total.item<double>(), xy + dr + col + hl + kd, 1e-4);
}

// The offset term (offset_weight > 0): with the 24 outputs at 0, L_off is the mean square of
// the finite offsets (a NaN place left out), added to the total with its weight; the 20-output
// terms are those of the stage without it. A row's offsets are its target and place minus
// the tcp's x, y (metres / 0.3).
TEST(VlmStage, OffsetTermClosedFormAndTheOffsetsOfARow) {
  auto t = torch::tensor({{0.2f, -0.4f, 0.6f, 0.1f, 0.5f, 2.f, 1.f, 3.f},
                          {-0.3f, 0.1f, 0.0f, 0.8f, 0.0f, -1.f, 0.f, 9.f}});
  const float nan = std::nanf("");
  const auto off = torch::tensor({{0.1f, -0.2f, 0.3f, nan}, {0.5f, 0.0f, -0.4f, 0.2f}});
  const auto out = torch::zeros({2, kVlmHeadOutputs + kVlmOffsetOutputs});
  const auto base = grounding_loss(torch::zeros({2, kVlmHeadOutputs}), t);
  const auto l = grounding_loss(out, t, 1.0, off, 2.5);
  const double mse = (0.01 + 0.04 + 0.09 + 0.25 + 0.0 + 0.16 + 0.04) / 7;
  EXPECT_NEAR(l.offset.item<double>(), mse, 1e-6);
  EXPECT_NEAR(l.xy.item<double>(), base.xy.item<double>(), 1e-7);
  EXPECT_NEAR(l.total.item<double>(), base.total.item<double>() + 2.5 * mse, 1e-5);
  EXPECT_EQ(base.offset.item<double>(), 0.0);
  EXPECT_THROW(grounding_loss(torch::zeros({2, kVlmHeadOutputs}), t, 1.0, off, 1.0), std::invalid_argument);  // no offset outputs
  EXPECT_THROW(grounding_loss(out, t, 1.0, {}, 1.0), std::invalid_argument);                                 // no offsets
  EXPECT_THROW(grounding_loss(out, t), std::invalid_argument);  // offset outputs without a weight
  const float row[gs::kGroundingSubgoalDims] = {0.2f, -0.4f, 0.6f, 0.1f, 0.f, 0.f, 0.f, 0.f};
  const float state[4] = {0.03f, -0.06f, 0.1f, 0.02f};  // tcp (0.1, -0.2) in units of 0.3 m
  const auto o = grounding_offsets(row, state);
  EXPECT_NEAR(o[0], 0.1f, 1e-6);
  EXPECT_NEAR(o[1], -0.2f, 1e-6);
  EXPECT_NEAR(o[2], 0.5f, 1e-6);
  EXPECT_NEAR(o[3], 0.3f, 1e-6);
}

// A stage with an offset weight: every batch row's offsets are its (possibly renamed) target
// and place minus its own frame's tcp, recomputed here from the demo and frame the batch
// names; the head has 24 outputs whose first 20 rows start where the stage without the term
// starts; a step's loss is the weighted sum of its logged parts; bad values are refused.
TEST(VlmStage, OffsetsFollowEachFrameAndTheColourSwap) {
  auto demos = grounded_demos(8, 6, 1);
  std::mt19937_64 rng(4);
  std::uniform_real_distribution<float> u(-0.25f, 0.25f);
  for (auto& d : demos)
    for (std::int64_t f = 0; f < d.steps; ++f) {
      d.state[static_cast<std::size_t>(f * 4)] = u(rng);  // tcp x, y (m)
      d.state[static_cast<std::size_t>(f * 4 + 1)] = u(rng);
      float* row = d.grounding.data() + f * d.grounding_dim;
      const int c = static_cast<int>(row[gs::kGroundColour]);
      for (int k = 0; k < 4; ++k) {  // cube columns: the named cube where the row says, the others anywhere
        row[gs::kGroundCubesX + 2 * k] = k == c ? row[gs::kGroundTargetX] : 3 * u(rng);
        row[gs::kGroundCubesX + 2 * k + 1] = k == c ? row[gs::kGroundTargetY] : 3 * u(rng);
      }
    }
  const Tokenizer tok = Tokenizer::train_byte_level_bpe(instructions_of(demos), 300);
  auto policy = tiny_policy(demos, tok, 5);
  auto cfg = quick_stage(3);
  cfg.offset_weight = 2.0;
  cfg.colour_swap = 0.5;
  cfg.xy_weight = 3.0;
  VlmStage stage(*policy, tok, demos, cfg);
  int swapped = 0, rows = 0;
  for (std::int64_t s = 0; s < 6; ++s) {
    const auto b = stage.batch(s);
    ASSERT_EQ(b.samples.size(), static_cast<std::size_t>(b.targets.size(0)));
    ASSERT_EQ(b.offsets.size(1), kVlmOffsetOutputs);
    for (std::size_t i = 0; i < b.samples.size(); ++i) {
      const auto [di, f] = b.samples[i];
      const Demo& d = demos[di];
      const double tx = d.state[static_cast<std::size_t>(f * 4)] / gs::kGroundingScale;
      const double ty = d.state[static_cast<std::size_t>(f * 4 + 1)] / gs::kGroundingScale;
      const auto row = b.targets[static_cast<std::int64_t>(i)];
      const auto o = b.offsets[static_cast<std::int64_t>(i)];
      EXPECT_NEAR(o[0].item<double>(), row[gs::kGroundTargetX].item<double>() - tx, 1e-5);
      EXPECT_NEAR(o[1].item<double>(), row[gs::kGroundTargetY].item<double>() - ty, 1e-5);
      EXPECT_NEAR(o[2].item<double>(), row[gs::kGroundPlaceX].item<double>() - tx, 1e-5);
      EXPECT_NEAR(o[3].item<double>(), row[gs::kGroundPlaceY].item<double>() - ty, 1e-5);
      swapped += b.instructions[i] != d.instruction;
      ++rows;
    }
  }
  EXPECT_GT(swapped, 0);  // renamed rows were checked too
  EXPECT_LT(swapped, rows);
  const auto head = stage.head_parameters();
  ASSERT_EQ(head[0].second.size(0), kVlmHeadOutputs + kVlmOffsetOutputs);
  auto plain_policy = tiny_policy(demos, tok, 5);
  auto plain_cfg = cfg;
  plain_cfg.offset_weight = 0.0;
  VlmStage plain(*plain_policy, tok, demos, plain_cfg);
  const auto plain_head = plain.head_parameters();
  ASSERT_EQ(plain_head[0].second.size(0), kVlmHeadOutputs);
  EXPECT_TRUE(torch::equal(head[0].second.narrow(0, 0, kVlmHeadOutputs), plain_head[0].second));
  EXPECT_TRUE(torch::equal(head[1].second.narrow(0, 0, kVlmHeadOutputs), plain_head[1].second));
  const VlmStageStep r = stage.step();
  EXPECT_GT(r.offset, 0.0);
  EXPECT_GT(r.offset_error_m, 0.0);
  EXPECT_NEAR(r.loss, 3.0 * r.xy + r.drawer + r.colour + r.held + r.kind + 2.0 * r.offset, 1e-5 * (1 + r.loss));
  EXPECT_EQ(plain.step().offset, 0.0);
  auto bad = quick_stage(1);
  bad.offset_weight = -1;
  ASSERT_EQ(bad.problems().size(), 1u);
  auto flat = demos;
  for (auto& d : flat) {
    std::vector<float> x;
    for (std::int64_t f = 0; f < d.steps; ++f) x.push_back(d.state[static_cast<std::size_t>(f * 4)]);
    d.state = x;
    d.state_dim = 1;
  }
  try {
    VlmStage refused(*plain_policy, tok, flat, cfg);
    ADD_FAILURE() << "expected a refusal";
  } catch (const std::invalid_argument& e) {
    EXPECT_NE(std::string(e.what()).find("the offset term needs the tcp's x, y"), std::string::npos) << e.what();
  }
}

// 80 steps on a tiny model: the loss of a fixed batch falls to under half, only the prefix
// (and the head) move, the action expert is bit-for-bit untouched, and a second run from the
// same seeds repeats every step's loss exactly.
TEST(VlmStage, LearnsMovesOnlyThePrefixAndIsDeterministic) {
  const auto demos = grounded_demos(8, 6, 1);
  const Tokenizer tok = Tokenizer::train_byte_level_bpe(instructions_of(demos), 300);
  auto policy = tiny_policy(demos, tok, 5);
  std::map<std::string, torch::Tensor> before;
  for (const auto& [k, v] : policy->named_parameters()) before[k] = v.detach().clone();
  VlmStage stage(*policy, tok, demos, quick_stage(80));
  const double first = stage.evaluate(0).loss;
  std::vector<double> losses;
  while (stage.steps_done() < 80) losses.push_back(stage.step().loss);
  const double last = stage.evaluate(0).loss;
  EXPECT_LT(last, 0.5 * first) << "first " << first << " last " << last;
  int prefix_moved = 0;
  for (const auto& [k, v] : policy->named_parameters()) {
    const bool same = torch::equal(v, before.at(k));
    if (k.find("lm_expert") != std::string::npos || k.find("action_") != std::string::npos) EXPECT_TRUE(same) << k;
    else prefix_moved += !same;
  }
  EXPECT_GT(prefix_moved, 10);
  auto again = tiny_policy(demos, tok, 5);
  VlmStage stage2(*again, tok, demos, quick_stage(80));
  for (std::size_t i = 0; i < losses.size(); ++i) ASSERT_EQ(stage2.step().loss, losses[i]) << "step " << i;
}

// The stage's groups run on VlmStageConfig::threads workers (as the action stage's): 1, 2 and
// 5 workers (more than its 4 groups) take bit-identical steps, and a step's loss is
// evaluate()'s, which pools the groups through one graph.
TEST(VlmStage, WorkerThreadsTakeBitIdenticalSteps) {
  const auto demos = grounded_demos(8, 6, 1);
  const Tokenizer tok = Tokenizer::train_byte_level_bpe(instructions_of(demos), 300);
  std::vector<double> losses1;
  std::vector<torch::Tensor> params1;
  for (int threads : {1, 2, 5}) {
    auto policy = tiny_policy(demos, tok, 5);
    auto cfg = quick_stage(3);
    cfg.threads = threads;
    VlmStage stage(*policy, tok, demos, cfg);
    std::vector<double> losses;
    while (stage.steps_done() < 3) {
      const double serial = stage.evaluate(stage.steps_done()).loss;
      const double loss = stage.step().loss;
      EXPECT_NEAR(loss, serial, 1e-6 * std::abs(serial)) << threads;
      losses.push_back(loss);
    }
    std::vector<torch::Tensor> params;
    for (const auto& kv : policy->named_parameters()) params.push_back(kv.second.detach().clone());
    if (threads == 1) {
      losses1 = losses, params1 = params;
      continue;
    }
    EXPECT_EQ(losses, losses1) << threads;
    for (std::size_t i = 0; i < params.size(); ++i) EXPECT_TRUE(torch::equal(params[i], params1[i])) << threads << " " << i;
  }
  auto bad = quick_stage(1);
  bad.threads = 0;
  ASSERT_EQ(bad.problems().size(), 1u);
}

// What the head reads decides what the stage can train. On the last layer's cached values
// (default) the loss cannot depend on that layer's queries, output projection, MLP or the
// final norm, so they stay bit-exact while its k / v projections move; on the final hidden
// states (head_input "hidden") they all move. Both learn; the head's width is H_kv x D or E.
TEST(VlmStage, TheHeadReadsTheCacheOrTheHiddenStates) {
  const auto demos = grounded_demos(8, 6, 1);
  const Tokenizer tok = Tokenizer::train_byte_level_bpe(instructions_of(demos), 300);
  for (const std::string input : {"cache_values", "hidden"}) {
    auto policy = tiny_policy(demos, tok, 5);
    const auto& text = policy->config().prefix.text;
    const std::string last = "text_model.layers." + std::to_string(text.n_layers - 1) + ".";
    std::map<std::string, torch::Tensor> before;
    for (const auto& [k, v] : policy->named_parameters()) before[k] = v.detach().clone();
    auto cfg = quick_stage(60);
    cfg.head_input = input;
    VlmStage stage(*policy, tok, demos, cfg);
    EXPECT_EQ(stage.head_parameters()[0].second.size(1), input == "hidden" ? text.width : text.n_kv_heads * text.head_dim);
    const double first = stage.evaluate(0).loss;
    while (stage.steps_done() < 60) stage.step();
    EXPECT_LT(stage.evaluate(0).loss, 0.6 * first) << input;
    int checked_fixed = 0, checked_moved = 0;
    for (const auto& [k, v] : policy->named_parameters()) {
      const bool same = torch::equal(v, before.at(k));
      const bool in_last = k.find(last) != std::string::npos;
      const bool kv = k.find("k_proj") != std::string::npos || k.find("v_proj") != std::string::npos ||
                      k.find("input_layernorm") != std::string::npos;
      const bool after_cache = (in_last && !kv) || k.find("text_model.norm.") != std::string::npos;
      if (after_cache) {
        EXPECT_EQ(same, input == "cache_values") << input << " " << k;
        ++checked_fixed;
      } else if (in_last && k.find("v_proj") != std::string::npos) {
        EXPECT_FALSE(same) << input << " " << k;
        ++checked_moved;
      }
    }
    EXPECT_GE(checked_fixed, 5) << input;
    EXPECT_GE(checked_moved, 1) << input;
  }
  VlmStageConfig bad = quick_stage(3);
  bad.head_input = "pooled";
  ASSERT_EQ(bad.problems().size(), 1u);
}

TEST(VlmStage, DemosWithoutGroundingRowsAreRejected) {
  auto demos = grounded_demos(4, 3, 2);
  demos[2].grounding.clear();
  demos[2].grounding_dim = 0;
  const Tokenizer tok = Tokenizer::build_word_level(instructions_of(demos));
  auto policy = tiny_policy(demos, tok, 1);
  try {
    VlmStage stage(*policy, tok, demos, quick_stage(3));
    FAIL() << "expected std::invalid_argument";
  } catch (const std::invalid_argument& e) {
    EXPECT_NE(std::string(e.what()).find("demo 2 has no obs/grounding rows of 8 columns"), std::string::npos) << e.what();
  }
  VlmStageConfig bad = quick_stage(3);
  bad.lr = -1;
  EXPECT_FALSE(bad.problems().empty());
}

// Whole colour words are renamed (punctuation and other words byte for byte, "reddish" and
// "redo" left alone), two colours consistently, the identity changes nothing.
TEST(VlmStage, ColourWordsArePermutedAsWholeWords) {
  EXPECT_EQ(permute_colour_words("put the red cube in the bowl", {1, 0, 2, 3}), "put the green cube in the bowl");
  EXPECT_EQ(permute_colour_words("stack the red cube on the blue cube", {2, 1, 0, 3}), "stack the blue cube on the red cube");
  EXPECT_EQ(permute_colour_words("red, then yellow.\n", {3, 2, 1, 0}), "yellow, then red.\n");
  EXPECT_EQ(permute_colour_words("a reddish redo of bluegreen", {1, 2, 3, 0}), "a reddish redo of bluegreen");
  EXPECT_EQ(permute_colour_words("open the drawer", {1, 2, 3, 0}), "open the drawer");
  EXPECT_EQ(permute_colour_words("put the green cube on the left plate", {0, 1, 2, 3}), "put the green cube on the left plate");
}

// The stage's four colour words are the simulator's: the colour part of each named cube's
// object name, in the grounding rows' colour order (sim::Object c = colour c). A colour
// renamed in the simulator, or reordered, fails here instead of silently never being swapped.
TEST(VlmStage, ColourWordsAreTheSimulatorsCubeColoursInRowOrder) {
  std::vector<std::string> word;
  for (int c = 0; c < guard::sim::kNumNamedCubes; ++c) {
    const std::string n = guard::sim::object_name(static_cast<guard::sim::Object>(c));
    ASSERT_NE(n.find("_cube"), std::string::npos) << n;
    word.push_back(n.substr(0, n.find('_')));
  }
  std::string all;
  for (const auto& w : word) all += (all.empty() ? "" : " ") + w;
  std::string shifted;
  for (int c = 0; c < guard::sim::kNumNamedCubes; ++c) shifted += (c ? " " : "") + word[static_cast<std::size_t>((c + 1) % 4)];
  EXPECT_EQ(permute_colour_words(all, {1, 2, 3, 0}), shifted);  // colour c -> c + 1, every word recognised
}

namespace {
// A row (with the cube columns) naming cube `c` at sub-goal `kind`, the cubes at (0.1 k, -0.2 k).
std::array<float, gs::kGroundingDims> cube_row(int c, gs::Subgoal::Kind kind, float place_x, float place_y, float held) {
  std::array<float, gs::kGroundingDims> r{};
  for (int k = 0; k < 4; ++k) {
    r[gs::kGroundCubesX + 2 * k] = 0.1f * static_cast<float>(k);
    r[gs::kGroundCubesX + 2 * k + 1] = -0.2f * static_cast<float>(k);
  }
  r[gs::kGroundTargetX] = c >= 0 ? r[gs::kGroundCubesX + 2 * c] : 0.7f;
  r[gs::kGroundTargetY] = c >= 0 ? r[gs::kGroundCubesX + 2 * c + 1] : 0.4f;
  r[gs::kGroundPlaceX] = place_x;
  r[gs::kGroundPlaceY] = place_y;
  r[gs::kGroundDrawer] = 0.25f;
  r[gs::kGroundColour] = static_cast<float>(c);
  r[gs::kGroundHeld] = held;
  r[gs::kGroundKind] = static_cast<float>(static_cast<int>(kind));
  return r;
}
}  // namespace

// The named cube follows the renaming (target from its cube columns, colour, held only when
// unchanged); a fixture place stays; a stacking base is renamed too (NaN when no cube stands
// at the place); a drawer row names no cube and stays as it is.
TEST(VlmStage, SwapRenamesTheNamedCubeAndTheStackingBase) {
  const std::array<int, 4> to{2, 3, 0, 1};
  auto r = cube_row(0, gs::Subgoal::Kind::kInBowl, 0.0f, 0.43f, 1.f);
  swap_grounding_row(r.data(), to);
  EXPECT_EQ(r[gs::kGroundColour], 2.f);
  EXPECT_EQ(r[gs::kGroundTargetX], 0.2f);
  EXPECT_EQ(r[gs::kGroundTargetY], -0.4f);
  EXPECT_EQ(r[gs::kGroundPlaceX], 0.0f);
  EXPECT_EQ(r[gs::kGroundPlaceY], 0.43f);
  EXPECT_EQ(r[gs::kGroundHeld], 0.f);  // the gripper holds red, not blue
  EXPECT_EQ(r[gs::kGroundDrawer], 0.25f);
  auto same = cube_row(1, gs::Subgoal::Kind::kInBowl, 0.0f, 0.43f, 1.f);
  swap_grounding_row(same.data(), {0, 1, 3, 2});  // green stays green: still held
  EXPECT_EQ(same[gs::kGroundColour], 1.f);
  EXPECT_EQ(same[gs::kGroundHeld], 1.f);
  // stack green (1) on yellow (3): green -> yellow's name 3, the base yellow -> 1
  auto st = cube_row(1, gs::Subgoal::Kind::kStackedOn, 0.3f, -0.6f, 0.f);
  swap_grounding_row(st.data(), to);
  EXPECT_EQ(st[gs::kGroundColour], 3.f);
  EXPECT_EQ(st[gs::kGroundTargetX], 0.3f);
  EXPECT_EQ(st[gs::kGroundPlaceX], 0.1f);
  EXPECT_EQ(st[gs::kGroundPlaceY], -0.2f);
  auto lost = cube_row(1, gs::Subgoal::Kind::kStackedOn, 0.55f, 0.55f, 0.f);
  swap_grounding_row(lost.data(), to);
  EXPECT_TRUE(std::isnan(lost[gs::kGroundPlaceX]));
  EXPECT_TRUE(std::isnan(lost[gs::kGroundPlaceY]));
  auto drawer = cube_row(-1, gs::Subgoal::Kind::kDrawerOpen, 0.7f, 0.4f, 0.f);
  const auto before = drawer;
  swap_grounding_row(drawer.data(), to);
  EXPECT_EQ(drawer, before);
}

// A place the row cannot say (NaN) is left out of L_xy's mean: the mean over the known
// entries; rows wider than 8 (the cube columns) read their first 8.
TEST(VlmStage, GroundingLossLeavesOutAnUnknownPlace) {
  const float nan = std::nanf("");
  auto t = torch::tensor({{0.2f, -0.4f, nan, nan, 0.5f, 2.f, 1.f, 3.f, 9.f, 9.f},
                          {-0.3f, 0.1f, 0.0f, 0.8f, 0.0f, -1.f, 0.f, 9.f, 9.f, 9.f}});
  const auto out = torch::zeros({2, kVlmHeadOutputs});
  const auto l = grounding_loss(out, t);
  EXPECT_NEAR(l.xy.item<double>(), (0.04 + 0.16 + 0.09 + 0.01 + 0.0 + 0.64) / 6, 1e-6);
  EXPECT_TRUE(std::isfinite(l.total.item<double>()));
  EXPECT_NEAR(l.drawer.item<double>(), 0.25 / 2, 1e-6);
}

namespace {
// grounded_demos with every frame's cubes at (0.1 k, -0.2 k) in the cube columns and the
// named cube's target there; colours from `colours` in turn.
std::vector<Demo> cube_column_demos(const std::vector<int>& colours, int T) {
  auto demos = grounded_demos(static_cast<int>(colours.size()), T, 4);
  const char* names[4] = {"red", "green", "blue", "yellow"};
  for (std::size_t i = 0; i < demos.size(); ++i) {
    const int c = colours[i];
    demos[i].instruction = std::string("put the ") + names[c] + " cube in the bowl";
    for (int t = 0; t < T; ++t) {
      const auto r = cube_row(c, gs::Subgoal::Kind::kInBowl, 0.f, 0.43f, t == T - 1 ? 1.f : 0.f);
      std::copy(r.begin(), r.end(), demos[i].grounding.begin() + t * gs::kGroundingDims);
    }
  }
  return demos;
}
int named_colour(const std::string& text) {
  const char* names[4] = {"red", "green", "blue", "yellow"};
  for (int k = 0; k < 4; ++k)
    if (text.find(std::string(" ") + names[k] + " ") != std::string::npos) return k;
  return -1;
}
}  // namespace

// With colour_swap = 1 every row asks for the cube its (renamed) instruction names: its colour
// label and target are that cube's; about 3/4 of the groups are renamed (a uniform permutation
// keeps the named colour with probability 1/4); a wording in swap_never_to never appears;
// instructions in swap_never_from are never renamed (the batch equals the stage without swaps);
// without swaps the batch is the recorded rows. Demos without the cube columns are refused.
TEST(VlmStage, ColourSwapAsksForTheRenamedCube) {
  const auto demos = cube_column_demos({0, 2, 3, 0, 2, 3, 0, 2}, 5);  // no green instruction recorded
  const Tokenizer tok = Tokenizer::train_byte_level_bpe(instructions_of(demos), 300);
  auto policy = tiny_policy(demos, tok, 5);
  auto cfg = quick_stage(10);
  cfg.colour_swap = 1.0;
  cfg.swap_never_to = {"put the green cube in the bowl"};
  VlmStage stage(*policy, tok, demos, cfg);
  int rows = 0, renamed_groups = 0, groups = 0;  // groups: first rows of the plain stage's groups
  for (std::int64_t s = 0; s < 40; ++s) {
    const auto b = stage.batch(s);
    ASSERT_EQ(b.targets.size(1), gs::kGroundingSubgoalDims);
    for (std::size_t i = 0; i < b.instructions.size(); ++i, ++rows) {
      const int c = named_colour(b.instructions[i]);
      ASSERT_GE(c, 0) << b.instructions[i];
      EXPECT_NE(c, 1) << "a held-out wording was produced";
      const auto row = b.targets[static_cast<std::int64_t>(i)];
      EXPECT_EQ(row[gs::kGroundColour].item<float>(), static_cast<float>(c));
      EXPECT_FLOAT_EQ(row[gs::kGroundTargetX].item<float>(), 0.1f * static_cast<float>(c));
      EXPECT_FLOAT_EQ(row[gs::kGroundTargetY].item<float>(), -0.2f * static_cast<float>(c));
    }
  }
  // renamed groups: count against a stage without swaps on the same draws
  VlmStage plain(*policy, tok, demos, quick_stage(10));
  for (std::int64_t s = 0; s < 40; ++s) {
    const auto a = stage.batch(s), p = plain.batch(s);
    ASSERT_EQ(a.instructions.size(), p.instructions.size());
    for (std::size_t i = 0; i < a.instructions.size(); ++i)
      if (i == 0 || p.instructions[i] != p.instructions[i - 1]) {
        ++groups;
        renamed_groups += a.instructions[i] != p.instructions[i];
      }
    // the recorded rows, as written
    for (std::size_t i = 0; i < p.instructions.size(); ++i)
      EXPECT_EQ(p.targets[static_cast<std::int64_t>(i)][gs::kGroundColour].item<float>(),
                static_cast<float>(named_colour(p.instructions[i])));
  }
  // the named colour goes to itself, to green (refused: held out) or to one of the two others
  // with probability 1/4, 1/4, 1/2: half the groups renamed; bounds about 3.5 standard errors
  const double frac = static_cast<double>(renamed_groups) / groups;
  EXPECT_GT(groups, 100);
  EXPECT_GT(frac, 0.5 - 3.5 * std::sqrt(0.25 / groups)) << renamed_groups << " of " << groups;
  EXPECT_LT(frac, 0.5 + 3.5 * std::sqrt(0.25 / groups)) << renamed_groups << " of " << groups;
  EXPECT_GT(rows, 300);
  // never renamed: the batch is the plain stage's
  auto keep = cfg;
  keep.swap_never_from = instructions_of(demos);
  VlmStage kept(*policy, tok, demos, keep);
  for (std::int64_t s = 0; s < 5; ++s) {
    const auto a = kept.batch(s), p = plain.batch(s);
    EXPECT_EQ(a.instructions, p.instructions);
    EXPECT_TRUE(torch::equal(a.targets, p.targets));
  }
  // rows of 8 columns (files from before the cube columns) serve a stage without swaps only
  auto old = demos;
  for (auto& d : old) {
    std::vector<float> g;
    for (int t = 0; t < d.steps; ++t)
      g.insert(g.end(), d.grounding.begin() + t * gs::kGroundingDims, d.grounding.begin() + t * gs::kGroundingDims + 8);
    d.grounding = g;
    d.grounding_dim = 8;
  }
  EXPECT_NO_THROW(VlmStage(*policy, tok, old, quick_stage(3)));
  try {
    VlmStage bad(*policy, tok, old, cfg);
    FAIL() << "expected std::invalid_argument";
  } catch (const std::invalid_argument& e) {
    EXPECT_NE(std::string(e.what()).find("has no obs/grounding rows of 16 columns (the colour swap needs every cube's position)"),
              std::string::npos)
        << e.what();
  }
  auto wrong = quick_stage(3);
  wrong.colour_swap = 1.5;
  EXPECT_EQ(wrong.problems().size(), 1u);
}

// The first-frame check in closed form: with the head's weights and bias at zero every
// prediction is (0, 0) and colour 0 (ties go to the first), so the error is the mean norm of
// the first rows' targets, the accuracy the share of red instructions, and the centroid
// baseline the mean distance from (0.15, -0.3) (the cubes at (0.1 k, -0.2 k)), in metres.
TEST(VlmStage, FirstFrameCheckInClosedForm) {
  const std::vector<int> colours{0, 2, 3, 0, 1, 2};
  const auto demos = cube_column_demos(colours, 4);
  const Tokenizer tok = Tokenizer::train_byte_level_bpe(instructions_of(demos), 300);
  auto policy = tiny_policy(demos, tok, 5);
  VlmStage stage(*policy, tok, demos, quick_stage(3));
  {
    torch::NoGradGuard ng;
    for (auto& [k, p] : stage.head_parameters()) p.zero_();
  }
  const auto r = stage.first_frames(4);
  double err = 0, base = 0;
  for (int c : colours) {
    err += std::hypot(0.1 * c, 0.2 * c) * 0.3 / colours.size();
    base += std::hypot(0.1 * c - 0.15, -0.2 * c + 0.3) * 0.3 / colours.size();
  }
  EXPECT_EQ(r.frames, 6);
  EXPECT_NEAR(r.target_error_m, err, 1e-6);
  EXPECT_NEAR(r.centroid_error_m, base, 1e-6);
  EXPECT_NEAR(r.colour_accuracy, 2.0 / 6, 1e-12);
}

// The whole job: demos with obs/grounding in the file, a BPE tokenizer trained on their
// instructions, the stage's log (one line per log_every steps), then action training; the
// checkpoint carries the BPE tokenizer.json, which reads back with the same encodings, and
// the training config records both.
TEST(VlmStage, TrainJobRunsTheStageFirstWithABpeTokenizer) {
  const auto dir = fs::path(GUARD_BINARY_DIR) / "test_tmp" / "vlm_stage_job";
  fs::remove_all(dir);
  fs::create_directories(dir);
  const auto demos = grounded_demos(4, 6, 3);
  const std::string path = (dir / "demos.h5").string();
  guard::testing::write_demo_file(path, demos);
  TrainJob job;
  job.demos_path = path;
  job.out_dir = (dir / "run").string();
  job.config_name = "tiny";
  job.train.steps = 3;
  job.train.batch_size = 4;
  job.tokenizer = "bpe";
  job.bpe_vocab = 300;
  job.vlm = quick_stage(20);
  job.vlm.log_every = 5;
  // the stage reports what it logs, to the caller (the library prints nothing)
  std::vector<VlmStageStep> reported;
  std::vector<VlmStageFirstFrames> reported_ff;
  VlmStageReport report;
  report.step = [&](const VlmStageStep& r, std::int64_t total) {
    EXPECT_EQ(total, 20);
    reported.push_back(r);
  };
  report.first_frames = [&](const VlmStageFirstFrames& ff) { reported_ff.push_back(ff); };
  run_train_job(job, {}, report);
  std::ifstream log(dir / "run" / "vlm_stage.jsonl");
  int lines = 0;
  nlohmann::json last_line;
  ASSERT_EQ(reported.size(), 4u);
  for (std::string line; std::getline(log, line); ++lines) {
    const auto j = nlohmann::json::parse(line);
    if (lines == 4) {
      last_line = j;
      continue;
    }
    EXPECT_EQ(j.at("step").get<int>(), 5 * (lines + 1));
    EXPECT_TRUE(j.contains("colour_accuracy") && j.contains("target_error_m"));
    EXPECT_EQ(reported[static_cast<std::size_t>(lines)].step, j.at("step").get<int>());
    EXPECT_DOUBLE_EQ(reported[static_cast<std::size_t>(lines)].loss, j.at("loss").get<double>());
  }
  EXPECT_EQ(lines, 5);  // 4 step lines, then the first-frame check
  EXPECT_EQ(last_line.at("first_frames").at("frames").get<int>(), 4);
  EXPECT_TRUE(last_line.at("first_frames").at("target_error_m").is_number());
  ASSERT_EQ(reported_ff.size(), 1u);
  EXPECT_DOUBLE_EQ(reported_ff[0].target_error_m, last_line.at("first_frames").at("target_error_m").get<double>());
  EXPECT_EQ(last_line.at("first_frames").at("localised").get<bool>(), first_frames_localise(reported_ff[0]));
  const auto model = dir / "run" / "checkpoints" / "last" / "pretrained_model";
  const Tokenizer back = Tokenizer::from_file((model / "tokenizer.json").string());
  EXPECT_EQ(back.model_type(), "BPE");
  const Tokenizer fresh = Tokenizer::train_byte_level_bpe(instructions_of(demos), 300);
  for (const char* s : {"put the red cube in the bowl", "shove the mauve cube into the basket"})
    EXPECT_EQ(back.encode(s), fresh.encode(s)) << s;
  std::ifstream cfg(model / "train_config.json");
  const auto j = nlohmann::json::parse(cfg);
  EXPECT_EQ(j.at("tokenizer").at("type"), "bpe");
  EXPECT_EQ(j.at("vlm_stage").at("steps").get<int>(), 20);
  EXPECT_NO_THROW(load_smolvla(model.string()));

  // The stage's own folder: the prefix as the stage left it. A second job starts from it
  // (init_from) with the VLM frozen: the prefix stays bit-exact, state_proj and the expert
  // train, the tokenizer is the folder's, and the first step is the one a Trainer on the
  // loaded folder takes (a second path: load, fit the normaliser, step).
  const auto stage_dir = dir / "run" / "vlm_stage" / "pretrained_model";
  ASSERT_TRUE(fs::exists(stage_dir / "model.safetensors"));
  const auto stage = load_smolvla(stage_dir.string());
  TrainJob next;
  next.demos_path = path;
  next.out_dir = (dir / "from_stage").string();
  next.init_from = stage_dir.string();
  next.config_name = "small";  // ignored: the folder decides
  next.train.steps = 2;
  next.train.batch_size = 4;
  next.train.freeze = "vlm";
  const auto first = run_train_job(next);
  const auto trained = load_smolvla((dir / "from_stage" / "checkpoints" / "last" / "pretrained_model").string());
  const auto ps = stage->named_parameters(), pt = trained->named_parameters();
  ASSERT_EQ(ps.size(), pt.size());
  int moved = 0;
  for (std::size_t i = 0; i < ps.size(); ++i) {
    const bool same = torch::equal(ps[i].second, pt[i].second);
    if (ps[i].first.rfind("model.vlm_with_expert.vlm.", 0) == 0)
      EXPECT_TRUE(same) << ps[i].first;
    else
      moved += same ? 0 : 1;
  }
  EXPECT_GT(moved, 4);
  EXPECT_EQ(trained->config().prefix.text.width, stage->config().prefix.text.width);
  {
    auto loaded = load_smolvla(stage_dir.string());
    auto loaded_demos = load_demos(path);
    keep_state_dims(loaded_demos, loaded->config().state_dim);
    loaded->normalizer() = fit_normalizer(loaded_demos, loaded->config());
    const Tokenizer stage_tok = Tokenizer::from_file((stage_dir / "tokenizer.json").string());
    TrainConfig t = next.train;
    Trainer trainer(*loaded, stage_tok, loaded_demos, t);
    trainer.step();
    const auto second = trainer.step();
    EXPECT_EQ(second.loss, first.loss);
  }
  std::ifstream next_cfg(dir / "from_stage" / "checkpoints" / "last" / "pretrained_model" / "train_config.json");
  const auto jn = nlohmann::json::parse(next_cfg);
  EXPECT_EQ(jn.at("policy").at("init_from").get<std::string>(), stage_dir.string());
  EXPECT_TRUE(jn.at("policy").at("train_expert_only").get<bool>());
  TrainJob missing = next;
  missing.init_from = (dir / "nowhere").string();
  EXPECT_THROW(run_train_job(missing), std::runtime_error);
  // a second stage into the run that holds the source would overwrite it: refused, source intact
  const auto stamp = fs::last_write_time(stage_dir / "model.safetensors");
  TrainJob onto = next;
  onto.out_dir = (dir / "run").string();
  onto.vlm = quick_stage(2);
  try {
    run_train_job(onto);
    FAIL() << "expected std::invalid_argument";
  } catch (const std::invalid_argument& e) {
    EXPECT_NE(std::string(e.what()).find("is the folder this job's VLM stage would overwrite"), std::string::npos) << e.what();
  }
  EXPECT_EQ(fs::last_write_time(stage_dir / "model.safetensors"), stamp);
}

// The first-frame check's verdict: the target error at most half the centroid's, on the numbers
// of docs/policies.md (a grounded stage 0.034 / 0.132 m, a seed that never localised 0.131 /
// 0.132 m), at the boundary, and false where the check has nothing to compare.
TEST(VlmStageFirstFrames, LocalisedMeansAtMostHalfTheCentroidsError) {
  auto ff = [](std::int64_t frames, double target, double centroid) {
    VlmStageFirstFrames f;
    f.frames = frames;
    f.target_error_m = target;
    f.centroid_error_m = centroid;
    f.colour_accuracy = 1.0;
    return f;
  };
  EXPECT_TRUE(first_frames_localise(ff(1400, 0.034, 0.132)));
  EXPECT_TRUE(first_frames_localise(ff(2800, 0.040, 0.131)));
  EXPECT_FALSE(first_frames_localise(ff(1400, 0.131, 0.132)));
  EXPECT_FALSE(first_frames_localise(ff(1400, 0.115, 0.132)));
  EXPECT_TRUE(first_frames_localise(ff(10, 0.0625, 0.125)));   // exactly half (both exact in binary)
  EXPECT_FALSE(first_frames_localise(ff(10, 0.0626, 0.125)));
  EXPECT_FALSE(first_frames_localise(ff(0, 0.0, 0.132)));      // no frames
  EXPECT_FALSE(first_frames_localise(ff(10, 0.01, std::nan(""))));  // no cube columns
  EXPECT_FALSE(first_frames_localise(ff(10, std::nan(""), 0.132)));
  EXPECT_FALSE(first_frames_localise(ff(10, 0.0, 0.0)));
}
