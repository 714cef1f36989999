// Runs a gnuplot script (private to guard_eval). The figures folder holds the
// PNGs only: every script and data file lives in the sibling folder
// figure_data_dir(figures_dir) ("<figures>_data"), where gnuplot runs.
#pragma once

#include <string>

namespace guard::eval::detail {

// "<figures_dir>_data" (created).
std::string figure_data_dir(const std::string& figures_dir);

// Writes <data dir>/NAME.gp with a pngcairo terminal of the given size whose output is
// <figures_dir>/NAME.png, runs gnuplot in the data dir, and returns the PNG path. Throws
// std::runtime_error naming the figure when gnuplot fails or is missing.
std::string run_gnuplot(const std::string& figures_dir, const std::string& name, const std::string& script,
                        int width = 1000, int height = 620);

}  // namespace guard::eval::detail
