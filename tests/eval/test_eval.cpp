// The evaluation protocol on a synthetic rollout file written in the real
// layout: splits, results.json completeness, the report.
#include <cmath>
#include <gtest/gtest.h>
#include <torch/torch.h>

#include <filesystem>
#include <cstdio>
#include <fstream>
#include <set>

#include "guard/baselines/failure_scorer.h"
#include "guard/eval/figures.h"
#include "guard/eval/protocol.h"
#include "guard/eval/report.h"
#include "guard/eval/rollout_dataset.h"
#include "guard/eval/splits.h"
#include "guard/eval/synthetic_rollouts.h"

namespace fs = std::filesystem;

namespace {

std::string synthetic_file() {
  static std::string path = [] {
    auto p = (fs::temp_directory_path() / ("guard_eval_test_" + std::to_string(::getpid()) + ".h5")).string();
    guard::eval::SyntheticRolloutConfig c;
    c.seed = 5;
    guard::eval::write_synthetic_rollouts(p, c);
    return p;
  }();
  return path;
}

}  // namespace

TEST(Splits, HoldOutWholeTasksAndNeverMixEpisodes) {
  auto ds = guard::eval::read_rollout_dataset(synthetic_file());
  ASSERT_EQ(ds.set.size(), 80u);
  guard::eval::SplitConfig sc;
  sc.seed = 3;
  auto splits = guard::eval::make_splits(ds.set, sc);
  ASSERT_EQ(splits.size(), 3u);
  std::set<int> all_unseen;
  for (const auto& sp : splits) {
    ASSERT_EQ(sp.unseen_tasks.size(), 3u);
    ASSERT_EQ(sp.seen_tasks.size(), 7u);
    for (int t : sp.unseen_tasks) all_unseen.insert(t);
    std::set<std::size_t> seen_idx;
    for (auto* part : {&sp.train, &sp.eval_seen, &sp.eval_unseen})
      for (auto i : *part) EXPECT_TRUE(seen_idx.insert(i).second) << "episode " << i << " in two partitions";
    EXPECT_EQ(seen_idx.size(), ds.set.size());
    const std::set<int> unseen(sp.unseen_tasks.begin(), sp.unseen_tasks.end());
    for (auto i : sp.eval_unseen) EXPECT_TRUE(unseen.count(ds.set.rollouts[i].task_id));
    for (auto* part : {&sp.train, &sp.eval_seen})
      for (auto i : *part) EXPECT_FALSE(unseen.count(ds.set.rollouts[i].task_id));
    // 60/40 within each seen task and label (rounded)
    const double frac = double(sp.train.size()) / double(sp.train.size() + sp.eval_seen.size());
    EXPECT_NEAR(frac, 0.6, 0.08);
  }
  EXPECT_EQ(all_unseen.size(), 9u);  // three splits hold out different tasks
  auto again = guard::eval::make_splits(ds.set, sc);
  for (std::size_t s = 0; s < 3; ++s) {
    EXPECT_EQ(again[s].train, splits[s].train);
    EXPECT_EQ(again[s].unseen_tasks, splits[s].unseen_tasks);
  }
  sc.n_unseen = 10;
  EXPECT_THROW(guard::eval::make_splits(ds.set, sc), std::invalid_argument);
}

TEST(Dataset, StreamsFollowTheRolloutLayout) {
  auto ds = guard::eval::read_rollout_dataset(synthetic_file());
  const auto& r = ds.set.rollouts.front();
  EXPECT_EQ(r.stream("guard").step_shape, std::vector<std::int64_t>{7});
  EXPECT_EQ(r.stream("guard/-c").step_shape, std::vector<std::int64_t>{6});
  EXPECT_EQ(r.stream("pre_velocity").step_shape, (std::vector<std::int64_t>{2, 1, 6}));
  EXPECT_EQ(r.stream("ee_samples").step_shape, (std::vector<std::int64_t>{4, 5, 3}));
  EXPECT_EQ(r.calib.size(), r.length());
  EXPECT_EQ(r.calib[4], 1);
  EXPECT_EQ(r.calib[5], 0);
  EXPECT_EQ(ds.variants.size(), 6u);
  EXPECT_THROW(guard::eval::read_rollout_dataset("/nonexistent.h5"), std::exception);
}

