// STAC (MMD^2 between consecutive chunk sample sets) and STAC-single.
#include "guard/baselines/stac.h"

#include <algorithm>
#include <cmath>
#include <stdexcept>

#include "json_util.h"
#include "threshold_json.h"

namespace guard::baselines {

namespace {
double sqdist(const float* a, const float* b, int D) {
  double s = 0.0;
  for (int j = 0; j < D; ++j) {
    const double d = static_cast<double>(a[j]) - b[j];
    s += d * d;
  }
  return s;
}
}  // namespace

double median_heuristic_gamma(const std::vector<float>& X, const std::vector<float>& Y, int D) {
  std::vector<const float*> pts;
  for (std::size_t i = 0; i + static_cast<std::size_t>(D) <= X.size(); i += static_cast<std::size_t>(D)) pts.push_back(X.data() + i);
  for (std::size_t i = 0; i + static_cast<std::size_t>(D) <= Y.size(); i += static_cast<std::size_t>(D)) pts.push_back(Y.data() + i);
  std::vector<double> d;
  for (std::size_t i = 0; i < pts.size(); ++i)
    for (std::size_t j = i + 1; j < pts.size(); ++j) d.push_back(sqdist(pts[i], pts[j], D));
  if (d.empty()) return 1.0 / D;
  const std::size_t mid = d.size() / 2;
  std::nth_element(d.begin(), d.begin() + static_cast<std::ptrdiff_t>(mid), d.end());
  double med = d[mid];
  if (d.size() % 2 == 0) {  // mean of the two middle values
    const double lo = *std::max_element(d.begin(), d.begin() + static_cast<std::ptrdiff_t>(mid));
    med = 0.5 * (med + lo);
  }
  return med > 0.0 ? 1.0 / (2.0 * med) : 1.0 / D;
}

double mmd2_rbf(const std::vector<float>& X, const std::vector<float>& Y, int D, double gamma) {
  const std::size_t n = X.size() / static_cast<std::size_t>(D), m = Y.size() / static_cast<std::size_t>(D);
  if (n == 0 || m == 0) throw std::invalid_argument("mmd2_rbf: empty sample set");
  auto mean_k = [&](const std::vector<float>& A, std::size_t na, const std::vector<float>& B, std::size_t nb) {
    double s = 0.0;
    for (std::size_t i = 0; i < na; ++i)
      for (std::size_t j = 0; j < nb; ++j) s += std::exp(-gamma * sqdist(A.data() + i * D, B.data() + j * D, D));
    return s / (static_cast<double>(na) * static_cast<double>(nb));
  };
  return mean_k(X, n, X, n) + mean_k(Y, m, Y, m) - 2.0 * mean_k(X, n, Y, m);
}

std::vector<std::string> StacConfig::problems() const {
  std::vector<std::string> p = threshold.problems();
  if (execution_horizon < 0) p.push_back("execution_horizon must be >= 0 (0 = H/2)");
  for (int d : action_dims)
    if (d < 0) p.push_back("action_dims must be >= 0, got " + std::to_string(d));
  if (threshold.rule == ThresholdRule::kMethod) p.push_back("threshold rule \"method\" is not available here");
  return p;
}

nlohmann::json to_json(const StacConfig& c) {
  return {{"samples_stream", c.samples_stream}, {"single_stream", c.single_stream},
          {"execution_horizon", c.execution_horizon}, {"action_dims", c.action_dims},
          {"median_heuristic", c.median_heuristic}, {"aggregation", to_string(c.aggregation)},
          {"threshold", to_json(c.threshold)}};
}

StacConfig stac_config_from_json(const nlohmann::json& j, StacConfig c) {
  detail::JsonReader rd(j, c.variant == StacVariant::kMmd ? "stac" : "stac_single");
  std::string agg = to_string(c.aggregation);
  rd.get("samples_stream", c.samples_stream);
  rd.get("single_stream", c.single_stream);
  rd.get("execution_horizon", c.execution_horizon);
  rd.get("action_dims", c.action_dims);
  rd.get("median_heuristic", c.median_heuristic);
  rd.get("aggregation", agg);
  std::vector<std::string> extra;
  detail::read_threshold(rd, c.threshold, extra);
  try {
    c.aggregation = parse_aggregation(agg);
  } catch (const std::exception& e) {
    extra.push_back(e.what());
  }
  for (auto& p : c.problems()) extra.push_back(p);
  rd.finish(extra);
  return c;
}

StacScorer::StacScorer(const StacConfig& cfg) : cfg_(cfg) { detail::throw_problems(method(), cfg_.problems()); }

nlohmann::json StacScorer::config() const {
  auto j = to_json(cfg_);
  if (cfg_.variant == StacVariant::kMmd) j.erase("single_stream");
  else {
    j.erase("samples_stream");
    j.erase("median_heuristic");
  }
  return j;
}

std::vector<std::string> StacScorer::required_streams() const {
  return {cfg_.variant == StacVariant::kMmd ? cfg_.samples_stream : cfg_.single_stream};
}

void StacScorer::fit(const RolloutSet& set, const std::vector<std::size_t>& train) {
  const auto names = required_streams();
  require_streams(set, train, names, method());
  reset_calibration();
  const auto& shape = set.rollouts[train.front()].stream(names[0]).step_shape;
  const std::size_t want = cfg_.variant == StacVariant::kMmd ? 3 : 2;
  if (shape.size() != want)
    throw std::invalid_argument(method() + ": stream \"" + names[0] + "\" must be " +
                                (want == 3 ? "(T, B, H, A)" : "(T, H, A)"));
  const int H = static_cast<int>(shape[want - 2]), A = static_cast<int>(shape[want - 1]);
  const int k = cfg_.execution_horizon > 0 ? cfg_.execution_horizon : H / 2;
  std::vector<std::string> p;
  if (k < 1 || k >= H)
    p.push_back("execution_horizon " + std::to_string(k) + " must be in [1, H - 1] for chunk horizon H = " +
                std::to_string(H) + " (no overlap otherwise)");
  std::vector<int> dims = cfg_.action_dims;
  if (dims.empty())
    for (int d = 0; d < std::max(A - 1, 1); ++d) dims.push_back(d);
  for (int d : dims)
    if (d >= A) p.push_back("action dim " + std::to_string(d) + " out of range for A = " + std::to_string(A));
  detail::throw_problems(method(), p);
  horizon_ = H;
  action_dim_ = A;
  k_ = k;
  dims_ = dims;
}

std::vector<double> StacScorer::raw_scores(const RolloutFeatures& r) const {
  if (!fitted()) throw std::logic_error(method() + ": scores before fit()");
  const auto& s = r.stream(required_streams()[0]);
  const bool mmd = cfg_.variant == StacVariant::kMmd;
  const auto& shape = s.step_shape;
  if (shape.size() != (mmd ? 3u : 2u) || shape[shape.size() - 2] != horizon_ || shape.back() != action_dim_)
    throw std::invalid_argument(method() + ": rollout " + r.id + ": stream \"" + required_streams()[0] +
                                "\" has a step shape different from the fitted one");
  const int B = mmd ? static_cast<int>(shape[0]) : 1;
  const int L = horizon_ - k_, Dd = static_cast<int>(dims_.size()), Df = L * Dd;
  const std::size_t T = s.length();
  std::vector<double> out(T, 0.0);
  // overlap of one sample b of step t: rows [from, from + L) of the chunk, selected dims
  auto overlap = [&](std::size_t t, int b, int from, std::vector<float>& dst) {
    const float* chunk = s.step(t) + static_cast<std::size_t>(b) * horizon_ * action_dim_;
    for (int h = 0; h < L; ++h)
      for (int j = 0; j < Dd; ++j) dst.push_back(chunk[(from + h) * action_dim_ + dims_[j]]);
  };
  for (std::size_t t = 1; t < T; ++t) {
    std::vector<float> prev, curr;
    for (int b = 0; b < B; ++b) {
      overlap(t - 1, b, k_, prev);
      overlap(t, b, 0, curr);
    }
    if (mmd) {
      const double gamma = cfg_.median_heuristic ? median_heuristic_gamma(prev, curr, Df) : 1.0 / Df;
      out[t] = mmd2_rbf(prev, curr, Df, gamma);
    } else {
      double acc = 0.0;
      for (int h = 0; h < L; ++h) acc += std::sqrt(sqdist(prev.data() + h * Dd, curr.data() + h * Dd, Dd));
      out[t] = acc / L;
    }
  }
  return out;
}

std::vector<double> StacScorer::step_scores(const RolloutFeatures& r) const {
  return aggregate(raw_scores(r), cfg_.aggregation);
}

void StacScorer::save_state(nlohmann::json& state, std::map<std::string, io::StTensor>&) const {
  state = {{"horizon", horizon_}, {"action_dim", action_dim_}, {"k", k_}, {"dims", dims_}};
}

void StacScorer::load_state(const nlohmann::json& state, const io::Safetensors&, const std::string&) {
  horizon_ = state.at("horizon").get<int>();
  action_dim_ = state.at("action_dim").get<int>();
  k_ = state.at("k").get<int>();
  dims_ = state.at("dims").get<std::vector<int>>();
}

}  // namespace guard::baselines
