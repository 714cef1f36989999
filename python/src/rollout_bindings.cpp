// guard._core, part 3: the rollout file reader (docs/rollout.md). The data is
// read by the same C++ code `guard evaluate` uses; arrays come back as torch
// tensors that own the read buffers (no copy).
#include <pybind11/stl.h>

#include <string>
#include <utility>

#include "bindings.h"
#include "guard/eval/rollout_dataset.h"
#include "guard/io/hdf5.h"
#include "guard/io/record_store.h"
#include "guard/rollout/episode_record.h"

namespace guard::python {
namespace {

using I = std::int64_t;

py::dict episode_dict(rollout::EpisodeRecord&& r) {
  const I T = r.n_chunks;
  py::dict d;
  d["name"] = rollout::episode_group_name(r.global_index);
  d["global_index"] = r.global_index;
  d["task_name"] = r.task_name;
  d["task_id"] = r.task_id;
  d["instruction"] = r.instruction;
  d["seed"] = r.seed;
  d["success"] = r.success;
  d["length"] = r.length;
  d["n_chunks"] = r.n_chunks;
  d["n_action_steps"] = r.n_action_steps;
  d["kinds"] = vector_tensor(std::move(r.kinds), {r.n_positions}, at::kByte);
  d["saliency"] = vector_tensor(std::move(r.saliency), {T, r.n_positions}, at::kFloat);
  if (!r.embedding_saliency.empty())
    d["embedding_saliency"] = vector_tensor(std::move(r.embedding_saliency), {T, r.n_positions}, at::kFloat);
  py::dict variants;
  for (auto& v : r.variants) {
    py::dict vd;
    vd["features"] = vector_tensor(std::move(v.features), {T, 7}, at::kDouble);
    vd["norms"] = vector_tensor(std::move(v.norms), {T, 4}, at::kDouble);
    vd["selected_visual"] = vector_tensor(std::move(v.selected_visual), {T, v.k_vis}, at::kInt);
    vd["selected_language"] = vector_tensor(std::move(v.selected_language), {T, v.k_lang}, at::kInt);
    vd["ok"] = vector_tensor(std::move(v.ok), {T}, at::kByte);
    variants[py::str(v.name)] = vd;
  }
  d["variants"] = variants;
  d["prefix_embedding"] = vector_tensor(std::move(r.prefix_embedding), {T, r.embed_dim}, at::kFloat);
  d["pre_velocity"] = vector_tensor(std::move(r.pre_velocity), {T, r.flow_steps, r.expert_width}, at::kFloat);
  d["sampled_chunks"] = vector_tensor(std::move(r.sampled_chunks), {T, r.n_samples, r.horizon, 4}, at::kFloat);
  d["sampled_ee"] = vector_tensor(std::move(r.sampled_ee), {T, r.n_samples, r.horizon, 3}, at::kFloat);
  d["executed_chunk"] = vector_tensor(std::move(r.executed_chunk), {T, r.horizon, 4}, at::kFloat);
  d["tcp"] = vector_tensor(std::move(r.tcp), {T, 3}, at::kFloat);
  d["timing_ms"] = vector_tensor(std::move(r.timing_ms), {T, static_cast<I>(rollout::kNumTimings)}, at::kDouble);
  if (!r.monitor_q.empty()) {
    d["monitor_q"] = vector_tensor(std::move(r.monitor_q), {T}, at::kDouble);
    d["monitor_tau"] = vector_tensor(std::move(r.monitor_tau), {T}, at::kDouble);
    d["monitor_alarm"] = vector_tensor(std::move(r.monitor_alarm), {T}, at::kByte);
  }
  return d;
}

}  // namespace

void bind_rollouts(py::module_& m) {
  m.def("read_episodes",
        [](const std::string& path, bool baselines) {
          std::vector<rollout::EpisodeRecord> records;
          {
            py::gil_scoped_release nogil;
            auto f = io::Hdf5File::open(path, io::FileMode::kReadOnly);
            auto data = f.open_group("data");
            rollout::EpisodeReadOptions o;
            o.baselines = baselines;
            o.frames = false;
            for (const auto& name : io::list_records(data, "ep_")) records.push_back(rollout::read_episode(data.open_group(name), o));
          }
          py::list out;
          for (auto& r : records) out.append(episode_dict(std::move(r)));
          return out;
        },
        py::arg("path"), py::arg("baselines") = true,
        "Every complete episode of a rollout file as a dict of tensors (the C++ reader of guard rollout/evaluate).");

  m.def("read_rollout_dataset",
        [](const std::string& path, const std::string& default_variant, bool baselines, bool leave_one_out) {
          eval::DatasetOptions o;
          o.default_variant = default_variant;
          o.baselines = baselines;
          o.leave_one_out_streams = leave_one_out;
          eval::RolloutDataset ds;
          {
            py::gil_scoped_release nogil;
            ds = eval::read_rollout_dataset(path, o);
          }
          py::list rollouts;
          for (auto& rf : ds.set.rollouts) {
            py::dict d;
            d["id"] = rf.id;
            d["task_id"] = rf.task_id;
            d["failed"] = rf.failed;
            const I T = static_cast<I>(rf.length());
            d["calib"] = vector_tensor(std::move(rf.calib), {static_cast<I>(rf.calib.size())}, at::kByte);
            d["lse"] = vector_tensor(std::move(rf.lse), {static_cast<I>(rf.lse.size())}, at::kByte);
            py::dict streams;
            for (auto& [name, s] : rf.streams) {
              std::vector<I> shape{T};
              shape.insert(shape.end(), s.step_shape.begin(), s.step_shape.end());
              streams[py::str(name)] = vector_tensor(std::move(s.data), shape, at::kFloat);
            }
            d["streams"] = streams;
            rollouts.append(d);
          }
          py::dict out;
          out["rollouts"] = rollouts;
          out["variants"] = ds.variants;
          out["task_names"] = ds.task_names;
          out["default_variant"] = ds.default_variant;
          out["n_action_steps"] = ds.n_action_steps;
          out["fingerprint"] = ds.fingerprint;
          return out;
        },
        py::arg("path"), py::arg("default_variant") = "kv_top_10", py::arg("baselines") = true,
        py::arg("leave_one_out") = false,
        "The streams every detector reads (eval/rollout_dataset.h): dict with rollouts (id, task_id, failed, calib, "
        "lse, streams {name: (T, ...) float32}), variants, task_names, default_variant, n_action_steps, fingerprint.");
}

}  // namespace guard::python
