// GUARD's detector (guard/detect) behind FailureScorer.
#include "guard/baselines/guard_scorer.h"

#include <fstream>
#include <limits>
#include <stdexcept>

#include "guard/detect/scoring.h"
#include "json_util.h"

namespace guard::baselines {

std::vector<std::string> GuardScorerConfig::problems() const {
  std::vector<std::string> p;
  if (stream.empty()) p.push_back("stream must be named");
  ClassifierConfig m = model;
  m.n_features = std::max(m.n_features, 1);
  for (auto& q : m.problems()) p.push_back("model: " + q);
  for (auto& q : conformal.problems()) p.push_back("conformal: " + q);
  if (!(alpha > 0.0 && alpha < 1.0)) p.push_back("alpha must be in (0, 1)");
  return p;
}

nlohmann::json to_json(const GuardScorerConfig& c) {
  return {{"stream", c.stream},
          {"type", to_string(c.model.type)},
          {"hidden", c.model.hidden},
          {"layers", c.model.layers},
          {"dropout", c.model.dropout},
          {"heads", c.model.heads},
          {"ff_dim", c.model.ff_dim},
          {"positional", to_string(c.model.positional)},
          {"max_len", c.model.max_len},
          {"lr", c.train.lr},
          {"weight_decay", c.train.weight_decay},
          {"batch_size", c.train.batch_size},
          {"grad_clip", c.train.grad_clip},
          {"max_epochs", c.train.max_epochs},
          {"max_steps", c.train.max_steps},
          {"patience", c.train.patience},
          {"val_fraction", c.train.val_fraction},
          {"window", c.train.window.length},
          {"per_episode", c.train.window.per_episode},
          {"short_episodes", to_string(c.train.window.short_episodes)},
          {"no_lse", to_string(c.train.targets.no_lse)},
          {"seed", c.train.seed},
          {"alpha", c.alpha},
          {"grid_points", c.conformal.grid_points},
          {"conformal_eps", c.conformal.eps},
          {"horizon", c.horizon},
          {"calibration_index", c.layout.calibration_index},
          {"lse_index", c.layout.lse_index}};
}

GuardScorerConfig guard_config_from_json(const nlohmann::json& j, GuardScorerConfig c) {
  detail::JsonReader rd(j, "guard");
  std::string type = to_string(c.model.type);
  std::string positional = to_string(c.model.positional);
  std::string short_episodes = to_string(c.train.window.short_episodes);
  std::string no_lse = to_string(c.train.targets.no_lse);
  rd.get("stream", c.stream);
  rd.get("type", type);
  rd.get("hidden", c.model.hidden);
  rd.get("layers", c.model.layers);
  rd.get("dropout", c.model.dropout);
  rd.get("heads", c.model.heads);
  rd.get("ff_dim", c.model.ff_dim);
  rd.get("positional", positional);
  rd.get("max_len", c.model.max_len);
  rd.get("lr", c.train.lr);
  rd.get("weight_decay", c.train.weight_decay);
  rd.get("batch_size", c.train.batch_size);
  rd.get("grad_clip", c.train.grad_clip);
  rd.get("max_epochs", c.train.max_epochs);
  rd.get("max_steps", c.train.max_steps);
  rd.get("patience", c.train.patience);
  rd.get("val_fraction", c.train.val_fraction);
  rd.get("window", c.train.window.length);
  rd.get("per_episode", c.train.window.per_episode);
  rd.get("short_episodes", short_episodes);
  rd.get("no_lse", no_lse);
  rd.get("seed", c.train.seed);
  rd.get("alpha", c.alpha);
  rd.get("grid_points", c.conformal.grid_points);
  rd.get("conformal_eps", c.conformal.eps);
  rd.get("horizon", c.horizon);
  rd.get("calibration_index", c.layout.calibration_index);
  rd.get("lse_index", c.layout.lse_index);
  c.train.targets.lse_index = c.layout.lse_index;
  std::vector<std::string> extra;
  auto parse = [&extra](auto&& fn) {
    try {
      fn();
    } catch (const std::exception& e) {
      extra.push_back(e.what());
    }
  };
  parse([&] { c.model.type = parse_classifier_type(type); });
  parse([&] { c.model.positional = parse_positional_encoding(positional); });
  parse([&] { c.train.window.short_episodes = parse_short_episode_rule(short_episodes); });
  parse([&] { c.train.targets.no_lse = parse_no_lse_rule(no_lse); });
  for (auto& p : c.problems()) extra.push_back(p);
  rd.finish(extra);
  return c;
}

GuardScorer::GuardScorer(const GuardScorerConfig& cfg) : cfg_(cfg) {
  detail::throw_problems("guard", cfg_.problems());
  thr_.rule = ThresholdRule::kMethod;
}

GuardScorer::GuardScorer(const Detector& detector, const GuardScorerConfig& cfg)
    : cfg_(cfg), det_(std::make_shared<Detector>(detector)) {
  thr_.rule = ThresholdRule::kMethod;
  cfg_.alpha = detector.alpha();
  cfg_.layout = detector.layout();
  cfg_.train.window = detector.window();
}

std::int64_t GuardScorer::optimizer_steps() const {
  return trained_ ? static_cast<std::int64_t>(trained_->history.optimizer_steps) : 0;
}

void GuardScorer::fit(const RolloutSet& set, const std::vector<std::size_t>& train) {
  require_streams(set, train, {cfg_.stream}, "guard");
  det_.reset();
  ClassifierConfig m = cfg_.model;
  m.n_features = n_features(set.rollouts[train.front()], cfg_.stream);  // require_streams: one (T, F) shape
  cfg_.model.n_features = m.n_features;
  trained_ = std::make_shared<TrainedClassifier>(train_classifier(set, train, cfg_.stream, m, cfg_.train));
}

void GuardScorer::calibrate(const RolloutSet& set, const std::vector<std::size_t>& calib) {
  if (!trained_) throw std::logic_error("guard: calibrate() before fit()");
  std::vector<ScoreCurve> curves;
  std::size_t n_fail = 0, horizon = 0;
  for (auto i : calib) {
    const auto& r = set.rollouts.at(i);
    if (r.failed) {
      ++n_fail;
      continue;
    }
    ScoreCurve c;
    c.q = dense_scores(trained_->model, trained_->normalizer, cfg_.train.window.length, r, cfg_.stream).q;
    c.t0 = post_calibration_start(r, cfg_.stream, cfg_.layout);
    horizon = std::max(horizon, feature_matrix(r, cfg_.stream).length());
    curves.push_back(std::move(c));
  }
  auto band = FunctionalConformalBand::fit(curves, cfg_.conformal);
  det_ = std::make_shared<Detector>(trained_->model, trained_->normalizer, cfg_.train.window, cfg_.layout, band,
                                    cfg_.alpha, cfg_.horizon > 0 ? cfg_.horizon : horizon);
  n_calib_failures_ = n_fail;
}

std::vector<double> GuardScorer::step_scores(const RolloutFeatures& r) const {
  feature_matrix(r, cfg_.stream);  // names the rollout when the stream is absent or not (T, F)
  if (det_) return det_->dense_scores(r, cfg_.stream).q;
  if (!trained_) throw std::logic_error("guard: step_scores() before fit()");
  return dense_scores(trained_->model, trained_->normalizer, cfg_.train.window.length, r, cfg_.stream).q;
}

double GuardScorer::episode_score(const RolloutFeatures& r) const {
  feature_matrix(r, cfg_.stream);
  if (det_) return det_->episode_score(r, cfg_.stream);
  if (!trained_) throw std::logic_error("guard: episode_score() before fit()");
  return guard::episode_score(trained_->model, trained_->normalizer, cfg_.train.window, r, cfg_.stream);
}

double GuardScorer::threshold(std::size_t t) const {
  if (!det_) return std::numeric_limits<double>::quiet_NaN();
  // the band lives on normalised time: u = t / (horizon - 1) with the detector's horizon
  const std::size_t h = det_->horizon();
  const double u = h > 1 ? static_cast<double>(t) / static_cast<double>(h - 1) : 0.0;
  return det_->band().threshold(u, det_->alpha());
}

AlarmResult GuardScorer::alarm(const RolloutFeatures& r, std::size_t first) const {
  if (!det_) throw std::logic_error("guard: alarm() before calibrate()");
  // Detector::alarm's rule; steps before `first` (when later than GUARD's own t0) cannot alarm,
  // and the band keeps its time axis.
  auto curve = det_->score_curve(r, cfg_.stream);
  for (std::size_t t = 0; t < first && t < curve.q.size(); ++t) curve.q[t] = -std::numeric_limits<double>::infinity();
  return first_alarm(curve, det_->band(), det_->alpha());
}

void GuardScorer::save(const std::string& prefix) const {
  if (!det_) throw std::logic_error("guard: save() needs a calibrated detector (call calibrate() first)");
  det_->save(prefix + ".detector");
  nlohmann::json root = {{"format", "guard.baselines.scorer"},
                         {"version", 1},
                         {"method", method()},
                         {"config", config()},
                         {"state", {{"detector_suffix", ".detector"}}},
                         {"calibration", {{"calibrated", true}}},
                         {"n_calibration_failures_ignored", n_calib_failures_}};
  const std::string path = prefix + ".json";
  std::ofstream f(path);
  if (!f) throw std::runtime_error(path + ": cannot open for writing");
  f << root.dump(1) << "\n";
  if (!f) throw std::runtime_error(path + ": write failed");
}

void GuardScorer::save_state(nlohmann::json& state, std::map<std::string, io::StTensor>&) const {
  state = {{"detector_suffix", ".detector"}};
}

void GuardScorer::load_state(const nlohmann::json& state, const io::Safetensors&, const std::string& where) {
  const std::string suffix = state.at("detector_suffix").get<std::string>();
  if (where.size() < 5 || where.substr(where.size() - 5) != ".json")
    throw std::runtime_error(where + ": expected a .json scorer file");
  det_ = std::make_shared<Detector>(Detector::load(where.substr(0, where.size() - 5) + suffix));
  cfg_.model.n_features = det_->n_features();
}

}  // namespace guard::baselines
