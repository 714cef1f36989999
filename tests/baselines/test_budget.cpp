// The evaluation's equal search budget: every learned method (SAFE-MLP/LSTM, LogpZO, FIPER,
// GUARD) stops at the same optimiser-step cap, and the protocol applies and records it. Also
// SAFE's training loss on rollouts of different lengths (the LSTM packed, the MLP in length
// buckets) against a second path: the per-rollout forward that scores episodes.
#include <gtest/gtest.h>

#include <algorithm>
#include <cmath>
#include <random>

#include "guard/baselines/failure_scorer.h"
#include "guard/baselines/safe.h"
#include "guard/eval/protocol.h"
#include "guard/testing/synthetic_features.h"

using namespace guard::baselines;
using nlohmann::json;

namespace {

RolloutSet ragged_set() {
  SyntheticConfig c;
  c.n_rollouts = 40;
  c.min_steps = 4;  // lengths 4..30: padding matters
  c.max_steps = 30;
  c.seed = 5;
  return make_synthetic_rollouts(c);
}

std::vector<std::size_t> first(std::size_t n) {
  std::vector<std::size_t> v(n);
  for (std::size_t i = 0; i < n; ++i) v[i] = i;
  return v;
}

// Small settings with caps far above the step budget, so the budget is what stops them.
std::vector<std::pair<std::string, json>> learned() {
  return {
      {"safe_mlp", {{"hidden", 16}, {"epochs", 500}, {"batch_size", 8}}},
      {"safe_lstm", {{"hidden", 8}, {"epochs", 500}, {"batch_size", 8}}},
      {"logpzo", {{"hidden", 16}, {"epochs", 500}}},
      {"fiper", {{"target_hidden", {16}}, {"predictor_hidden", {16}}, {"rnd_out", 8}, {"max_epochs", 500}, {"patience", 1000}, {"batch_size", 64}}},
      {"guard", {{"hidden", 8}, {"layers", 1}, {"max_epochs", 500}, {"patience", 1000}, {"batch_size", 16}}},
  };
}

}  // namespace

TEST(Budget, EveryLearnedMethodStopsAtTheOptimiserStepCap) {
  const auto set = ragged_set();
  const auto train = first(30);
  for (const auto& [method, base] : learned()) {
    for (int cap : {7, 13}) {
      json cfg = base;
      cfg["max_steps"] = cap;
      auto s = make_scorer(method, cfg);
      s->fit(set, train);
      EXPECT_EQ(s->optimizer_steps(), cap) << method << " cap " << cap;
    }
    // without the cap the same settings take more steps: the cap is what stopped them
    auto uncapped = make_scorer(method, base);
    if (method == "safe_mlp" || method == "safe_lstm" || method == "logpzo") {
      uncapped->fit(set, train);
      EXPECT_GT(uncapped->optimizer_steps(), 13) << method;
    }
  }
  EXPECT_TRUE(is_learned("safe_lstm") && is_learned("safe_mlp") && is_learned("logpzo") && is_learned("fiper"));
  EXPECT_FALSE(is_learned("knn_euclidean") || is_learned("stac") || is_learned("length") || is_learned("guard"));
}

TEST(Budget, ConfigurationsCarryTheCapAndRecordIt) {
  guard::eval::EvalConfig c;
  EXPECT_EQ(c.optimizer_steps, 0);  // guard evaluate without --quick: each method's own epochs
  c.use_quick_budget();
  EXPECT_EQ(c.optimizer_steps, guard::eval::EvalConfig::kQuickOptimizerSteps);
  for (const auto& g : guard::eval::guard_search_configs(c)) EXPECT_EQ(g.train.max_steps, c.optimizer_steps);
  c.optimizer_steps = -1;
  bool named = false;
  for (const auto& p : c.problems()) named = named || p.find("optimizer_steps") != std::string::npos;
  EXPECT_TRUE(named);
  // every learned scorer's JSON round-trips the cap (the protocol refits from it)
  for (const auto& [method, base] : learned()) {
    json cfg = base;
    cfg["max_steps"] = 11;
    EXPECT_EQ(make_scorer(method, cfg)->config().at("max_steps").get<int>(), 11) << method;
  }
}

