// SAFE-MLP and SAFE-LSTM on pooled pre-velocity features.
#include "guard/baselines/safe.h"

#include <algorithm>
#include <cmath>
#include <limits>
#include <random>
#include <stdexcept>

#include "guard/detect/classifier.h"
#include "json_util.h"
#include "threshold_json.h"
#include "torch_util.h"

namespace guard::baselines {

FlowPooling parse_flow_pooling(const std::string& name) {
  if (name == "first") return FlowPooling::kFirst;
  if (name == "last") return FlowPooling::kLast;
  if (name == "mean") return FlowPooling::kMean;
  if (name == "first_last") return FlowPooling::kFirstLast;
  throw std::invalid_argument("pooling: expected first | last | mean | first_last, got \"" + name + "\"");
}

std::string to_string(FlowPooling p) {
  switch (p) {
    case FlowPooling::kFirst: return "first";
    case FlowPooling::kLast: return "last";
    case FlowPooling::kMean: return "mean";
    case FlowPooling::kFirstLast: return "first_last";
  }
  return "mean";
}

std::vector<float> pool_pre_velocity(const float* x, int K, int H, int W, FlowPooling pooling) {
  // mean over the horizon for each flow step: (K, W)
  std::vector<double> per_k(static_cast<std::size_t>(K) * W, 0.0);
  for (int k = 0; k < K; ++k)
    for (int h = 0; h < H; ++h)
      for (int w = 0; w < W; ++w) per_k[static_cast<std::size_t>(k) * W + w] += x[(static_cast<std::size_t>(k) * H + h) * W + w];
  for (auto& v : per_k) v /= H;
  std::vector<float> out;
  auto row = [&](int k) {
    for (int w = 0; w < W; ++w) out.push_back(static_cast<float>(per_k[static_cast<std::size_t>(k) * W + w]));
  };
  switch (pooling) {
    case FlowPooling::kFirst: row(0); break;
    case FlowPooling::kLast: row(K - 1); break;
    case FlowPooling::kFirstLast: row(0); row(K - 1); break;
    case FlowPooling::kMean:
      for (int w = 0; w < W; ++w) {
        double s = 0.0;
        for (int k = 0; k < K; ++k) s += per_k[static_cast<std::size_t>(k) * W + w];
        out.push_back(static_cast<float>(s / K));
      }
      break;
  }
  return out;
}

std::vector<std::string> SafeConfig::problems() const {
  std::vector<std::string> p = threshold.problems();
  if (stream.empty()) p.push_back("stream must be named");
  if (hidden < 1) p.push_back("hidden must be >= 1");
  if (!(lr > 0.0)) p.push_back("lr must be > 0");
  if (!(lambda >= 0.0)) p.push_back("lambda must be >= 0");
  if (epochs < 1) p.push_back("epochs must be >= 1");
  if (batch_size < 1) p.push_back("batch_size must be >= 1");
  if (max_steps < 0) p.push_back("max_steps must be >= 0 (0: no cap)");
  if (threshold.rule == ThresholdRule::kMethod) p.push_back("threshold rule \"method\" is not available here");
  return p;
}

nlohmann::json to_json(const SafeConfig& c) {
  return {{"model", c.model == SafeModel::kMlp ? "mlp" : "lstm"},
          {"stream", c.stream}, {"pooling", to_string(c.pooling)}, {"hidden", c.hidden}, {"lr", c.lr},
          {"lambda", c.lambda}, {"epochs", c.epochs}, {"batch_size", c.batch_size}, {"max_steps", c.max_steps},
          {"seed", c.seed}, {"threshold", to_json(c.threshold)}};
}

SafeConfig safe_config_from_json(const nlohmann::json& j, SafeConfig c) {
  detail::JsonReader rd(j, "safe");
  std::string model = c.model == SafeModel::kMlp ? "mlp" : "lstm", pooling = to_string(c.pooling);
  rd.get("model", model);
  rd.get("stream", c.stream);
  rd.get("pooling", pooling);
  rd.get("hidden", c.hidden);
  rd.get("lr", c.lr);
  rd.get("lambda", c.lambda);
  rd.get("epochs", c.epochs);
  rd.get("batch_size", c.batch_size);
  rd.get("max_steps", c.max_steps);
  rd.get("seed", c.seed);
  std::vector<std::string> extra;
  detail::read_threshold(rd, c.threshold, extra);
  if (model == "mlp") c.model = SafeModel::kMlp;
  else if (model == "lstm") c.model = SafeModel::kLstm;
  else extra.push_back("\"model\": expected mlp | lstm, got \"" + model + "\"");
  try {
    c.pooling = parse_flow_pooling(pooling);
  } catch (const std::exception& e) {
    extra.push_back(e.what());
  }
  for (auto& p : c.problems()) extra.push_back(p);
  rd.finish(extra);
  return c;
}

namespace detail {

// The SAFE network: MLP per step, or LSTM + linear head. forward: (N, T, D) -> logits (N, T).
struct SafeNetImpl : torch::nn::Module {
  SafeNetImpl(bool lstm_, int in, int hidden) : lstm(lstm_) {
    if (lstm) {
      rnn = register_module("lstm", torch::nn::LSTM(torch::nn::LSTMOptions(in, hidden).num_layers(1).batch_first(true)));
      head = register_module("head", torch::nn::Linear(hidden, 1));
    } else {
      fc1 = register_module("fc1", torch::nn::Linear(in, hidden));
      head = register_module("head", torch::nn::Linear(hidden, 1));
    }
  }
  torch::Tensor forward(const torch::Tensor& x) {
    if (lstm) return head->forward(std::get<0>(rnn->forward(x))).squeeze(-1);
    return head->forward(torch::relu(fc1->forward(x))).squeeze(-1);
  }
  bool lstm;
  torch::nn::LSTM rnn{nullptr};
  torch::nn::Linear fc1{nullptr}, head{nullptr};
};
TORCH_MODULE(SafeNet);

struct SafeNetBox {
  SafeNet net{nullptr};
};

}  // namespace detail

std::vector<std::pair<int64_t, int64_t>> length_groups(const std::vector<int64_t>& sorted_lengths, int64_t step_overhead_rows,
                                                       int max_groups) {
  // cost(i, j) of a group [i, j): (j - i + overhead) * len[j - 1] row-steps; best[g][j] over g groups
  const auto n = static_cast<int64_t>(sorted_lengths.size());
  if (n == 0) return {};
  for (int64_t i = 1; i < n; ++i)
    if (sorted_lengths[static_cast<std::size_t>(i)] < sorted_lengths[static_cast<std::size_t>(i - 1)])
      throw std::invalid_argument("length_groups: lengths must be sorted ascending");
  const int G = std::max(1, std::min<int>(max_groups, static_cast<int>(n)));
  const double inf = std::numeric_limits<double>::infinity();
  auto len = [&](int64_t j) { return static_cast<double>(std::max<int64_t>(1, sorted_lengths[static_cast<std::size_t>(j)])); };
  std::vector<std::vector<double>> best(G + 1, std::vector<double>(n + 1, inf));
  std::vector<std::vector<int64_t>> cut(G + 1, std::vector<int64_t>(n + 1, 0));
  best[0][0] = 0.0;
  for (int g = 1; g <= G; ++g)
    for (int64_t j = 1; j <= n; ++j)
      for (int64_t i = g - 1; i < j; ++i) {
        if (best[g - 1][i] == inf) continue;
        const double c = best[g - 1][i] + static_cast<double>(j - i + step_overhead_rows) * len(j - 1);
        if (c < best[g][j]) best[g][j] = c, cut[g][j] = i;
      }
  int g_best = 1;
  for (int g = 2; g <= G; ++g)
    if (best[g][n] < best[g_best][n]) g_best = g;
  std::vector<std::pair<int64_t, int64_t>> out;
  for (int64_t j = n, g = g_best; g > 0; --g) {
    out.emplace_back(cut[g][j], j);
    j = cut[g][j];
  }
  std::reverse(out.begin(), out.end());
  return out;
}

SafeScorer::SafeScorer(const SafeConfig& cfg) : cfg_(cfg) { detail::throw_problems(method(), cfg_.problems()); }

std::string SafeScorer::method() const { return cfg_.model == SafeModel::kMlp ? "safe_mlp" : "safe_lstm"; }

nlohmann::json SafeScorer::config() const { return to_json(cfg_); }

std::vector<float> SafeScorer::pooled(const RolloutFeatures& r, std::size_t* T) const {
  const auto& s = r.stream(cfg_.stream);
  if (s.step_shape != step_shape_)
    throw std::invalid_argument(method() + ": rollout " + r.id + ": stream \"" + cfg_.stream +
                                "\" has a step shape different from the fitted one");
  // (K, H, W), or (K, W) already mean-pooled over the horizon (what guard rollout records)
  const int K = static_cast<int>(step_shape_[0]);
  const int H = step_shape_.size() == 3 ? static_cast<int>(step_shape_[1]) : 1, W = static_cast<int>(step_shape_.back());
  *T = s.length();
  std::vector<float> out;
  out.reserve(*T * static_cast<std::size_t>(in_dim_));
  for (std::size_t t = 0; t < *T; ++t) {
    auto p = pool_pre_velocity(s.step(t), K, H, W, cfg_.pooling);
    out.insert(out.end(), p.begin(), p.end());
  }
  return out;
}

void SafeScorer::make_net() {
  ScopedGlobalSeed seeded(cfg_.seed);  // seeded init under the global lock, safe beside other fits
  net_ = std::make_shared<detail::SafeNetBox>();
  net_->net = detail::SafeNet(cfg_.model == SafeModel::kLstm, in_dim_, cfg_.hidden);
}

void SafeScorer::fit(const RolloutSet& set, const std::vector<std::size_t>& train) {
  require_streams(set, train, {cfg_.stream}, method());
  reset_calibration();
  net_.reset();
  losses_.clear();
  steps_ = 0;
  step_shape_ = set.rollouts[train.front()].stream(cfg_.stream).step_shape;
  if (step_shape_.size() != 2 && step_shape_.size() != 3)
    throw std::invalid_argument(method() + ": stream \"" + cfg_.stream + "\" must be (T, K, H, W) or (T, K, W)");
  in_dim_ = static_cast<int>(step_shape_.back()) * (cfg_.pooling == FlowPooling::kFirstLast ? 2 : 1);

  // padded (N, Tmax, D) inputs, masks and labels
  const int64_t N = static_cast<int64_t>(train.size());
  std::vector<std::vector<float>> xs;
  std::vector<std::size_t> lens;
  std::size_t Tmax = 1, n_fail = 0;
  for (auto i : train) {
    std::size_t T = 0;
    xs.push_back(pooled(set.rollouts[i], &T));
    lens.push_back(T);
    Tmax = std::max(Tmax, T);
    n_fail += set.rollouts[i].failed ? 1 : 0;
  }
  auto X = torch::zeros({N, static_cast<int64_t>(Tmax), in_dim_});
  auto M = torch::zeros({N, static_cast<int64_t>(Tmax)});
  auto Y = torch::zeros({N});
  for (int64_t n = 0; n < N; ++n) {
    const int64_t T = static_cast<int64_t>(lens[static_cast<std::size_t>(n)]);
    if (T > 0) {
      X[n].narrow(0, 0, T).copy_(torch::from_blob(xs[static_cast<std::size_t>(n)].data(), {T, in_dim_}, torch::kFloat32));
      M[n].narrow(0, 0, T).fill_(1.0);
    }
    Y[n] = set.rollouts[train[static_cast<std::size_t>(n)]].failed ? 1.0 : 0.0;
  }
  const double n_s = static_cast<double>(N) - static_cast<double>(n_fail);
  const double w_f = static_cast<double>(N) / (static_cast<double>(n_fail) + 1.0), w_s = static_cast<double>(N) / (n_s + 1.0);
  auto Wt = Y * w_f + (1.0 - Y) * w_s;  // (N,) class weights
  std::vector<int64_t> len64(lens.begin(), lens.end());
  auto Lens = torch::tensor(len64, torch::kLong);  // (N,) steps per rollout

  make_net();
  auto& net = net_->net;
  net->train();
  std::vector<torch::Tensor> weights;  // non-bias weights for the L2 term
  for (const auto& p : net->named_parameters())
    if (p.key().find("bias") == std::string::npos) weights.push_back(p.value());
  torch::optim::Adam opt(net->parameters(), torch::optim::AdamOptions(cfg_.lr));
  auto gen = at::detail::createCPUGenerator(cfg_.seed + 1);
  const auto capped = [&] { return cfg_.max_steps > 0 && steps_ >= cfg_.max_steps; };
  for (int e = 0; e < cfg_.epochs && !capped(); ++e) {
    auto perm = torch::randperm(N, gen, torch::kLong);
    double acc = 0.0;
    int nb = 0;
    for (int64_t b = 0; b < N && !capped(); b += cfg_.batch_size) {
      auto idx = perm.narrow(0, b, std::min<int64_t>(cfg_.batch_size, N - b));
      // The batch's loss is a sum of per-rollout terms, so it is computed over groups of rollouts
      // of similar length, each padded only to its own longest (length_groups): the loss and
      // gradient of one padded batch for ~60 % of its recurrent work (rollouts run 5-75 steps).
      const auto n_b = idx.size(0);
      torch::Tensor loss = torch::zeros({});
      auto by_len = idx.index_select(0, std::get<1>(Lens.index_select(0, idx).sort(c10::optional<bool>(true), /*dim=*/0, /*descending=*/false)));
      const auto sorted_lens = Lens.index_select(0, by_len).contiguous();
      const std::vector<int64_t> lens_v(sorted_lens.data_ptr<int64_t>(), sorted_lens.data_ptr<int64_t>() + n_b);
      for (const auto& [lo, hi] : length_groups(lens_v, cfg_.model == SafeModel::kLstm ? kLstmStepOverheadRows : 0)) {
        auto sub = by_len.narrow(0, lo, hi - lo);
        const int64_t Tk = std::max<int64_t>(1, lens_v[static_cast<std::size_t>(hi - 1)]);
        auto x = X.index_select(0, sub).narrow(1, 0, Tk), m = M.index_select(0, sub).narrow(1, 0, Tk);
        auto y = Y.index_select(0, sub), w = Wt.index_select(0, sub);
        auto p = torch::sigmoid(net->forward(x));  // (n_k, T_k)
        torch::Tensor per_step;
        if (cfg_.model == SafeModel::kMlp) {
          auto cs = (p * m).cumsum(1);
          per_step = cs * (1.0 - 2.0 * y).unsqueeze(1);  // +s on successes, -s on failures
        } else {
          per_step = torch::binary_cross_entropy(p.clamp(1e-7, 1.0 - 1e-7), y.unsqueeze(1).expand_as(p),
                                                 {}, at::Reduction::None);
        }
        auto seq = (per_step * m).sum(1) / m.sum(1).clamp_min(1.0);
        loss = loss + (w * seq).sum();
      }
      loss = loss / static_cast<double>(n_b);
      torch::Tensor l2 = torch::zeros({});
      for (auto& W : weights) l2 = l2 + W.pow(2).sum();
      loss = loss + cfg_.lambda * l2;
      opt.zero_grad();
      loss.backward();
      opt.step();
      ++steps_;
      acc += loss.item<double>();
      ++nb;
    }
    losses_.push_back(acc / nb);
  }
  net->eval();  // the last step's weights are kept (SAFE)
}

std::vector<double> SafeScorer::step_scores(const RolloutFeatures& r) const {
  if (!fitted()) throw std::logic_error(method() + ": step_scores() before fit()");
  std::size_t T = 0;
  auto x = pooled(r, &T);
  std::vector<double> out(T, 0.0);
  if (T == 0) return out;
  torch::NoGradGuard g;
  auto X = torch::from_blob(x.data(), {1, static_cast<int64_t>(T), in_dim_}, torch::kFloat32);
  auto p = torch::sigmoid(net_->net->forward(X))[0].to(torch::kFloat64).contiguous();
  out.assign(p.data_ptr<double>(), p.data_ptr<double>() + T);
  return cfg_.model == SafeModel::kMlp ? aggregate(out, Aggregation::kCumsum) : out;
}

void SafeScorer::save_state(nlohmann::json& state, std::map<std::string, io::StTensor>& arrays) const {
  state = {{"in_dim", in_dim_}, {"step_shape", step_shape_}, {"loss_history", losses_}};
  detail::put_module(*net_->net, "net", arrays);
}

void SafeScorer::load_state(const nlohmann::json& state, const io::Safetensors& arrays, const std::string& where) {
  in_dim_ = state.at("in_dim").get<int>();
  step_shape_ = state.at("step_shape").get<std::vector<std::int64_t>>();
  losses_ = state.at("loss_history").get<std::vector<double>>();
  make_net();
  detail::get_module(*net_->net, "net", arrays, where);
  net_->net->eval();
}

}  // namespace guard::baselines
