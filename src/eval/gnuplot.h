// Runs a gnuplot script in a folder (private to guard_eval): writes
// DIR/NAME.gp with a pngcairo terminal of the given size and an output of
// NAME.png, runs gnuplot there, and returns the PNG path. Throws
// std::runtime_error naming the figure when gnuplot fails or is missing.
#pragma once

#include <string>

namespace guard::eval::detail {

std::string run_gnuplot(const std::string& dir, const std::string& name, const std::string& script,
                        int width = 1000, int height = 620);

}  // namespace guard::eval::detail