// SAFE's first recorded loss, at the initial weights (lr so small that one Adam step cannot move
// the scores at this tolerance), equals the loss rebuilt from the per-rollout forward that
// scores episodes: sum_i w_i * masked mean_t l(p_it, y_i) / N with SAFE's class weights, where
// l is BCE(p, y) for the LSTM and +/- the cumulative sum for the MLP. A padding step that leaked
// into the loss, or a packed sequence that mixed rollouts, breaks the equality.
TEST(Safe, TrainingLossOnRaggedRolloutsEqualsThePerRolloutForward) {
  const auto set = ragged_set();
  const auto train = first(30);
  for (const bool lstm : {true, false}) {
    SafeConfig c;
    c.model = lstm ? SafeModel::kLstm : SafeModel::kMlp;
    c.hidden = 16;
    c.lr = 1e-12;
    c.lambda = 0.0;
    c.epochs = 1;
    c.batch_size = 512;  // one batch: every rollout, every length
    SafeScorer s(c);
    s.fit(set, train);
    ASSERT_EQ(s.loss_history().size(), 1u);
    double n_f = 0;
    for (auto i : train) n_f += set.rollouts[i].failed ? 1 : 0;
    const double N = static_cast<double>(train.size()), w_f = N / (n_f + 1.0), w_s = N / (N - n_f + 1.0);
    double want = 0.0;
    for (auto i : train) {
      const auto& r = set.rollouts[i];
      const auto p = s.step_scores(r);  // LSTM: p_t; MLP: cumulative sum of p_t
      ASSERT_EQ(p.size(), r.length());
      const double y = r.failed ? 1.0 : 0.0;
      double seq = 0.0;
      for (double v : p) {
        if (lstm) {
          const double q = std::clamp(v, 1e-7, 1.0 - 1e-7);
          seq += -(y * std::log(q) + (1.0 - y) * std::log(1.0 - q));
        } else {
          seq += v * (1.0 - 2.0 * y);
        }
      }
      want += (r.failed ? w_f : w_s) * seq / std::max<double>(1.0, static_cast<double>(p.size()));
    }
    want /= N;
    EXPECT_NEAR(s.loss_history()[0], want, 1e-5 * (1.0 + std::abs(want))) << (lstm ? "lstm" : "mlp");
  }
}

// The length groups are the cheapest split: a closed form, and exhaustive search on small cases.
TEST(Safe, LengthGroupsAreTheCheapestSplit) {
  const std::vector<std::int64_t> two = {1, 1, 1, 10, 10, 10};
  const auto g = length_groups(two, 0, 6);
  ASSERT_EQ(g.size(), 2u);  // 3 * 1 + 3 * 10 = 33 row-steps, against 60 for one group
  EXPECT_EQ(g[0], std::make_pair(std::int64_t{0}, std::int64_t{3}));
  EXPECT_EQ(g[1], std::make_pair(std::int64_t{3}, std::int64_t{6}));
  EXPECT_EQ(length_groups(two, 100, 6).size(), 1u);  // a step overhead of 100 rows: one group
  std::mt19937 rng(3);
  for (int trial = 0; trial < 200; ++trial) {
    const int n = 1 + static_cast<int>(rng() % 8), overhead = static_cast<int>(rng() % 5), G = 1 + static_cast<int>(rng() % 4);
    std::vector<std::int64_t> len(n);
    for (auto& v : len) v = 1 + static_cast<std::int64_t>(rng() % 20);
    std::sort(len.begin(), len.end());
    auto cost = [&](const std::vector<std::pair<std::int64_t, std::int64_t>>& groups) {
      double c = 0;
      for (const auto& [a, b] : groups) c += static_cast<double>(b - a + overhead) * static_cast<double>(len[b - 1]);
      return c;
    };
    const auto got = length_groups(len, overhead, G);
    ASSERT_LE(got.size(), static_cast<std::size_t>(G));
    ASSERT_EQ(got.front().first, 0);
    ASSERT_EQ(got.back().second, n);
    for (std::size_t k = 1; k < got.size(); ++k) ASSERT_EQ(got[k].first, got[k - 1].second);
    double best = 1e300;  // every split into <= G consecutive groups (bit mask of cut points)
    for (int mask = 0; mask < (1 << (n - 1)); ++mask) {
      if (__builtin_popcount(static_cast<unsigned>(mask)) + 1 > G) continue;
      std::vector<std::pair<std::int64_t, std::int64_t>> groups;
      std::int64_t start = 0;
      for (int i = 1; i < n; ++i)
        if (mask & (1 << (i - 1))) groups.emplace_back(start, i), start = i;
      groups.emplace_back(start, n);
      best = std::min(best, cost(groups));
    }
    EXPECT_DOUBLE_EQ(cost(got), best) << "trial " << trial;
  }
  EXPECT_THROW(length_groups({3, 2}, 0, 2), std::invalid_argument);
}
