// Every method behind FailureScorer on synthetic rollouts built for its signal:
// AUC > 0.9 on held-out rollouts, alarms fire on failures and stay quiet on
// successes, scores are causal (later steps never change earlier scores, and a
// prefix scores like the full rollout), and save/load round-trips.
#include <gtest/gtest.h>

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <filesystem>
#include <unistd.h>
#include <random>

#include "guard/baselines/embedding_scorers.h"
#include "guard/baselines/failure_scorer.h"
#include "guard/baselines/fiper.h"
#include "guard/baselines/guard_scorer.h"
#include "guard/baselines/logpzo.h"
#include "guard/baselines/safe.h"
#include "guard/baselines/stac.h"
#include "guard/testing/synthetic_features.h"
#include "guard_test_config.h"
#include "scratch_dir.h"

using namespace guard::baselines;
using nlohmann::json;

namespace {

// 150 rollouts: [0, 60) train, [60, 100) calibration, [100, 150) test.
const RolloutSet& data() {
  static const RolloutSet set = [] {
    SyntheticConfig c;
    c.n_rollouts = 150;
    c.shift = 4.0;
    c.seed = 11;
    return make_synthetic_rollouts(c);
  }();
  return set;
}
std::vector<std::size_t> range(std::size_t a, std::size_t b) {
  std::vector<std::size_t> v;
  for (auto i = a; i < b; ++i) v.push_back(i);
  return v;
}

struct Case {
  std::string method;
  json config;
};

// Small, fast settings per method (the published defaults are exercised by the bench).
std::vector<Case> cases() {
  return {
      {"safe_mlp", {{"hidden", 32}, {"epochs", 150}, {"lr", 3e-3}, {"lambda", 1e-3}}},
      {"safe_lstm", {{"hidden", 16}, {"epochs", 80}, {"lr", 1e-2}, {"lambda", 1e-3}}},
      {"knn_euclidean", {{"k", 5}}},
      {"knn_cosine", {{"k", 5}}},
      {"mahalanobis", json::object()},
      {"pca_kmeans", {{"pca_dim", 16}, {"clusters", 8}}},
      {"logpzo", {{"hidden", 64}, {"epochs", 40}, {"lr", 1e-3}}},
      {"fiper",
       {{"target_hidden", {64, 64}}, {"predictor_hidden", {64, 64, 64}}, {"rnd_out", 32}, {"lr", 1e-3},
        {"max_epochs", 40}, {"window", 3}}},
      {"stac", json::object()},
      {"stac_single", json::object()},
      {"guard", {{"hidden", 16}, {"max_epochs", 15}, {"window", 8}, {"per_episode", 4}, {"dropout", 0.0}}},
  };
}

// gtest prints the method name for a parameter.
void PrintTo(const Case& c, std::ostream* os) { *os << c.method; }

class ScorerTest : public ::testing::TestWithParam<Case> {};

// A copy of r with every stream perturbed from step `from` on.
RolloutFeatures perturb_after(const RolloutFeatures& r, std::size_t from, std::uint64_t seed) {
  RolloutFeatures c = r;
  std::mt19937_64 gen(seed);
  std::normal_distribution<float> n01;
  for (auto& [name, s] : c.streams) {
    const std::size_t n = s.step_size();
    for (std::size_t i = from * n; i < s.data.size(); ++i) s.data[i] += 3.0f * n01(gen);
  }
  for (std::size_t t = from; t < c.calib.size(); ++t) c.calib[t] = 0;
  return c;
}

}  // namespace

