// Classifier training: windows, masked BCE, AdamW, clipping, early stopping.
#include "guard/detect/training.h"

#include <torch/torch.h>

#include <algorithm>
#include <chrono>
#include <cmath>
#include <numeric>
#include <random>
#include <stdexcept>

namespace guard {

std::vector<std::string> TrainConfig::problems(int n_features) const {
  std::vector<std::string> out;
  if (!(lr > 0.0) || !std::isfinite(lr)) out.push_back("train: lr must be finite and > 0, got " + std::to_string(lr));
  if (!(weight_decay >= 0.0)) out.push_back("train: weight_decay must be >= 0, got " + std::to_string(weight_decay));
  if (batch_size < 1) out.push_back("train: batch_size must be >= 1, got " + std::to_string(batch_size));
  if (!(grad_clip >= 0.0)) out.push_back("train: grad_clip must be >= 0 (0 = off), got " + std::to_string(grad_clip));
  if (max_epochs < 1) out.push_back("train: max_epochs must be >= 1, got " + std::to_string(max_epochs));
  if (patience < 1) out.push_back("train: patience must be >= 1, got " + std::to_string(patience));
  if (max_steps < 0) out.push_back("train: max_steps must be >= 0 (0: no cap), got " + std::to_string(max_steps));
  if (!(val_fraction >= 0.0 && val_fraction < 1.0))
    out.push_back("train: val_fraction must be in [0, 1), got " + std::to_string(val_fraction));
  for (auto& p : window.problems()) out.push_back("train: " + p);
  for (auto& p : targets.problems(n_features)) out.push_back("train: " + p);
  return out;
}

namespace {

// Windows of a split as tensors: x (N, w, F) normalised, y (N, w) targets, m (N, w) 0/1 mask.
struct WindowTensors {
  torch::Tensor x, y, m;
  std::size_t n = 0;
};

WindowTensors build_windows(const RolloutSet& set, const std::string& stream, const std::vector<std::size_t>& idx,
                            const std::vector<EpisodeTargets>& tg, const FeatureNormalizer& norm,
                            const WindowConfig& wc, std::size_t* n_short) {
  std::vector<std::size_t> lengths;
  for (std::size_t k = 0; k < idx.size(); ++k)
    lengths.push_back(tg[idx[k]].y.empty() ? 0 : set.rollouts[idx[k]].streams.at(stream).length());
  const auto refs = sample_windows(lengths, wc, n_short);
  const int F = norm.n_features();
  const int64_t N = static_cast<int64_t>(refs.size()), w = wc.length;
  WindowTensors out;
  out.n = refs.size();
  out.x = torch::zeros({N, w, F});
  out.y = torch::zeros({N, w});
  out.m = torch::zeros({N, w});
  float* xp = out.x.data_ptr<float>();
  float* yp = out.y.data_ptr<float>();
  float* mp = out.m.data_ptr<float>();
  for (int64_t k = 0; k < N; ++k) {
    const auto& r = refs[static_cast<std::size_t>(k)];
    const std::size_t e = idx[r.episode];
    const FeatureStream& x = set.rollouts[e].streams.at(stream);  // (T, F)
    const auto& y = tg[e].y;
    for (std::size_t j = 0; j < r.length; ++j) {
      float* dst = xp + (k * w + static_cast<int64_t>(j)) * F;
      std::copy(x.step(r.start + j), x.step(r.start + j) + F, dst);
      norm.apply(dst);
      yp[k * w + static_cast<int64_t>(j)] = y[r.start + j];
      mp[k * w + static_cast<int64_t>(j)] = 1.0f;
    }
  }
  return out;
}

// Masked mean BCE over a window batch.
torch::Tensor masked_bce(const torch::Tensor& logits, const torch::Tensor& y, const torch::Tensor& m) {
  return torch::binary_cross_entropy_with_logits(logits, y, m, {}, at::Reduction::Sum) / m.sum().clamp_min(1.0);
}

double eval_loss(const Classifier& model, const WindowTensors& w, int batch) {
  torch::NoGradGuard no_grad;
  double total = 0.0, count = 0.0;
  for (int64_t b0 = 0; b0 < static_cast<int64_t>(w.n); b0 += batch) {
    const int64_t b1 = std::min<int64_t>(b0 + batch, static_cast<int64_t>(w.n));
    auto x = w.x.slice(0, b0, b1), y = w.y.slice(0, b0, b1), m = w.m.slice(0, b0, b1);
    auto logits = model.logits(x, m.to(torch::kBool));
    total += torch::binary_cross_entropy_with_logits(logits, y, m, {}, at::Reduction::Sum).item<double>();
    count += m.sum().item<double>();
  }
  return count > 0 ? total / count : NAN;
}

}  // namespace

TrainedClassifier train_classifier(const RolloutSet& set, const std::vector<std::size_t>& train_indices,
                                   const std::string& stream, const ClassifierConfig& model_cfg,
                                   const TrainConfig& cfg) {
  const auto t_start = std::chrono::steady_clock::now();
  if (train_indices.empty()) throw std::invalid_argument("train_classifier: empty training split");
  if (train_indices.front() >= set.size()) throw std::out_of_range("train_classifier: training index out of range");
  const int F = n_features(set.rollouts[train_indices.front()], stream);
  auto problems = cfg.problems(F);
  for (auto& p : model_cfg.problems()) problems.push_back(p);
  if (model_cfg.n_features != F)
    problems.push_back("train_classifier: classifier n_features " + std::to_string(model_cfg.n_features) +
                       " differs from the stream's F=" + std::to_string(F));
  if (model_cfg.type == ClassifierType::kTransformer && model_cfg.max_len < cfg.window.length)
    problems.push_back("train_classifier: Transformer max_len " + std::to_string(model_cfg.max_len) +
                       " is shorter than the window length " + std::to_string(cfg.window.length));
  if (!problems.empty()) {
    std::string msg = problems.front();
    for (std::size_t i = 1; i < problems.size(); ++i) msg += "; " + problems[i];
    throw std::invalid_argument(msg);
  }
  std::size_t longest = 0;
  for (std::size_t i : train_indices) {
    if (i >= set.size()) throw std::out_of_range("train_classifier: training index out of range");
    const auto p = feature_problems(set.rollouts[i], stream);
    if (!p.empty()) throw std::invalid_argument("train_classifier: " + p.front());
    const int Fi = n_features(set.rollouts[i], stream);
    if (Fi != F)
      throw std::invalid_argument("train_classifier: rollout '" + set.rollouts[i].id + "', stream \"" + stream +
                                  "\": expected F=" + std::to_string(F) + " features, got " + std::to_string(Fi));
    longest = std::max(longest, set.rollouts[i].streams.at(stream).length());
  }
  if (longest < static_cast<std::size_t>(cfg.window.length))
    throw std::invalid_argument("train_classifier: window length w=" + std::to_string(cfg.window.length) +
                                " is longer than every training episode (longest has " + std::to_string(longest) +
                                " steps)");

  // split (each part in the order of train_indices), normaliser (training part only), targets, windows
  auto [tr_sorted, va_sorted] = stratified_split(set, train_indices, cfg.val_fraction, cfg.seed);
  auto in_given_order = [&train_indices](const std::vector<std::size_t>& part) {
    std::vector<std::size_t> out;
    for (std::size_t i : train_indices)
      if (std::binary_search(part.begin(), part.end(), i)) out.push_back(i);
    return out;
  };
  const std::vector<std::size_t> tr = in_given_order(tr_sorted), va = in_given_order(va_sorted);
  if (tr.empty()) throw std::invalid_argument("train_classifier: the training part of the split is empty");
  FeatureNormalizer norm = FeatureNormalizer::fit(set, tr, stream);
  std::vector<EpisodeTargets> tg(set.size());  // by rollout index; filled for train_indices only
  for (std::size_t i : train_indices) tg[i] = from_first_lse(set.rollouts[i], stream, cfg.targets);
  TrainHistory hist;
  hist.n_train_episodes = tr.size();
  hist.n_val_episodes = va.size();
  for (std::size_t i : train_indices) {
    hist.n_no_lse_failures += tg[i].no_lse_failure ? 1 : 0;
    hist.n_excluded += tg[i].y.empty() ? 1 : 0;
  }
  std::size_t short_tr = 0, short_va = 0;
  WindowTensors wtr = build_windows(set, stream, tr, tg, norm, cfg.window, &short_tr);
  WindowTensors wva = build_windows(set, stream, va, tg, norm, cfg.window, &short_va);
  hist.n_short_episodes = short_tr + short_va;
  hist.n_train_windows = wtr.n;
  hist.n_val_windows = wva.n;
  if (wtr.n == 0) throw std::invalid_argument("train_classifier: no training windows (every episode short or excluded)");

  // model and optimiser; dropout draws from the model's own generator (thread-safe, seeded)
  Classifier model(model_cfg, cfg.seed);
  model.seed_dropout(cfg.seed + 1);
  torch::optim::AdamW opt(model.parameters(),
                          torch::optim::AdamWOptions(cfg.lr).weight_decay(cfg.weight_decay));
  std::mt19937_64 rng(cfg.seed ^ 0x9e3779b97f4a7c15ULL);
  std::vector<int64_t> order(wtr.n);
  std::iota(order.begin(), order.end(), 0);
  const bool use_val = wva.n > 0;
  double best = INFINITY;
  int since_best = 0;
  Classifier best_model = model.clone();
  // the optimiser-step cap ends training inside an epoch; that partial epoch is still validated
  const auto capped = [&] { return cfg.max_steps > 0 && hist.optimizer_steps >= static_cast<std::size_t>(cfg.max_steps); };
  for (int epoch = 0; epoch < cfg.max_epochs && !capped(); ++epoch) {
    model.set_training(true);
    std::shuffle(order.begin(), order.end(), rng);
    auto perm = torch::from_blob(order.data(), {static_cast<int64_t>(order.size())}, torch::kInt64);
    double sum = 0.0;
    int batches = 0;
    for (int64_t b0 = 0; b0 < static_cast<int64_t>(wtr.n) && !capped(); b0 += cfg.batch_size) {
      const int64_t b1 = std::min<int64_t>(b0 + cfg.batch_size, static_cast<int64_t>(wtr.n));
      auto ib = perm.slice(0, b0, b1);
      auto x = wtr.x.index_select(0, ib), y = wtr.y.index_select(0, ib), m = wtr.m.index_select(0, ib);
      opt.zero_grad();
      auto loss = masked_bce(model.logits(x, m.to(torch::kBool)), y, m);
      loss.backward();
      if (cfg.grad_clip > 0.0) torch::nn::utils::clip_grad_norm_(model.parameters(), cfg.grad_clip);
      opt.step();
      ++hist.optimizer_steps;
      sum += loss.item<double>();
      ++batches;
    }
    model.set_training(false);
    hist.train_loss.push_back(sum / std::max(1, batches));
    const double monitor = use_val ? eval_loss(model, wva, 1024) : hist.train_loss.back();
    if (use_val) hist.val_loss.push_back(monitor);
    if (monitor < best - 1e-7) {
      best = monitor;
      since_best = 0;
      hist.best_epoch = epoch;
      best_model = model.clone();
    } else if (use_val && ++since_best >= cfg.patience) {
      break;
    }
  }
  best_model.set_training(false);
  hist.seconds = std::chrono::duration<double>(std::chrono::steady_clock::now() - t_start).count();
  return TrainedClassifier{best_model, norm, hist};
}

}  // namespace guard
