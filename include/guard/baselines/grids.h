// The published hyper-parameter grids, as data: each grid point is a JSON config
// that make_scorer(method, point) accepts. Selection (on the selection split) is the evaluation's job.
#pragma once

#include <nlohmann/json.hpp>
#include <string>
#include <vector>

namespace guard::baselines {

// Every grid point of `method` (the cartesian product of its published axes); methods
// without a published grid (FIPER, STAC) get the documented small grid in docs/baselines.md.
// Throws naming the method when unknown.
std::vector<nlohmann::json> hyperparameter_grid(const std::string& method);
// The axes of the grid: key -> list of values.
nlohmann::json grid_axes(const std::string& method);

}  // namespace guard::baselines