// One case per method (each ctest process pays libtorch's start-up once): fit, calibrate,
// separation and alarms, causality, prefix consistency, save/load and determinism.
TEST_P(ScorerTest, AllProperties) {
  const auto& cs = GetParam();
  auto m = make_scorer(cs.method, cs.config);
  EXPECT_EQ(m->method(), cs.method);
  m->fit(data(), range(0, 60));
  ASSERT_TRUE(m->fitted());
  // the training budget spent: SAFE takes one full batch (60 rollouts < 512) per epoch
  const auto steps = m->optimizer_steps();
  if (cs.method == "safe_mlp" || cs.method == "safe_lstm")
    EXPECT_EQ(steps, cs.config["epochs"].get<std::int64_t>()) << cs.method;
  else if (cs.method == "logpzo" || cs.method == "fiper" || cs.method == "guard")
    EXPECT_GT(steps, 0) << cs.method;
  else
    EXPECT_EQ(steps, 0) << cs.method;

  // causality: perturbing steps > t0 leaves s_0..s_t0 unchanged; a prefix scores like the full rollout
  for (std::size_t i : {100u, 101u}) {
    const auto& r = data().rollouts[i];
    const auto full = m->step_scores(r);
    ASSERT_EQ(full.size(), r.length());
    const std::size_t t0 = r.length() / 2;
    const auto pert = m->step_scores(perturb_after(r, t0 + 1, i));
    const auto pre = m->step_scores(r.prefix(t0 + 1));
    ASSERT_EQ(pre.size(), t0 + 1);
    bool later_changed = false;
    for (std::size_t t = 0; t < full.size(); ++t) {
      const double tol = 1e-5 * (1.0 + std::abs(full[t]));
      if (t <= t0) {
        EXPECT_NEAR(pert[t], full[t], tol) << cs.method << " step " << t << " changed by later steps";
        EXPECT_NEAR(pre[t], full[t], tol) << cs.method << " prefix step " << t;
      } else if (std::abs(pert[t] - full[t]) > tol) {
        later_changed = true;
      }
    }
    EXPECT_TRUE(later_changed) << cs.method << ": the perturbation must reach the later scores";
  }

  // separation and alarms on held-out rollouts
  m->calibrate(data(), range(60, 100));
  ASSERT_TRUE(m->calibrated());
  EXPECT_GT(m->n_calibration_failures_ignored(), 0u);
  const auto ev = evaluate_scorer(*m, data(), range(100, 150));
  std::printf("%s: AUC %.3f TPR %.2f TNR %.2f det %.2f\n", cs.method.c_str(), ev.roc_auc, ev.tpr, ev.tnr,
              ev.mean_detection_time);
  EXPECT_GT(ev.roc_auc, 0.9) << cs.method;
  EXPECT_GE(ev.tpr, 0.8) << cs.method << ": fires on injected anomalies";
  EXPECT_GE(ev.tnr, 0.7) << cs.method << ": quiet on in-distribution rollouts";
  EXPECT_LT(ev.mean_detection_time, 1.0);

  // save/load round trip
  const auto dir = std::filesystem::path(GUARD_BINARY_DIR) / "tests" / "baselines_tmp";
  std::filesystem::create_directories(dir);
  const std::string prefix = (dir / cs.method).string();
  m->save(prefix);
  auto l = load_scorer(prefix);
  EXPECT_EQ(l->method(), cs.method);
  EXPECT_EQ(l->config(), m->config());
  EXPECT_TRUE(l->calibrated());
  for (std::size_t i : {100u, 110u, 121u}) {
    const auto& r = data().rollouts[i];
    const auto a = m->step_scores(r), b = l->step_scores(r);
    ASSERT_EQ(a.size(), b.size());
    for (std::size_t t = 0; t < a.size(); ++t) EXPECT_NEAR(a[t], b[t], 1e-6 * (1.0 + std::abs(a[t]))) << cs.method;
    EXPECT_EQ(m->alarm(r).alarm, l->alarm(r).alarm);
    EXPECT_EQ(m->alarm(r).t_alarm, l->alarm(r).t_alarm);
  }
  for (std::size_t t : {0u, 5u, 40u}) {
    if (std::isnan(m->threshold(t))) EXPECT_TRUE(std::isnan(l->threshold(t))) << cs.method;  // FIPER: an AND of two
    else EXPECT_NEAR(m->threshold(t), l->threshold(t), 1e-9 * (1 + std::abs(m->threshold(t))));
  }

  // determinism: a second fit with the same seed gives identical scores
  auto b = make_scorer(cs.method, cs.config);
  b->fit(data(), range(0, 60));
  b->calibrate(data(), range(60, 100));
  EXPECT_EQ(b->step_scores(data().rollouts[95]), m->step_scores(data().rollouts[95])) << cs.method;
}

