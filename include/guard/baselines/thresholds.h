// Temporal aggregation of per-step scores and the online thresholds the
// competing methods calibrate on successful rollouts:
//   - ModulationBand: FAIL-Detect's functional conformal band (mean + modulation),
//     used by SAFE for SAFE-MLP/LSTM, the embedding detectors and LogpZO;
//   - max_quantile: a constant threshold, the q-quantile of per-episode maxima
//     (STAC, FIPER).
#pragma once

#include <cstddef>
#include <cstdint>
#include <string>
#include <vector>

namespace guard::baselines {

// How per-step raw scores r_t become the reported s_t.
enum class Aggregation {
  kRaw,          // s_t = r_t
  kCumsum,       // s_t = sum_{tau <= t} r_tau
  kRunningMean,  // s_t = (1/(t+1)) sum_{tau <= t} r_tau
};

// "raw" | "cumsum" | "running_mean" (throws naming the accepted values).
Aggregation parse_aggregation(const std::string& name);
// The name accepted by parse_aggregation.
std::string to_string(Aggregation a);
// Applies `a` causally to r (T,).
std::vector<double> aggregate(const std::vector<double>& r, Aggregation a);
// Trailing-window sums over w >= 1 steps, partial at the start: s_t = sum_{max(0,t-w+1)..t} r.
std::vector<double> windowed_sum(const std::vector<double>& r, int w);
// Maximum of v (-inf when empty).
double max_of(const std::vector<double>& v);
// Linear-interpolation quantile (numpy's default) of v at q in [0,1]; throws on an empty v.
double quantile(std::vector<double> v, double q);
// Conformal rank ceil((n+1)(1-alpha)) clamped to [1, n] (1e-9 tolerance on the ceil).
std::size_t conformal_rank(std::size_t n, double alpha);

// Settings of the FAIL-Detect functional conformal band.
struct ModulationBandConfig {
  double alpha = 0.05;          // miscoverage level in (0,1)
  double mean_fraction = 0.3;   // share of calibration curves for mu and the modulation (rest: the band)
  std::uint64_t seed = 0;       // seeds the split of the calibration curves

  // Every problem (alpha in (0,1), mean_fraction in (0,1)).
  std::vector<std::string> problems() const;
};

// Upper band U(t) = mu(t) + h m(t) over the raw step index t (curves padded with their
// last value to the longest calibration length; the band's last value is used beyond it).
// mu: mean of the mean-split curves; m(t): max residual |x_i(t) - mu(t)| over the mean-split
// curves whose max residual is <= the conformal_rank(n, alpha)-th smallest, + 1e-8;
// h: the conformal_rank-th smallest of max_t (x_j(t) - mu(t))/m(t) over the band split.
class ModulationBand {
 public:
  // An empty band.
  ModulationBand() = default;
  // Fits on >= 2 successful calibration curves (each non-empty, finite). Throws otherwise.
  static ModulationBand fit(const std::vector<std::vector<double>>& curves, const ModulationBandConfig& cfg);
  // Rebuilds a band from stored parts; throws on inconsistent sizes.
  static ModulationBand from_parts(std::vector<double> mu, std::vector<double> modulation, double h);

  // True when fitted.
  bool fitted() const { return !mu_.empty(); }
  // mu(t), (T_max,).
  const std::vector<double>& mu() const { return mu_; }
  // m(t), (T_max,).
  const std::vector<double>& modulation() const { return mod_; }
  // The multiplier h.
  double h() const { return h_; }
  // U(t) (t beyond the calibration length uses the last value).
  double threshold(std::size_t t) const;

 private:
  std::vector<double> mu_, mod_;
  double h_ = 0.0;
};

// The q-quantile (linear interpolation) of max_t s_t over the given curves; throws when empty.
double max_quantile(const std::vector<std::vector<double>>& curves, double q);

}  // namespace guard::baselines
