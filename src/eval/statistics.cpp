#include "guard/eval/statistics.h"

#include <algorithm>
#include <array>
#include <cmath>
#include <limits>
#include <map>
#include <random>
#include <stdexcept>

#include "guard/detect/metrics.h"

namespace guard::eval {

namespace {

const double kNaN = std::numeric_limits<double>::quiet_NaN();

bool both_classes(const std::vector<int>& y) {
  bool p = false, n = false;
  for (int v : y) (v ? p : n) = true;
  return p && n;
}

}  // namespace

double auc_or_nan(const std::vector<double>& s, const std::vector<int>& y, const std::vector<int>& tasks, bool within) {
  if (within) return within_task_auc(s, y, tasks);
  return both_classes(y) ? roc_auc(s, y) : kNaN;
}

double within_task_auc(const std::vector<double>& scores, const std::vector<int>& labels, const std::vector<int>& tasks) {
  if (scores.size() != labels.size() || tasks.size() != labels.size())
    throw std::invalid_argument("within_task_auc: scores, labels and tasks differ in length");
  std::map<int, std::pair<std::vector<double>, std::vector<double>>> by_task;  // task -> (failures, successes)
  for (std::size_t i = 0; i < scores.size(); ++i)
    (labels[i] ? by_task[tasks[i]].first : by_task[tasks[i]].second).push_back(scores[i]);
  double wins = 0, pairs = 0;
  for (auto& [t, fs] : by_task) {
    auto& [f, s] = fs;
    if (f.empty() || s.empty()) continue;
    std::sort(s.begin(), s.end());
    for (double x : f) {
      const auto lo = std::lower_bound(s.begin(), s.end(), x), hi = std::upper_bound(s.begin(), s.end(), x);
      wins += static_cast<double>(lo - s.begin()) + 0.5 * static_cast<double>(hi - lo);
    }
    pairs += static_cast<double>(f.size()) * static_cast<double>(s.size());
  }
  return pairs > 0 ? wins / pairs : kNaN;
}

Interval percentile_interval(double estimate, std::vector<double> draws, double level) {
  Interval out;
  out.estimate = estimate;
  draws.erase(std::remove_if(draws.begin(), draws.end(), [](double v) { return !std::isfinite(v); }), draws.end());
  out.n_resamples = static_cast<int>(draws.size());
  if (draws.empty() || !std::isfinite(estimate)) {
    out.lo = out.hi = kNaN;
    return out;
  }
  std::sort(draws.begin(), draws.end());
  const double a = (1.0 - level) / 2.0;
  auto at = [&](double q) {
    const double pos = q * static_cast<double>(draws.size() - 1);
    const auto i = static_cast<std::size_t>(std::floor(pos));
    const double f = pos - static_cast<double>(i);
    return i + 1 < draws.size() ? draws[i] * (1 - f) + draws[i + 1] * f : draws[i];
  };
  out.lo = at(a);
  out.hi = at(1.0 - a);
  return out;
}

double within_task_balanced_accuracy(const std::vector<bool>& alarms, const std::vector<int>& labels,
                                     const std::vector<int>& tasks) {
  if (alarms.size() != labels.size() || tasks.size() != labels.size())
    throw std::invalid_argument("within_task_balanced_accuracy: alarms, labels and tasks differ in length");
  std::vector<double> indicator(alarms.size());
  for (std::size_t i = 0; i < alarms.size(); ++i) indicator[i] = alarms[i] ? 1.0 : 0.0;
  return within_task_auc(indicator, labels, tasks);
}

Interval paired_auc_difference(const std::vector<ScoredEpisodes>& a, const std::vector<ScoredEpisodes>& b,
                               int n_resamples, std::uint64_t seed, double level, bool within_task) {
  if (a.size() != b.size()) throw std::invalid_argument("paired_auc_difference: the two methods have different split counts");
  for (std::size_t s = 0; s < a.size(); ++s)
    if (a[s].labels != b[s].labels || a[s].scores.size() != b[s].scores.size())
      throw std::invalid_argument("paired_auc_difference: split " + std::to_string(s) + " is not the same episodes for both methods");
  auto mean_diff = [&](const std::vector<std::vector<std::size_t>>& draw) {
    double sum = 0;
    int n = 0;
    for (std::size_t s = 0; s < a.size(); ++s) {
      std::vector<double> sa, sb;
      std::vector<int> y, tk;
      for (auto i : draw[s]) {
        sa.push_back(a[s].scores[i]);
        sb.push_back(b[s].scores[i]);
        y.push_back(a[s].labels[i]);
        tk.push_back(a[s].tasks.empty() ? 0 : a[s].tasks[i]);
      }
      const double da = auc_or_nan(sa, y, tk, within_task), db = auc_or_nan(sb, y, tk, within_task);
      if (!std::isfinite(da) || !std::isfinite(db)) continue;
      sum += da - db;
      ++n;
    }
    return n > 0 ? sum / n : kNaN;
  };
  std::vector<std::vector<std::size_t>> identity(a.size());
  // strata: per split, the indices of each outcome
  std::vector<std::array<std::vector<std::size_t>, 2>> strata(a.size());
  for (std::size_t s = 0; s < a.size(); ++s)
    for (std::size_t i = 0; i < a[s].labels.size(); ++i) {
      identity[s].push_back(i);
      strata[s][a[s].labels[i] ? 1 : 0].push_back(i);
    }
  const double estimate = mean_diff(identity);
  std::mt19937_64 rng(seed);
  std::vector<double> draws;
  draws.reserve(static_cast<std::size_t>(std::max(n_resamples, 0)));
  for (int k = 0; k < n_resamples; ++k) {
    std::vector<std::vector<std::size_t>> draw(a.size());
    for (std::size_t s = 0; s < a.size(); ++s)
      for (const auto& stratum : strata[s])
        for (std::size_t j = 0; j < stratum.size(); ++j) draw[s].push_back(stratum[rng() % stratum.size()]);
    draws.push_back(mean_diff(draw));
  }
  return percentile_interval(estimate, std::move(draws), level);
}

Interval mean_interval(const std::vector<double>& values, int n_resamples, std::uint64_t seed, double level) {
  // the pooled mean of one-value units is their mean: the same bootstrap serves both
  std::vector<std::vector<double>> units;
  for (double x : values)
    if (std::isfinite(x)) units.push_back({x});
  return pooled_mean_interval(units, n_resamples, seed, level);
}

Interval pooled_mean_interval(const std::vector<std::vector<double>>& per_episode, int n_resamples, std::uint64_t seed,
                              double level) {
  auto pooled = [&](const std::vector<std::size_t>& idx) {
    double s = 0, n = 0;
    for (auto i : idx)
      for (double x : per_episode[i]) {
        s += x;
        n += 1;
      }
    return n > 0 ? s / n : kNaN;
  };
  std::vector<std::size_t> all;
  for (std::size_t i = 0; i < per_episode.size(); ++i) all.push_back(i);
  if (all.empty()) return percentile_interval(kNaN, {}, level);
  std::mt19937_64 rng(seed);
  std::vector<double> draws;
  for (int k = 0; k < n_resamples; ++k) {
    std::vector<std::size_t> d(all.size());
    for (auto& i : d) i = all[rng() % all.size()];
    draws.push_back(pooled(d));
  }
  return percentile_interval(pooled(all), std::move(draws), level);
}

}  // namespace guard::eval