INSTANTIATE_TEST_SUITE_P(AllMethods, ScorerTest, ::testing::ValuesIn(cases()),
                         [](const ::testing::TestParamInfo<Case>& i) { return i.param.method; });

TEST(Embedding, BatchedScoresMatchPerStepReference) {
  // the batched (matmul) scores against the per-step distance() path
  for (const char* method : {"knn_euclidean", "knn_cosine", "mahalanobis", "pca_kmeans"}) {
    EmbeddingScorerConfig c;
    c.k = 3;
    c.pca_dim = 6;
    c.clusters = 5;
    c.metric = std::string(method) == "knn_cosine" ? KnnMetric::kCosine : KnnMetric::kEuclidean;
    const auto kind = std::string(method).rfind("knn", 0) == 0 ? EmbeddingMethod::kKnn
                      : std::string(method) == "mahalanobis" ? EmbeddingMethod::kMahalanobis
                                                            : EmbeddingMethod::kPcaKMeans;
    EmbeddingScorer s(kind, c);
    s.fit(data(), range(0, 30));
    const auto& r = data().rollouts[100];
    const auto sc = s.step_scores(r);
    const auto& e = r.stream(streams::kEmbedding);
    for (std::size_t t = 0; t < sc.size(); ++t) {
      const double ref = s.distance(e.step(t), false) - s.distance(e.step(t), true);
      EXPECT_NEAR(sc[t], ref, 1e-5 * (1 + std::abs(ref))) << method << " t " << t;
    }
  }

  // SAFE's episode score: max over t < task_min_step
  {
    EmbeddingScorerConfig c0;
    EmbeddingScorer s0(EmbeddingMethod::kMahalanobis, c0);
    s0.fit(data(), range(0, 30));
    const auto& r = data().rollouts[100];
    const auto sc = s0.step_scores(r);
    EXPECT_DOUBLE_EQ(episode_score_before(s0, r, 3), *std::max_element(sc.begin(), sc.begin() + 3));
    EXPECT_DOUBLE_EQ(episode_score_before(s0, r, 0), s0.episode_score(r));
    const auto mins = task_min_steps(data(), range(0, 150));
    ASSERT_EQ(mins.size(), 4u);
    for (std::size_t i = 0; i < 150; ++i) EXPECT_LE(mins.at(data().rollouts[i].task_id), data().rollouts[i].length());
  }

  // one-sided, cumulative: the running sum of the success distance
  EmbeddingScorerConfig c;
  c.k = 1;
  c.two_sided = false;
  c.cumulative = true;
  EmbeddingScorer s(EmbeddingMethod::kKnn, c);
  s.fit(data(), range(0, 30));
  const auto& r = data().rollouts[100];
  const auto sc = s.step_scores(r);
  double acc = 0.0;
  const auto& e = r.stream(streams::kEmbedding);
  for (std::size_t t = 0; t < sc.size(); ++t) {
    acc += s.distance(e.step(t), false);
    EXPECT_NEAR(sc[t], acc, 1e-5 * (1 + acc));
  }
  // a training step is its own nearest neighbour: one-sided 1-NN distance 0
  const auto tr = s.step_scores(data().rollouts[0]);
  EXPECT_NEAR(tr[0], 0.0, 1e-3);
}

