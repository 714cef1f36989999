// Functional conformal band.
#include "guard/detect/conformal.h"

#include <algorithm>
#include <cmath>
#include <stdexcept>

namespace guard {

std::vector<std::string> ConformalConfig::problems() const {
  std::vector<std::string> out;
  if (grid_points < 2) out.push_back("conformal: grid_points J must be >= 2, got " + std::to_string(grid_points));
  if (!(eps > 0.0) || !std::isfinite(eps))
    out.push_back("conformal: eps must be finite and > 0 (it keeps sigma = 0 grid points finite), got " +
                  std::to_string(eps));
  return out;
}

double normalized_time(std::size_t t, std::size_t t0, std::size_t T_last) {
  if (T_last <= t0) return 0.0;
  return (static_cast<double>(t) - static_cast<double>(t0)) / static_cast<double>(T_last - t0);
}

std::vector<double> resample_post_calibration(const ScoreCurve& curve, int grid_points) {
  const std::size_t T = curve.q.size();
  if (curve.t0 >= T)
    throw std::invalid_argument("resample: curve of " + std::to_string(T) + " steps has no post-calibration step (t0=" +
                                std::to_string(curve.t0) + ")");
  if (grid_points < 2) throw std::invalid_argument("resample: grid_points must be >= 2");
  const std::size_t t0 = curve.t0, last = T - 1;
  std::vector<double> out(static_cast<std::size_t>(grid_points));
  if (last == t0) {
    std::fill(out.begin(), out.end(), curve.q[t0]);
    return out;
  }
  const double span = static_cast<double>(last - t0);
  for (int j = 0; j < grid_points; ++j) {
    const double pos = static_cast<double>(t0) + span * static_cast<double>(j) / static_cast<double>(grid_points - 1);
    std::size_t lo = static_cast<std::size_t>(std::floor(pos));
    if (lo >= last) lo = last - 1;
    const double frac = std::min(1.0, std::max(0.0, pos - static_cast<double>(lo)));
    out[static_cast<std::size_t>(j)] = curve.q[lo] + frac * (curve.q[lo + 1] - curve.q[lo]);
  }
  return out;
}

FunctionalConformalBand FunctionalConformalBand::fit(const std::vector<ScoreCurve>& successes,
                                                     const ConformalConfig& cfg) {
  const auto p = cfg.problems();
  if (!p.empty()) throw std::invalid_argument(p.front());
  const std::size_t J = static_cast<std::size_t>(cfg.grid_points);
  std::vector<std::vector<double>> curves;
  std::size_t skipped = 0;
  for (std::size_t i = 0; i < successes.size(); ++i) {
    const auto& c = successes[i];
    for (double v : c.q)
      if (!std::isfinite(v))
        throw std::invalid_argument("conformal fit: calibration curve " + std::to_string(i) +
                                    " has a non-finite score");
    if (c.t0 >= c.q.size()) {
      ++skipped;
      continue;
    }
    curves.push_back(resample_post_calibration(c, cfg.grid_points));
  }
  const std::size_t n = curves.size();
  if (n < 2)
    throw std::invalid_argument("conformal fit: need at least 2 successful calibration rollouts with a "
                                "post-calibration step, got " +
                                std::to_string(n) + " (of " + std::to_string(successes.size()) + ", " +
                                std::to_string(skipped) + " without post-calibration steps)");
  FunctionalConformalBand b;
  b.cfg_ = cfg;
  b.n_skipped_ = skipped;
  b.mu_.assign(J, 0.0);
  b.sigma_.assign(J, 0.0);
  for (const auto& c : curves)
    for (std::size_t j = 0; j < J; ++j) b.mu_[j] += c[j];
  for (std::size_t j = 0; j < J; ++j) b.mu_[j] /= static_cast<double>(n);
  for (const auto& c : curves)
    for (std::size_t j = 0; j < J; ++j) {
      const double d = c[j] - b.mu_[j];
      b.sigma_[j] += d * d;
    }
  for (std::size_t j = 0; j < J; ++j) b.sigma_[j] = std::sqrt(b.sigma_[j] / static_cast<double>(n - 1));
  b.scores_.reserve(n);
  for (const auto& c : curves) {
    double a = -INFINITY;
    for (std::size_t j = 0; j < J; ++j) a = std::max(a, (c[j] - b.mu_[j]) / (b.sigma_[j] + cfg.eps));
    b.scores_.push_back(a);
  }
  std::sort(b.scores_.begin(), b.scores_.end());
  return b;
}

FunctionalConformalBand FunctionalConformalBand::from_parts(const ConformalConfig& cfg, std::vector<double> mu,
                                                            std::vector<double> sigma, std::vector<double> scores,
                                                            std::size_t n_skipped) {
  const auto p = cfg.problems();
  if (!p.empty()) throw std::invalid_argument(p.front());
  const std::size_t J = static_cast<std::size_t>(cfg.grid_points);
  if (mu.size() != J || sigma.size() != J)
    throw std::invalid_argument("conformal band: mu/sigma must have J=" + std::to_string(J) + " entries, got " +
                                std::to_string(mu.size()) + "/" + std::to_string(sigma.size()));
  if (scores.size() < 2) throw std::invalid_argument("conformal band: need at least 2 scores");
  for (double s : sigma)
    if (!(s >= 0.0) || !std::isfinite(s)) throw std::invalid_argument("conformal band: sigma must be finite and >= 0");
  for (double m : mu)
    if (!std::isfinite(m)) throw std::invalid_argument("conformal band: mu must be finite");
  FunctionalConformalBand b;
  b.cfg_ = cfg;
  b.mu_ = std::move(mu);
  b.sigma_ = std::move(sigma);
  b.scores_ = std::move(scores);
  std::sort(b.scores_.begin(), b.scores_.end());
  b.n_skipped_ = n_skipped;
  return b;
}

std::size_t FunctionalConformalBand::n_zero_sigma() const {
  return static_cast<std::size_t>(std::count(sigma_.begin(), sigma_.end(), 0.0));
}

double FunctionalConformalBand::nonconformity(const ScoreCurve& curve) const {
  if (!fitted()) throw std::logic_error("conformal band: not fitted");
  const auto c = resample_post_calibration(curve, cfg_.grid_points);
  double a = -INFINITY;
  for (std::size_t j = 0; j < c.size(); ++j) a = std::max(a, (c[j] - mu_[j]) / (sigma_[j] + cfg_.eps));
  return a;
}

std::size_t FunctionalConformalBand::k_alpha(double alpha) const {
  if (!(alpha > 0.0 && alpha < 1.0)) throw std::invalid_argument("conformal: alpha must be in (0,1), got " + std::to_string(alpha));
  if (!fitted()) throw std::logic_error("conformal band: not fitted");
  const double n = static_cast<double>(scores_.size());
  const double k = std::ceil((n + 1.0) * (1.0 - alpha) - 1e-9);
  return static_cast<std::size_t>(std::max(1.0, std::min(n, k)));
}

double FunctionalConformalBand::lambda(double alpha) const { return scores_[k_alpha(alpha) - 1]; }

std::vector<double> FunctionalConformalBand::band(double alpha) const {
  const double lam = lambda(alpha);
  std::vector<double> out(mu_.size());
  for (std::size_t j = 0; j < mu_.size(); ++j) out[j] = mu_[j] + lam * (sigma_[j] + cfg_.eps);
  return out;
}

double FunctionalConformalBand::threshold_with_lambda(double u, double lam) const {
  if (!fitted()) throw std::logic_error("conformal band: not fitted");
  const std::size_t J = mu_.size();
  u = std::min(1.0, std::max(0.0, u));
  const double pos = u * static_cast<double>(J - 1);
  std::size_t lo = static_cast<std::size_t>(std::floor(pos));
  if (lo >= J - 1) lo = J - 2;
  const double frac = std::min(1.0, std::max(0.0, pos - static_cast<double>(lo)));
  const double b0 = mu_[lo] + lam * (sigma_[lo] + cfg_.eps);
  const double b1 = mu_[lo + 1] + lam * (sigma_[lo + 1] + cfg_.eps);
  return b0 + frac * (b1 - b0);
}

double FunctionalConformalBand::threshold(double u, double alpha) const {
  return threshold_with_lambda(u, lambda(alpha));
}

}  // namespace guard
