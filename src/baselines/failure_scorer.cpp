// FailureScorer: shared calibration, alarms, save/load, the method registry and evaluation.
#include "guard/baselines/failure_scorer.h"

#include <cmath>
#include <fstream>
#include <limits>
#include <stdexcept>

#include "guard/baselines/embedding_scorers.h"
#include "guard/baselines/fiper.h"
#include "guard/baselines/guard_scorer.h"
#include "guard/baselines/logpzo.h"
#include "guard/baselines/reference_scorers.h"
#include "guard/baselines/safe.h"
#include "guard/baselines/stac.h"
#include "guard/detect/metrics.h"
#include "json_util.h"

namespace guard::baselines {

ThresholdRule parse_threshold_rule(const std::string& name) {
  if (name == "modulation_band") return ThresholdRule::kModulationBand;
  if (name == "max_quantile") return ThresholdRule::kMaxQuantile;
  if (name == "method") return ThresholdRule::kMethod;
  throw std::invalid_argument("threshold rule: expected modulation_band | max_quantile | method, got \"" + name + "\"");
}

std::string to_string(ThresholdRule rule) {
  switch (rule) {
    case ThresholdRule::kModulationBand: return "modulation_band";
    case ThresholdRule::kMaxQuantile: return "max_quantile";
    case ThresholdRule::kMethod: return "method";
  }
  return "method";
}

std::vector<std::string> ThresholdConfig::problems() const {
  auto p = band.problems();
  if (!(quantile > 0.0 && quantile <= 1.0)) p.push_back("quantile must be in (0, 1], got " + std::to_string(quantile));
  return p;
}

nlohmann::json to_json(const ThresholdConfig& c) {
  return {{"rule", to_string(c.rule)},
          {"alpha", c.band.alpha},
          {"mean_fraction", c.band.mean_fraction},
          {"seed", c.band.seed},
          {"quantile", c.quantile}};
}

ThresholdConfig threshold_from_json(const nlohmann::json& j, ThresholdConfig base) {
  detail::JsonReader rd(j, "threshold");
  std::string rule = to_string(base.rule);
  rd.get("rule", rule);
  rd.get("alpha", base.band.alpha);
  rd.get("mean_fraction", base.band.mean_fraction);
  rd.get("seed", base.band.seed);
  rd.get("quantile", base.quantile);
  std::vector<std::string> extra;
  try {
    base.rule = parse_threshold_rule(rule);
  } catch (const std::exception& e) {
    extra.push_back(e.what());
  }
  for (auto& p : base.problems()) extra.push_back(p);
  rd.finish(extra);
  return base;
}

double FailureScorer::episode_score(const RolloutFeatures& r) const {
  const auto s = step_scores(r);
  if (s.empty()) throw std::invalid_argument(method() + ": rollout " + r.id + " has no steps");
  return max_of(s);
}

void FailureScorer::reset_calibration() {
  band_ = ModulationBand();
  tau_ = 0.0;
  calibrated_ = false;
  n_calib_failures_ = 0;
}

void FailureScorer::calibrate(const RolloutSet& set, const std::vector<std::size_t>& calib) {
  if (!fitted()) throw std::logic_error(method() + ": calibrate() before fit()");
  std::vector<std::vector<double>> curves;
  std::size_t n_fail = 0;
  for (auto i : calib) {
    const auto& r = set.rollouts.at(i);
    if (r.failed) {
      ++n_fail;
      continue;
    }
    auto s = step_scores(r);
    if (!s.empty()) curves.push_back(std::move(s));
  }
  if (curves.size() < 2)
    throw std::invalid_argument(method() + ": calibration needs >= 2 successful rollouts, got " +
                                std::to_string(curves.size()));
  const auto& tc = threshold_config();
  if (tc.rule == ThresholdRule::kModulationBand) {
    band_ = ModulationBand::fit(curves, tc.band);
  } else if (tc.rule == ThresholdRule::kMaxQuantile) {
    tau_ = max_quantile(curves, tc.quantile);
  } else {
    throw std::logic_error(method() + ": threshold rule \"method\" needs the method's own calibrate()");
  }
  n_calib_failures_ = n_fail;
  calibrated_ = true;
}

bool FailureScorer::calibrated() const { return calibrated_; }

double FailureScorer::threshold(std::size_t t) const {
  if (!calibrated()) return std::numeric_limits<double>::quiet_NaN();
  if (threshold_config().rule == ThresholdRule::kModulationBand) return band_.threshold(t);
  return tau_;
}

AlarmResult FailureScorer::alarm(const RolloutFeatures& r, std::size_t first) const {
  if (!calibrated()) throw std::logic_error(method() + ": alarm() before calibrate()");
  const auto s = step_scores(r);
  AlarmResult a;
  a.n_windows = s.size();
  for (std::size_t t = first; t < s.size(); ++t) {
    if (s[t] > threshold(t)) {
      a.alarm = true;
      a.t_alarm = t;
      a.w_star = t + 1;
      a.detection_time = static_cast<double>(t + 1) / static_cast<double>(s.size());
      break;
    }
  }
  return a;
}

namespace {

std::vector<double> vec(const nlohmann::json& j) { return j.get<std::vector<double>>(); }

nlohmann::json calibration_state(const FailureScorer& s, const ThresholdConfig& tc, const ModulationBand& band,
                                 double tau, bool calibrated) {
  nlohmann::json c = {{"calibrated", calibrated}};
  if (!calibrated) return c;
  if (tc.rule == ThresholdRule::kModulationBand) {
    c["mu"] = band.mu();
    c["modulation"] = band.modulation();
    c["h"] = band.h();
  } else {
    c["tau"] = tau;
  }
  return c;
}

}  // namespace

void FailureScorer::save(const std::string& prefix) const {
  if (!fitted()) throw std::logic_error(method() + ": save() before fit()");
  nlohmann::json state = nlohmann::json::object();
  std::map<std::string, io::StTensor> arrays;
  save_state(state, arrays);
  nlohmann::json root = {{"format", "guard.baselines.scorer"},
                         {"version", 1},
                         {"method", method()},
                         {"config", config()},
                         {"state", state},
                         {"calibration", calibration_state(*this, threshold_config(), band_, tau_, calibrated_)},
                         {"n_calibration_failures_ignored", n_calib_failures_}};
  io::write_safetensors(prefix + ".safetensors", arrays, {{"format", "guard.baselines.scorer"}, {"method", method()}});
  const std::string path = prefix + ".json";
  std::ofstream f(path);
  if (!f) throw std::runtime_error(path + ": cannot open for writing");
  f << root.dump(1) << "\n";
  if (!f) throw std::runtime_error(path + ": write failed");
}

std::vector<std::string> scorer_methods() {
  return {"safe_mlp", "safe_lstm", "knn_euclidean", "knn_cosine", "mahalanobis", "pca_kmeans",
          "logpzo", "fiper", "stac", "stac_single", "guard"};
}

std::vector<std::string> reference_methods() { return {"chance", "length"}; }

bool is_learned(const std::string& method) {
  return method == "safe_mlp" || method == "safe_lstm" || method == "logpzo" || method == "fiper";
}


std::unique_ptr<FailureScorer> make_scorer(const std::string& method, const nlohmann::json& config) {
  if (method == "safe_mlp" || method == "safe_lstm") {
    SafeConfig base;
    base.model = method == "safe_mlp" ? SafeModel::kMlp : SafeModel::kLstm;
    auto c = safe_config_from_json(config, base);
    if ((c.model == SafeModel::kMlp) != (method == "safe_mlp"))
      throw std::invalid_argument(method + ": invalid config: \"model\" contradicts the method name");
    return std::make_unique<SafeScorer>(c);
  }
  if (method == "knn_euclidean" || method == "knn_cosine") {
    EmbeddingScorerConfig base;
    base.metric = method == "knn_cosine" ? KnnMetric::kCosine : KnnMetric::kEuclidean;
    auto c = embedding_config_from_json(config, base);
    if ((c.metric == KnnMetric::kCosine) != (method == "knn_cosine"))
      throw std::invalid_argument(method + ": invalid config: \"metric\" contradicts the method name");
    return std::make_unique<EmbeddingScorer>(EmbeddingMethod::kKnn, c);
  }
  if (method == "mahalanobis")
    return std::make_unique<EmbeddingScorer>(EmbeddingMethod::kMahalanobis, embedding_config_from_json(config, {}));
  if (method == "pca_kmeans")
    return std::make_unique<EmbeddingScorer>(EmbeddingMethod::kPcaKMeans, embedding_config_from_json(config, {}));
  if (method == "logpzo") return std::make_unique<LogpZOScorer>(logpzo_config_from_json(config, {}));
  if (method == "fiper") return std::make_unique<FiperScorer>(fiper_config_from_json(config, {}));
  if (method == "stac" || method == "stac_single") {
    StacConfig base;
    base.variant = method == "stac" ? StacVariant::kMmd : StacVariant::kSingle;
    return std::make_unique<StacScorer>(stac_config_from_json(config, base));
  }
  if (method == "guard") return std::make_unique<GuardScorer>(guard_config_from_json(config, {}));
  if (method == "length" || method == "chance") {
    ReferenceConfig base;
    base.kind = method == "length" ? ReferenceKind::kLength : ReferenceKind::kChance;
    return std::make_unique<ReferenceScorer>(reference_config_from_json(config, base));
  }
  std::string known;
  for (const auto& m : scorer_methods()) known += (known.empty() ? "" : " | ") + m;
  for (const auto& m : reference_methods()) known += " | " + m;
  throw std::invalid_argument("unknown failure scorer \"" + method + "\" (expected " + known + ")");
}

std::unique_ptr<FailureScorer> load_scorer(const std::string& prefix) {
  const std::string path = prefix + ".json";
  std::ifstream f(path);
  if (!f) throw std::runtime_error(path + ": cannot open (expected a file written by FailureScorer::save)");
  nlohmann::json root;
  try {
    f >> root;
  } catch (const std::exception& e) {
    throw std::runtime_error(path + ": not valid JSON (" + e.what() + ")");
  }
  auto field = [&](const char* key) -> const nlohmann::json& {
    if (!root.is_object() || !root.contains(key)) throw std::runtime_error(path + ": missing field \"" + key + "\"");
    return root.at(key);
  };
  if (field("format") != "guard.baselines.scorer")
    throw std::runtime_error(path + ": field \"format\": expected \"guard.baselines.scorer\", got " + field("format").dump());
  if (field("version") != 1) throw std::runtime_error(path + ": field \"version\": expected 1, got " + field("version").dump());
  if (!field("method").is_string()) throw std::runtime_error(path + ": field \"method\": expected a string");
  std::unique_ptr<FailureScorer> s;
  try {
    s = make_scorer(field("method").get<std::string>(), field("config"));
  } catch (const std::exception& e) {
    throw std::runtime_error(path + ": field \"config\": " + e.what());
  }
  io::Safetensors arrays;
  if (s->method() != "guard") arrays = io::read_safetensors(prefix + ".safetensors");
  try {
    s->calibrated_ = false;
    s->load_state(field("state"), arrays, path);  // FIPER and GUARD restore their own calibration
    const auto& cal = field("calibration");
    if (cal.value("calibrated", false) && s->method() != "guard" && s->method() != "fiper") {
      if (s->threshold_config().rule == ThresholdRule::kModulationBand)
        s->band_ = ModulationBand::from_parts(vec(cal.at("mu")), vec(cal.at("modulation")), cal.at("h").get<double>());
      else
        s->tau_ = cal.at("tau").get<double>();
      s->calibrated_ = true;
    }
    s->n_calib_failures_ = root.value("n_calibration_failures_ignored", std::size_t{0});
  } catch (const nlohmann::json::exception& e) {
    throw std::runtime_error(path + ": field \"state\"/\"calibration\": " + e.what());
  }
  return s;
}

double episode_score_before(const FailureScorer& scorer, const RolloutFeatures& r, std::size_t n_steps) {
  auto s = scorer.step_scores(r);
  if (s.empty()) throw std::invalid_argument(scorer.method() + ": rollout " + r.id + " has no steps");
  if (n_steps > 0 && n_steps < s.size()) s.resize(n_steps);
  return max_of(s);
}

std::map<int, std::size_t> task_min_steps(const RolloutSet& set, const std::vector<std::size_t>& indices) {
  std::map<int, std::size_t> m;
  for (auto i : indices) {
    const auto& r = set.rollouts.at(i);
    auto it = m.find(r.task_id);
    if (it == m.end()) m.emplace(r.task_id, r.length());
    else it->second = std::min(it->second, r.length());
  }
  return m;
}

ScorerEvaluation evaluate_scorer(const FailureScorer& scorer, const RolloutSet& set,
                                 const std::vector<std::size_t>& indices,
                                 const std::function<std::size_t(const RolloutFeatures&)>& alarm_from) {
  ScorerEvaluation ev;
  std::vector<int> labels;
  for (auto i : indices) {
    const auto& r = set.rollouts.at(i);
    ev.episode_scores.push_back(scorer.episode_score(r));
    labels.push_back(r.failed ? 1 : 0);
    if (scorer.calibrated()) ev.alarms.push_back(scorer.alarm(r, alarm_from ? alarm_from(r) : 0));
  }
  const double nan = std::numeric_limits<double>::quiet_NaN();
  bool has_pos = false, has_neg = false;
  for (int y : labels) (y ? has_pos : has_neg) = true;
  ev.roc_auc = has_pos && has_neg ? roc_auc(ev.episode_scores, labels) : nan;
  ev.tpr = ev.tnr = ev.balanced_accuracy = ev.mean_detection_time = nan;
  if (!ev.alarms.empty()) {
    const auto m = detection_metrics(ev.alarms, labels);
    ev.tpr = m.tpr;
    ev.tnr = m.tnr;
    ev.balanced_accuracy = m.balanced_accuracy;
    ev.mean_detection_time = m.mean_detection_time;
  }
  return ev;
}

}  // namespace guard::baselines