TEST(Protocol, ResultsHaveEveryMethodAndMetricAndTheReportRenders) {
  at::set_num_threads(1);
  auto ds = guard::eval::read_rollout_dataset(synthetic_file());
  guard::eval::EvalConfig cfg;
  cfg.splits.seed = 1;
  cfg.budget = 1;
  cfg.guard_budget = 1;
  cfg.guard_train.max_epochs = 10;
  // Short training: this test checks the plumbing, not the published budgets.
  cfg.overrides = {{"safe_lstm", {{"epochs", 40}}}, {"safe_mlp", {{"epochs", 40}}},
                   {"logpzo", {{"epochs", 20}}},
                   {"fiper", {{"max_epochs", 10}, {"target_hidden", {64, 64}}, {"predictor_hidden", {64, 64, 64}}, {"rnd_out", 32}}}};
  cfg.log = [](const std::string& s) { std::fprintf(stderr, "[eval] %s\n", s.c_str()); };
  auto results = guard::eval::run_protocol(ds, cfg);
  for (const auto& m : guard::baselines::scorer_methods()) {
    ASSERT_TRUE(results["methods"].contains(m)) << m;
    const auto& j = results["methods"][m];
    ASSERT_EQ(j["per_split"].size(), 3u) << m;
    for (const auto& run : j["per_split"]) {
      EXPECT_FALSE(run.contains("error")) << m << ": " << run.dump();
      for (const char* part : {"seen", "unseen"})
        for (const char* k : {"roc_auc", "tpr", "tnr", "balanced_accuracy", "detection_time"})
          EXPECT_TRUE(run[part].contains(k)) << m << " " << part << " " << k;
    }
    EXPECT_TRUE(j["mean"]["seen"]["roc_auc"].is_number()) << m;
  }
  // The synthetic failures are visible in GUARD's stream.
  EXPECT_GT(results["methods"]["guard"]["mean"]["seen"]["roc_auc"].get<double>(), 0.8);
  EXPECT_TRUE(results["methods"]["guard"]["mean"]["alphas"].contains("0.05"));
  // Each split records which calibration score its band sits on: k = min(n, ceil((n + 1)(1 - alpha))).
  for (const auto& run : results["methods"]["guard"]["per_split"]) {
    for (const auto& [key, alpha] : {std::pair<const char*, double>{"0.05", 0.05}, {"0.10", 0.10}}) {
      ASSERT_TRUE(run["alphas"][key].contains("band")) << run.dump();
      const auto& b = run["alphas"][key]["band"];
      const auto n = b["n_calibration"].get<std::size_t>();
      EXPECT_GE(n, 2u);
      const auto k = std::min<std::size_t>(n, static_cast<std::size_t>(std::ceil((n + 1) * (1 - alpha) - 1e-9)));
      EXPECT_EQ(b["k_alpha"].get<std::size_t>(), k) << key;
      EXPECT_TRUE(b["lambda"].is_number()) << key;
    }
    EXPECT_LE(run["alphas"]["0.10"]["band"]["lambda"].get<double>(), run["alphas"]["0.05"]["band"]["lambda"].get<double>());
  }
  EXPECT_EQ(results["table2"].size(), 5u);
  EXPECT_EQ(results["leave_one_out"].size(), 7u);
  for (const char* key : {"table2", "leave_one_out", "saliency_target"})
    for (auto it = results[key].begin(); it != results[key].end(); ++it)
      for (const auto& run : (*it)["per_split"])
        EXPECT_FALSE(run.contains("error")) << key << " " << it.key() << ": " << run.dump();
  EXPECT_TRUE(results["saliency_target"].contains("emb_top_10"));
  // Table 2's default row refits each split's chosen configuration on the same stream, so it
  // reproduces Table 1's GUARD fit (same settings and seed); the KV-cache row of the saliency-target
  // table is that same refit.
  const auto& t1 = results["methods"]["guard"]["per_split"];
  const auto& t2 = results["table2"]["kv_top_10"]["per_split"];
  ASSERT_EQ(t2.size(), t1.size());
  for (std::size_t s = 0; s < t1.size(); ++s)
    for (const char* part : {"seen", "unseen"})
      EXPECT_NEAR(t2[s][part]["roc_auc"].get<double>(), t1[s][part]["roc_auc"].get<double>(), 1e-12) << s << " " << part;
  EXPECT_EQ(results["saliency_target"]["kv_top_10"], results["table2"]["kv_top_10"]);
  const auto report = guard::eval::render_report(results);
  for (const char* needle : {"Table 1", "GUARD", "SAFE-LSTM", "STAC-single", "Table 2", "Leave-one-feature-out",
                             "conformal α = 0.05", "Policy success per task"})
    EXPECT_NE(report.find(needle), std::string::npos) << needle;
  // The figures are drawn and non-empty PNGs.
  const auto dir = (fs::temp_directory_path() / ("guard_eval_fig_" + std::to_string(::getpid()))).string();
  auto pngs = guard::eval::render_figures(results, ds, dir);
  EXPECT_EQ(pngs.size(), 4u);
  for (const auto& p : pngs) {
    ASSERT_TRUE(fs::exists(p)) << p;
    EXPECT_GT(fs::file_size(p), 5000u) << p;
    std::ifstream f(p, std::ios::binary);
    char magic[4] = {};
    f.read(magic, 4);
    EXPECT_EQ(std::string(magic + 1, 3), "PNG") << p;
  }
  fs::remove_all(dir);
}
