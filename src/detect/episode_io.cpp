// Episode sets in HDF5 through guard::io's wrapper.
#include "guard/detect/episode_io.h"

#include <algorithm>
#include <nlohmann/json.hpp>
#include <stdexcept>

#include "guard/io/hdf5.h"

namespace guard {

namespace {
constexpr const char* kFormat = "guard.episode_set";
constexpr std::int64_t kVersion = 1;
}  // namespace

void write_episode_set(const std::string& path, const EpisodeSet& set) {
  set.validate("write_episode_set(" + path + ")");
  const int F = set.n_features();
  auto file = io::Hdf5File::open(path, io::FileMode::kCreate);
  file.set_attr("format", kFormat);
  file.set_attr("version", kVersion);
  file.set_attr("n_features", static_cast<std::int64_t>(F));
  file.set_attr("n_episodes", static_cast<std::int64_t>(set.size()));
  file.set_attr("feature_names", nlohmann::json(set.feature_names).dump());
  auto root = file.require_group("episodes");
  for (std::size_t i = 0; i < set.size(); ++i) {
    const Episode& ep = set.episodes[i];
    if (ep.id.find('/') != std::string::npos || ep.id == "." || ep.id == "..")
      throw std::invalid_argument(path + ": episode '" + ep.id + "': id must not contain '/' (it names an HDF5 group)");
    auto g = root.create_group(ep.id);
    g.set_attr("index", static_cast<std::int64_t>(i));
    g.set_attr("task_id", static_cast<std::int64_t>(ep.task_id));
    g.set_attr("failed", static_cast<std::int64_t>(ep.failed ? 1 : 0));
    const auto T = static_cast<std::int64_t>(ep.length());
    g.write<float>("x", ep.x, {T, static_cast<std::int64_t>(F)});
    g.write<std::uint8_t>("calib", ep.calib, {T});
    g.mark_complete();
  }
  file.close();
}

EpisodeSet read_episode_set(const std::string& path, const EpisodeReadOptions& options) {
  auto file = io::Hdf5File::open(path, io::FileMode::kReadOnly);
  auto fail = [&](const std::string& msg) { throw std::runtime_error(path + ": " + msg); };
  if (!file.has_attr("format") || file.attr_string("format") != kFormat)
    fail("attribute format: expected '" + std::string(kFormat) + "' (not an episode set)");
  const auto version = file.attr_int64("version");
  if (version != kVersion)
    fail("attribute version: expected " + std::to_string(kVersion) + ", got " + std::to_string(version));
  const auto F = file.attr_int64("n_features");
  if (F <= 0) fail("attribute n_features: expected > 0, got " + std::to_string(F));
  const auto N = file.attr_int64("n_episodes");
  EpisodeSet set;
  try {
    auto names = nlohmann::json::parse(file.attr_string("feature_names"));
    set.feature_names = names.get<std::vector<std::string>>();
  } catch (const nlohmann::json::exception& e) {
    fail(std::string("attribute feature_names: expected a JSON list of strings (") + e.what() + ")");
  }
  if (!set.feature_names.empty() && static_cast<std::int64_t>(set.feature_names.size()) != F)
    fail("attribute feature_names: expected " + std::to_string(F) + " names, got " +
         std::to_string(set.feature_names.size()));
  if (!file.has_group("episodes")) fail("group /episodes: missing");
  auto root = file.open_group("episodes");
  std::vector<std::pair<std::int64_t, Episode>> eps;
  std::size_t skipped = 0;
  for (const auto& id : root.list_groups()) {
    auto g = root.open_group(id);
    const std::string where = "episode '" + id + "'";
    if (!g.is_complete()) {
      if (options.skip_incomplete) {
        ++skipped;
        continue;
      }
      fail(where + ": group is incomplete (no commit marker; the writer was interrupted)");
    }
    for (const char* a : {"index", "task_id", "failed"})
      if (!g.has_attr(a)) fail(where + ", attribute " + a + ": missing");
    for (const char* d : {"x", "calib"})
      if (!g.has_dataset(d)) fail(where + ", field " + d + ": missing dataset");
    Episode ep;
    ep.id = id;
    ep.task_id = static_cast<int>(g.attr_int64("task_id"));
    const auto failed = g.attr_int64("failed");
    if (failed != 0 && failed != 1) fail(where + ", attribute failed: expected 0 or 1, got " + std::to_string(failed));
    ep.failed = failed == 1;
    auto x = g.open_dataset("x");
    auto xs = x.shape();
    if (xs.size() != 2 || xs[1] != F)
      fail(where + ", field x: expected shape (T, " + std::to_string(F) + "), got rank " + std::to_string(xs.size()) +
           (xs.size() == 2 ? " with " + std::to_string(xs[1]) + " columns" : std::string()));
    if (x.dtype() != io::DType::kFloat32)
      fail(where + ", field x: expected dtype float32, got " + io::dtype_name(x.dtype()));
    ep.n_features = static_cast<int>(F);
    ep.x = x.read<float>().data;
    auto c = g.open_dataset("calib");
    auto cs = c.shape();
    if (cs.size() != 1 || cs[0] != xs[0])
      fail(where + ", field calib: expected shape (" + std::to_string(xs[0]) + ",)");
    if (c.dtype() != io::DType::kUInt8)
      fail(where + ", field calib: expected dtype uint8, got " + io::dtype_name(c.dtype()));
    ep.calib = c.read<std::uint8_t>().data;
    const auto problems = ep.problems();
    if (!problems.empty()) fail(problems.front());
    eps.emplace_back(g.attr_int64("index"), std::move(ep));
  }
  if (static_cast<std::int64_t>(eps.size() + skipped) != N)
    fail("attribute n_episodes: says " + std::to_string(N) + " episodes, found " + std::to_string(eps.size() + skipped) +
         " groups (truncated file?)");
  std::stable_sort(eps.begin(), eps.end(), [](const auto& a, const auto& b) { return a.first < b.first; });
  for (std::size_t i = 1; i < eps.size(); ++i)
    if (eps[i].first == eps[i - 1].first)
      fail("episode '" + eps[i].second.id + "', attribute index: duplicate index " + std::to_string(eps[i].first));
  set.episodes.reserve(eps.size());
  for (auto& e : eps) set.episodes.push_back(std::move(e.second));
  return set;
}

EpisodeSet read_rollout_stream(const std::string& path, const RolloutStreamOptions& options) {
  auto file = io::Hdf5File::open(path, io::FileMode::kReadOnly);
  auto fail = [&](const std::string& msg) { throw std::runtime_error(path + ": " + msg); };
  if (!file.has_attr("format") || file.attr_string("format") != "guard-rollouts")
    fail("attribute format: expected 'guard-rollouts' (not a rollout file)");
  if (!file.has_group("data")) fail("group /data: missing");
  auto data = file.open_group("data");
  EpisodeSet set;
  for (const auto& id : data.list_groups()) {
    auto g = data.open_group(id);
    const std::string where = "episode '" + id + "'";
    if (!g.is_complete()) {
      if (options.skip_incomplete) continue;
      fail(where + ": group is incomplete (no commit marker)");
    }
    for (const char* a : {"task_id", "success"})
      if (!g.has_attr(a)) fail(where + ", attribute " + a + ": missing");
    if (!g.has_dataset(options.dataset)) fail(where + ", field " + options.dataset + ": missing dataset");
    auto d = g.open_dataset(options.dataset);
    const auto shape = d.shape();
    if (shape.empty()) fail(where + ", field " + options.dataset + ": expected (T, ...), got a scalar");
    std::int64_t F = 1;
    for (std::size_t k = 1; k < shape.size(); ++k) F *= shape[k];
    if (F <= 0) fail(where + ", field " + options.dataset + ": no features per step");
    Episode ep;
    ep.id = id;
    ep.task_id = static_cast<int>(g.attr_int64("task_id"));
    ep.failed = g.attr_int64("success") == 0;
    ep.n_features = static_cast<int>(F);
    if (d.dtype() == io::DType::kFloat32) {
      ep.x = d.read<float>().data;
    } else if (d.dtype() == io::DType::kFloat64) {
      const auto v = d.read<double>().data;
      ep.x.assign(v.begin(), v.end());
    } else {
      fail(where + ", field " + options.dataset + ": expected float32 or float64, got " + io::dtype_name(d.dtype()));
    }
    const auto T = static_cast<std::size_t>(shape[0]);
    ep.calib.assign(T, 0);
    if (!options.calib_dataset.empty() && g.has_dataset(options.calib_dataset)) {
      auto c = g.open_dataset(options.calib_dataset);
      const auto cs = c.shape();
      if (cs.size() != 2 || static_cast<std::size_t>(cs[0]) != T || options.calib_column < 0 ||
          options.calib_column >= cs[1])
        fail(where + ", field " + options.calib_dataset + ": expected (" + std::to_string(T) + ", > " +
             std::to_string(options.calib_column) + ") for the calibration column");
      std::vector<double> cv;
      if (c.dtype() == io::DType::kFloat64) {
        cv = c.read<double>().data;
      } else if (c.dtype() == io::DType::kFloat32) {
        const auto f = c.read<float>().data;
        cv.assign(f.begin(), f.end());
      } else {
        fail(where + ", field " + options.calib_dataset + ": expected float32 or float64");
      }
      for (std::size_t t = 0; t < T; ++t)
        ep.calib[t] = cv[t * static_cast<std::size_t>(cs[1]) + static_cast<std::size_t>(options.calib_column)] > 0.5 ? 1 : 0;
    }
    set.episodes.push_back(std::move(ep));
  }
  const auto p = set.problems();
  if (!p.empty()) fail(p.front());
  return set;
}

}  // namespace guard
