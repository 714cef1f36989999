#include "guard/rollout/episode_record.h"

#include <cstdio>
#include <sstream>

#include "guard/io/record_store.h"
#include "guard/rollout/rollout_schema.h"

namespace guard::rollout {

const char* const kTimingNames[kNumTimings] = {"sim", "encode", "sample_saliency", "probe", "baselines"};

namespace {

using I = std::int64_t;

void size_check(std::vector<std::string>& out, const char* field, std::size_t got, std::size_t want) {
  if (got == want) return;
  std::ostringstream os;
  os << "episode record: " << field << " has " << got << " values, expected " << want;
  out.push_back(os.str());
}

// gzip for non-empty arrays (HDF5 cannot chunk a zero extent).
io::DatasetOptions compressed(const std::vector<I>& shape) {
  io::DatasetOptions o;
  bool empty = false;
  for (auto d : shape) empty = empty || d == 0;
  if (!empty) o.gzip_level = 4;
  return o;
}

// A dataset of rank `rank` whose first extent is `rows` (rows < 0: any), checked before
// anything is allocated (the read itself refuses shapes its stored bytes cannot back).
template <class T>
std::vector<T> read_as(const io::Hdf5Group& g, const std::string& path, int rank, std::vector<I>* shape = nullptr,
                       I rows = -1) {
  auto ds = g.open_dataset(path, io::dtype_of<T>(), rank);
  if (rows >= 0) {
    const auto s = ds.shape();
    if (s.empty() || s[0] != rows)
      throw io::Hdf5Error(g.file_name() + ": " + ds.path() + ": expected " + std::to_string(rows) +
                          " rows (n_chunks), found first extent " + (s.empty() ? std::string("none") : std::to_string(s[0])));
  }
  auto a = ds.template read<T>();
  if (shape) *shape = a.shape;
  return std::move(a.data);
}

// An integer attribute in [lo, hi], named in the error otherwise (a cast to int would wrap).
int int_attr(const io::Hdf5Group& g, const char* key, std::int64_t lo, std::int64_t hi) {
  const std::int64_t v = g.attr_int64(key);
  if (v < lo || v > hi)
    throw io::Hdf5Error(g.file_name() + ": " + g.path() + ": attribute " + key + " = " + std::to_string(v) + ", expected " +
                        std::to_string(lo) + ".." + std::to_string(hi));
  return static_cast<int>(v);
}

constexpr std::int64_t kIntMax = 2147483647;

// Extent i of a shape just read, as an int (an empty dataset can declare any extent).
int extent(const std::vector<I>& shape, std::size_t i, const io::Hdf5Group& g) {
  if (shape[i] > kIntMax)
    throw io::Hdf5Error(g.file_name() + ": " + g.path() + ": a dataset extent of " + std::to_string(shape[i]) +
                        ", expected at most 2^31 - 1");
  return static_cast<int>(shape[i]);
}

}  // namespace

std::vector<std::string> EpisodeRecord::problems() const {
  std::vector<std::string> out;
  const auto T = static_cast<std::size_t>(n_chunks);
  const auto N = static_cast<std::size_t>(n_positions);
  size_check(out, "kinds", kinds.size(), N);
  size_check(out, "saliency", saliency.size(), T * N);
  if (!embedding_saliency.empty()) size_check(out, "embedding_saliency", embedding_saliency.size(), T * N);
  for (const auto& v : variants) {
    size_check(out, ("variant " + v.name + " features").c_str(), v.features.size(), T * 7);
    size_check(out, ("variant " + v.name + " norms").c_str(), v.norms.size(), T * 4);
    size_check(out, ("variant " + v.name + " selected_visual").c_str(), v.selected_visual.size(), T * v.k_vis);
    size_check(out, ("variant " + v.name + " selected_language").c_str(), v.selected_language.size(), T * v.k_lang);
    size_check(out, ("variant " + v.name + " ok").c_str(), v.ok.size(), T);
  }
  size_check(out, "prefix_embedding", prefix_embedding.size(), T * embed_dim);
  size_check(out, "pre_velocity", pre_velocity.size(), T * flow_steps * expert_width);
  size_check(out, "sampled_chunks", sampled_chunks.size(), T * n_samples * horizon * 4);
  size_check(out, "sampled_ee", sampled_ee.size(), T * n_samples * horizon * 3);
  size_check(out, "executed_chunk", executed_chunk.size(), T * horizon * 4);
  size_check(out, "tcp", tcp.size(), T * 3);
  size_check(out, "timing_ms", timing_ms.size(), T * kNumTimings);
  if (!monitor_q.empty() || !monitor_tau.empty() || !monitor_alarm.empty()) {
    size_check(out, "monitor_q", monitor_q.size(), T);
    size_check(out, "monitor_tau", monitor_tau.size(), T);
    size_check(out, "monitor_alarm", monitor_alarm.size(), T);
  }
  if (!agentview_rgb.empty()) size_check(out, "agentview_rgb", agentview_rgb.size(), T * image_size * image_size * 3);
  if (!eye_in_hand_rgb.empty()) size_check(out, "eye_in_hand_rgb", eye_in_hand_rgb.size(), T * image_size * image_size * 3);
  return out;
}

std::string episode_group_name(int global_index) {
  char buf[32];
  std::snprintf(buf, sizeof buf, "ep_%05d", global_index);
  return buf;
}

namespace {

// The episode's content in its (new, still temporary) group.
void fill_episode(io::Hdf5Group& g, const EpisodeRecord& r) {
  const I T = r.n_chunks;
  g.set_attr("global_index", r.global_index);
  g.set_attr("task_name", r.task_name);
  g.set_attr("task_id", r.task_id);
  g.set_attr("instruction", r.instruction);
  g.set_attr("seed", static_cast<std::int64_t>(r.seed));
  g.set_attr("success", static_cast<std::int64_t>(r.success ? 1 : 0));
  g.set_attr("length", r.length);
  g.set_attr("n_chunks", r.n_chunks);
  g.set_attr("n_action_steps", r.n_action_steps);
  g.set_attr("image_size", r.image_size);
  g.set_attr("sim_nonfinite_actions", r.sim_nonfinite_actions);
  g.set_attr("sim_physics_warnings", r.sim_physics_warnings);

  auto guard = g.create_group("guard");
  std::string order;
  for (const auto& v : r.variants) order += (order.empty() ? "" : ",") + v.name;
  guard.set_attr("variants", order);  // HDF5 lists groups by name; this keeps the recorded order
  guard.write("kinds", r.kinds);
  guard.write("saliency", r.saliency, {T, r.n_positions}, compressed({T, r.n_positions}));
  if (!r.embedding_saliency.empty()) guard.write("embedding_saliency", r.embedding_saliency, {T, r.n_positions}, compressed({T, r.n_positions}));
  for (const auto& v : r.variants) {
    auto vg = guard.create_group(v.name);
    vg.write("features", v.features, {T, 7}).set_attr("columns", kFeatureColumns);  // docs/rollout-format.md
    vg.write("norms", v.norms, {T, 4}).set_attr("columns", kNormColumns);
    vg.write("selected_visual", v.selected_visual, {T, v.k_vis});
    vg.write("selected_language", v.selected_language, {T, v.k_lang});
    vg.write("ok", v.ok, {T});
    vg.set_attr("warnings", v.warnings.summary());
  }
  auto b = g.create_group("baselines");
  b.write("prefix_embedding", r.prefix_embedding, {T, r.embed_dim}, compressed({T, r.embed_dim}));
  b.write("pre_velocity", r.pre_velocity, {T, r.flow_steps, r.expert_width}, compressed({T, r.flow_steps, r.expert_width}));
  b.write("sampled_chunks", r.sampled_chunks, {T, r.n_samples, r.horizon, 4}, compressed({T, r.n_samples, r.horizon, 4}));
  b.write("sampled_ee", r.sampled_ee, {T, r.n_samples, r.horizon, 3}, compressed({T, r.n_samples, r.horizon, 3}));
  b.write("executed_chunk", r.executed_chunk, {T, r.horizon, 4});
  b.write("tcp", r.tcp, {T, 3});
  if (!r.monitor_q.empty() || r.stopped_on_alarm) {
    auto m = g.create_group("monitor");
    m.write("q", r.monitor_q, {T});
    m.write("tau", r.monitor_tau, {T});
    m.write("alarm", r.monitor_alarm, {T});
    m.set_attr("stopped_on_alarm", static_cast<std::int64_t>(r.stopped_on_alarm ? 1 : 0));
  }
  auto tg = g.write("timing_ms", r.timing_ms, {T, static_cast<I>(kNumTimings)});
  std::string names;
  for (int i = 0; i < kNumTimings; ++i) names += (i ? "," : "") + std::string(kTimingNames[i]);
  tg.set_attr("columns", names);
  if (!r.agentview_rgb.empty()) {
    auto o = g.create_group("obs");
    const I S = r.image_size;
    o.write("agentview_rgb", r.agentview_rgb, {T, S, S, 3}, compressed({T, S, S, 3}));
    o.write("eye_in_hand_rgb", r.eye_in_hand_rgb, {T, S, S, 3}, compressed({T, S, S, 3}));
  }
}

}  // namespace

void write_episode(io::Hdf5Group& data, const EpisodeRecord& r) {
  const auto p = r.problems();
  if (!p.empty()) throw std::invalid_argument(p.front());
  io::append_record(data, episode_group_name(r.global_index), [&](io::Hdf5Group& g) { fill_episode(g, r); });
}

EpisodeRecord read_episode(const io::Hdf5Group& g, const EpisodeReadOptions& options) {
  EpisodeRecord r;
  r.global_index = int_attr(g, "global_index", 0, kIntMax);
  r.task_name = g.attr_string("task_name");
  r.task_id = int_attr(g, "task_id", 0, kIntMax);
  r.instruction = g.attr_string("instruction");
  r.seed = static_cast<std::uint64_t>(g.attr_int64("seed"));
  r.success = g.attr_int64("success") != 0;
  r.length = int_attr(g, "length", 0, kIntMax);
  r.n_chunks = int_attr(g, "n_chunks", 0, kIntMax);
  r.n_action_steps = g.has_attr("n_action_steps") ? int_attr(g, "n_action_steps", 0, kIntMax) : 0;
  r.image_size = g.has_attr("image_size") ? int_attr(g, "image_size", 0, 1 << 16) : 0;
  const I T = r.n_chunks;
  r.sim_nonfinite_actions = g.attr_int64("sim_nonfinite_actions");
  r.sim_physics_warnings = g.attr_int64("sim_physics_warnings");
  std::vector<I> shape;
  r.kinds = read_as<std::uint8_t>(g, "guard/kinds", 1);
  r.n_positions = static_cast<int>(r.kinds.size());
  r.saliency = read_as<float>(g, "guard/saliency", 2, nullptr, T);
  if (g.has_dataset("guard/embedding_saliency")) r.embedding_saliency = read_as<float>(g, "guard/embedding_saliency", 2, nullptr, T);
  auto guard = g.open_group("guard");
  std::vector<std::string> names;
  {
    std::stringstream ss(guard.attr_string("variants"));
    std::string name;
    while (std::getline(ss, name, ',')) names.push_back(name);
  }
  for (const auto& name : names) {
    VariantStream v;
    v.name = name;
    auto vg = guard.open_group(name);
    v.features = read_as<double>(vg, "features", 2, nullptr, T);
    v.norms = read_as<double>(vg, "norms", 2, nullptr, T);
    v.selected_visual = read_as<std::int32_t>(vg, "selected_visual", 2, &shape, T);
    v.k_vis = extent(shape, 1, g);
    v.selected_language = read_as<std::int32_t>(vg, "selected_language", 2, &shape, T);
    v.k_lang = extent(shape, 1, g);
    v.ok = read_as<std::uint8_t>(vg, "ok", 1, nullptr, T);
    r.variants.push_back(std::move(v));
  }
  if (options.baselines) {
    r.prefix_embedding = read_as<float>(g, "baselines/prefix_embedding", 2, &shape, T);
    r.embed_dim = extent(shape, 1, g);
    r.pre_velocity = read_as<float>(g, "baselines/pre_velocity", 3, &shape, T);
    r.flow_steps = extent(shape, 1, g);
    r.expert_width = extent(shape, 2, g);
    r.sampled_chunks = read_as<float>(g, "baselines/sampled_chunks", 4, &shape, T);
    r.n_samples = extent(shape, 1, g);
    r.horizon = extent(shape, 2, g);
    r.sampled_ee = read_as<float>(g, "baselines/sampled_ee", 4, nullptr, T);
    r.executed_chunk = read_as<float>(g, "baselines/executed_chunk", 3, &shape, T);
    r.horizon = extent(shape, 1, g);
  }
  r.tcp = read_as<float>(g, "baselines/tcp", 2, nullptr, T);
  r.timing_ms = read_as<double>(g, "timing_ms", 2, nullptr, T);
  if (g.has_group("monitor")) {
    auto m = g.open_group("monitor");
    r.monitor_q = read_as<double>(g, "monitor/q", 1, nullptr, T);
    r.monitor_tau = read_as<double>(g, "monitor/tau", 1, nullptr, T);
    r.monitor_alarm = read_as<std::uint8_t>(g, "monitor/alarm", 1, nullptr, T);
    r.stopped_on_alarm = m.attr_int64("stopped_on_alarm") != 0;
  }
  if (options.frames && g.has_group("obs")) {
    r.agentview_rgb = read_as<std::uint8_t>(g, "obs/agentview_rgb", 4, &shape, T);
    r.image_size = extent(shape, 1, g);
    r.eye_in_hand_rgb = read_as<std::uint8_t>(g, "obs/eye_in_hand_rgb", 4, nullptr, T);
  }
  const auto p = r.problems();
  if (!p.empty()) throw io::Hdf5Error(g.file_name() + ": " + g.path() + ": " + p.front());
  return r;
}

}  // namespace guard::rollout
