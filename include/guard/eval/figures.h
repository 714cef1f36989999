// The report's PNG figures, drawn by gnuplot (Debian's gnuplot-nox, pngcairo
// terminal). Every figure leaves its data (.dat) and script (.gp) beside the
// PNG so it can be restyled and redrawn with `gnuplot figure.gp`.
#pragma once

#include <nlohmann/json.hpp>
#include <string>
#include <vector>

#include "guard/eval/rollout_dataset.h"

namespace guard::eval {

// Draws into dir (created): online_detection.png (balanced accuracy bars and
// detection-time markers, unseen tasks), alpha_sensitivity.png (TPR, TNR,
// balanced accuracy vs alpha), entropy_sensitivity.png (E-S phase plot of
// every chunk step with G iso-contours), failed_aligned_lse.png (S, theta,
// E, B, G of failed episodes aligned at their first LSE, mean +- sd).
// Returns the PNG paths written; throws std::runtime_error naming the figure
// when gnuplot fails or is missing.
std::vector<std::string> render_figures(const nlohmann::json& results, const RolloutDataset& data,
                                        const std::string& dir);

}  // namespace guard::eval
