// Classifiers, training and search on synthetic problems: separation on held-out
// episodes, chance level on shuffled labels, determinism, bad input.
#include <gtest/gtest.h>
#include <torch/torch.h>

#include <cmath>
#include <filesystem>
#include <fstream>
#include <nlohmann/json.hpp>
#include <numeric>
#include <random>
#include <map>
#include <optional>
#include <thread>

#include "guard/detect/metrics.h"
#include "guard/detect/scoring.h"
#include "guard/detect/search.h"
#include "guard/detect/training.h"
#include "guard_test_config.h"
#include "synthetic.h"

namespace guard {
namespace {

std::vector<std::size_t> iota(std::size_t n) {
  std::vector<std::size_t> v(n);
  std::iota(v.begin(), v.end(), 0);
  return v;
}

TrainConfig small_train(int w = 10, int n = 6) {
  TrainConfig t;
  t.lr = 3e-3;
  t.batch_size = 64;
  t.max_epochs = 25;
  t.patience = 6;
  t.window.length = w;
  t.window.per_episode = n;
  t.seed = 1;
  return t;
}

ClassifierConfig small_model(ClassifierType type) {
  ClassifierConfig m;
  m.type = type;
  m.hidden = 16;
  m.layers = 1;
  m.dropout = 0.0;
  m.heads = 2;
  m.ff_dim = 32;
  m.max_len = 16;
  return m;
}

double held_out_auc(const TrainedClassifier& tc, const RolloutSet& test, const WindowConfig& w) {
  std::vector<double> s;
  for (const auto& e : test.rollouts) s.push_back(episode_score(tc.model, tc.normalizer, w, e, testing::kStream));
  return roc_auc(s, test.labels());
}

TEST(Classifier, ShapesAndPaddingDoNotLeakIntoValidSteps) {
  for (auto type : {ClassifierType::kGRU, ClassifierType::kLSTM, ClassifierType::kTransformer}) {
    Classifier c(small_model(type), 3);
    auto x = torch::randn({2, 8, 7});
    auto valid = torch::ones({2, 8}, torch::kBool);
    valid.index_put_({1, torch::indexing::Slice(5, 8)}, false);
    auto p = c.probabilities(x, valid);
    ASSERT_EQ(p.sizes(), (std::vector<int64_t>{2, 8}));
    // row 1 evaluated alone on its 5 valid steps gives the same probabilities
    auto alone = c.probabilities(x.slice(0, 1, 2).slice(1, 0, 5), torch::Tensor());
    EXPECT_TRUE(torch::allclose(alone, p.slice(0, 1, 2).slice(1, 0, 5), 1e-5, 1e-6)) << to_string(type);
    // changing padded values changes nothing on valid steps
    auto x2 = x.clone();
    x2.index_put_({1, torch::indexing::Slice(5, 8)}, 100.0);
    EXPECT_TRUE(torch::allclose(c.probabilities(x2, valid).slice(1, 0, 5), p.slice(1, 0, 5), 1e-5, 1e-6));
    EXPECT_TRUE((p >= 0).all().item<bool>() && (p <= 1).all().item<bool>());
  }
  ClassifierConfig bad = small_model(ClassifierType::kTransformer);
  bad.heads = 3;  // does not divide 16
  bad.dropout = 1.5;
  EXPECT_EQ(bad.problems().size(), 2u);
  EXPECT_THROW(Classifier(bad, 0), std::invalid_argument);
}

TEST(Training, SeparatesLseDropOnHeldOutEpisodes) {
  const auto train = testing::synthetic_set(60, 1);
  const auto test = testing::synthetic_set(40, 2);
  for (auto type : {ClassifierType::kGRU, ClassifierType::kTransformer}) {
    const auto cfg = small_train();
    const auto tc = train_classifier(train, iota(train.size()), testing::kStream, small_model(type), cfg);
    const double auc = held_out_auc(tc, test, cfg.window);
    std::printf("%s: held-out AUC %.4f after %zu epochs (%.2f s)\n", to_string(type).c_str(), auc,
                tc.history.train_loss.size(), tc.history.seconds);
    EXPECT_GT(auc, 0.95) << to_string(type);
    EXPECT_EQ(tc.history.n_val_episodes, 12u);
    EXPECT_EQ(tc.history.n_no_lse_failures, 0u);
    EXPECT_GE(tc.history.best_epoch, 0);
  }
}

TEST(Training, NearChanceOnShuffledLabels) {
  // labels independent of the features (both in training and in the held-out set):
  // the held-out AUC must stay near 1/2 (std ~0.06 for 50/50 episodes; bound 0.2)
  auto train = testing::synthetic_set(60, 3, 40, 60, 0.0f);
  auto test = testing::synthetic_set(100, 4, 40, 60, 0.0f);
  std::mt19937_64 rng(5);
  for (auto* s : {&train, &test}) {
    auto y = s->labels();
    std::shuffle(y.begin(), y.end(), rng);
    for (std::size_t i = 0; i < s->size(); ++i) {
      s->rollouts[i].failed = y[i] == 1;
      auto& x = testing::features(s->rollouts[i]);
      for (std::size_t t = 0; t < x.length(); ++t) x.data[t * 7 + 6] = 0.f;  // no LSE
    }
  }
  const auto cfg = small_train();
  const auto tc = train_classifier(train, iota(train.size()), testing::kStream, small_model(ClassifierType::kGRU), cfg);
  EXPECT_EQ(tc.history.n_no_lse_failures, 30u);  // every failure lacks an LSE: rule applied and counted
  const double auc = held_out_auc(tc, test, cfg.window);
  std::printf("shuffled labels: held-out AUC %.4f\n", auc);
  EXPECT_NEAR(auc, 0.5, 0.2);
}

TEST(Training, SameSeedSameWeightsDifferentSeedDifferent) {
  const auto train = testing::synthetic_set(20, 6);
  auto cfg = small_train();
  cfg.max_epochs = 3;
  const auto m = small_model(ClassifierType::kLSTM);
  const auto a = train_classifier(train, iota(20), testing::kStream, m, cfg);
  const auto b = train_classifier(train, iota(20), testing::kStream, m, cfg);
  cfg.seed = 2;
  const auto c = train_classifier(train, iota(20), testing::kStream, m, cfg);
  const auto ta = a.model.named_tensors(), tb = b.model.named_tensors(), tcn = c.model.named_tensors();
  ASSERT_EQ(ta.size(), tb.size());
  bool any_diff = false;
  for (std::size_t k = 0; k < ta.size(); ++k) {
    EXPECT_TRUE(torch::equal(ta[k].second, tb[k].second)) << ta[k].first;
    any_diff = any_diff || !torch::equal(ta[k].second, tcn[k].second);
  }
  EXPECT_TRUE(any_diff);
  EXPECT_EQ(a.history.train_loss, b.history.train_loss);
}

// The backbones are built from single-layer pieces (so dropout can use the net's own
// generator); in evaluation mode they compute what libtorch's multi-layer GRU / LSTM and
// TransformerEncoderLayer compute with the same weights (an independent code path).
TEST(Classifier, BackbonesMatchLibtorchModulesWithTheSameWeights) {
  torch::manual_seed(5);
  auto x = torch::randn({3, 9, 7});
  auto valid = torch::ones({3, 9}, torch::kBool);
  valid.index_put_({2, torch::indexing::Slice(6, 9)}, false);
  auto named = [](const Classifier& c) {
    std::map<std::string, at::Tensor> m;
    for (auto& [k, v] : c.named_tensors()) m[k] = v;
    return m;
  };
  for (auto type : {ClassifierType::kGRU, ClassifierType::kLSTM}) {
    auto cfg = small_model(type);
    cfg.layers = 3;
    cfg.dropout = 0.3;
    Classifier c(cfg, 11);
    auto mine = named(c);
    const std::string stem = type == ClassifierType::kGRU ? "gru" : "lstm";
    torch::nn::GRU gru{nullptr};
    torch::nn::LSTM lstm{nullptr};
    torch::nn::Module* ref = nullptr;
    if (type == ClassifierType::kGRU) {
      gru = torch::nn::GRU(torch::nn::GRUOptions(7, 16).num_layers(3).batch_first(true).dropout(0.3));
      ref = gru.get();
    } else {
      lstm = torch::nn::LSTM(torch::nn::LSTMOptions(7, 16).num_layers(3).batch_first(true).dropout(0.3));
      ref = lstm.get();
    }
    ref->eval();
    {
      torch::NoGradGuard ng;
      for (auto& p : ref->named_parameters()) {  // weight_ih_l2 <- gru2.weight_ih_l0
        const std::string k = p.key();
        const auto cut = k.rfind("_l");
        const std::string ours = stem + k.substr(cut + 2) + "." + k.substr(0, cut) + "_l0";
        ASSERT_TRUE(mine.count(ours)) << ours;
        p.value().copy_(mine[ours]);
      }
    }
    torch::NoGradGuard ng;
    auto h = type == ClassifierType::kGRU ? std::get<0>(gru->forward(x)) : std::get<0>(lstm->forward(x));
    auto expected = torch::sigmoid(torch::nn::functional::linear(h, mine["head.weight"], mine["head.bias"]).squeeze(-1));
    EXPECT_TRUE(torch::allclose(c.probabilities(x, torch::Tensor()), expected, 1e-5, 1e-6)) << stem;
  }
  {
    auto cfg = small_model(ClassifierType::kTransformer);
    cfg.layers = 2;
    cfg.dropout = 0.2;
    Classifier c(cfg, 12);
    auto mine = named(c);
    torch::NoGradGuard ng;
    auto h = torch::nn::functional::linear(x, mine["input_proj.weight"], mine["input_proj.bias"]) +
             mine["pos_table"].slice(0, 0, 9).unsqueeze(0);
    for (int l = 0; l < 2; ++l) {
      torch::nn::TransformerEncoderLayer ref(torch::nn::TransformerEncoderLayerOptions(16, 2).dim_feedforward(32).dropout(0.2));
      ref->eval();
      const std::string p = "encoder" + std::to_string(l) + ".";
      const std::map<std::string, std::string> names = {
          {"self_attn.in_proj_weight", "in_proj.weight"}, {"self_attn.in_proj_bias", "in_proj.bias"},
          {"self_attn.out_proj.weight", "out_proj.weight"}, {"self_attn.out_proj.bias", "out_proj.bias"},
          {"linear1.weight", "linear1.weight"}, {"linear1.bias", "linear1.bias"},
          {"linear2.weight", "linear2.weight"}, {"linear2.bias", "linear2.bias"},
          {"norm1.weight", "norm1.weight"}, {"norm1.bias", "norm1.bias"},
          {"norm2.weight", "norm2.weight"}, {"norm2.bias", "norm2.bias"}};
      for (auto& q : ref->named_parameters()) {
        ASSERT_TRUE(names.count(q.key())) << q.key();
        q.value().copy_(mine[p + names.at(q.key())]);
      }
      h = ref->forward(h.transpose(0, 1), torch::Tensor(), valid.logical_not()).transpose(0, 1);
    }
    auto expected = torch::sigmoid(torch::nn::functional::linear(h, mine["head.weight"], mine["head.bias"]).squeeze(-1));
    auto got = c.probabilities(x, valid);
    EXPECT_TRUE(torch::allclose(got.slice(0, 0, 2), expected.slice(0, 0, 2), 1e-5, 1e-6));
    EXPECT_TRUE(torch::allclose(got.slice(0, 2, 3).slice(1, 0, 6), expected.slice(0, 2, 3).slice(1, 0, 6), 1e-5, 1e-6));
  }
}

// Training draws nothing from libtorch's global generator: two fits side by side in threads
// (dropout on, every backbone) give the weights of the same fits one after another, and
// draws from the global generator in between change nothing.
TEST(Training, FitsInParallelThreadsGiveTheSameWeights) {
  const auto train = testing::synthetic_set(20, 6);
  auto cfg = small_train();
  cfg.max_epochs = 3;
  for (auto type : {ClassifierType::kGRU, ClassifierType::kLSTM, ClassifierType::kTransformer}) {
    auto m = small_model(type);
    m.layers = 2;
    m.dropout = 0.3;
    const auto a = train_classifier(train, iota(20), testing::kStream, m, cfg);
    torch::manual_seed(123);
    (void)torch::rand({1000});
    std::vector<std::optional<TrainedClassifier>> out(2);
    std::thread t1([&] { out[0] = train_classifier(train, iota(20), testing::kStream, m, cfg); });
    std::thread t2([&] { out[1] = train_classifier(train, iota(20), testing::kStream, m, cfg); });
    t1.join();
    t2.join();
    const auto ta = a.model.named_tensors();
    for (auto& o : out) {
      ASSERT_TRUE(o.has_value());
      const auto tb = o->model.named_tensors();
      ASSERT_EQ(ta.size(), tb.size());
      for (std::size_t k = 0; k < ta.size(); ++k) EXPECT_TRUE(torch::equal(ta[k].second, tb[k].second)) << ta[k].first;
      EXPECT_EQ(a.history.train_loss, o->history.train_loss);
    }
  }
}

TEST(Training, BadInputGivesClearErrors) {
  auto set = testing::synthetic_set(10, 7, 10, 12);
  const auto m = small_model(ClassifierType::kGRU);
  auto expect_msg = [&](const std::vector<std::size_t>& idx, const TrainConfig& cfg, const std::string& part) {
    try {
      train_classifier(set, idx, testing::kStream, m, cfg);
      FAIL() << "expected an error containing " << part;
    } catch (const std::exception& e) {
      EXPECT_NE(std::string(e.what()).find(part), std::string::npos) << e.what();
    }
  };
  expect_msg({}, small_train(), "empty training split");
  expect_msg(iota(10), small_train(20, 4), "longer than every training episode");
  auto cfg = small_train();
  cfg.lr = -1;
  cfg.batch_size = 0;
  expect_msg(iota(10), cfg, "lr must be");
  expect_msg(iota(10), cfg, "batch_size");
  testing::features(set.rollouts[3]).data[5] = NAN;
  expect_msg(iota(10), small_train(), "rollout 'ep3', stream \"guard\": non-finite");
  // a short episode (T < w) becomes one whole-episode window, counted
  auto mixed = testing::synthetic_set(12, 8, 20, 30);
  testing::features(mixed.rollouts[0]).data.resize(5 * 7);
  mixed.rollouts[0].calib.resize(5);
  auto c2 = small_train(10, 2);
  c2.max_epochs = 1;
  const auto tc = train_classifier(mixed, iota(12), testing::kStream, m, c2);
  EXPECT_EQ(tc.history.n_short_episodes, 1u);
  EXPECT_EQ(tc.history.n_train_windows + tc.history.n_val_windows, 11u * 2u + 1u);
}

TEST(Search, LogsEveryTrialAndSelectsTheBestEvalAuc) {
  const auto set = testing::synthetic_set(40, 9);
  std::vector<std::size_t> train, eval;
  for (std::size_t i = 0; i < set.size(); ++i) (i < 28 ? train : eval).push_back(i);
  SearchSpace space = SearchSpace::paper_manipulation({{5, 4}, {10, 4}});
  space.hidden = {16};
  space.layers = {1};
  space.batch_size = {64};
  EXPECT_EQ(space.size(), 3u * 5 * 5 * 4 * 4 * 2);
  SearchConfig cfg;
  cfg.budget = 3;
  cfg.seed = 4;
  cfg.base = small_train();
  cfg.base.max_epochs = 4;
  const auto dir = std::filesystem::path(GUARD_BINARY_DIR) / "tests" / "detect_tmp";
  std::filesystem::create_directories(dir);
  cfg.log_path = (dir / "search.jsonl").string();
  std::filesystem::remove(cfg.log_path);
  const auto res = hyperparameter_search(set, train, eval, testing::kStream, space, cfg);
  ASSERT_EQ(res.trials.size(), 3u);
  ASSERT_GE(res.best, 0);
  for (const auto& t : res.trials) {
    EXPECT_TRUE(t.error.empty()) << t.error;
    EXPECT_LE(t.eval_auc, res.trials[res.best].eval_auc);
  }
  std::ifstream in(cfg.log_path);
  std::string line;
  int n = 0;
  while (std::getline(in, line)) {
    const auto j = nlohmann::json::parse(line);
    EXPECT_EQ(j.at("index").get<std::size_t>(), res.trials[n].trial.index);
    EXPECT_NEAR(j.at("eval_auc").get<double>(), res.trials[n].eval_auc, 1e-12);
    EXPECT_TRUE(j.contains("lr") && j.contains("window") && j.contains("model"));
    EXPECT_EQ(j.at("n_no_lse_failures").get<int>(), 0);
    ++n;
  }
  EXPECT_EQ(n, 3);
  // same seed -> same subset; grid mode is strided and in order
  EXPECT_EQ(search_indices(space, cfg), search_indices(space, cfg));
  cfg.grid = true;
  cfg.budget = 4;
  const auto g = search_indices(space, cfg);
  EXPECT_EQ(g, (std::vector<std::size_t>{0, space.size() / 4, space.size() / 2, 3 * space.size() / 4}));
  // decoding covers every list: the last index is the last value of each
  const auto last = search_trial(space, space.size() - 1, cfg);
  EXPECT_EQ(last.model.type, ClassifierType::kTransformer);
  EXPECT_EQ(last.train.window.length, 10);
  EXPECT_DOUBLE_EQ(last.train.grad_clip, 2.0);
  EXPECT_DOUBLE_EQ(last.train.lr, 3e-3);
  EXPECT_EQ(SearchSpace::windows_metaworld().size(), 20u);
  EXPECT_EQ(SearchSpace::paper_alpamayo().windows.size(), 8u);
}

}  // namespace
}  // namespace guard
