#include "guard/eval/rollout_dataset.h"

#include <algorithm>
#include <stdexcept>

#include "guard/core/kv_cache.h"
#include "guard/io/hdf5.h"
#include "guard/io/record_store.h"
#include "guard/probe/guard_probe.h"
#include "guard/rollout/episode_record.h"

namespace guard::eval {

std::string variant_stream(const std::string& variant) { return "guard/" + variant; }

std::string drop_feature_stream(int feature) { return std::string("guard/-") + kGuardFeatureNames.at(feature); }

namespace {

FeatureStream stream_of(std::vector<float> data, std::vector<std::int64_t> step_shape) {
  FeatureStream s;
  s.step_shape = std::move(step_shape);
  s.data = std::move(data);
  return s;
}

FeatureStream features_stream(const std::vector<double>& x, int drop = -1) {
  FeatureStream s;
  const int F = static_cast<int>(kGuardFeatureNames.size());
  s.step_shape = {drop < 0 ? F : F - 1};
  for (std::size_t i = 0; i < x.size(); ++i)
    if (static_cast<int>(i % F) != drop) s.data.push_back(static_cast<float>(x[i]));
  return s;
}

}  // namespace

RolloutDataset read_rollout_dataset(const std::string& path, const DatasetOptions& options) {
  auto f = io::Hdf5File::open(path, io::FileMode::kReadOnly);
  if (!f.has_attr("format") || f.attr_string("format") != "guard-rollouts")
    throw io::Hdf5Error(path + ": /: attribute format is not \"guard-rollouts\" (not a guard rollout file)");
  RolloutDataset ds;
  ds.default_variant = options.default_variant;
  if (f.has_attr("fingerprint")) ds.fingerprint = f.attr_string("fingerprint");
  auto data = f.open_group("data");
  for (const auto& name : io::list_records(data, "ep_")) {  // complete episodes only
    auto g = data.open_group(name);
    rollout::EpisodeReadOptions ro;
    ro.baselines = options.baselines;
    ro.frames = false;  // no stream reads them
    const rollout::EpisodeRecord r = rollout::read_episode(g, ro);
    if (ds.n_action_steps == 0) ds.n_action_steps = r.n_action_steps;
    if (ds.variants.empty())
      for (const auto& v : r.variants) ds.variants.push_back(v.name);
    RolloutFeatures rf;
    rf.id = name;
    rf.task_id = r.task_id;
    rf.failed = !r.success;
    const auto T = static_cast<std::int64_t>(r.n_chunks);
    (void)T;
    if (options.baselines) {
      rf.streams[streams::kEmbedding] = stream_of(r.prefix_embedding, {r.embed_dim});
      rf.streams[streams::kPreVelocity] = stream_of(r.pre_velocity, {r.flow_steps, 1, r.expert_width});
      if (r.n_samples > 0) {  // --samples 0 records none: FIPER and STAC have nothing to read then
        rf.streams[streams::kActionSamples] = stream_of(r.sampled_chunks, {r.n_samples, r.horizon, 4});
        rf.streams[streams::kEeSamples] = stream_of(r.sampled_ee, {r.n_samples, r.horizon, 3});
      }
      rf.streams[streams::kExecutedChunk] = stream_of(r.executed_chunk, {r.horizon, 4});
    }
    const rollout::VariantStream* def = nullptr;
    for (const auto& v : r.variants) {
      rf.streams[variant_stream(v.name)] = features_stream(v.features);
      if (v.name == options.default_variant) def = &v;
    }
    if (!def)
      throw io::Hdf5Error(path + ": /data/" + name + "/guard: no variant \"" + options.default_variant + "\"");
    rf.streams[streams::kGuard] = features_stream(def->features);
    if (options.leave_one_out_streams)
      for (int j = 0; j < static_cast<int>(kGuardFeatureNames.size()); ++j)
        rf.streams[drop_feature_stream(j)] = features_stream(def->features, j);
    for (int t = 0; t < r.n_chunks; ++t) {
      rf.calib.push_back(def->features[static_cast<std::size_t>(t) * 7 + kGuardFeatureC] > 0.5 ? 1 : 0);
      rf.lse.push_back(def->features[static_cast<std::size_t>(t) * 7 + kGuardFeatureB] > 0.5 ? 1 : 0);
    }
    if (static_cast<int>(ds.task_names.size()) <= r.task_id) ds.task_names.resize(r.task_id + 1);
    ds.task_names[r.task_id] = r.task_name;
    ds.attended_positions.push_back(static_cast<int>(std::count_if(r.kinds.begin(), r.kinds.end(), [](std::uint8_t k) {
      return k != static_cast<std::uint8_t>(TokenKind::kPadding);
    })));
    ds.set.rollouts.push_back(std::move(rf));
  }
  if (ds.set.rollouts.empty()) throw io::Hdf5Error(path + ": /data: no complete episode");
  ds.set.validate(path);
  return ds;
}

}  // namespace guard::eval
