// GUARD probe configuration with the paper's defaults (sections 3.2-3.4).
#pragma once

#include <cstdint>
#include <string>
#include <vector>

namespace guard {

// Which cache positions of a modality are ablated (paper Table 2).
enum class SelectionMode { kTop, kRandom, kLeast };

// Returns "top", "random" or "least".
const char* selection_mode_name(SelectionMode mode);
// Parses "top" | "random" | "least"; throws std::invalid_argument otherwise.
SelectionMode parse_selection_mode(const std::string& name);

struct ProbeConfig {
  double rho_vis = 0.1;          // fraction of visual positions ablated, in (0, 1]
  double rho_lang = 0.1;         // fraction of language positions ablated, in (0, 1]
  SelectionMode selection = SelectionMode::kTop;
  double lambda_p = 0.05;        // probe noise scale and probe time, in (0, 1]
  double gamma = 2.0;            // entropy correction exponent of the threshold
  double mu = 0.8;               // safety margin of the threshold, > 0
  int calib_start = 25;          // first chunk-generation step of the calibration window (inclusive)
  int calib_end = 35;            // last chunk-generation step of the window (inclusive)
  double eps = 1e-8;             // stabiliser of every ratio and log
  int n_flow_steps = 10;         // K Euler steps of action generation
  int saliency_steps = 0;        // steps back-propagated for saliency: 0 = all K (faithful), s = last s
  std::uint64_t seed = 0;        // mixed with the episode seed: probe noise xi, random selection

  // Every problem with the values, one line each; empty when valid.
  std::vector<std::string> problems() const;
  // Throws std::invalid_argument listing every problem.
  void validate() const;
  // Problems of running an episode of n_chunks chunk-generation steps (e.g.
  // the calibration window ends after the episode).
  std::vector<std::string> problems_for_episode(int n_chunks) const;
  // Number of Euler steps whose autograd history saliency uses.
  int grad_steps() const { return saliency_steps == 0 ? n_flow_steps : saliency_steps; }
};

}  // namespace guard
