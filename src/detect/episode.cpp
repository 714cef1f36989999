// Episodes and episode sets: validation, calibration start, subsets and splits.
#include "guard/detect/episode.h"

#include <algorithm>
#include <cmath>
#include <random>
#include <set>
#include <sstream>
#include <stdexcept>

namespace guard {

std::vector<std::string> FeatureLayout::problems(int n_features) const {
  std::vector<std::string> out;
  if (calibration_index < -1 || calibration_index >= n_features)
    out.push_back("feature layout: calibration_index " + std::to_string(calibration_index) +
                  " outside [-1, " + std::to_string(n_features - 1) + "]");
  if (lse_index < -1 || lse_index >= n_features)
    out.push_back("feature layout: lse_index " + std::to_string(lse_index) + " outside [-1, " +
                  std::to_string(n_features - 1) + "]");
  return out;
}

std::vector<std::string> Episode::problems() const {
  std::vector<std::string> out;
  const std::string where = "episode '" + id + "'";
  if (n_features <= 0) {
    out.push_back(where + ", field n_features: expected > 0, got " + std::to_string(n_features));
    return out;
  }
  if (x.size() % static_cast<std::size_t>(n_features) != 0)
    out.push_back(where + ", field x: size " + std::to_string(x.size()) + " is not a multiple of F=" +
                  std::to_string(n_features));
  const std::size_t T = length();
  if (T == 0) out.push_back(where + ", field x: expected at least one step, got 0");
  if (calib.size() != T)
    out.push_back(where + ", field calib: expected " + std::to_string(T) + " flags, got " +
                  std::to_string(calib.size()));
  for (std::size_t t = 0; t < calib.size(); ++t)
    if (calib[t] > 1) {
      out.push_back(where + ", field calib: expected 0/1, got " + std::to_string(calib[t]) + " at t=" +
                    std::to_string(t));
      break;
    }
  for (std::size_t i = 0; i < x.size(); ++i)
    if (!std::isfinite(x[i])) {
      std::ostringstream s;
      s << where << ", field x: non-finite value " << x[i] << " at t=" << i / static_cast<std::size_t>(n_features)
        << ", feature " << i % static_cast<std::size_t>(n_features);
      out.push_back(s.str());
      break;
    }
  return out;
}

std::size_t post_calibration_start(const Episode& ep) { return post_calibration_start(ep.calib); }

std::size_t post_calibration_start(const std::vector<uint8_t>& calib) {
  for (std::size_t t = calib.size(); t-- > 0;)
    if (calib[t]) return t + 1;
  return 0;
}

void calibration_from_feature(Episode& ep, int index) {
  if (index < 0 || index >= ep.n_features)
    throw std::invalid_argument("episode '" + ep.id + "': calibration feature index " + std::to_string(index) +
                                " outside [0, " + std::to_string(ep.n_features - 1) + "]");
  const std::size_t T = ep.length();
  ep.calib.assign(T, 0);
  for (std::size_t t = 0; t < T; ++t) ep.calib[t] = ep.at(t, index) > 0.5f ? 1 : 0;
}

std::vector<std::string> EpisodeSet::problems() const {
  std::vector<std::string> out;
  const int F = n_features();
  if (!feature_names.empty() && static_cast<int>(feature_names.size()) != F)
    out.push_back("feature_names: expected " + std::to_string(F) + " names, got " +
                  std::to_string(feature_names.size()));
  std::set<std::string> ids;
  for (const auto& ep : episodes) {
    if (ep.n_features != F)
      out.push_back("episode '" + ep.id + "', field x: expected F=" + std::to_string(F) + " features, got " +
                    std::to_string(ep.n_features));
    if (ep.id.empty()) out.push_back("episode with empty id");
    if (!ids.insert(ep.id).second) out.push_back("episode '" + ep.id + "': duplicate id");
    for (auto& p : ep.problems()) out.push_back(std::move(p));
  }
  return out;
}

void EpisodeSet::validate(const std::string& what) const {
  const auto p = problems();
  if (p.empty()) return;
  std::string msg = what + ": " + std::to_string(p.size()) + " problem(s): " + p.front();
  for (std::size_t i = 1; i < p.size() && i < 8; ++i) msg += "; " + p[i];
  if (p.size() > 8) msg += "; ...";
  throw std::invalid_argument(msg);
}

EpisodeSet EpisodeSet::subset(const std::vector<std::size_t>& indices) const {
  EpisodeSet out;
  out.feature_names = feature_names;
  out.episodes.reserve(indices.size());
  for (std::size_t i : indices) {
    if (i >= episodes.size())
      throw std::out_of_range("episode set subset: index " + std::to_string(i) + " >= size " +
                              std::to_string(episodes.size()));
    out.episodes.push_back(episodes[i]);
  }
  return out;
}

std::vector<std::size_t> EpisodeSet::indices_of_tasks(const std::vector<int>& tasks) const {
  std::vector<std::size_t> out;
  for (std::size_t i = 0; i < episodes.size(); ++i)
    if (std::find(tasks.begin(), tasks.end(), episodes[i].task_id) != tasks.end()) out.push_back(i);
  return out;
}

std::vector<int> EpisodeSet::labels() const {
  std::vector<int> out;
  out.reserve(episodes.size());
  for (const auto& ep : episodes) out.push_back(ep.failed ? 1 : 0);
  return out;
}

std::pair<std::vector<std::size_t>, std::vector<std::size_t>> stratified_split(
    const EpisodeSet& set, const std::vector<std::size_t>& indices, double second_fraction, uint64_t seed) {
  if (!(second_fraction >= 0.0 && second_fraction < 1.0))
    throw std::invalid_argument("stratified_split: second_fraction must be in [0, 1), got " +
                                std::to_string(second_fraction));
  std::mt19937_64 rng(seed);
  std::vector<std::size_t> first, second;
  for (int label = 0; label <= 1; ++label) {
    std::vector<std::size_t> group;
    for (std::size_t i : indices) {
      if (i >= set.size()) throw std::out_of_range("stratified_split: index out of range");
      if (static_cast<int>(set.episodes[i].failed) == label) group.push_back(i);
    }
    std::shuffle(group.begin(), group.end(), rng);
    std::size_t n2 = static_cast<std::size_t>(std::llround(second_fraction * static_cast<double>(group.size())));
    if (second_fraction > 0.0 && n2 == 0 && group.size() >= 2) n2 = 1;
    if (n2 >= group.size() && group.size() >= 2) n2 = group.size() - 1;
    second.insert(second.end(), group.begin(), group.begin() + static_cast<std::ptrdiff_t>(n2));
    first.insert(first.end(), group.begin() + static_cast<std::ptrdiff_t>(n2), group.end());
  }
  std::sort(first.begin(), first.end());
  std::sort(second.begin(), second.end());
  return {first, second};
}

}  // namespace guard
