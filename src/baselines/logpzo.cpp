// LogpZO: rectified-flow velocity nets on the observation embedding, one-step score.
#include "guard/baselines/logpzo.h"

#include <cmath>
#include <stdexcept>

#include "guard/detect/classifier.h"
#include "json_util.h"
#include "threshold_json.h"
#include "torch_util.h"

namespace guard::baselines {

std::vector<std::string> LogpZOConfig::problems() const {
  std::vector<std::string> p = threshold.problems();
  if (stream.empty()) p.push_back("stream must be named");
  if (hidden < 1) p.push_back("hidden must be >= 1");
  if (!(lr > 0.0)) p.push_back("lr must be > 0");
  if (batch_size < 1) p.push_back("batch_size must be >= 1");
  if (epochs < 1) p.push_back("epochs must be >= 1");
  if (max_steps < 0) p.push_back("max_steps must be >= 0 (0: no cap)");
  if (threshold.rule == ThresholdRule::kMethod) p.push_back("threshold rule \"method\" is not available here");
  return p;
}

nlohmann::json to_json(const LogpZOConfig& c) {
  return {{"stream", c.stream},   {"two_sided", c.two_sided}, {"cumulative", c.cumulative},
          {"standardize", c.standardize}, {"hidden", c.hidden}, {"lr", c.lr},
          {"batch_size", c.batch_size}, {"epochs", c.epochs}, {"max_steps", c.max_steps}, {"seed", c.seed},
          {"threshold", to_json(c.threshold)}};
}

LogpZOConfig logpzo_config_from_json(const nlohmann::json& j, LogpZOConfig c) {
  detail::JsonReader rd(j, "logpzo");
  rd.get("stream", c.stream);
  rd.get("two_sided", c.two_sided);
  rd.get("cumulative", c.cumulative);
  rd.get("standardize", c.standardize);
  rd.get("hidden", c.hidden);
  rd.get("lr", c.lr);
  rd.get("batch_size", c.batch_size);
  rd.get("epochs", c.epochs);
  rd.get("max_steps", c.max_steps);
  rd.get("seed", c.seed);
  std::vector<std::string> extra;
  detail::read_threshold(rd, c.threshold, extra);
  for (auto& p : c.problems()) extra.push_back(p);
  rd.finish(extra);
  return c;
}

LogpZOScorer::LogpZOScorer(const LogpZOConfig& cfg) : cfg_(cfg) { detail::throw_problems("logpzo", cfg_.problems()); }

nlohmann::json LogpZOScorer::config() const { return to_json(cfg_); }

namespace {

torch::Tensor velocity(detail::MlpBox& net, const torch::Tensor& x, const torch::Tensor& t) {
  return net.net->forward(torch::cat({x, t}, 1));
}

torch::Tensor standardize(torch::Tensor X, const std::vector<float>& mean, const std::vector<float>& scale) {
  if (mean.empty()) return X;
  const int64_t D = static_cast<int64_t>(mean.size());
  auto m = torch::from_blob(const_cast<float*>(mean.data()), {1, D}, torch::kFloat32);
  auto s = torch::from_blob(const_cast<float*>(scale.data()), {1, D}, torch::kFloat32);
  return (X - m) / s;
}

}  // namespace

void LogpZOScorer::fit(const RolloutSet& set, const std::vector<std::size_t>& train) {
  require_streams(set, train, {cfg_.stream}, "logpzo");
  reset_calibration();
  net_[0].reset();
  net_[1].reset();
  steps_ = 0;
  const auto& shape = set.rollouts[train.front()].stream(cfg_.stream).step_shape;
  if (shape.size() != 1) throw std::invalid_argument("logpzo: stream \"" + cfg_.stream + "\" must be (T, D)");
  dim_ = static_cast<int>(shape[0]);
  std::vector<float> rows[2];
  for (auto i : train) {
    const auto& r = set.rollouts[i];
    const auto& d = r.stream(cfg_.stream).data;
    rows[r.failed ? 1 : 0].insert(rows[r.failed ? 1 : 0].end(), d.begin(), d.end());
  }
  if (rows[0].empty()) throw std::invalid_argument("logpzo: the training split has no successful steps");
  if (cfg_.two_sided && rows[1].empty())
    throw std::invalid_argument("logpzo: two_sided needs failed training rollouts, the split has none");
  mean_.clear();
  scale_.clear();
  if (cfg_.standardize) {  // statistics over all training steps
    std::vector<float> all = rows[0];
    all.insert(all.end(), rows[1].begin(), rows[1].end());
    auto X = detail::rows_tensor(all, static_cast<int64_t>(all.size()) / dim_, dim_).to(torch::kFloat64);
    auto m = X.mean(0), s = X.std(0, false).clamp_min(1e-6);
    for (int j = 0; j < dim_; ++j) {
      mean_.push_back(static_cast<float>(m[j].item<double>()));
      scale_.push_back(static_cast<float>(s[j].item<double>()));
    }
  }
  for (int c = 0; c < (cfg_.two_sided ? 2 : 1); ++c) {
    std::shared_ptr<detail::MlpBox> net;
    {
      ScopedGlobalSeed seeded(cfg_.seed + static_cast<std::uint64_t>(c));  // seeded init under the global lock
      net = detail::make_mlp(dim_ + 1, {cfg_.hidden, cfg_.hidden}, dim_, detail::Act::kSiLU);
    }
    auto gen = at::detail::createCPUGenerator(cfg_.seed * 2 + 17 + static_cast<std::uint64_t>(c));
    const int64_t n = static_cast<int64_t>(rows[c].size()) / dim_;
    auto X = standardize(detail::rows_tensor(rows[c], n, dim_), mean_, scale_);
    torch::optim::Adam opt(net->net->parameters(), torch::optim::AdamOptions(cfg_.lr));
    double epoch_loss = 0.0;
    // the configuration's optimiser-step cap is shared by its nets (the success net takes the odd one)
    const std::int64_t n_nets = cfg_.two_sided ? 2 : 1;
    const std::int64_t cap = cfg_.max_steps > 0 ? cfg_.max_steps / n_nets + (c < cfg_.max_steps % n_nets ? 1 : 0) : -1;
    std::int64_t net_steps = 0;
    for (int e = 0; e < cfg_.epochs && net_steps != cap; ++e) {
      auto perm = torch::randperm(n, gen, torch::kLong);
      double acc = 0.0;
      int nb = 0;
      for (int64_t b = 0; b < n && net_steps != cap; b += cfg_.batch_size, ++net_steps) {
        const int64_t m = std::min<int64_t>(cfg_.batch_size, n - b);
        auto x0 = X.index_select(0, perm.narrow(0, b, m));
        auto x1 = torch::randn({m, dim_}, gen);
        auto t = torch::rand({m, 1}, gen);
        auto xt = x0 + t * (x1 - x0);
        auto loss = (velocity(*net, xt, t) - (x1 - x0)).pow(2).sum(1).mean();
        opt.zero_grad();
        loss.backward();
        opt.step();
        ++steps_;
        acc += loss.item<double>();
        ++nb;
      }
      epoch_loss = acc / nb;
    }
    net->net->eval();
    net_[c] = net;
    final_loss_[c] = epoch_loss;
  }
}

double LogpZOScorer::logpzo(const float* x, bool failed) const {
  if (!fitted()) throw std::logic_error("logpzo: score before fit()");
  const auto& net = net_[failed ? 1 : 0];
  if (!net) throw std::logic_error("logpzo: no failure net (one-sided)");
  torch::NoGradGuard g;
  auto X = standardize(torch::from_blob(const_cast<float*>(x), {1, dim_}, torch::kFloat32).clone(), mean_, scale_);
  auto z = X + velocity(*net, X, torch::zeros({1, 1}));
  return z.pow(2).sum().item<double>();
}

std::vector<double> LogpZOScorer::step_scores(const RolloutFeatures& r) const {
  if (!fitted()) throw std::logic_error("logpzo: step_scores() before fit()");
  const auto& s = r.stream(cfg_.stream);
  if (s.step_shape.size() != 1 || s.step_shape[0] != dim_)
    throw std::invalid_argument("logpzo: rollout " + r.id + ": stream \"" + cfg_.stream + "\" must be (T, " + std::to_string(dim_) + ")");
  const int64_t T = static_cast<int64_t>(s.length());
  std::vector<double> out(static_cast<std::size_t>(T), 0.0);
  if (T == 0) return out;
  torch::NoGradGuard g;
  auto X = standardize(detail::rows_tensor(s.data, T, dim_), mean_, scale_);
  auto t0 = torch::zeros({T, 1});
  auto sc = (X + velocity(*net_[0], X, t0)).pow(2).sum(1);
  if (cfg_.two_sided) sc = sc - (X + velocity(*net_[1], X, t0)).pow(2).sum(1);
  sc = sc.to(torch::kFloat64).contiguous();
  out.assign(sc.data_ptr<double>(), sc.data_ptr<double>() + T);
  return aggregate(out, cfg_.cumulative ? Aggregation::kCumsum : Aggregation::kRaw);
}

void LogpZOScorer::save_state(nlohmann::json& state, std::map<std::string, io::StTensor>& arrays) const {
  state = {{"dim", dim_}, {"final_loss", {final_loss_[0], final_loss_[1]}}};
  if (!mean_.empty()) {
    arrays["mean"] = detail::st_tensor(mean_, {dim_});
    arrays["scale"] = detail::st_tensor(scale_, {dim_});
  }
  detail::put_module(*net_[0]->net, "success", arrays);
  if (net_[1]) detail::put_module(*net_[1]->net, "failure", arrays);
}

void LogpZOScorer::load_state(const nlohmann::json& state, const io::Safetensors& arrays, const std::string& where) {
  dim_ = state.at("dim").get<int>();
  final_loss_[0] = state.at("final_loss").at(0).get<double>();
  final_loss_[1] = state.at("final_loss").at(1).get<double>();
  mean_.clear();
  scale_.clear();
  if (cfg_.standardize) {
    mean_ = detail::st_get(arrays, "mean", where).data;
    scale_ = detail::st_get(arrays, "scale", where).data;
  }
  for (int c = 0; c < (cfg_.two_sided ? 2 : 1); ++c) {
    net_[c] = detail::make_mlp(dim_ + 1, {cfg_.hidden, cfg_.hidden}, dim_, detail::Act::kSiLU);
    detail::get_module(*net_[c]->net, c == 0 ? "success" : "failure", arrays, where);
    net_[c]->net->eval();
  }
}

}  // namespace guard::baselines
