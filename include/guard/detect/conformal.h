// Functional conformal upper band over successful calibration score curves
// (appendix "Functional Conformal Prediction for Online Failure Detection").
#pragma once

#include <cstddef>
#include <string>
#include <vector>

namespace guard {

// Settings of the band.
struct ConformalConfig {
  int grid_points = 101;  // J: points u_j = j/(J-1) of the normalised-time grid (>= 2)
  double eps = 1e-6;      // epsilon in (q~ - mu)/(sigma + eps) and in the band (> 0, so sigma = 0 is safe)

  // Every problem (J >= 2, eps > 0 and finite).
  std::vector<std::string> problems() const;
};

// A dense causal score curve q(0:T-1) of one rollout with its post-calibration start t^0.
struct ScoreCurve {
  std::vector<double> q;  // (T,) q(t) for t = 0..T-1
  std::size_t t0 = 0;     // first post-calibration step (post_calibration_start)
};

// Normalised time u(t) = (t - t0)/(T_last - t0) with T_last = T-1; 0 when T_last == t0.
double normalized_time(std::size_t t, std::size_t t0, std::size_t T_last);

// Linear resampling of q(t0..T-1) onto u_j = j/(J-1), j = 0..J-1 (a constant curve when
// only one post-calibration step exists). Throws when t0 >= T (no post-calibration step).
std::vector<double> resample_post_calibration(const ScoreCurve& curve, int grid_points);

// The fitted band: mu(u_j), sigma(u_j) (n-1 denominator) and the sorted scores A_(1..n).
class FunctionalConformalBand {
 public:
  // An empty band (not fitted).
  FunctionalConformalBand() = default;
  // Fits on n >= 2 successful calibration curves (curves without a post-calibration step are
  // skipped and counted). Throws when fewer than 2 usable curves remain or a value is non-finite.
  static FunctionalConformalBand fit(const std::vector<ScoreCurve>& successes, const ConformalConfig& cfg);
  // Rebuilds a band from stored parts (load); throws on inconsistent sizes.
  static FunctionalConformalBand from_parts(const ConformalConfig& cfg, std::vector<double> mu,
                                            std::vector<double> sigma, std::vector<double> scores,
                                            std::size_t n_skipped = 0);

  // True when fitted.
  bool fitted() const { return !mu_.empty(); }
  // n: calibration curves used.
  std::size_t n() const { return scores_.size(); }
  // Curves skipped at fit (no post-calibration step).
  std::size_t n_skipped() const { return n_skipped_; }
  // Grid points where sigma(u_j) == 0 (the band there is mu + lambda eps).
  std::size_t n_zero_sigma() const;
  // The settings used at fit.
  const ConformalConfig& config() const { return cfg_; }
  // mu(u_j), (J,).
  const std::vector<double>& mu() const { return mu_; }
  // sigma(u_j), (J,).
  const std::vector<double>& sigma() const { return sigma_; }
  // A_(1) <= ... <= A_(n).
  const std::vector<double>& scores() const { return scores_; }

  // One-sided functional nonconformity A = max_j (q~(u_j) - mu(u_j))/(sigma(u_j) + eps).
  double nonconformity(const ScoreCurve& curve) const;
  // k_alpha = min(n, ceil((n+1)(1-alpha))) (1-based; ceil taken with a 1e-9 tolerance). alpha in (0,1).
  std::size_t k_alpha(double alpha) const;
  // lambda_alpha = A_(k_alpha).
  double lambda(double alpha) const;
  // B_alpha(u_j) = mu(u_j) + lambda_alpha (sigma(u_j) + eps), (J,).
  std::vector<double> band(double alpha) const;
  // B_alpha(u) by linear interpolation on the grid, u clamped to [0,1].
  double threshold(double u, double alpha) const;
  // Same as threshold() with lambda given (saves the order statistic in a loop).
  double threshold_with_lambda(double u, double lambda) const;

 private:
  ConformalConfig cfg_;
  std::vector<double> mu_, sigma_, scores_;
  std::size_t n_skipped_ = 0;
};

}  // namespace guard
