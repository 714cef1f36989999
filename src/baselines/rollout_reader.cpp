// The baselines' streams from a `guard rollout` HDF5 file.
#include "guard/baselines/rollout_reader.h"

#include <stdexcept>

#include "guard/io/hdf5.h"

namespace guard::baselines {

namespace {

FeatureStream to_stream(io::Array<float> a) {
  FeatureStream s;
  s.step_shape.assign(a.shape.begin() + (a.shape.empty() ? 0 : 1), a.shape.end());
  if (s.step_shape.empty()) s.step_shape = {1};
  s.data = std::move(a.data);
  return s;
}

}  // namespace

RolloutSet read_rollout_features(const std::string& path, const RolloutReadOptions& options) {
  auto file = io::Hdf5File::open(path, io::FileMode::kReadOnly);
  if (!file.has_group("data")) throw std::runtime_error(path + ": missing group /data (not a guard rollout file)");
  const auto data = file.open_group("data");
  const std::pair<const char*, const char*> names[] = {
      {"baselines/prefix_embedding", streams::kEmbedding},
      {"baselines/pre_velocity", streams::kPreVelocity},
      {"baselines/sampled_chunks", streams::kActionSamples},
      {"baselines/sampled_ee", streams::kEeSamples},
      {"baselines/executed_chunk", streams::kExecutedChunk},
  };
  RolloutSet set;
  for (const auto& name : data.list_groups()) {
    const auto g = data.open_group(name);
    const std::string where = path + ": /data/" + name;
    if (!g.is_complete()) {
      if (options.skip_incomplete) continue;
      throw std::runtime_error(where + ": incomplete episode group (no commit marker)");
    }
    RolloutFeatures r;
    r.id = name;
    if (!g.has_attr("success")) throw std::runtime_error(where + ": missing attribute \"success\"");
    r.failed = g.attr_int64("success") == 0;
    r.task_id = g.has_attr("task_id") ? static_cast<int>(g.attr_int64("task_id")) : 0;
    for (const auto& [src, dst] : names) {
      if (!g.has_dataset(src)) {
        if (options.require_all) throw std::runtime_error(where + ": missing dataset \"" + src + "\"");
        continue;
      }
      r.streams[dst] = to_stream(g.open_dataset(src, io::DType::kFloat32, -1).read<float>());
    }
    if (!options.guard_variant.empty()) {
      const std::string fp = "guard/" + options.guard_variant + "/features";
      if (!g.has_dataset(fp)) throw std::runtime_error(where + ": missing dataset \"" + fp + "\"");
      const auto a = g.open_dataset(fp, io::DType::kFloat64, 2).read<double>();
      FeatureStream s;
      s.step_shape = {a.shape[1]};
      s.data.assign(a.data.begin(), a.data.end());
      const std::size_t T = static_cast<std::size_t>(a.shape[0]), F = static_cast<std::size_t>(a.shape[1]);
      if (F > 5) {
        r.calib.resize(T);
        for (std::size_t t = 0; t < T; ++t) r.calib[t] = a.data[t * F + 5] > 0.5 ? 1 : 0;
      }
      r.streams[streams::kGuard] = std::move(s);
    }
    const auto p = r.problems();
    if (!p.empty()) throw std::runtime_error(path + ": " + p.front());
    set.rollouts.push_back(std::move(r));
  }
  return set;
}

}  // namespace guard::baselines
