// Hyper-parameter search with a JSON-lines log.
#include "guard/detect/search.h"

#include <algorithm>
#include <chrono>
#include <cmath>
#include <fstream>
#include <nlohmann/json.hpp>
#include <random>
#include <set>
#include <stdexcept>

#include "guard/detect/metrics.h"
#include "guard/detect/scoring.h"

namespace guard {

SearchSpace SearchSpace::paper_manipulation(std::vector<std::pair<int, int>> windows) {
  SearchSpace s;
  s.models = {ClassifierType::kGRU, ClassifierType::kLSTM, ClassifierType::kTransformer};
  s.hidden = {32, 64, 96, 128};
  s.layers = {1, 2, 3};
  s.heads = {4};
  s.ff_dim = {128};
  s.dropout = {0.0, 0.05, 0.10, 0.20, 0.30};
  s.lr = {3e-4, 5e-4, 1e-3, 2e-3, 3e-3};
  s.weight_decay = {0.0, 1e-5, 1e-4, 1e-3};
  s.batch_size = {128, 256, 512};
  s.grad_clip = {0.0, 0.5, 1.0, 2.0};
  s.windows = std::move(windows);
  return s;
}

SearchSpace SearchSpace::paper_alpamayo() {
  SearchSpace s;
  s.models = {ClassifierType::kTransformer};
  s.hidden = {64, 96, 128};
  s.layers = {1, 2, 3};
  s.heads = {4, 8};
  s.ff_dim = {64, 128, 256};
  s.dropout = {0.15, 0.20, 0.25, 0.30};
  s.lr = {3e-4, 5e-4, 7e-4, 1e-3};
  s.weight_decay = {0.0, 1e-6, 1e-5, 1e-4};
  s.batch_size = {128, 256, 512};
  s.grad_clip = {0.5, 1.0, 2.0};
  for (int w : {3, 5})
    for (int n : {2, 3, 4, 5}) s.windows.emplace_back(w, n);
  return s;
}

std::vector<std::pair<int, int>> SearchSpace::windows_libero() { return {{20, 8}}; }

std::vector<std::pair<int, int>> SearchSpace::windows_simpler() {
  return {{3, 16}, {5, 12}, {8, 8}, {10, 8}, {12, 6}, {15, 6}, {18, 5}, {20, 4}, {20, 8}};
}

std::vector<std::pair<int, int>> SearchSpace::windows_metaworld() {
  std::vector<std::pair<int, int>> out;
  for (int w : {3, 4, 5, 6})
    for (int n : {4, 8, 16, 32, 64}) out.emplace_back(w, n);
  return out;
}

std::size_t SearchSpace::size() const {
  return models.size() * hidden.size() * layers.size() * heads.size() * ff_dim.size() * dropout.size() * lr.size() *
         weight_decay.size() * batch_size.size() * grad_clip.size() * windows.size();
}

std::vector<std::string> SearchSpace::problems() const {
  std::vector<std::string> out;
  auto need = [&](bool empty, const char* name) {
    if (empty) out.push_back(std::string("search space: list ") + name + " is empty");
  };
  need(models.empty(), "models");
  need(hidden.empty(), "hidden");
  need(layers.empty(), "layers");
  need(heads.empty(), "heads");
  need(ff_dim.empty(), "ff_dim");
  need(dropout.empty(), "dropout");
  need(lr.empty(), "lr");
  need(weight_decay.empty(), "weight_decay");
  need(batch_size.empty(), "batch_size");
  need(grad_clip.empty(), "grad_clip");
  need(windows.empty(), "windows");
  for (auto [w, n] : windows)
    if (w < 1 || n < 1)
      out.push_back("search space: window (" + std::to_string(w) + "," + std::to_string(n) + ") must be >= (1,1)");
  return out;
}

SearchTrial search_trial(const SearchSpace& s, std::size_t i, const SearchConfig& cfg) {
  if (i >= s.size()) throw std::out_of_range("search_trial: index " + std::to_string(i) + " >= space size");
  SearchTrial t;
  t.index = i;
  auto take = [&i](std::size_t n) {
    const std::size_t k = i % n;
    i /= n;
    return k;
  };
  // fastest-varying first
  t.train = cfg.base;
  t.train.grad_clip = s.grad_clip[take(s.grad_clip.size())];
  t.train.batch_size = s.batch_size[take(s.batch_size.size())];
  t.train.weight_decay = s.weight_decay[take(s.weight_decay.size())];
  t.train.lr = s.lr[take(s.lr.size())];
  t.model.dropout = s.dropout[take(s.dropout.size())];
  t.model.ff_dim = s.ff_dim[take(s.ff_dim.size())];
  t.model.heads = s.heads[take(s.heads.size())];
  t.model.layers = s.layers[take(s.layers.size())];
  t.model.hidden = s.hidden[take(s.hidden.size())];
  t.model.type = s.models[take(s.models.size())];
  const auto [w, n] = s.windows[take(s.windows.size())];
  t.train.window.length = w;
  t.train.window.per_episode = n;
  t.model.n_features = cfg.n_features;
  t.model.max_len = std::max(t.model.max_len, w);
  t.train.seed = cfg.seed + t.index;
  return t;
}

std::vector<std::size_t> search_indices(const SearchSpace& space, const SearchConfig& cfg) {
  const auto p = space.problems();
  if (!p.empty()) throw std::invalid_argument(p.front());
  const std::size_t N = space.size();
  const std::size_t k = std::min(N, cfg.budget);
  std::vector<std::size_t> out;
  if (k == 0) return out;
  if (cfg.grid) {
    for (std::size_t j = 0; j < k; ++j) out.push_back(j * N / k);
    return out;
  }
  std::mt19937_64 rng(cfg.seed);
  std::uniform_int_distribution<std::size_t> pick(0, N - 1);
  std::set<std::size_t> seen;
  while (out.size() < k) {
    const std::size_t i = pick(rng);
    if (seen.insert(i).second) out.push_back(i);
  }
  return out;
}

namespace {

nlohmann::json trial_json(const TrialResult& r) {
  const auto& m = r.trial.model;
  const auto& t = r.trial.train;
  nlohmann::json j = {{"index", r.trial.index},
                      {"model", to_string(m.type)},
                      {"hidden", m.hidden},
                      {"layers", m.layers},
                      {"dropout", m.dropout},
                      {"lr", t.lr},
                      {"weight_decay", t.weight_decay},
                      {"batch_size", t.batch_size},
                      {"grad_clip", t.grad_clip},
                      {"window", t.window.length},
                      {"windows_per_episode", t.window.per_episode},
                      {"seed", t.seed},
                      {"epochs", r.epochs},
                      {"n_no_lse_failures", r.n_no_lse_failures},
                      {"n_short_episodes", r.n_short_episodes},
                      {"seconds", r.seconds}};
  if (m.type == ClassifierType::kTransformer) {
    j["heads"] = m.heads;
    j["ff_dim"] = m.ff_dim;
  }
  j["eval_auc"] = std::isfinite(r.eval_auc) ? nlohmann::json(r.eval_auc) : nlohmann::json(nullptr);
  j["best_val_loss"] = std::isfinite(r.best_val_loss) ? nlohmann::json(r.best_val_loss) : nlohmann::json(nullptr);
  if (!r.error.empty()) j["error"] = r.error;
  return j;
}

}  // namespace

SearchResult hyperparameter_search(const RolloutSet& set, const std::vector<std::size_t>& train_indices,
                                   const std::vector<std::size_t>& eval_indices, const std::string& stream,
                                   const SearchSpace& space, const SearchConfig& cfg) {
  if (train_indices.empty()) throw std::invalid_argument("hyperparameter_search: empty training split");
  if (eval_indices.empty()) throw std::invalid_argument("hyperparameter_search: empty selection split");
  std::vector<int> labels;
  for (std::size_t i : eval_indices) labels.push_back(set.rollouts.at(i).failed ? 1 : 0);
  if (std::count(labels.begin(), labels.end(), 1) == 0 || std::count(labels.begin(), labels.end(), 0) == 0)
    throw std::invalid_argument("hyperparameter_search: selection split needs both failures and successes");
  std::ofstream log;
  if (!cfg.log_path.empty()) {
    log.open(cfg.log_path, std::ios::app);
    if (!log) throw std::runtime_error(cfg.log_path + ": cannot open search log for appending");
  }
  SearchResult res;
  for (std::size_t idx : search_indices(space, cfg)) {
    TrialResult r;
    r.trial = search_trial(space, idx, cfg);
    r.eval_auc = NAN;
    r.best_val_loss = NAN;
    const auto t0 = std::chrono::steady_clock::now();
    try {
      auto trained = train_classifier(set, train_indices, stream, r.trial.model, r.trial.train);
      r.epochs = static_cast<int>(trained.history.train_loss.size());
      r.n_no_lse_failures = trained.history.n_no_lse_failures;
      r.n_short_episodes = trained.history.n_short_episodes;
      if (!trained.history.val_loss.empty() && trained.history.best_epoch >= 0)
        r.best_val_loss = trained.history.val_loss[static_cast<std::size_t>(trained.history.best_epoch)];
      std::vector<double> scores;
      for (std::size_t i : eval_indices)
        scores.push_back(
            episode_score(trained.model, trained.normalizer, r.trial.train.window, set.rollouts[i], stream));
      r.eval_auc = roc_auc(scores, labels);
    } catch (const std::exception& e) {
      r.error = e.what();
    }
    r.seconds = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
    if (log) log << trial_json(r).dump() << "\n" << std::flush;
    res.trials.push_back(r);
    const auto k = static_cast<long>(res.trials.size() - 1);
    if (std::isfinite(r.eval_auc) && (res.best < 0 || r.eval_auc > res.trials[static_cast<std::size_t>(res.best)].eval_auc))
      res.best = k;
  }
  return res;
}

}  // namespace guard
