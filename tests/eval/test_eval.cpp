// The evaluation protocol on a synthetic rollout file written in the real
// layout: splits, results.json completeness, the report.
#include <array>
#include <cmath>
#include <gtest/gtest.h>

#include <functional>
#include <torch/torch.h>

#include <filesystem>
#include <cstdio>
#include <fstream>
#include <map>
#include <random>
#include <set>

#include "guard/baselines/failure_scorer.h"
#include "guard/eval/figures.h"
#include "guard/eval/protocol.h"
#include "guard/eval/report.h"
#include "guard/eval/rollout_dataset.h"
#include "guard/eval/splits.h"
#include "guard/eval/statistics.h"
#include "guard/detect/metrics.h"
#include "guard/baselines/guard_scorer.h"
#include "guard/detect/targets.h"
#include "guard/probe/guard_probe.h"
#include "guard/testing/synthetic_rollouts.h"
#include "scratch_dir.h"

namespace fs = std::filesystem;

namespace {

// A protocol on the synthetic file with short settings (plumbing, not the published budgets).
guard::eval::EvalConfig short_config(std::uint64_t split_seed, int n_splits) {
  at::set_num_threads(1);
  guard::eval::EvalConfig cfg;
  cfg.splits.seed = split_seed;
  cfg.splits.n_splits = n_splits;
  return cfg;
}

// Removes every "seconds" key (wall-clock timings differ between any two runs).
void drop_seconds(nlohmann::json& j) {
  if (j.is_object()) {
    j.erase("seconds");
    for (auto& [k, v] : j.items()) drop_seconds(v);
  } else if (j.is_array()) {
    for (auto& v : j) drop_seconds(v);
  }
}

std::string synthetic_file() {
  static std::string path = [] {
    auto p = (guard::testing::scratch_dir("guard_eval_test_") / "synthetic.h5").string();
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
  ASSERT_EQ(splits.size(), 10u);
  std::set<int> all_unseen;
  std::set<std::vector<int>> distinct;
  for (const auto& sp : splits) {
    ASSERT_EQ(sp.unseen_tasks.size(), 3u);
    ASSERT_EQ(sp.seen_tasks.size(), 7u);
    EXPECT_TRUE(distinct.insert(sp.unseen_tasks).second) << "split " << sp.index << " repeats a held-out set";
    for (int t : sp.unseen_tasks) all_unseen.insert(t);
    // train, selection, seen-test and unseen are disjoint and cover the set
    std::set<std::size_t> seen_idx;
    for (auto* part : {&sp.train, &sp.selection, &sp.seen_test, &sp.unseen})
      for (auto i : *part) EXPECT_TRUE(seen_idx.insert(i).second) << "episode " << i << " in two partitions";
    EXPECT_EQ(seen_idx.size(), ds.set.size());
    const std::set<int> unseen(sp.unseen_tasks.begin(), sp.unseen_tasks.end());
    for (auto i : sp.unseen) EXPECT_TRUE(unseen.count(ds.set.rollouts[i].task_id));
    for (auto* part : {&sp.train, &sp.selection, &sp.seen_test}) {
      EXPECT_FALSE(part->empty());
      for (auto i : *part) EXPECT_FALSE(unseen.count(ds.set.rollouts[i].task_id));
    }
    // 50/25/25 within each seen task and label (rounded)
    const double n_seen = double(sp.train.size() + sp.selection.size() + sp.seen_test.size());
    EXPECT_NEAR(sp.train.size() / n_seen, 0.5, 0.08);
    EXPECT_NEAR(sp.selection.size() / n_seen, 0.25, 0.08);
  }
  EXPECT_EQ(all_unseen.size(), 10u);  // the first four splits rotate through every task
  auto again = guard::eval::make_splits(ds.set, sc);
  for (std::size_t s = 0; s < splits.size(); ++s) {
    EXPECT_EQ(again[s].train, splits[s].train);
    EXPECT_EQ(again[s].selection, splits[s].selection);
    EXPECT_EQ(again[s].unseen_tasks, splits[s].unseen_tasks);
  }
  auto bad = sc;
  bad.selection_fraction = 0.5;  // no seen-test share left
  EXPECT_THROW(guard::eval::make_splits(ds.set, bad), std::invalid_argument);
  bad = sc;
  bad.n_splits = 121;  // C(10, 3) = 120 distinct held-out sets
  EXPECT_THROW(guard::eval::make_splits(ds.set, bad), std::invalid_argument);
  sc.n_unseen = 10;
  EXPECT_THROW(guard::eval::make_splits(ds.set, sc), std::invalid_argument);
}

// Whole groups held out (e.g. skills): each split's unseen tasks are exactly the tasks of
// n_unseen groups, every group is held out once in the first splits, the seen partitions
// never hold a task of a held-out group. One group per task (names in id order) is the
// per-task protocol exactly, a second path to the same splits.
TEST(Splits, HoldOutWholeGroups) {
  auto ds = guard::eval::read_rollout_dataset(synthetic_file());
  guard::eval::SplitConfig sc;
  sc.seed = 3;
  std::set<int> tasks;
  for (const auto& r : ds.set.rollouts) tasks.insert(r.task_id);
  ASSERT_EQ(tasks.size(), 10u);
  for (int t : tasks) sc.task_groups[t] = "skill_" + std::to_string(t % 4);  // groups of 3, 3, 2, 2 tasks
  sc.n_unseen = 1;
  sc.n_splits = 4;
  const auto splits = guard::eval::make_splits(ds.set, sc);
  ASSERT_EQ(splits.size(), 4u);
  std::set<std::string> held;
  for (const auto& sp : splits) {
    ASSERT_FALSE(sp.unseen_tasks.empty());
    const std::string g = sc.task_groups.at(sp.unseen_tasks.front());
    held.insert(g);
    std::vector<int> expect;
    for (int t : tasks)
      if (sc.task_groups.at(t) == g) expect.push_back(t);
    EXPECT_EQ(sp.unseen_tasks, expect) << "split " << sp.index;
    EXPECT_EQ(sp.seen_tasks.size() + sp.unseen_tasks.size(), 10u);
    for (auto* part : {&sp.train, &sp.selection, &sp.seen_test})
      for (auto i : *part) EXPECT_NE(sc.task_groups.at(ds.set.rollouts[i].task_id), g);
    std::size_t n_unseen_eps = 0;
    for (const auto& r : ds.set.rollouts) n_unseen_eps += sc.task_groups.at(r.task_id) == g ? 1 : 0;
    EXPECT_EQ(sp.unseen.size(), n_unseen_eps);
  }
  EXPECT_EQ(held.size(), 4u);
  auto bad = sc;
  bad.n_splits = 5;  // C(4, 1) = 4 distinct held-out sets
  EXPECT_THROW(guard::eval::make_splits(ds.set, bad), std::invalid_argument);
  bad = sc;
  bad.task_groups.erase(*tasks.begin());
  EXPECT_THROW(guard::eval::make_splits(ds.set, bad), std::invalid_argument);

  guard::eval::SplitConfig per_task;
  per_task.seed = 3;
  guard::eval::SplitConfig singletons = per_task;
  for (int t : tasks) {
    char name[16];
    std::snprintf(name, sizeof(name), "t%03d", t);
    singletons.task_groups[t] = name;
  }
  const auto a = guard::eval::make_splits(ds.set, per_task), b = guard::eval::make_splits(ds.set, singletons);
  ASSERT_EQ(a.size(), b.size());
  for (std::size_t s = 0; s < a.size(); ++s) {
    EXPECT_EQ(a[s].unseen_tasks, b[s].unseen_tasks);
    EXPECT_EQ(a[s].train, b[s].train);
    EXPECT_EQ(a[s].selection, b[s].selection);
    EXPECT_EQ(a[s].seen_test, b[s].seen_test);
  }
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
  // 12 cache positions of which the last is padding (kind 3): 11 attended, in every episode
  ASSERT_EQ(ds.attended_positions.size(), ds.set.size());
  for (int n : ds.attended_positions) EXPECT_EQ(n, 11);
  EXPECT_THROW(guard::eval::read_rollout_dataset("/nonexistent.h5"), std::exception);
}

// The premise statistics in closed form: two episodes with S and E chosen by hand.
TEST(Premise, MeansSharesAndTheEntropyBoundInClosedForm) {
  using guard::eval::variant_stream;
  guard::eval::RolloutDataset ds;
  ds.task_names = {"pick"};
  // per episode: (S_top, S_random, S_least, E) per step
  const std::vector<std::vector<std::array<float, 4>>> steps = {
      {{0.3f, 0.2f, 0.1f, 1.0f}, {0.1f, 0.2f, 0.3f, 2.0f}},                          // ordered, not ordered
      {{0.5f, 0.4f, 0.1f, 0.5f}, {0.6f, 0.1f, 0.05f, 0.5f}, {0.2f, 0.3f, 0.1f, 1.5f}}};  // 2 of 3 ordered
  ds.attended_positions = {8, 20};
  for (std::size_t e = 0; e < steps.size(); ++e) {
    guard::RolloutFeatures r;
    r.id = "ep_" + std::to_string(e);
    r.failed = e == 1;
    for (int v = 0; v < 3; ++v) {
      guard::FeatureStream f;
      f.step_shape = {7};
      for (const auto& st : steps[e]) {
        std::vector<float> row(7, 0.0f);
        row[0] = st[static_cast<std::size_t>(v)];
        row[2] = st[3];
        f.data.insert(f.data.end(), row.begin(), row.end());
      }
      r.streams[variant_stream(v == 0 ? "kv_top_10" : (v == 1 ? "kv_random_10" : "kv_least_10"))] = f;
    }
    ds.set.rollouts.push_back(r);
  }
  const auto p = guard::eval::premise_statistics(ds, 50, 7);
  ASSERT_TRUE(p.contains("all"));
  const auto& all = p["all"];
  EXPECT_EQ(all["chunk_steps"].get<int>(), 5);
  // pooled over the 5 steps
  EXPECT_NEAR(all["mean_S_top"]["estimate"].get<double>(), (0.3 + 0.1 + 0.5 + 0.6 + 0.2) / 5, 1e-6);
  EXPECT_NEAR(all["share_top_gt_random_gt_least"]["estimate"].get<double>(), 3.0 / 5, 1e-12);
  EXPECT_NEAR(all["mean_E"]["estimate"].get<double>(), (1.0 + 2.0 + 0.5 + 0.5 + 1.5) / 5, 1e-6);
  EXPECT_NEAR(all["mean_ln_N"]["estimate"].get<double>(), (2 * std::log(8.0) + 3 * std::log(20.0)) / 5, 1e-9);
  EXPECT_NEAR(all["mean_E_over_ln_N"]["estimate"].get<double>(),
              ((1.0 + 2.0) / std::log(8.0) + (0.5 + 0.5 + 1.5) / std::log(20.0)) / 5, 1e-6);
  // the failure group is episode 1 alone
  EXPECT_NEAR(p["all/failure"]["mean_E_over_ln_N"]["estimate"].get<double>(), (2.5 / 3) / std::log(20.0), 1e-6);
  EXPECT_NEAR(p["pick/success"]["share_top_gt_random_gt_least"]["estimate"].get<double>(), 0.5, 1e-12);
  // the interval brackets the estimate
  EXPECT_LE(all["mean_E"]["lo"].get<double>(), all["mean_E"]["estimate"].get<double>() + 1e-12);
  EXPECT_GE(all["mean_E"]["hi"].get<double>(), all["mean_E"]["estimate"].get<double>() - 1e-12);
  // without the attended positions the S statistics stay and the entropy ones are left out
  ds.attended_positions.clear();
  const auto q = guard::eval::premise_statistics(ds, 50, 7);
  EXPECT_FALSE(q["all"].contains("mean_E"));
  EXPECT_EQ(q["all"]["mean_S_top"], all["mean_S_top"]);
}

TEST(Protocol, ResultsHaveEveryMethodAndMetricAndTheReportRenders) {
  auto ds = guard::eval::read_rollout_dataset(synthetic_file());
  auto cfg = short_config(1, 3);
  cfg.variant_seeds = 1;
  cfg.bootstrap = 200;
  cfg.budget = 1;
  cfg.guard_budget = 1;
  cfg.guard_train.max_epochs = 10;
  // Short training: this test checks the plumbing, not the published budgets.
  cfg.overrides = {{"safe_lstm", {{"epochs", 40}}}, {"safe_mlp", {{"epochs", 40}}},
                   {"logpzo", {{"epochs", 20}}},
                   {"fiper", {{"max_epochs", 10}, {"target_hidden", {64, 64}}, {"predictor_hidden", {64, 64, 64}}, {"rnd_out", 32}}}};
  cfg.log = [](const std::string& s) { std::fprintf(stderr, "[eval] %s\n", s.c_str()); };
  std::vector<guard::eval::ScoreRow> rows;
  auto results = guard::eval::run_protocol(ds, cfg, &rows);
  auto all_methods = guard::baselines::reference_methods();
  for (const auto& m : guard::baselines::scorer_methods()) all_methods.push_back(m);
  // one score per (method, split, episode), every episode once per split in its role
  EXPECT_EQ(rows.size(), all_methods.size() * 3 * ds.set.size());
  std::map<std::string, int> roles;
  for (const auto& r : rows) ++roles[r.role];
  for (const char* role : {"train", "selection", "seen-test", "unseen"}) EXPECT_GT(roles[role], 0) << role;
  // the horizons: every task cut at its shortest episode, the monitored part after t0 = 5
  for (auto it = results["horizons"]["per_task"].begin(); it != results["horizons"]["per_task"].end(); ++it) {
    EXPECT_EQ((*it)["first_alarm_step"].get<int>(), 5) << it.key();
    EXPECT_EQ((*it)["monitored"].get<int>(), (*it)["cut"].get<int>() - 5) << it.key();
  }
  // a paired difference against every other method, with an interval around its estimate
  for (const auto& m : all_methods) {
    if (m == "guard") continue;
    ASSERT_TRUE(results["paired_differences"].contains(m)) << m;
    const auto& d = results["paired_differences"][m]["unseen"]["roc_auc"];
    EXPECT_LE(d["lo"].get<double>(), d["estimate"].get<double>() + 1e-12) << m;
    EXPECT_GE(d["hi"].get<double>(), d["estimate"].get<double>() - 1e-12) << m;
  }
  EXPECT_TRUE(results["premise"].contains("all"));
  for (const auto& m : all_methods) {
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
    // the training budget as spent: gradient-trained methods count their optimiser steps,
    // the others spend none
    const bool learned = m == "safe_lstm" || m == "safe_mlp" || m == "logpzo" || m == "fiper" || m == "guard";
    const double steps = j["budget"]["optimizer_steps_per_split"]["mean"].get<double>();
    if (learned) EXPECT_GT(steps, 0.0) << m;
    else EXPECT_EQ(steps, 0.0) << m;
  }
  // The synthetic failures are visible in GUARD's stream (seen-test is ~14 episodes per split
  // cut at the task horizon, so the bound is loose).
  EXPECT_GT(results["methods"]["guard"]["mean"]["seen"]["roc_auc"].get<double>(), 0.7);
  EXPECT_GT(results["methods"]["guard"]["mean"]["unseen"]["roc_auc"].get<double>(), 0.7);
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
  EXPECT_TRUE(results["leave_one_out"]["b"].contains("unseen_minus_default"));
  // Table 2's default row refits each split's chosen configuration on the same stream, so it
  // reproduces Table 1's GUARD fit (same settings and seed); the KV-cache row of the saliency-target
  // table is that same refit.
  const auto& t1 = results["methods"]["guard"]["per_split"];
  const auto& t2 = results["table2"]["kv_top_10"]["per_split"];
  ASSERT_EQ(t2.size(), t1.size());
  for (std::size_t s = 0; s < t1.size(); ++s)
    for (const char* part : {"seen", "unseen"})
      EXPECT_NEAR(t2[s][part]["within_task_auc"].get<double>(), t1[s][part]["within_task_auc"].get<double>(), 1e-12) << s << " " << part;
  EXPECT_EQ(results["saliency_target"]["kv_top_10"].dump(), results["table2"]["kv_top_10"].dump());
  const auto report = guard::eval::render_report(results);
  for (const char* needle : {"Table 1", "GUARD", "SAFE-LSTM", "STAC-single", "Table 2", "Leave-one-feature-out",
                             "conformal α = 0.05", "Policy success per task", "p vs chance, unseen",
                             "Balanced acc. within tasks", "null distribution", "| mean E | ln N | E / ln N |"})
    EXPECT_NE(report.find(needle), std::string::npos) << needle;
  // The settings name what a split holds out: tasks here, whole skills with --hold-out skills.
  EXPECT_NE(report.find(" task-held-out splits, "), std::string::npos);
  {
    auto by_skill = results;
    by_skill["protocol"]["hold_out"] = "skills";
    const auto r = guard::eval::render_report(by_skill);
    EXPECT_NE(r.find(" skill-held-out splits, "), std::string::npos);
    EXPECT_NE(r.find(" unseen skill(s) each, every task of it held out"), std::string::npos);
    EXPECT_EQ(r.find(" task-held-out splits, "), std::string::npos);
  }
  // The figures are drawn and non-empty PNGs.
  const auto dir = (guard::testing::scratch_dir("guard_eval_test_") / "figures").string();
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
  // the figures folder holds figures only (scripts and data sit in <figures>_data)
  for (const auto& e : fs::directory_iterator(dir)) EXPECT_EQ(e.path().extension(), ".png") << e.path();
  EXPECT_TRUE(fs::exists(fs::path(dir + "_data") / "online_detection.dat"));
  fs::remove_all(dir);
  fs::remove_all(dir + "_data");
}

// Only length separates the outcomes (no failure signal; every failure runs past every
// success): under the protocol every method, the length row included, sits near chance,
// while the same runs scored on whole episodes let length alone decide.
// Reading only GUARD's streams (guard evaluate --methods guard,length,chance) gives the same
// GUARD streams and calibration flags, no baseline stream, and the same reference rows.
// Table 1 with one column block per policy, from hand-built results: every cell is the
// block's mean ± sd in percent, best / second best marked within each column (references not
// ranked), a method one block lacks shows "—", and each block's line names the policy and
// GUARD's unseen lead over its best other detector with the paired interval.
TEST(Report, Table1ByPolicyHasOneColumnBlockPerPolicy) {
  auto method = [](double seen, double unseen) {
    return nlohmann::json{{"mean", {{"seen", {{"within_task_auc", seen}}}, {"unseen", {{"within_task_auc", unseen}}}}},
                          {"std", {{"seen", {{"within_task_auc", 0.01}}}, {"unseen", {{"within_task_auc", 0.02}}}}}};
  };
  nlohmann::json a = {{"protocol", {{"metric", "within_task_auc"}}},
                      {"dataset", {{"policy", "pi0-abc"}, {"episodes", 500}, {"success_rate", 0.4}}},
                      {"splits", nlohmann::json::array({1, 2, 3})},
                      {"methods",
                       {{"chance", method(0.5, 0.5)}, {"guard", method(0.70, 0.65)}, {"knn_cosine", method(0.80, 0.54)},
                        {"fiper", method(0.60, 0.60)}}}};
  auto diff = [](double e, double lo, double hi) {
    nlohmann::json d;
    d["unseen"]["within_task_auc"] = {{"estimate", e}, {"lo", lo}, {"hi", hi}};
    return d;
  };
  a["paired_differences"]["fiper"] = diff(0.05, 0.01, 0.09);
  nlohmann::json b = a;
  b["dataset"]["policy"] = "smolvla-def";
  b["methods"].erase("fiper");
  b["methods"]["guard"] = method(0.75, 0.70);
  b["paired_differences"] = nlohmann::json::object();
  b["paired_differences"]["knn_cosine"] = diff(0.15, 0.1, 0.2);
  const std::string t = guard::eval::render_table1_by_policy({{"Pi0", a}, {"SmolVLA", b}});
  EXPECT_NE(t.find("| Method | Pi0: seen | Pi0: unseen | Pi0: average | SmolVLA: seen | SmolVLA: unseen | SmolVLA: average |"),
            std::string::npos)
      << t;
  // GUARD: Pi0 seen 70 (second after k-NN's 80), unseen 65 (best), average 67.5 (best; k-NN 67.0 second);
  // SmolVLA: seen 75 second, unseen 70 best, average 72.5 best
  EXPECT_NE(t.find("| GUARD | <u>70.00 ± 1.00</u> | **65.00 ± 2.00** |"), std::string::npos) << t;
  EXPECT_NE(t.find("| <u>75.00 ± 1.00</u> | **70.00 ± 2.00** | **72.50** |"), std::string::npos) << t;
  EXPECT_NE(t.find("| FIPER | 60.00 ± 1.00 | <u>60.00 ± 2.00</u> | 60.00 | — | — | — |"), std::string::npos) << t;
  EXPECT_NE(t.find("| *Chance* (reference) | 50.00 ± 1.00 | 50.00 ± 2.00 | 50.00 |"), std::string::npos) << t;
  // Pi0's best other detector on unseen is FIPER (60 > 54), SmolVLA's is k-NN
  EXPECT_NE(t.find("**Pi0**: policy pi0-abc, 500 episodes, success 40.00 %, 3 splits; GUARD − FIPER (best other detector, "
                   "unseen): +5.0 [+1.0, +9.0] points"),
            std::string::npos)
      << t;
  EXPECT_NE(t.find("GUARD − Cosine k-NN (best other detector, unseen): +15.0 [+10.0, +20.0] points"), std::string::npos) << t;
  auto pooled = b;
  pooled["protocol"]["metric"] = "roc_auc";
  EXPECT_THROW(guard::eval::render_table1_by_policy({{"Pi0", a}, {"SmolVLA", pooled}}), std::invalid_argument);
  try {
    guard::eval::render_table1_by_policy({{"Pi0", a}, {"empty", nlohmann::json::object()}});
    ADD_FAILURE() << "expected an error";
  } catch (const std::invalid_argument& e) {
    EXPECT_NE(std::string(e.what()).find("empty: field methods: missing"), std::string::npos) << e.what();
  }
}

TEST(Dataset, GuardOnlyReadLeavesTheBaselinesStreamsOnDisk) {
  guard::eval::DatasetOptions light;
  light.baselines = false;
  const auto full = guard::eval::read_rollout_dataset(synthetic_file());
  const auto lean = guard::eval::read_rollout_dataset(synthetic_file(), light);
  ASSERT_EQ(full.set.size(), lean.set.size());
  for (std::size_t i = 0; i < full.set.size(); ++i) {
    const auto& a = full.set.rollouts[i];
    const auto& b = lean.set.rollouts[i];
    EXPECT_EQ(a.stream(guard::baselines::streams::kGuard).data, b.stream(guard::baselines::streams::kGuard).data);
    EXPECT_EQ(a.calib, b.calib);
    EXPECT_TRUE(a.streams.count(guard::baselines::streams::kEmbedding));
    EXPECT_FALSE(b.streams.count(guard::baselines::streams::kEmbedding));
    EXPECT_FALSE(b.streams.count(guard::baselines::streams::kActionSamples));
  }
  auto cfg = short_config(1, 2);
  cfg.methods = {"chance", "length"};
  cfg.table2 = cfg.embedding_target = cfg.leave_one_out = false;
  cfg.bootstrap = 0;
  cfg.chance_draws = 0;
  auto a = guard::eval::run_protocol(full, cfg)["methods"], b = guard::eval::run_protocol(lean, cfg)["methods"];
  drop_seconds(a);
  drop_seconds(b);
  EXPECT_EQ(a, b);
}

TEST(Protocol, LengthAloneGivesChanceUnderTheTaskHorizon) {
  at::set_num_threads(1);
  auto p = (guard::testing::scratch_dir("guard_eval_test_") / "leak.h5").string();
  guard::eval::SyntheticRolloutConfig sc;
  sc.seed = 9;
  sc.signal = 0.0;
  sc.episodes_per_task = 16;
  sc.failure_extra_chunks = 6;
  guard::eval::write_synthetic_rollouts(p, sc);
  auto ds = guard::eval::read_rollout_dataset(p);
  auto cfg = short_config(2, 4);
  cfg.methods = {"chance", "length", "knn_euclidean", "safe_mlp", "guard"};
  cfg.budget = 1;
  cfg.guard_budget = 1;
  cfg.guard_train.max_epochs = 8;
  cfg.overrides = {{"safe_mlp", {{"epochs", 40}}}};
  cfg.table2 = cfg.embedding_target = cfg.leave_one_out = false;
  cfg.bootstrap = 0;
  auto results = guard::eval::run_protocol(ds, cfg);
  for (const auto& m : cfg.methods) {
    const auto& mean = results["methods"][m]["mean"];
    std::printf("%s: unseen %.3f seen-test %.3f whole-episode unseen %.3f\n", m.c_str(), mean["unseen"]["roc_auc"].get<double>(),
                mean["seen"]["roc_auc"].get<double>(), mean["whole_episode"]["unseen"]["roc_auc"].get<double>());
    // 4 splits x ~48 unseen episodes: sd of a mean AUC under the null ~0.05; 0.15 is 3 sd
    EXPECT_NEAR(mean["unseen"]["roc_auc"].get<double>(), 0.5, 0.15) << m;
    EXPECT_NEAR(mean["seen"]["roc_auc"].get<double>(), 0.5, 0.15) << m;
    // within a task the cut makes every episode equally long: length ties exactly, and its
    // band (a rule of the task and the time only) alarms alike on both outcomes of a task
    if (m == "length") {
      EXPECT_DOUBLE_EQ(mean["unseen"]["within_task_auc"].get<double>(), 0.5);
      EXPECT_DOUBLE_EQ(mean["unseen"]["balanced_accuracy_within_task"].get<double>(), 0.5);
      EXPECT_DOUBLE_EQ(mean["seen"]["balanced_accuracy_within_task"].get<double>(), 0.5);
    }
  }
  // The chance row's null distribution: its draw 0 is the chance row itself; over 1000
  // independent draws the mean split-mean AUC is 1/2 (sd of one draw ~0.05: 0.01 is > 6 se).
  const auto& cn = results["chance_null"];
  ASSERT_EQ(cn["draws"].get<int>(), 1000);
  for (const char* part : {"seen", "unseen"})
    for (const char* metric : {"within_task_auc", "roc_auc"}) {
      const auto& d = cn[part][metric];
      EXPECT_NEAR(d["draw_0"].get<double>(), results["methods"]["chance"]["mean"][part][metric].get<double>(), 1e-12)
          << part << " " << metric;
      EXPECT_NEAR(d["mean"].get<double>(), 0.5, 0.01) << part << " " << metric;
      EXPECT_LT(d["lo"].get<double>(), 0.5);
      EXPECT_GT(d["hi"].get<double>(), 0.5);
      // p vs chance: (1 + draws at or above the method's mean) / 1001, in (0, 1]
      for (const char* m : {"length", "guard"}) {
        const double pv = results["methods"][m]["vs_chance"][part][metric].get<double>();
        EXPECT_GE(pv, 1.0 / 1001);
        EXPECT_LE(pv, 1.0);
      }
    }
  // p recomputed by a second path: the splits again, the null draws, the count
  {
    const auto splits = guard::eval::make_splits(ds.set, cfg.splits);
    std::vector<std::vector<std::size_t>> unseen;
    for (const auto& sp : splits) unseen.push_back(sp.unseen);
    const auto null = guard::eval::chance_split_means(ds.set, unseen, 1000, true);
    const double g = results["methods"]["guard"]["mean"]["unseen"]["within_task_auc"].get<double>();
    const auto reach = std::count_if(null.begin(), null.end(), [&](double d) { return d >= g - 1e-12; });
    EXPECT_DOUBLE_EQ(results["methods"]["guard"]["vs_chance"]["unseen"]["within_task_auc"].get<double>(),
                     (1.0 + reach) / 1001.0);
    EXPECT_NEAR(null[0], results["methods"]["chance"]["mean"]["unseen"]["within_task_auc"].get<double>(), 1e-12);
  }
  // length within tasks is exactly 1/2: about half the null draws reach it
  EXPECT_NEAR(results["methods"]["length"]["vs_chance"]["unseen"]["within_task_auc"].get<double>(), 0.5, 0.1);
  // on whole episodes the same length row separates perfectly: the leak this protocol removes
  EXPECT_GT(results["methods"]["length"]["mean"]["whole_episode"]["unseen"]["roc_auc"].get<double>(), 0.99);
  fs::remove(p);
}

// Paired bootstrap on cases with a known answer.
TEST(Statistics, PairedBootstrapKnownAnswers) {
  using guard::eval::ScoredEpisodes;
  std::vector<ScoredEpisodes> perfect, constant, noisy;
  std::mt19937_64 rng(4);
  std::normal_distribution<double> g;
  for (int s = 0; s < 3; ++s) {
    ScoredEpisodes p, c, n;
    for (int i = 0; i < 30; ++i) {
      const int y = i % 3 == 0;
      p.labels.push_back(y);
      p.scores.push_back(y ? 1.0 + i : -1.0 - i);  // every failure above every success
      c.labels.push_back(y);
      c.scores.push_back(0.25);                    // ties everywhere: AUC 1/2
      n.labels.push_back(y);
      n.scores.push_back(g(rng));
    }
    perfect.push_back(p);
    constant.push_back(c);
    noisy.push_back(n);
  }
  // AUC 1 against 1/2 in every split and every resample (strata keep both classes)
  auto d = guard::eval::paired_auc_difference(perfect, constant, 500, 1);
  EXPECT_DOUBLE_EQ(d.estimate, 0.5);
  EXPECT_DOUBLE_EQ(d.lo, 0.5);
  EXPECT_DOUBLE_EQ(d.hi, 0.5);
  EXPECT_EQ(d.n_resamples, 500);
  // a method against itself: exactly 0
  auto z = guard::eval::paired_auc_difference(noisy, noisy, 300, 2);
  EXPECT_EQ(z.estimate, 0.0);
  EXPECT_EQ(z.lo, 0.0);
  EXPECT_EQ(z.hi, 0.0);
  // perfect against noise: the estimate is 1 - mean AUC(noise), inside its own interval, which is
  // strictly above 0 and below 1/2 + a margin
  double mean_noise = 0;
  for (const auto& n : noisy) mean_noise += guard::roc_auc(n.scores, n.labels) / 3.0;
  auto pn = guard::eval::paired_auc_difference(perfect, noisy, 1000, 3);
  EXPECT_NEAR(pn.estimate, 1.0 - mean_noise, 1e-12);
  EXPECT_LT(pn.lo, pn.estimate);
  EXPECT_GT(pn.hi, pn.estimate);
  EXPECT_GT(pn.lo, 0.2);
  // mismatched episodes are refused
  auto short_split = noisy;
  short_split[1].labels.pop_back();
  short_split[1].scores.pop_back();
  EXPECT_THROW(guard::eval::paired_auc_difference(noisy, short_split, 10, 1), std::invalid_argument);
  // the mean interval of a constant is that constant
  auto m = guard::eval::mean_interval({0.7, 0.7, 0.7}, 100, 1);
  EXPECT_DOUBLE_EQ(m.lo, 0.7);
  EXPECT_DOUBLE_EQ(m.hi, 0.7);
}

TEST(Statistics, WithinTaskAucUsesOnlyPairsOfOneTask) {
  // task 0: failure 3 vs success 1, 2 -> 2 wins of 2; task 1: failure 0 vs success 5 -> 0 of 1;
  // pooled over pairs: 2 / 3. A cross-task ordering (task 1's success above all) is ignored.
  const std::vector<double> s{3, 1, 2, 0, 5};
  const std::vector<int> y{1, 0, 0, 1, 0}, task{0, 0, 0, 1, 1};
  EXPECT_DOUBLE_EQ(guard::eval::within_task_auc(s, y, task), 2.0 / 3.0);
  // a score constant within each task gives exactly 1/2, whatever it is across tasks
  EXPECT_DOUBLE_EQ(guard::eval::within_task_auc({7, 7, 7, 1, 1}, y, task), 0.5);
  EXPECT_TRUE(std::isnan(guard::eval::within_task_auc({1, 2}, {1, 1}, {0, 0})));
}

TEST(Statistics, WithinTaskBalancedAccuracyWeighsTasksByTheirPairs) {
  // task 0: failures alarm 1, 1, 0 (TPR 2/3), successes 0, 1 (TNR 1/2): (2/3 + 1/2) / 2 = 7/12 over 6 pairs;
  // task 1: failure 1, successes 0, 0, 0: 1 over 3 pairs; task 2 has failures only (no pair).
  const std::vector<bool> a{true, true, false, false, true, true, false, false, false, true};
  const std::vector<int> y{1, 1, 1, 0, 0, 1, 0, 0, 0, 1}, task{0, 0, 0, 0, 0, 1, 1, 1, 1, 2};
  EXPECT_DOUBLE_EQ(guard::eval::within_task_balanced_accuracy(a, y, task), (6 * 7.0 / 12 + 3 * 1.0) / 9);
  // alarms that depend only on the task: exactly 1/2 whatever the tasks' outcome mix
  const std::vector<bool> by_task{true, true, true, true, true, false, false, false, false, true};
  EXPECT_DOUBLE_EQ(guard::eval::within_task_balanced_accuracy(by_task, y, task), 0.5);
  EXPECT_TRUE(std::isnan(guard::eval::within_task_balanced_accuracy({true}, {1}, {0})));
  EXPECT_THROW(guard::eval::within_task_balanced_accuracy({true}, {1, 0}, {0, 0}), std::invalid_argument);
}

// Leaving b out of the classifier's inputs must not change its training targets: the
// targets of the "-b" stream read b_t from the default stream's flags.
TEST(Protocol, LeaveOneOutWithoutBKeepsTheTargets) {
  auto ds = guard::eval::read_rollout_dataset(synthetic_file());
  int checked = 0;
  for (const auto& r : ds.set.rollouts) {
    if (!r.failed) continue;
    guard::baselines::GuardScorerConfig full, minus_b;
    full.stream = guard::baselines::streams::kGuard;
    minus_b.stream = guard::eval::drop_feature_stream(guard::kGuardFeatureB);
    minus_b.layout.lse_index = -1;
    minus_b.layout.calibration_index = guard::kGuardFeatureC;
    minus_b.train.targets.lse_index = -1;
    EXPECT_EQ(guard::n_features(r, minus_b.stream), 6);
    const auto tf = guard::from_first_lse(r, full.stream, full.train.targets);
    const auto tb = guard::from_first_lse(r, minus_b.stream, minus_b.train.targets);
    EXPECT_EQ(tb.y, tf.y) << r.id;
    EXPECT_EQ(tb.t_lse, tf.t_lse) << r.id;
    checked += tf.t_lse >= 0;
  }
  EXPECT_GT(checked, 5);  // failures with a low-sensitivity event were compared
}

// Splits fitted side by side (--eval-jobs 2) give exactly the numbers of one after another:
// the seeded initialisations take the global-generator lock, training draws from own generators.
TEST(Protocol, ParallelSplitsGiveTheSameNumbers) {
  // Every method's splits, GUARD's and its variant refits included, fit side by side: the
  // initial weights are drawn under one lock and GUARD's dropout has its own generator.
  auto ds = guard::eval::read_rollout_dataset(synthetic_file());
  auto cfg = short_config(4, 4);
  cfg.methods = {"safe_lstm", "safe_mlp", "logpzo", "fiper", "pca_kmeans", "stac", "guard"};
  cfg.budget = 2;
  cfg.guard_budget = 2;
  cfg.guard_train.max_epochs = 4;
  cfg.guard_space.dropout = {0.3};  // dropout on: its masks must not depend on the threads
  cfg.overrides = {{"safe_lstm", {{"epochs", 15}}}, {"safe_mlp", {{"epochs", 15}}}, {"logpzo", {{"epochs", 8}}},
                   {"fiper", {{"max_epochs", 4}, {"target_hidden", {32, 32}}, {"predictor_hidden", {32, 32, 32}}, {"rnd_out", 16}}}};
  cfg.embedding_target = cfg.leave_one_out = false;
  cfg.table2 = true;
  cfg.variant_seeds = 1;
  cfg.bootstrap = 50;
  cfg.threads = 1;
  cfg.jobs = 1;
  auto one = guard::eval::run_protocol(ds, cfg);
  cfg.jobs = 2;
  auto two = guard::eval::run_protocol(ds, cfg);
  for (const auto& m : cfg.methods) {
    EXPECT_EQ(two["methods"][m]["parallel_splits"].get<int>(), 2) << m;
    auto a = one["methods"][m]["per_split"], b = two["methods"][m]["per_split"];
    for (auto* runs : {&a, &b})
      for (auto& r : *runs) r.erase("seconds");
    EXPECT_EQ(a.dump(), b.dump()) << m;
  }
  EXPECT_EQ(one["paired_differences"].dump(), two["paired_differences"].dump());
  ASSERT_TRUE(one.contains("table2"));
  EXPECT_EQ(one["table2"].dump(), two["table2"].dump());
}

// The search spread over processes (guard slurm evaluate): every unit run on its own from a
// fresh scorer, its partial result through JSON text, and the merge give the one-process
// results.json and scores.jsonl exactly (timings aside); missing units and partials of other
// settings are refused by name.
TEST(Protocol, SearchUnitsMergeToTheOneProcessResults) {
  auto ds = guard::eval::read_rollout_dataset(synthetic_file());
  auto cfg = short_config(3, 4);
  cfg.methods = {"length", "chance", "safe_mlp", "knn_cosine", "stac", "guard"};
  cfg.budget = 3;
  cfg.guard_budget = 3;
  cfg.guard_train.max_epochs = 4;
  cfg.overrides = {{"safe_mlp", {{"epochs", 10}}}};
  cfg.embedding_target = false;
  cfg.table2 = cfg.leave_one_out = true;
  cfg.variant_seeds = 1;
  cfg.bootstrap = 50;
  cfg.chance_draws = 20;
  cfg.threads = 1;
  std::vector<guard::eval::ScoreRow> rows_one, rows_merged;
  auto one = guard::eval::run_protocol(ds, cfg, &rows_one);

  const std::size_t per = 2;  // 3 configurations -> blocks [0, 2) and [2, 3)
  const auto units = guard::eval::search_units(ds, cfg, per);
  std::map<std::string, std::size_t> per_method;
  for (const auto& u : units) per_method[u.method] += 1;
  EXPECT_EQ(per_method["length"], 4u);     // 4 splits, one configuration each
  EXPECT_EQ(per_method["safe_mlp"], 8u);   // two blocks per split
  EXPECT_EQ(per_method["guard"], 8u);

  std::vector<guard::eval::SearchPartial> partials;
  for (std::size_t k = units.size(); k-- > 0;)  // any order
    partials.push_back({"unit-" + std::to_string(k) + ".json",
                        nlohmann::json::parse(guard::eval::run_search_unit(ds, cfg, per, k).dump())});
  // GUARD's variant refits as units too: they read the chosen configurations from the search's partials
  const std::size_t n_variants = guard::eval::variant_unit_count(ds, cfg);
  EXPECT_GE(n_variants, 4u * 8u);  // 4 splits x (Table 2's KV variants + 7 leave-one-out rows)
  auto with_variants = partials;
  for (std::size_t k = 0; k < n_variants; ++k)
    with_variants.push_back({"variant-" + std::to_string(k) + ".json",
                             nlohmann::json::parse(guard::eval::run_variant_unit(ds, cfg, partials, k).dump())});
  auto merged = guard::eval::run_protocol(ds, cfg, &rows_merged, with_variants);
  auto merged_search_only = guard::eval::run_protocol(ds, cfg, nullptr, partials);  // variants refit in the merge
  drop_seconds(one);
  drop_seconds(merged);
  drop_seconds(merged_search_only);
  ASSERT_TRUE(one.contains("table2") && one.contains("leave_one_out"));
  EXPECT_EQ(one["leave_one_out"].dump(), merged["leave_one_out"].dump());
  EXPECT_EQ(one.dump(), merged_search_only.dump());
  {  // a variant unit missing is named
    auto lacking_variant = with_variants;
    lacking_variant.pop_back();
    try {
      guard::eval::run_protocol(ds, cfg, nullptr, lacking_variant);
      ADD_FAILURE() << "a missing variant unit passed";
    } catch (const std::exception& e) {
      EXPECT_NE(std::string(e.what()).find("1 of " + std::to_string(n_variants) + " variant units missing: " +
                                           std::to_string(n_variants - 1) + " (leave one out: -b"),
                std::string::npos)
          << e.what();
    }
  }
  for (const auto& m : cfg.methods) EXPECT_EQ(one["methods"][m].dump(), merged["methods"][m].dump()) << m;
  EXPECT_EQ(one.dump(), merged.dump());
  ASSERT_EQ(rows_one.size(), rows_merged.size());
  const auto tmp = guard::testing::scratch_dir("guard_eval_test_") / "units";
  fs::create_directories(tmp);
  const auto a = (tmp / "scores_one.jsonl").string(), b = (tmp / "scores_merged.jsonl").string();
  guard::eval::write_scores_jsonl(a, rows_one);
  guard::eval::write_scores_jsonl(b, rows_merged);
  std::ifstream fa(a), fb(b);
  EXPECT_EQ(std::string(std::istreambuf_iterator<char>(fa), {}), std::string(std::istreambuf_iterator<char>(fb), {}));

  auto error_of = [&](const std::vector<guard::eval::SearchPartial>& ps, const guard::eval::EvalConfig& c) {
    try {
      guard::eval::run_protocol(ds, c, nullptr, ps);
    } catch (const std::exception& e) {
      return std::string(e.what());
    }
    return std::string("(no error)");
  };
  auto lacking = partials;
  lacking.erase(lacking.begin() + 1);  // unit units.size() - 2
  const std::size_t gone = units.size() - 2;
  EXPECT_NE(error_of(lacking, cfg).find("1 of " + std::to_string(units.size()) + " search units missing: " +
                                        std::to_string(gone) + " (method " + units[gone].method),
            std::string::npos)
      << error_of(lacking, cfg);
  auto other = cfg;
  other.splits.seed = 7;  // another run's partials
  const auto e = error_of(partials, other);
  EXPECT_NE(e.find("unit-" + std::to_string(units.size() - 1) + ".json: settings differ from this evaluation's at /"),
            std::string::npos)
      << e;
}
