// Temporal aggregation, quantiles and FAIL-Detect's functional conformal band.
#include "guard/baselines/thresholds.h"

#include <algorithm>
#include <cmath>
#include <limits>
#include <numeric>
#include <random>
#include <stdexcept>

namespace guard::baselines {

Aggregation parse_aggregation(const std::string& name) {
  if (name == "raw") return Aggregation::kRaw;
  if (name == "cumsum") return Aggregation::kCumsum;
  if (name == "running_mean") return Aggregation::kRunningMean;
  throw std::invalid_argument("aggregation: expected raw | cumsum | running_mean, got \"" + name + "\"");
}

std::string to_string(Aggregation a) {
  switch (a) {
    case Aggregation::kRaw: return "raw";
    case Aggregation::kCumsum: return "cumsum";
    case Aggregation::kRunningMean: return "running_mean";
  }
  return "raw";
}

std::vector<double> aggregate(const std::vector<double>& r, Aggregation a) {
  if (a == Aggregation::kRaw) return r;
  std::vector<double> s(r.size());
  double acc = 0.0;
  for (std::size_t t = 0; t < r.size(); ++t) {
    acc += r[t];
    s[t] = a == Aggregation::kCumsum ? acc : acc / static_cast<double>(t + 1);
  }
  return s;
}

std::vector<double> windowed_sum(const std::vector<double>& r, int w) {
  if (w < 1) throw std::invalid_argument("windowed_sum: window must be >= 1, got " + std::to_string(w));
  std::vector<double> s(r.size());
  for (std::size_t t = 0; t < r.size(); ++t) {
    const std::size_t a = t + 1 >= static_cast<std::size_t>(w) ? t + 1 - static_cast<std::size_t>(w) : 0;
    double acc = 0.0;  // summed directly (no running difference) so s_t is exact
    for (std::size_t u = a; u <= t; ++u) acc += r[u];
    s[t] = acc;
  }
  return s;
}

double max_of(const std::vector<double>& v) {
  double m = -std::numeric_limits<double>::infinity();
  for (double x : v) m = std::max(m, x);
  return m;
}

double quantile(std::vector<double> v, double q) {
  if (v.empty()) throw std::invalid_argument("quantile: empty sample");
  if (!(q >= 0.0 && q <= 1.0)) throw std::invalid_argument("quantile: q must be in [0, 1]");
  std::sort(v.begin(), v.end());
  const double pos = q * static_cast<double>(v.size() - 1);
  const std::size_t lo = static_cast<std::size_t>(std::floor(pos));
  const std::size_t hi = std::min(lo + 1, v.size() - 1);
  return v[lo] + (pos - static_cast<double>(lo)) * (v[hi] - v[lo]);
}

std::size_t conformal_rank(std::size_t n, double alpha) {
  const double x = static_cast<double>(n + 1) * (1.0 - alpha);
  long k = static_cast<long>(std::ceil(x - 1e-9));
  k = std::max(1L, std::min(k, static_cast<long>(n)));
  return static_cast<std::size_t>(k);
}

std::vector<std::string> ModulationBandConfig::problems() const {
  std::vector<std::string> p;
  if (!(alpha > 0.0 && alpha < 1.0)) p.push_back("alpha must be in (0, 1), got " + std::to_string(alpha));
  if (!(mean_fraction > 0.0 && mean_fraction < 1.0))
    p.push_back("mean_fraction must be in (0, 1), got " + std::to_string(mean_fraction));
  return p;
}

ModulationBand ModulationBand::fit(const std::vector<std::vector<double>>& curves, const ModulationBandConfig& cfg) {
  const auto p = cfg.problems();
  if (!p.empty()) throw std::invalid_argument("modulation band: " + p.front());
  if (curves.size() < 2)
    throw std::invalid_argument("modulation band: needs >= 2 successful calibration curves, got " +
                                std::to_string(curves.size()));
  std::size_t T = 0;
  for (const auto& c : curves) {
    if (c.empty()) throw std::invalid_argument("modulation band: empty calibration curve");
    for (double x : c)
      if (!std::isfinite(x)) throw std::invalid_argument("modulation band: non-finite calibration score");
    T = std::max(T, c.size());
  }
  // pad each curve with its last value to T
  auto padded = [&](const std::vector<double>& c, std::size_t t) { return t < c.size() ? c[t] : c.back(); };
  // seeded split: mean_fraction for mu/modulation (at least 1), the rest for h (at least 1)
  std::vector<std::size_t> order(curves.size());
  std::iota(order.begin(), order.end(), 0);
  std::mt19937_64 gen(cfg.seed);
  std::shuffle(order.begin(), order.end(), gen);
  std::size_t n1 = static_cast<std::size_t>(std::lround(cfg.mean_fraction * static_cast<double>(curves.size())));
  n1 = std::max<std::size_t>(1, std::min(n1, curves.size() - 1));
  const std::vector<std::size_t> A(order.begin(), order.begin() + static_cast<std::ptrdiff_t>(n1));
  const std::vector<std::size_t> B(order.begin() + static_cast<std::ptrdiff_t>(n1), order.end());

  ModulationBand band;
  band.mu_.assign(T, 0.0);
  for (auto i : A)
    for (std::size_t t = 0; t < T; ++t) band.mu_[t] += padded(curves[i], t);
  for (auto& m : band.mu_) m /= static_cast<double>(A.size());
  // residual curves of the mean split; keep those whose max residual is within the conformal rank
  std::vector<double> max_res(A.size());
  for (std::size_t a = 0; a < A.size(); ++a) {
    double m = 0.0;
    for (std::size_t t = 0; t < T; ++t) m = std::max(m, std::abs(padded(curves[A[a]], t) - band.mu_[t]));
    max_res[a] = m;
  }
  std::vector<double> sorted = max_res;
  std::sort(sorted.begin(), sorted.end());
  const double cut = sorted[conformal_rank(sorted.size(), cfg.alpha) - 1];
  band.mod_.assign(T, 0.0);
  for (std::size_t a = 0; a < A.size(); ++a) {
    if (max_res[a] > cut) continue;
    for (std::size_t t = 0; t < T; ++t)
      band.mod_[t] = std::max(band.mod_[t], std::abs(padded(curves[A[a]], t) - band.mu_[t]));
  }
  for (auto& m : band.mod_) m += 1e-8;
  // nonconformity of the band split
  std::vector<double> scores;
  for (auto b : B) {
    double s = -std::numeric_limits<double>::infinity();
    for (std::size_t t = 0; t < T; ++t) s = std::max(s, (padded(curves[b], t) - band.mu_[t]) / band.mod_[t]);
    scores.push_back(s);
  }
  std::sort(scores.begin(), scores.end());
  band.h_ = scores[conformal_rank(scores.size(), cfg.alpha) - 1];
  return band;
}

ModulationBand ModulationBand::from_parts(std::vector<double> mu, std::vector<double> modulation, double h) {
  if (mu.empty() || mu.size() != modulation.size() || !std::isfinite(h))
    throw std::invalid_argument("modulation band: mu (" + std::to_string(mu.size()) + ") and modulation (" +
                                std::to_string(modulation.size()) + ") must be non-empty, equal-sized, h finite");
  ModulationBand b;
  b.mu_ = std::move(mu);
  b.mod_ = std::move(modulation);
  b.h_ = h;
  return b;
}

double ModulationBand::threshold(std::size_t t) const {
  if (mu_.empty()) return std::numeric_limits<double>::quiet_NaN();
  const std::size_t i = std::min(t, mu_.size() - 1);
  return mu_[i] + h_ * mod_[i];
}

double max_quantile(const std::vector<std::vector<double>>& curves, double q) {
  std::vector<double> m;
  for (const auto& c : curves)
    if (!c.empty()) m.push_back(max_of(c));
  if (m.empty()) throw std::invalid_argument("max_quantile: no non-empty calibration curve");
  return quantile(m, q);
}

}  // namespace guard::baselines
