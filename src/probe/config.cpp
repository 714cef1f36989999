#include "guard/core/problems.h"
#include "guard/probe/config.h"

#include <cmath>
#include <sstream>
#include <stdexcept>

namespace guard {

const char* selection_mode_name(SelectionMode mode) {
  switch (mode) {
    case SelectionMode::kTop: return "top";
    case SelectionMode::kRandom: return "random";
    case SelectionMode::kLeast: return "least";
  }
  return "unknown";
}

SelectionMode parse_selection_mode(const std::string& name) {
  if (name == "top") return SelectionMode::kTop;
  if (name == "random") return SelectionMode::kRandom;
  if (name == "least") return SelectionMode::kLeast;
  throw std::invalid_argument("selection mode '" + name + "': expected top, random or least");
}

namespace {

template <typename T>
void check(std::vector<std::string>& out, bool ok, const char* field, T value, const char* expected) {
  if (ok) return;
  std::ostringstream os;
  os << "probe config: " << field << " = " << value << ", expected " << expected;
  out.push_back(os.str());
}

}  // namespace

std::vector<std::string> ProbeConfig::problems() const {
  std::vector<std::string> out;
  check(out, rho_vis > 0.0 && rho_vis <= 1.0, "rho_vis", rho_vis, "a fraction in (0, 1]");
  check(out, rho_lang > 0.0 && rho_lang <= 1.0, "rho_lang", rho_lang, "a fraction in (0, 1]");
  check(out, lambda_p > 0.0 && lambda_p <= 1.0, "lambda_p", lambda_p, "a probe scale in (0, 1]");
  check(out, std::isfinite(gamma) && gamma >= 0.0, "gamma", gamma, "a finite exponent >= 0");
  check(out, std::isfinite(mu) && mu > 0.0, "mu", mu, "a finite margin > 0");
  check(out, calib_start >= 0, "calib_start", calib_start, "a chunk step >= 0");
  check(out, calib_end >= calib_start, "calib_end", calib_end, "a chunk step >= calib_start");
  check(out, eps > 0.0 && eps < 1e-2, "eps", eps, "a small positive stabiliser (0 < eps < 1e-2)");
  check(out, n_flow_steps >= 1, "n_flow_steps", n_flow_steps, "at least 1 Euler step");
  check(out, saliency_steps >= 0 && saliency_steps <= n_flow_steps, "saliency_steps", saliency_steps,
        "0 (all steps) or 1..n_flow_steps");
  return out;
}

void ProbeConfig::validate() const { throw_if_problems(problems()); }

std::vector<std::string> ProbeConfig::problems_for_episode(int n_chunks) const {
  std::vector<std::string> out = problems();
  if (calib_end >= n_chunks) {
    std::ostringstream os;
    os << "probe config: calibration window [" << calib_start << ", " << calib_end
       << "] ends past the episode of " << n_chunks << " chunk steps (last step " << n_chunks - 1
       << "); shorten the window or lengthen the episode";
    out.push_back(os.str());
  }
  return out;
}

}  // namespace guard
