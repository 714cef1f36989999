// The fitted Detector: assembly, scoring, alarms, save/load, fitting.
#include "guard/detect/detector.h"

#include <torch/torch.h>

#include <algorithm>
#include <cmath>
#include <fstream>
#include <nlohmann/json.hpp>
#include <stdexcept>

#include "guard/io/safetensors.h"

namespace guard {

Detector::Detector(Classifier model, FeatureNormalizer normalizer, WindowConfig window, FeatureLayout layout,
                   FunctionalConformalBand band, double alpha, std::size_t horizon)
    : model_(std::move(model)),
      norm_(std::move(normalizer)),
      window_(window),
      layout_(layout),
      band_(std::move(band)),
      alpha_(alpha),
      horizon_(horizon) {
  std::vector<std::string> p = norm_.problems();
  for (auto& s : window_.problems()) p.push_back(s);
  if (norm_.n_features() != model_.config().n_features)
    p.push_back("detector: normaliser has " + std::to_string(norm_.n_features()) + " features, classifier " +
                std::to_string(model_.config().n_features));
  for (auto& s : layout_.problems(model_.config().n_features)) p.push_back("detector: " + s);
  if (!band_.fitted()) p.push_back("detector: conformal band not fitted");
  if (!(alpha_ > 0.0 && alpha_ < 1.0)) p.push_back("detector: alpha must be in (0,1), got " + std::to_string(alpha_));
  if (horizon_ < 1) p.push_back("detector: horizon must be >= 1");
  if (model_.config().type == ClassifierType::kTransformer && model_.config().max_len < window_.length)
    p.push_back("detector: Transformer max_len is shorter than the window");
  if (!p.empty()) {
    std::string msg = p.front();
    for (std::size_t i = 1; i < p.size(); ++i) msg += "; " + p[i];
    throw std::invalid_argument(msg);
  }
  model_.set_training(false);
}

DenseScores Detector::dense_scores(const RolloutFeatures& r, const std::string& stream) const {
  return guard::dense_scores(model_, norm_, window_.length, r, stream);
}

ScoreCurve Detector::score_curve(const RolloutFeatures& r, const std::string& stream) const {
  ScoreCurve c;
  c.q = dense_scores(r, stream).q;
  c.t0 = post_calibration_start(r, stream, layout_);
  return c;
}

double Detector::episode_score(const RolloutFeatures& r, const std::string& stream) const {
  return guard::episode_score(model_, norm_, window_, r, stream);
}

AlarmResult Detector::alarm(const RolloutFeatures& r, const std::string& stream, double alpha) const {
  return first_alarm(score_curve(r, stream), band_, alpha > 0.0 ? alpha : alpha_);
}

namespace {

constexpr const char* kFormat = "guard.detector";
constexpr int kVersion = 2;  // 2: classifier layers as single-layer modules (gru0, encoder0, ...)

std::string short_rule(ShortEpisodeRule r) { return to_string(r); }

template <class T>
T get_field(const nlohmann::json& j, const char* key, const std::string& file, const std::string& section) {
  if (!j.contains(key)) throw std::runtime_error(file + ": field " + section + key + ": missing");
  try {
    return j.at(key).get<T>();
  } catch (const nlohmann::json::exception& e) {
    throw std::runtime_error(file + ": field " + section + key + ": wrong type (" + e.what() + ")");
  }
}

}  // namespace

void Detector::save(const std::string& prefix) const {
  const std::string weights = prefix + ".safetensors", config = prefix + ".json";
  std::map<std::string, io::StTensor> tensors;
  for (const auto& [name, t] : model_.named_tensors()) {
    auto c = t.detach().to(torch::kFloat32).contiguous();
    io::StTensor f;
    f.dtype = "F32";
    f.shape.assign(c.sizes().begin(), c.sizes().end());
    f.data.assign(c.data_ptr<float>(), c.data_ptr<float>() + c.numel());
    tensors.emplace(name, std::move(f));
  }
  io::write_safetensors(weights, tensors, {{"format", kFormat}});
  const auto& mc = model_.config();
  nlohmann::json j;
  j["format"] = kFormat;
  j["version"] = kVersion;
  j["weights"] = weights.substr(weights.find_last_of('/') == std::string::npos ? 0 : weights.find_last_of('/') + 1);
  j["classifier"] = {{"type", to_string(mc.type)}, {"n_features", mc.n_features}, {"hidden", mc.hidden},
                     {"layers", mc.layers},         {"dropout", mc.dropout},       {"heads", mc.heads},
                     {"ff_dim", mc.ff_dim},         {"positional", to_string(mc.positional)},
                     {"max_len", mc.max_len}};
  j["window"] = {{"length", window_.length}, {"per_episode", window_.per_episode},
                 {"short_episodes", short_rule(window_.short_episodes)}};
  j["layout"] = {{"calibration_index", layout_.calibration_index}, {"lse_index", layout_.lse_index}};
  j["alpha"] = alpha_;
  j["horizon"] = horizon_;
  j["normalizer"] = {{"mean", norm_.mean}, {"scale", norm_.scale}};
  j["band"] = {{"grid_points", band_.config().grid_points}, {"eps", band_.config().eps}, {"mu", band_.mu()},
               {"sigma", band_.sigma()}, {"scores", band_.scores()}, {"n_skipped", band_.n_skipped()}};
  std::ofstream out(config, std::ios::trunc);
  if (!out) throw std::runtime_error(config + ": cannot open for writing");
  out << j.dump(2) << "\n";
  if (!out) throw std::runtime_error(config + ": write failed");
}

Detector Detector::load(const std::string& prefix) {
  const std::string config = prefix + ".json";
  std::ifstream in(config);
  if (!in) throw std::runtime_error(config + ": cannot open detector config");
  nlohmann::json j;
  try {
    j = nlohmann::json::parse(in);
  } catch (const nlohmann::json::exception& e) {
    throw std::runtime_error(config + ": not valid JSON (" + e.what() + ")");
  }
  if (get_field<std::string>(j, "format", config, "") != kFormat)
    throw std::runtime_error(config + ": field format: expected '" + std::string(kFormat) + "'");
  if (const int v = get_field<int>(j, "version", config, ""); v != kVersion)
    throw std::runtime_error(config + ": field version: expected " + std::to_string(kVersion) + ", got " + std::to_string(v) +
                             (v == 1 ? " (version 1 stored multi-layer libtorch modules; fit the detector again)" : ""));
  for (const char* s : {"classifier", "window", "layout", "normalizer", "band"})
    if (!j.contains(s) || !j[s].is_object()) throw std::runtime_error(config + ": field " + s + ": missing object");
  const auto& jc = j["classifier"];
  ClassifierConfig mc;
  WindowConfig wc;
  FeatureLayout layout;
  try {
    mc.type = parse_classifier_type(get_field<std::string>(jc, "type", config, "classifier."));
    mc.positional = parse_positional_encoding(get_field<std::string>(jc, "positional", config, "classifier."));
    wc.short_episodes =
        parse_short_episode_rule(get_field<std::string>(j["window"], "short_episodes", config, "window."));
  } catch (const std::invalid_argument& e) {
    throw std::runtime_error(config + ": " + e.what());
  }
  mc.n_features = get_field<int>(jc, "n_features", config, "classifier.");
  mc.hidden = get_field<int>(jc, "hidden", config, "classifier.");
  mc.layers = get_field<int>(jc, "layers", config, "classifier.");
  mc.dropout = get_field<double>(jc, "dropout", config, "classifier.");
  mc.heads = get_field<int>(jc, "heads", config, "classifier.");
  mc.ff_dim = get_field<int>(jc, "ff_dim", config, "classifier.");
  mc.max_len = get_field<int>(jc, "max_len", config, "classifier.");
  const auto mp = mc.problems();
  if (!mp.empty()) throw std::runtime_error(config + ": " + mp.front());
  wc.length = get_field<int>(j["window"], "length", config, "window.");
  wc.per_episode = get_field<int>(j["window"], "per_episode", config, "window.");
  layout.calibration_index = get_field<int>(j["layout"], "calibration_index", config, "layout.");
  layout.lse_index = get_field<int>(j["layout"], "lse_index", config, "layout.");
  FeatureNormalizer norm;
  norm.mean = get_field<std::vector<float>>(j["normalizer"], "mean", config, "normalizer.");
  norm.scale = get_field<std::vector<float>>(j["normalizer"], "scale", config, "normalizer.");
  const auto& jb = j["band"];
  ConformalConfig cc;
  cc.grid_points = get_field<int>(jb, "grid_points", config, "band.");
  cc.eps = get_field<double>(jb, "eps", config, "band.");
  FunctionalConformalBand band;
  try {
    band = FunctionalConformalBand::from_parts(cc, get_field<std::vector<double>>(jb, "mu", config, "band."),
                                               get_field<std::vector<double>>(jb, "sigma", config, "band."),
                                               get_field<std::vector<double>>(jb, "scores", config, "band."),
                                               get_field<std::size_t>(jb, "n_skipped", config, "band."));
  } catch (const std::invalid_argument& e) {
    throw std::runtime_error(config + ": field band: " + e.what());
  }
  const double alpha = get_field<double>(j, "alpha", config, "");
  const auto horizon = get_field<std::size_t>(j, "horizon", config, "");

  // weights: the file named in the config, next to it
  const std::string wname = get_field<std::string>(j, "weights", config, "");
  const auto slash = prefix.find_last_of('/');
  const std::string weights = (slash == std::string::npos ? std::string() : prefix.substr(0, slash + 1)) + wname;
  io::Safetensors stored;
  try {
    stored = io::read_safetensors(weights);
  } catch (const io::SafetensorsError& e) {
    throw std::runtime_error(e.what());
  }
  Classifier model(mc, 0);
  std::vector<std::pair<std::string, at::Tensor>> tensors;
  for (const auto& [name, t] : stored.tensors) {
    if (t.dtype != "F32") throw std::runtime_error(weights + ": tensor '" + name + "': expected dtype F32, got " + t.dtype);
    auto v = torch::from_blob(const_cast<float*>(t.data.data()), t.shape, torch::kFloat32).clone();
    tensors.emplace_back(name, v);
  }
  try {
    model.load_tensors(tensors);
  } catch (const std::invalid_argument& e) {
    throw std::runtime_error(weights + ": " + e.what());
  }
  try {
    return Detector(std::move(model), std::move(norm), wc, layout, std::move(band), alpha, horizon);
  } catch (const std::invalid_argument& e) {
    throw std::runtime_error(config + ": " + e.what());
  }
}

Detector fit_detector(const RolloutSet& set, const std::vector<std::size_t>& train_indices,
                      const std::vector<std::size_t>& calib_indices, const std::string& stream,
                      const ClassifierConfig& model_cfg, const TrainConfig& train_cfg,
                      const ConformalConfig& conformal_cfg, double alpha, const FeatureLayout& layout,
                      DetectorFitReport* report) {
  if (train_indices.empty()) throw std::invalid_argument("fit_detector: empty training split");
  const auto lp = layout.problems(n_features(set.rollouts.at(train_indices.front()), stream));
  if (!lp.empty()) throw std::invalid_argument("fit_detector: " + lp.front());
  if (calib_indices.empty()) throw std::invalid_argument("fit_detector: empty calibration split");
  TrainConfig tc = train_cfg;
  tc.targets.lse_index = layout.lse_index;
  TrainedClassifier trained = train_classifier(set, train_indices, stream, model_cfg, tc);
  std::vector<ScoreCurve> curves;
  std::vector<std::size_t> lengths;
  std::size_t failures = 0;
  for (std::size_t i : calib_indices) {
    const RolloutFeatures& r = set.rollouts.at(i);
    if (r.failed) {
      ++failures;
      continue;
    }
    ScoreCurve c;
    c.q = dense_scores(trained.model, trained.normalizer, tc.window.length, r, stream).q;
    c.t0 = post_calibration_start(r, stream, layout);
    curves.push_back(std::move(c));
    lengths.push_back(feature_matrix(r, stream).length());
  }
  if (curves.size() < 2)
    throw std::invalid_argument("fit_detector: need at least 2 successful calibration rollouts, got " +
                                std::to_string(curves.size()) + " (" + std::to_string(failures) + " failures ignored)");
  auto band = FunctionalConformalBand::fit(curves, conformal_cfg);
  std::sort(lengths.begin(), lengths.end());
  const std::size_t horizon = lengths[lengths.size() / 2];  // median successful length
  if (report) {
    report->history = trained.history;
    report->n_calibration_successes = curves.size();
    report->n_calibration_failures_ignored = failures;
  }
  return Detector(std::move(trained.model), std::move(trained.normalizer), tc.window, layout, std::move(band), alpha,
                  horizon);
}

}  // namespace guard