TEST(Fiper, RndScoreFallsOnTrainingData) {
  FiperConfig c;
  c.target_hidden = {64, 64};
  c.predictor_hidden = {64, 64, 64};
  c.rnd_out = 32;
  c.lr = 1e-3;
  c.val_fraction = 0.0;  // train on every success; measure on those same rollouts
  auto mean_rnd = [&](int epochs) {
    c.max_epochs = epochs;
    FiperScorer f(c);
    f.fit(data(), range(0, 60));
    double acc = 0.0;
    int n = 0;
    for (auto i : data().with_label(range(0, 60), false)) {
      const auto& e = data().rollouts[i].stream(streams::kEmbedding);
      for (std::size_t t = 0; t < e.length(); ++t, ++n) acc += f.rnd_score(e.step(t));
    }
    return acc / n;
  };
  const double early = mean_rnd(1), late = mean_rnd(100);
  std::printf("RND on training successes: 1 epoch %.4f, 100 epochs %.4f\n", early, late);
  EXPECT_LT(late, 0.5 * early);

  // the alarm is the AND of both windowed thresholds
  auto m = make_scorer("fiper", cases()[7].config);
  m->fit(data(), range(0, 60));
  m->calibrate(data(), range(60, 100));
  auto* f = dynamic_cast<FiperScorer*>(m.get());
  ASSERT_NE(f, nullptr);
  const auto [tr, ta] = f->thresholds();
  for (std::size_t i = 100; i < 150; ++i) {
    const auto& r = data().rollouts[i];
    const auto s = f->scores(r);
    const auto a = f->alarm(r);
    long first = -1;
    for (std::size_t t = 0; t < s.rnd.size() && first < 0; ++t)
      if (s.rnd_window[t] > tr && s.ace_window[t] > ta) first = static_cast<long>(t);
    EXPECT_EQ(a.alarm, first >= 0);
    if (a.alarm) EXPECT_EQ(static_cast<long>(a.t_alarm), first);
    // the threshold-free scalar is the min of both windows over their fit-time scales
    const auto [sr, sa] = f->score_scales();
    const auto sc = f->step_scores(r);
    for (std::size_t t = 0; t < sc.size(); ++t)
      EXPECT_DOUBLE_EQ(sc[t], std::min(s.rnd_window[t] / sr, s.ace_window[t] / sa));
  }
}

// FIPER's ROC score must not depend on calibrate(): calibrating on other successes moves the
// alarm thresholds but leaves every episode score (hence the ROC-AUC) exactly as it was.
TEST(Fiper, EpisodeScoresDoNotDependOnCalibration) {
  auto m = make_scorer("fiper", cases()[7].config);
  m->fit(data(), range(0, 60));
  std::vector<double> before;
  for (std::size_t i = 100; i < 150; ++i) before.push_back(m->episode_score(data().rollouts[i]));
  auto* f = dynamic_cast<FiperScorer*>(m.get());
  ASSERT_NE(f, nullptr);
  m->calibrate(data(), range(60, 100));
  const auto t1 = f->thresholds();
  for (std::size_t i = 100; i < 150; ++i) EXPECT_EQ(m->episode_score(data().rollouts[i]), before[i - 100]);
  m->calibrate(data(), range(100, 150));
  const auto t2 = f->thresholds();
  EXPECT_TRUE(t1.first != t2.first || t1.second != t2.second);  // the thresholds did move
  for (std::size_t i = 100; i < 150; ++i) EXPECT_EQ(m->episode_score(data().rollouts[i]), before[i - 100]);
  // and a saved and loaded scorer scores the same
  const auto prefix = (guard::testing::scratch_dir("guard_test_scorers_") / "fiper_scales").string();
  m->save(prefix);
  auto back = load_scorer(prefix);
  for (std::size_t i = 100; i < 150; ++i) EXPECT_EQ(back->episode_score(data().rollouts[i]), before[i - 100]);
}

