// FIPER: RND observation novelty and action-chunk entropy, windowed, AND-thresholded.
#include "guard/baselines/fiper.h"

#include <algorithm>
#include <cmath>
#include <limits>
#include <numeric>
#include <random>
#include <stdexcept>

#include "guard/detect/classifier.h"
#include "json_util.h"
#include "torch_util.h"

namespace guard::baselines {

double grid_entropy_bits(const float* points, int B, const std::array<double, 3>& origin,
                         const std::array<double, 3>& cell) {
  if (B < 1) return 0.0;
  std::vector<std::array<long, 3>> idx(static_cast<std::size_t>(B));
  for (int b = 0; b < B; ++b)
    for (int a = 0; a < 3; ++a)
      idx[static_cast<std::size_t>(b)][static_cast<std::size_t>(a)] =
          static_cast<long>(std::floor((points[b * 3 + a] - origin[static_cast<std::size_t>(a)]) / cell[static_cast<std::size_t>(a)]));
  std::sort(idx.begin(), idx.end());
  double H = 0.0;
  std::size_t i = 0;
  while (i < idx.size()) {
    std::size_t j = i;
    while (j < idx.size() && idx[j] == idx[i]) ++j;
    const double p = static_cast<double>(j - i) / B;
    H -= p * std::log2(p);
    i = j;
  }
  return H;
}

double action_chunk_entropy(const float* samples, int B, int H, const std::array<double, 3>& origin,
                            const std::array<double, 3>& cell) {
  std::vector<float> pts(static_cast<std::size_t>(B) * 3);
  double acc = 0.0;
  for (int h = 0; h < H; ++h) {
    for (int b = 0; b < B; ++b)
      for (int a = 0; a < 3; ++a) pts[static_cast<std::size_t>(b * 3 + a)] = samples[(b * H + h) * 3 + a];
    acc += grid_entropy_bits(pts.data(), B, origin, cell);
  }
  return H > 0 ? acc / H : 0.0;
}

std::vector<std::string> FiperConfig::problems() const {
  std::vector<std::string> p;
  if (embedding_stream.empty() || ee_stream.empty()) p.push_back("streams must be named");
  if (target_hidden.empty()) p.push_back("target_hidden must list at least one width");
  for (int h : target_hidden)
    if (h < 1) p.push_back("target_hidden widths must be >= 1");
  for (int h : predictor_hidden)
    if (h < 1) p.push_back("predictor_hidden widths must be >= 1");
  if (rnd_out < 1) p.push_back("rnd_out must be >= 1");
  if (!(lr > 0.0)) p.push_back("lr must be > 0");
  if (!(weight_decay >= 0.0)) p.push_back("weight_decay must be >= 0");
  if (batch_size < 1) p.push_back("batch_size must be >= 1");
  if (max_epochs < 1) p.push_back("max_epochs must be >= 1");
  if (max_steps < 0) p.push_back("max_steps must be >= 0 (0: no cap)");
  if (patience < 1) p.push_back("patience must be >= 1");
  if (!(val_fraction >= 0.0 && val_fraction < 1.0)) p.push_back("val_fraction must be in [0, 1)");
  if (!(cell_fraction > 0.0)) p.push_back("cell_fraction must be > 0");
  if (window < 1) p.push_back("window must be >= 1");
  if (!(quantile > 0.0 && quantile <= 1.0)) p.push_back("quantile must be in (0, 1]");
  return p;
}

nlohmann::json to_json(const FiperConfig& c) {
  return {{"embedding_stream", c.embedding_stream}, {"ee_stream", c.ee_stream},
          {"target_hidden", c.target_hidden},       {"predictor_hidden", c.predictor_hidden},
          {"rnd_out", c.rnd_out},                   {"lr", c.lr},
          {"weight_decay", c.weight_decay},         {"batch_size", c.batch_size},
          {"max_epochs", c.max_epochs},             {"max_steps", c.max_steps},
          {"patience", c.patience},
          {"val_fraction", c.val_fraction},         {"standardize", c.standardize},
          {"cell_fraction", c.cell_fraction},       {"window", c.window},
          {"quantile", c.quantile},                 {"seed", c.seed}};
}

FiperConfig fiper_config_from_json(const nlohmann::json& j, FiperConfig c) {
  detail::JsonReader rd(j, "fiper");
  rd.get("embedding_stream", c.embedding_stream);
  rd.get("ee_stream", c.ee_stream);
  rd.get("target_hidden", c.target_hidden);
  rd.get("predictor_hidden", c.predictor_hidden);
  rd.get("rnd_out", c.rnd_out);
  rd.get("lr", c.lr);
  rd.get("weight_decay", c.weight_decay);
  rd.get("batch_size", c.batch_size);
  rd.get("max_epochs", c.max_epochs);
  rd.get("max_steps", c.max_steps);
  rd.get("patience", c.patience);
  rd.get("val_fraction", c.val_fraction);
  rd.get("standardize", c.standardize);
  rd.get("cell_fraction", c.cell_fraction);
  rd.get("window", c.window);
  rd.get("quantile", c.quantile);
  rd.get("seed", c.seed);
  rd.finish(c.problems());
  return c;
}

FiperScorer::FiperScorer(const FiperConfig& cfg) : cfg_(cfg) {
  detail::throw_problems("fiper", cfg_.problems());
  thr_.rule = ThresholdRule::kMethod;
  thr_.quantile = cfg_.quantile;
}

nlohmann::json FiperScorer::config() const { return to_json(cfg_); }

namespace {

void orthogonal_init(torch::nn::Sequential& net) {
  torch::NoGradGuard g;
  for (auto& m : net->modules(/*include_self=*/false))
    if (auto* lin = m->as<torch::nn::Linear>()) {
      torch::nn::init::orthogonal_(lin->weight);
      torch::nn::init::zeros_(lin->bias);
    }
}

// (n, D) standardised embeddings of the given steps.
torch::Tensor standardized(const float* x, int64_t n, int D, const std::vector<float>& mean, const std::vector<float>& scale) {
  auto X = torch::from_blob(const_cast<float*>(x), {n, D}, torch::kFloat32).clone();
  if (!mean.empty()) {
    auto m = torch::from_blob(const_cast<float*>(mean.data()), {1, D}, torch::kFloat32);
    auto s = torch::from_blob(const_cast<float*>(scale.data()), {1, D}, torch::kFloat32);
    X = (X - m) / s;
  }
  return X;
}

}  // namespace

void FiperScorer::fit(const RolloutSet& set, const std::vector<std::size_t>& train) {
  require_streams(set, train, required_streams(), "fiper");
  reset_calibration();
  target_.reset();
  predictor_.reset();
  steps_ = 0;
  const auto succ = set.with_label(train, false);
  if (succ.size() < 2) throw std::invalid_argument("fiper: needs >= 2 successful training rollouts, got " + std::to_string(succ.size()));
  const auto& es = set.rollouts[succ.front()].stream(cfg_.embedding_stream).step_shape;
  const auto& ps = set.rollouts[succ.front()].stream(cfg_.ee_stream).step_shape;
  if (es.size() != 1) throw std::invalid_argument("fiper: stream \"" + cfg_.embedding_stream + "\" must be (T, D)");
  if (ps.size() != 3 || ps[2] != 3) throw std::invalid_argument("fiper: stream \"" + cfg_.ee_stream + "\" must be (T, B, H, 3)");
  dim_ = static_cast<int>(es[0]);

  // episode split of the successes for early stopping
  std::vector<std::size_t> order = succ;
  std::mt19937_64 gen(cfg_.seed);
  std::shuffle(order.begin(), order.end(), gen);
  std::size_t n_val = static_cast<std::size_t>(std::lround(cfg_.val_fraction * static_cast<double>(order.size())));
  n_val = std::min(n_val, order.size() - 1);
  std::vector<float> tr_rows, va_rows;
  for (std::size_t i = 0; i < order.size(); ++i) {
    const auto& d = set.rollouts[order[i]].stream(cfg_.embedding_stream).data;
    (i < n_val ? va_rows : tr_rows).insert((i < n_val ? va_rows : tr_rows).end(), d.begin(), d.end());
  }
  const int64_t n_tr = static_cast<int64_t>(tr_rows.size()) / dim_, n_va = static_cast<int64_t>(va_rows.size()) / dim_;
  mean_.clear();
  scale_.clear();
  if (cfg_.standardize) {
    auto X = detail::rows_tensor(tr_rows, n_tr, dim_).to(torch::kFloat64);
    auto m = X.mean(0), s = X.std(0, /*unbiased=*/false).clamp_min(1e-6);
    for (int j = 0; j < dim_; ++j) {
      mean_.push_back(static_cast<float>(m[j].item<double>()));
      scale_.push_back(static_cast<float>(s[j].item<double>()));
    }
  }
  auto Xtr = standardized(tr_rows.data(), n_tr, dim_, mean_, scale_);
  auto Xva = n_va > 0 ? standardized(va_rows.data(), n_va, dim_, mean_, scale_) : torch::Tensor();

  {
    ScopedGlobalSeed seeded(cfg_.seed);  // seeded init under the global lock, safe beside other fits
    target_ = detail::make_mlp(dim_, cfg_.target_hidden, cfg_.rnd_out, detail::Act::kReLU);
    predictor_ = detail::make_mlp(dim_, cfg_.predictor_hidden, cfg_.rnd_out, detail::Act::kReLU);
    orthogonal_init(target_->net);
    orthogonal_init(predictor_->net);
  }
  for (auto& p : target_->net->parameters()) p.set_requires_grad(false);
  torch::Tensor Ytr, Yva;
  {
    torch::NoGradGuard g;
    Ytr = target_->net->forward(Xtr);
    if (n_va > 0) Yva = target_->net->forward(Xva);
  }
  torch::optim::AdamW opt(predictor_->net->parameters(),
                          torch::optim::AdamWOptions(cfg_.lr).weight_decay(cfg_.weight_decay));
  auto gen_t = at::detail::createCPUGenerator(cfg_.seed + 1);
  val_.clear();
  double best = std::numeric_limits<double>::infinity();
  int since = 0;
  std::map<std::string, io::StTensor> best_state;
  // an optimiser-step cap shortens the run, and the cosine decay to the epochs it allows
  const int64_t per_epoch = (n_tr + cfg_.batch_size - 1) / cfg_.batch_size;
  const int epochs = cfg_.max_steps > 0 && per_epoch > 0
                         ? static_cast<int>(std::min<int64_t>(cfg_.max_epochs, (cfg_.max_steps + per_epoch - 1) / per_epoch))
                         : cfg_.max_epochs;
  const auto capped = [&] { return cfg_.max_steps > 0 && steps_ >= cfg_.max_steps; };
  for (int e = 0; e < epochs && !capped(); ++e) {
    const double lr = cfg_.lr * 0.5 * (1.0 + std::cos(M_PI * e / epochs));  // cosine decay
    for (auto& grp : opt.param_groups()) static_cast<torch::optim::AdamWOptions&>(grp.options()).lr(lr);
    auto perm = torch::randperm(n_tr, gen_t, torch::kLong);
    for (int64_t b = 0; b < n_tr && !capped(); b += cfg_.batch_size) {
      auto idx = perm.narrow(0, b, std::min<int64_t>(cfg_.batch_size, n_tr - b));
      auto pred = predictor_->net->forward(Xtr.index_select(0, idx));
      auto loss = (pred - Ytr.index_select(0, idx)).pow(2).sum(1).mean();
      opt.zero_grad();
      loss.backward();
      opt.step();
      ++steps_;
    }
    if (n_va == 0) continue;
    double v;
    {
      torch::NoGradGuard g;
      v = (predictor_->net->forward(Xva) - Yva).pow(2).sum(1).mean().item<double>();
    }
    val_.push_back(v);
    if (v < best) {
      best = v;
      since = 0;
      best_state.clear();
      detail::put_module(*predictor_->net, "p", best_state);
    } else if (++since >= cfg_.patience) {
      break;
    }
  }
  if (!best_state.empty()) {
    io::Safetensors st;
    st.tensors = best_state;
    detail::get_module(*predictor_->net, "p", st, "fiper early stopping");
  }
  predictor_->net->eval();
  target_->net->eval();

  // ACE grid over the successful training predictions
  std::array<double, 3> lo{}, hi{};
  lo.fill(std::numeric_limits<double>::infinity());
  hi.fill(-std::numeric_limits<double>::infinity());
  for (auto i : succ) {
    const auto& d = set.rollouts[i].stream(cfg_.ee_stream).data;
    for (std::size_t k = 0; k < d.size(); ++k) {
      lo[k % 3] = std::min(lo[k % 3], static_cast<double>(d[k]));
      hi[k % 3] = std::max(hi[k % 3], static_cast<double>(d[k]));
    }
  }
  for (int a = 0; a < 3; ++a) {
    origin_[a] = lo[a];
    const double range = hi[a] - lo[a];
    cell_[a] = range > 0.0 ? cfg_.cell_fraction * range : 1.0;  // a constant axis: one cell
  }
  // provisional thresholds from the fitting successes (calibrate() replaces them); the
  // threshold-free score keeps these fit-time scales, so its ranking never depends on calibration
  set_thresholds(set, succ);
  score_rnd_ = tau_rnd_;
  score_ace_ = tau_ace_;
  calibrated_ = false;
}

double FiperScorer::rnd_score(const float* x) const {
  if (!fitted()) throw std::logic_error("fiper: rnd_score() before fit()");
  torch::NoGradGuard g;
  auto X = standardized(x, 1, dim_, mean_, scale_);
  return (target_->net->forward(X) - predictor_->net->forward(X)).norm().item<double>();
}

FiperScores FiperScorer::scores(const RolloutFeatures& r) const {
  if (!fitted()) throw std::logic_error("fiper: scores before fit()");
  const auto& e = r.stream(cfg_.embedding_stream);
  const auto& p = r.stream(cfg_.ee_stream);
  if (e.step_shape.size() != 1 || e.step_shape[0] != dim_)
    throw std::invalid_argument("fiper: rollout " + r.id + ": stream \"" + cfg_.embedding_stream + "\" must be (T, " + std::to_string(dim_) + ")");
  if (p.step_shape.size() != 3 || p.step_shape[2] != 3)
    throw std::invalid_argument("fiper: rollout " + r.id + ": stream \"" + cfg_.ee_stream + "\" must be (T, B, H, 3)");
  const std::size_t T = e.length();
  FiperScores s;
  s.rnd.assign(T, 0.0);
  s.ace.assign(T, 0.0);
  if (T > 0) {
    torch::NoGradGuard g;
    auto X = standardized(e.data.data(), static_cast<int64_t>(T), dim_, mean_, scale_);
    auto d = (target_->net->forward(X) - predictor_->net->forward(X)).norm(2, 1).to(torch::kFloat64).contiguous();
    s.rnd.assign(d.data_ptr<double>(), d.data_ptr<double>() + T);
  }
  const int B = static_cast<int>(p.step_shape[0]), H = static_cast<int>(p.step_shape[1]);
  for (std::size_t t = 0; t < T; ++t) s.ace[t] = action_chunk_entropy(p.step(t), B, H, origin_, cell_);
  s.rnd_window = windowed_sum(s.rnd, cfg_.window);
  s.ace_window = windowed_sum(s.ace, cfg_.window);
  return s;
}

std::vector<double> FiperScorer::step_scores(const RolloutFeatures& r) const {
  const auto s = scores(r);
  std::vector<double> out(s.rnd.size());
  for (std::size_t t = 0; t < out.size(); ++t) out[t] = std::min(s.rnd_window[t] / score_rnd_, s.ace_window[t] / score_ace_);
  return out;
}

void FiperScorer::set_thresholds(const RolloutSet& set, const std::vector<std::size_t>& idx) {
  std::vector<double> mr, ma;
  for (auto i : idx) {
    const auto s = scores(set.rollouts[i]);
    if (s.rnd.empty()) continue;
    mr.push_back(max_of(s.rnd_window));
    ma.push_back(max_of(s.ace_window));
  }
  if (mr.size() < 2) throw std::invalid_argument("fiper: thresholds need >= 2 successful rollouts, got " + std::to_string(mr.size()));
  tau_rnd_ = std::max(quantile(mr, cfg_.quantile), 1e-12);
  tau_ace_ = std::max(quantile(ma, cfg_.quantile), 1e-12);
}

void FiperScorer::calibrate(const RolloutSet& set, const std::vector<std::size_t>& calib) {
  if (!fitted()) throw std::logic_error("fiper: calibrate() before fit()");
  const auto succ = set.with_label(calib, false);
  set_thresholds(set, succ);
  n_calib_failures_ = calib.size() - succ.size();
  calibrated_ = true;
}

double FiperScorer::threshold(std::size_t) const {
  return std::numeric_limits<double>::quiet_NaN();
}

AlarmResult FiperScorer::alarm(const RolloutFeatures& r, std::size_t first) const {
  if (!calibrated()) throw std::logic_error("fiper: alarm() before calibrate()");
  const auto s = scores(r);
  AlarmResult a;
  a.n_windows = s.rnd.size();
  for (std::size_t t = first; t < s.rnd.size(); ++t)
    if (s.rnd_window[t] > tau_rnd_ && s.ace_window[t] > tau_ace_) {  // both must exceed
      a.alarm = true;
      a.t_alarm = t;
      a.w_star = t + 1;
      a.detection_time = static_cast<double>(t + 1) / static_cast<double>(s.rnd.size());
      break;
    }
  return a;
}

void FiperScorer::save_state(nlohmann::json& state, std::map<std::string, io::StTensor>& arrays) const {
  state = {{"dim", dim_},         {"origin", origin_},   {"cell", cell_},         {"tau_rnd", tau_rnd_},
           {"tau_ace", tau_ace_}, {"score_rnd", score_rnd_}, {"score_ace", score_ace_},
           {"calibrated", calibrated_}, {"val_history", val_}};
  if (!mean_.empty()) {
    arrays["mean"] = detail::st_tensor(mean_, {dim_});
    arrays["scale"] = detail::st_tensor(scale_, {dim_});
  }
  detail::put_module(*target_->net, "target", arrays);
  detail::put_module(*predictor_->net, "predictor", arrays);
}

void FiperScorer::load_state(const nlohmann::json& state, const io::Safetensors& arrays, const std::string& where) {
  dim_ = state.at("dim").get<int>();
  origin_ = state.at("origin").get<std::array<double, 3>>();
  cell_ = state.at("cell").get<std::array<double, 3>>();
  tau_rnd_ = state.at("tau_rnd").get<double>();
  tau_ace_ = state.at("tau_ace").get<double>();
  score_rnd_ = state.value("score_rnd", tau_rnd_);  // files before the fix scored with the taus
  score_ace_ = state.value("score_ace", tau_ace_);
  val_ = state.at("val_history").get<std::vector<double>>();
  mean_.clear();
  scale_.clear();
  if (cfg_.standardize) {
    mean_ = detail::st_get(arrays, "mean", where).data;
    scale_ = detail::st_get(arrays, "scale", where).data;
  }
  target_ = detail::make_mlp(dim_, cfg_.target_hidden, cfg_.rnd_out, detail::Act::kReLU);
  predictor_ = detail::make_mlp(dim_, cfg_.predictor_hidden, cfg_.rnd_out, detail::Act::kReLU);
  detail::get_module(*target_->net, "target", arrays, where);
  detail::get_module(*predictor_->net, "predictor", arrays, where);
  target_->net->eval();
  predictor_->net->eval();
  calibrated_ = state.at("calibrated").get<bool>();
}

}  // namespace guard::baselines
