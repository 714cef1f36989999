// Published hyper-parameter grids (shared/notes/baselines.md) as JSON data.
#include "guard/baselines/grids.h"

#include <stdexcept>

#include "guard/baselines/failure_scorer.h"

namespace guard::baselines {

nlohmann::json grid_axes(const std::string& method) {
  using J = nlohmann::json;
  if (method == "safe_mlp" || method == "safe_lstm")  // SAFE: lr x lambda x pooling, 3 seeds
    return {{"lr", J::array({1e-4, 3e-4, 1e-3})},
            {"lambda", J::array({1e-3, 1e-2, 1e-1, 1.0})},
            {"pooling", J::array({"first", "last", "mean", "first_last"})},
            {"seed", J::array({0, 1, 2})}};
  if (method == "knn_euclidean" || method == "knn_cosine")
    return {{"k", J::array({1, 5, 10})}, {"cumulative", J::array({false, true})}};
  if (method == "mahalanobis") return {{"cumulative", J::array({false, true})}};
  if (method == "pca_kmeans")
    return {{"pca_dim", J::array({32, 64, 128})}, {"clusters", J::array({16, 32, 64})},
            {"cumulative", J::array({false, true})}};
  // LogpZO has no published grid beyond the cumulative option; its 3 seeds make the search
  // as wide as the others' (the protocol's equal budget of configurations).
  if (method == "logpzo") return {{"cumulative", J::array({false, true})}, {"seed", J::array({0, 1, 2})}};
  // no published grid: a small documented one (docs/baselines.md)
  if (method == "fiper") return {{"window", J::array({1, 5, 10})}, {"quantile", J::array({0.9, 0.95, 0.99})}};
  if (method == "stac" || method == "stac_single")
    return {{"aggregation", J::array({"cumsum", "raw", "running_mean"})}};
  if (method == "guard") return J::object();  // GUARD's own search lives in the detect/eval areas
  std::string known;
  for (const auto& m : scorer_methods()) known += (known.empty() ? "" : " | ") + m;
  throw std::invalid_argument("hyperparameter_grid: unknown method \"" + method + "\" (expected " + known + ")");
}

std::vector<nlohmann::json> hyperparameter_grid(const std::string& method) {
  const auto axes = grid_axes(method);
  std::vector<nlohmann::json> points = {nlohmann::json::object()};
  for (auto it = axes.begin(); it != axes.end(); ++it) {
    std::vector<nlohmann::json> next;
    for (const auto& p : points)
      for (const auto& v : it.value()) {
        auto q = p;
        q[it.key()] = v;
        next.push_back(std::move(q));
      }
    points = std::move(next);
  }
  return points;
}

}  // namespace guard::baselines