TEST(Stac, ConsistentChunksScoreZeroAndSingleMatchesHand) {
  // two calls of a 1-sample chunk, H = 4, k = 2, A = 2 (dim 1 dropped as gripper)
  RolloutFeatures r;
  r.id = "hand";
  auto& ex = r.streams[streams::kExecutedChunk];
  ex.step_shape = {4, 2};
  ex.data = {0, 9, 1, 9, 2, 9, 3, 9,    // call 0: a = 0,1,2,3
             2, 9, 3, 9, 4, 9, 5, 9,    // call 1: consistent overlap (2,3)
             5, 9, 9, 9, 6, 9, 7, 9};   // call 2: overlap prev (4,5) vs curr (5,9): |1| and |4|
  RolloutSet set;
  set.rollouts.push_back(r);
  StacConfig c;
  c.variant = StacVariant::kSingle;
  c.execution_horizon = 2;
  c.aggregation = Aggregation::kRaw;
  StacScorer s(c);
  s.fit(set, {0});
  const auto raw = s.raw_scores(r);
  ASSERT_EQ(raw.size(), 3u);
  EXPECT_DOUBLE_EQ(raw[0], 0.0);
  EXPECT_DOUBLE_EQ(raw[1], 0.0);
  EXPECT_DOUBLE_EQ(raw[2], 2.5);
  // cumulative aggregation
  c.aggregation = Aggregation::kCumsum;
  StacScorer s2(c);
  s2.fit(set, {0});
  EXPECT_EQ(s2.step_scores(r), std::vector<double>({0.0, 0.0, 2.5}));
  // no overlap: k >= H is refused with the reason
  c.execution_horizon = 4;
  StacScorer s3(c);
  EXPECT_THROW(s3.fit(set, {0}), std::invalid_argument);

  // MMD of consistent successes is small next to failures
  auto m = make_scorer("stac", {{"aggregation", "raw"}});
  m->fit(data(), range(0, 60));
  double succ = 0.0, fail = 0.0;
  int ns = 0, nf = 0;
  for (std::size_t i = 100; i < 150; ++i) {
    const auto s = m->step_scores(data().rollouts[i]);
    const double mx = *std::max_element(s.begin(), s.end());
    (data().rollouts[i].failed ? fail : succ) += mx;
    (data().rollouts[i].failed ? nf : ns) += 1;
  }
  EXPECT_LT(succ / ns, 0.5 * fail / nf);
}

TEST(Input, MissingStreamIsNamed) {
  RolloutSet set = data();
  set.rollouts[3].streams.erase(streams::kEmbedding);
  auto m = make_scorer("mahalanobis");
  try {
    m->fit(set, range(0, 10));
    FAIL();
  } catch (const std::invalid_argument& e) {
    EXPECT_NE(std::string(e.what()).find("rollout_3"), std::string::npos) << e.what();
    EXPECT_NE(std::string(e.what()).find("embedding"), std::string::npos) << e.what();
  }
  RolloutSet bad = data();
  bad.rollouts[2].streams[streams::kEmbedding].data.push_back(1.0f);
  EXPECT_FALSE(bad.problems().empty());
  EXPECT_THROW(bad.validate(), std::invalid_argument);
  EXPECT_TRUE(data().problems().empty());
}

TEST(Guard, AdapterMatchesTheDetector) {
  auto m = make_scorer("guard", cases().back().config);
  m->fit(data(), range(0, 60));
  m->calibrate(data(), range(60, 100));
  auto* g = dynamic_cast<GuardScorer*>(m.get());
  ASSERT_NE(g, nullptr);
  ASSERT_NE(g->detector(), nullptr);
  const auto& r = data().rollouts[90];
  const std::string& s = g->settings().stream;
  EXPECT_EQ(g->step_scores(r), g->detector()->dense_scores(r, s).q);
  EXPECT_DOUBLE_EQ(g->episode_score(r), g->detector()->episode_score(r, s));
  EXPECT_EQ(g->alarm(r).t_alarm, g->detector()->alarm(r, s).t_alarm);
  // wrapping an existing detector gives the same answers
  GuardScorer w(*g->detector());
  EXPECT_EQ(w.step_scores(r), g->step_scores(r));
}

// Every setting survives the JSON round trip: the evaluation refits the chosen configuration
// from it and a saved scorer is rebuilt from it, so a dropped field would train another model.
TEST(Guard, ConfigJsonRoundTripKeepsEverySetting) {
  GuardScorerConfig c;
  c.stream = "guard/-E";
  c.model.type = guard::ClassifierType::kTransformer;
  c.model.hidden = 48;
  c.model.layers = 3;
  c.model.dropout = 0.35;
  c.model.heads = 6;
  c.model.ff_dim = 96;
  c.model.positional = guard::PositionalEncoding::kLearned;
  c.model.max_len = 40;
  c.train.lr = 3e-4;
  c.train.weight_decay = 0.02;
  c.train.batch_size = 64;
  c.train.grad_clip = 1.5;
  c.train.max_epochs = 17;
  c.train.patience = 3;
  c.train.val_fraction = 0.25;
  c.train.window.length = 12;
  c.train.window.per_episode = 6;
  c.train.window.short_episodes = guard::ShortEpisodeRule::kSkip;
  c.train.targets.no_lse = guard::NoLseRule::kLastStep;
  c.train.seed = 77;
  c.alpha = 0.05;
  c.conformal.grid_points = 51;
  c.conformal.eps = 1e-4;
  c.horizon = 33;
  c.layout.calibration_index = 4;
  c.layout.lse_index = 5;
  const auto j = to_json(c);
  const auto r = guard_config_from_json(j, {});
  EXPECT_EQ(to_json(r), j);
  EXPECT_EQ(r.stream, c.stream);
  EXPECT_EQ(r.model.type, c.model.type);
  EXPECT_EQ(r.model.hidden, 48);
  EXPECT_EQ(r.model.layers, 3);
  EXPECT_DOUBLE_EQ(r.model.dropout, 0.35);
  EXPECT_EQ(r.model.heads, 6);
  EXPECT_EQ(r.model.ff_dim, 96);
  EXPECT_EQ(r.model.positional, guard::PositionalEncoding::kLearned);
  EXPECT_EQ(r.model.max_len, 40);
  EXPECT_DOUBLE_EQ(r.train.lr, 3e-4);
  EXPECT_DOUBLE_EQ(r.train.weight_decay, 0.02);
  EXPECT_EQ(r.train.batch_size, 64);
  EXPECT_DOUBLE_EQ(r.train.grad_clip, 1.5);
  EXPECT_EQ(r.train.max_epochs, 17);
  EXPECT_EQ(r.train.patience, 3);
  EXPECT_DOUBLE_EQ(r.train.val_fraction, 0.25);
  EXPECT_EQ(r.train.window.length, 12);
  EXPECT_EQ(r.train.window.per_episode, 6);
  EXPECT_EQ(r.train.window.short_episodes, guard::ShortEpisodeRule::kSkip);
  EXPECT_EQ(r.train.targets.no_lse, guard::NoLseRule::kLastStep);
  EXPECT_EQ(r.train.targets.lse_index, 5);
  EXPECT_EQ(r.train.seed, 77u);
  EXPECT_DOUBLE_EQ(r.alpha, 0.05);
  EXPECT_EQ(r.conformal.grid_points, 51);
  EXPECT_DOUBLE_EQ(r.conformal.eps, 1e-4);
  EXPECT_EQ(r.horizon, 33u);
  EXPECT_EQ(r.layout.calibration_index, 4);
  EXPECT_EQ(r.layout.lse_index, 5);
  // Unknown names are refused with the field.
  auto bad = j;
  bad["positional"] = "rotary";
  EXPECT_THROW(guard_config_from_json(bad, {}), std::invalid_argument);
  bad = j;
  bad["no_lse"] = "drop";
  EXPECT_THROW(guard_config_from_json(bad, {}), std::invalid_argument);
}
