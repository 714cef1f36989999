// The rollout-file checker (rollout_schema.h, docs/rollout-format.md). It walks
// the file in the order the reader does and stops at the first problem, so
// its message is the one field to fix. Torch-free.
#include "guard/rollout/rollout_schema.h"

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <limits>
#include <set>
#include <sstream>

#include "guard/io/hdf5.h"
#include "guard/io/record_store.h"

namespace guard::rollout {

namespace {

using I = std::int64_t;
using io::DType;

// What each method of guard evaluate reads beyond GUARD's core (every episode's
// attributes, guard/*, baselines/tcp, timing_ms). guard evaluate reads all five
// baselines' datasets as soon as one method other than guard/length/chance
// runs, so every such method needs all five; samples: B >= 1 sampled chunks.
struct MethodNeeds {
  const char* name;
  bool baselines;
  bool samples;
  const char* reads;
};
const std::vector<MethodNeeds>& method_table() {
  static const std::vector<MethodNeeds> t = {
      {"safe_mlp", true, false, "baselines/pre_velocity"},
      {"safe_lstm", true, false, "baselines/pre_velocity"},
      {"knn_euclidean", true, false, "baselines/prefix_embedding"},
      {"knn_cosine", true, false, "baselines/prefix_embedding"},
      {"mahalanobis", true, false, "baselines/prefix_embedding"},
      {"pca_kmeans", true, false, "baselines/prefix_embedding"},
      {"logpzo", true, false, "baselines/prefix_embedding"},
      {"fiper", true, true, "baselines/prefix_embedding, baselines/sampled_ee"},
      {"stac", true, true, "baselines/sampled_chunks"},
      {"stac_single", true, false, "baselines/executed_chunk"},
      {"guard", false, false, "guard/<variant>/features"},
      {"chance", false, false, "labels only"},
      {"length", false, false, "n_chunks only"},
  };
  return t;
}

const char* const kBaselineDatasets[] = {"prefix_embedding", "pre_velocity", "sampled_chunks", "sampled_ee",
                                         "executed_chunk"};

std::string shape_text(const std::vector<I>& s) {
  std::string out = "(";
  for (std::size_t i = 0; i < s.size(); ++i) out += (i ? ", " : "") + std::to_string(s[i]);
  return out + (s.size() == 1 ? ",)" : ")");
}

std::vector<std::string> split_commas(const std::string& s) {
  std::vector<std::string> out;
  std::stringstream ss(s);
  std::string item;
  while (std::getline(ss, item, ',')) out.push_back(item);
  if (!s.empty() && s.back() == ',') out.push_back("");
  return out;
}

std::string join(const std::vector<std::string>& v, const char* sep = ", ") {
  std::string out;
  for (const auto& s : v) out += (out.empty() ? "" : sep) + s;
  return out;
}

class Checker {
 public:
  explicit Checker(std::string file) : file_(std::move(file)) {}

  [[noreturn]] void fail(const std::string& path, const std::string& expected, const std::string& found) const {
    throw RolloutSchemaError(file_ + ": " + path + ": expected " + expected + ", found " + found);
  }

  // What an attribute holds, for "found ...": its value and type, or "no such attribute".
  std::string describe_attr(const io::Hdf5Object& o, const std::string& key) const {
    if (!o.has_attr(key)) return "none (missing)";
    try {
      return "the integer " + std::to_string(o.attr_int64(key));
    } catch (const io::Hdf5Error&) {
    }
    try {
      return "the string \"" + o.attr_string(key) + "\"";
    } catch (const io::Hdf5Error&) {
    }
    try {
      std::ostringstream os;
      os << o.attr_double(key);
      return "the float " + os.str();
    } catch (const io::Hdf5Error&) {
    }
    return "an attribute of another type (not a scalar integer, float or string)";
  }

  std::string attr_path(const io::Hdf5Object& o, const std::string& key) const {
    return o.path() + (o.path() == "/" ? "" : "/") + "@" + key;
  }

  // An integer scalar attribute in [lo, hi].
  I int_attr(const io::Hdf5Object& o, const std::string& key, I lo, I hi, const std::string& what) const {
    I v = 0;
    try {
      v = o.attr_int64(key);
    } catch (const io::Hdf5Error&) {
      fail(attr_path(o, key), "an integer attribute (" + what + ")", describe_attr(o, key));
    }
    if (v < lo || v > hi)
      fail(attr_path(o, key), "an integer in [" + std::to_string(lo) + ", " + std::to_string(hi) + "] (" + what + ")",
           std::to_string(v));
    return v;
  }
  // A string attribute.
  std::string str_attr(const io::Hdf5Object& o, const std::string& key, const std::string& what) const {
    try {
      return o.attr_string(key);
    } catch (const io::Hdf5Error&) {
      fail(attr_path(o, key), "a string attribute (" + what + ")", describe_attr(o, key));
    }
  }

  // A dataset of dtype `dt` whose shape matches `want` (-1: any extent); `label`
  // spells the shape with its letters ("(T, 7)"), `sizes` gives their values.
  std::vector<I> dataset(const io::Hdf5Group& g, const std::string& rel, DType dt, const std::vector<I>& want,
                         const std::string& label, const std::string& sizes, const std::string& meaning) const {
    const std::string path = g.path() + "/" + rel;
    const std::string expected = std::string("a ") + io::dtype_name(dt) + " dataset of shape " + label +
                                 (sizes.empty() ? "" : " with " + sizes) + " (" + meaning + ")";
    if (!g.has_dataset(rel)) fail(path, expected, g.exists(rel) ? "a group" : "nothing (missing)");
    const io::Hdf5Dataset d = g.open_dataset(rel);
    const DType have = d.dtype();  // an unsupported type throws naming file, path and the accepted ones
    if (have != dt) fail(path, expected, std::string("dtype ") + io::dtype_name(have));
    const auto s = d.shape();
    bool ok = s.size() == want.size();
    for (std::size_t i = 0; ok && i < s.size(); ++i) ok = want[i] < 0 || s[i] == want[i];
    if (!ok) fail(path, expected, "shape " + shape_text(s));
    return s;
  }

  template <class T>
  std::vector<T> read(const io::Hdf5Group& g, const std::string& rel) const {
    return g.open_dataset(rel).read<T>().data;
  }

  // Every value finite (the detectors' streams refuse NaN/Inf).
  void finite(const io::Hdf5Group& g, const std::string& rel, const std::vector<I>& shape, bool is_double) const {
    std::vector<double> v;
    if (is_double) {
      v = read<double>(g, rel);
    } else {
      const auto f = read<float>(g, rel);
      v.assign(f.begin(), f.end());
    }
    for (std::size_t i = 0; i < v.size(); ++i)
      if (!std::isfinite(v[i])) fail(g.path() + "/" + rel, "finite values (the detectors refuse NaN/Inf)",
                                     (std::isnan(v[i]) ? "NaN" : "Inf") + std::string(" at ") + index_text(shape, i));
  }

  static std::string index_text(const std::vector<I>& shape, std::size_t flat) {
    std::vector<I> idx(shape.size());
    for (std::size_t k = shape.size(); k-- > 0;) {
      const I d = std::max<I>(1, shape[k]);
      idx[k] = static_cast<I>(flat % static_cast<std::size_t>(d));
      flat /= static_cast<std::size_t>(d);
    }
    std::string out = "[";
    for (std::size_t k = 0; k < idx.size(); ++k) out += (k ? ", " : "") + std::to_string(idx[k]);
    return out + "]";
  }

  // An optional "columns" attribute of a dataset must list `names`.
  void columns(const io::Hdf5Group& g, const std::string& rel, const char* names) const {
    const io::Hdf5Dataset d = g.open_dataset(rel);
    if (!d.has_attr("columns")) return;
    const std::string have = str_attr(d, "columns", std::string("the column names ") + names);
    if (have != names) fail(attr_path(d, "columns"), std::string("\"") + names + "\" (the columns in this order)", "\"" + have + "\"");
  }

  const std::string& file() const { return file_; }

 private:
  std::string file_;
};

// Shapes that must agree between episodes (the detectors' step shapes).
struct Common {
  bool set = false;
  std::string first;  // the first episode's path
  std::vector<std::string> variants;
  std::map<std::string, std::vector<I>> step_shape;  // dataset -> shape without T
};

}  // namespace

std::vector<std::string> rollout_check_methods() {
  std::vector<std::string> out;
  for (const auto& m : method_table()) out.push_back(m.name);
  return out;
}

RolloutCheckSummary check_rollout_file(const std::string& path, const RolloutCheckOptions& options) {
  const auto& table = method_table();
  std::vector<const MethodNeeds*> wanted;
  for (const auto& name : options.methods) {
    auto it = std::find_if(table.begin(), table.end(), [&](const MethodNeeds& m) { return name == m.name; });
    if (it == table.end())
      throw std::invalid_argument("--methods: unknown method \"" + name + "\" (expected " + join(rollout_check_methods(), " | ") + ")");
    wanted.push_back(&*it);
  }
  const bool need_baselines = std::any_of(wanted.begin(), wanted.end(), [](const MethodNeeds* m) { return m->baselines; });
  const MethodNeeds* need_samples = nullptr;
  for (const auto* m : wanted)
    if (m->samples && !need_samples) need_samples = m;

  Checker c(path);
  RolloutCheckSummary sum;
  sum.path = path;
  auto f = io::Hdf5File::open(path, io::FileMode::kReadOnly);

  // root
  if (!f.has_attr("format") || c.describe_attr(f, "format") != "the string \"guard-rollouts\"")
    c.fail("/@format", "the string \"guard-rollouts\" (the file type)", c.describe_attr(f, "format"));
  if (!f.has_attr("version"))
    c.fail("/@version", "the integer schema version " + std::to_string(kRolloutSchemaVersion), "none (missing)");
  sum.version = static_cast<int>(c.int_attr(f, "version", std::numeric_limits<I>::min(), std::numeric_limits<I>::max(),
                                            "the schema version"));
  if (sum.version < kRolloutSchemaMinVersion || sum.version > kRolloutSchemaVersion)
    c.fail("/@version",
           "a schema version this guard reads (" + std::to_string(kRolloutSchemaMinVersion) + " or " +
               std::to_string(kRolloutSchemaVersion) + ")",
           std::to_string(sum.version));
  if (sum.version >= 2 && f.has_attr("fingerprint")) c.str_attr(f, "fingerprint", "the run fingerprint, JSON");
  if (!f.has_group("data"))
    c.fail("/data", "a group of episodes /data/ep_<index, 5 digits>", f.exists("data") ? "a dataset" : "nothing (missing)");
  const auto data = f.open_group("data");
  const auto names = io::list_records(data, "ep_");
  for (const auto& g : data.list_groups())
    if (g.rfind("ep_", 0) == 0 && std::find(names.begin(), names.end(), g) == names.end()) ++sum.skipped;
  if (names.empty())
    c.fail("/data", "at least one complete episode (a group ep_<index> with the attribute complete = 1)",
           "none" + (sum.skipped ? " (" + std::to_string(sum.skipped) + " ep_* groups without complete = 1)" : std::string()));

  Common common;
  std::map<I, std::pair<std::string, std::string>> task_names;  // id -> (name, first episode)
  std::map<std::string, std::pair<I, std::string>> task_ids;    // name -> (id, first episode)
  std::map<I, RolloutTaskSummary> tasks;
  bool all_baselines = true;
  std::string baselines_missing;  // first missing dataset, for the summary
  for (const auto& name : names) {
    const auto ep = data.open_group(name);
    const std::string ep_path = ep.path();
    // attributes
    c.int_attr(ep, "global_index", 0, 2147483647, "the episode's index in the collection");
    if (ep.has_attr("task_id")) {
      bool is_int = true;
      try {
        ep.attr_int64("task_id");
      } catch (const io::Hdf5Error&) {
        is_int = false;
      }
      if (!is_int)
        c.fail(c.attr_path(ep, "task_id"),
               common.set ? "an integer like the task_id of " + common.first + " (task ids are of one type: integer task indices)"
                          : std::string("an integer task index (task ids are of one type: integers; the name goes in task_name)"),
               c.describe_attr(ep, "task_id"));
    }
    const I task_id = c.int_attr(ep, "task_id", 0, 2147483647, "the task index");
    const std::string task_name = c.str_attr(ep, "task_name", "the task's name");
    c.str_attr(ep, "instruction", "the language instruction");
    c.int_attr(ep, "seed", std::numeric_limits<I>::min(), std::numeric_limits<I>::max(), "the episode seed");
    const I success = c.int_attr(ep, "success", 0, 1, "1 = success, 0 = failure");
    c.int_attr(ep, "length", 0, 2147483647, "control steps executed");
    const I T = c.int_attr(ep, "n_chunks", 0, 2147483647, "T, the chunk-generation steps");
    if (ep.has_attr("n_action_steps")) c.int_attr(ep, "n_action_steps", 0, 2147483647, "actions executed per chunk");
    if (ep.has_attr("image_size")) c.int_attr(ep, "image_size", 0, 1 << 16, "camera frame side");
    c.int_attr(ep, "sim_nonfinite_actions", std::numeric_limits<I>::min(), std::numeric_limits<I>::max(),
               "non-finite actions counted (0 when not simulated)");
    c.int_attr(ep, "sim_physics_warnings", std::numeric_limits<I>::min(), std::numeric_limits<I>::max(),
               "physics warnings counted (0 when not simulated)");
    {
      auto it = task_names.find(task_id);
      if (it != task_names.end() && it->second.first != task_name)
        c.fail(c.attr_path(ep, "task_name"),
               "\"" + it->second.first + "\", the task_name of task_id " + std::to_string(task_id) + " in " +
                   it->second.second + " (one name per task id)",
               "\"" + task_name + "\"");
      auto jt = task_ids.find(task_name);
      if (jt != task_ids.end() && jt->second.first != task_id)
        c.fail(c.attr_path(ep, "task_id"),
               std::to_string(jt->second.first) + ", the task_id of task_name \"" + task_name + "\" in " + jt->second.second +
                   " (one id per task name)",
               std::to_string(task_id));
      task_names.emplace(task_id, std::make_pair(task_name, ep_path));
      task_ids.emplace(task_name, std::make_pair(task_id, ep_path));
    }
    const std::string tsz = "T = " + std::to_string(T) + " (@n_chunks)";

    // guard/
    if (!ep.has_group("guard")) c.fail(ep_path + "/guard", "a group of GUARD's streams", "nothing (missing)");
    const auto gg = ep.open_group("guard");
    const auto kinds_shape = c.dataset(ep, "guard/kinds", DType::kUInt8, {-1}, "(N,)", "", "token kind of each cache position");
    const I N = kinds_shape[0];
    {
      const auto k = c.read<std::uint8_t>(ep, "guard/kinds");
      for (std::size_t i = 0; i < k.size(); ++i)
        if (k[i] > 3)
          c.fail(ep_path + "/guard/kinds", "token kinds 0 visual, 1 language, 2 other, 3 padding",
                 std::to_string(k[i]) + " at [" + std::to_string(i) + "]");
    }
    const std::string nsz = tsz + ", N = " + std::to_string(N) + " (guard/kinds)";
    c.dataset(ep, "guard/saliency", DType::kFloat32, {T, N}, "(T, N)", nsz, "KV-cache saliency");
    if (ep.exists("guard/embedding_saliency"))
      c.dataset(ep, "guard/embedding_saliency", DType::kFloat32, {T, N}, "(T, N)", nsz, "token-embedding saliency");
    const std::string vlist = c.str_attr(gg, "variants", "the probe variants, a comma list in recorded order");
    const auto variants = split_commas(vlist);
    for (const auto& v : variants)
      if (v.empty()) c.fail(c.attr_path(gg, "variants"), "a comma list of variant names without empty names", "\"" + vlist + "\"");
    if (std::find(variants.begin(), variants.end(), options.default_variant) == variants.end())
      c.fail(c.attr_path(gg, "variants"), "a list that includes \"" + options.default_variant + "\" (the variant behind GUARD's stream)",
             "\"" + vlist + "\"");
    if (common.set && variants != common.variants)
      c.fail(c.attr_path(gg, "variants"), "\"" + join(common.variants, ",") + "\", the variants of " + common.first +
                                              " (every episode records the same variants)",
             "\"" + vlist + "\"");
    for (const auto& v : variants) {
      if (!gg.has_group(v))
        c.fail(gg.path() + "/" + v, "the group of variant \"" + v + "\" (listed in @variants)", "nothing (missing)");
      const std::string p = "guard/" + v + "/";
      const auto fs = c.dataset(ep, p + "features", DType::kFloat64, {T, 7}, "(T, 7)", tsz, std::string("[") + kFeatureColumns + "]");
      c.columns(ep, p + "features", kFeatureColumns);
      c.finite(ep, p + "features", fs, true);
      {
        const auto x = c.read<double>(ep, p + "features");
        for (std::size_t i = 0; i < x.size(); ++i) {
          const std::size_t col = i % 7;
          if ((col == 5 || col == 6) && x[i] != 0.0 && x[i] != 1.0)
            c.fail(ep_path + "/" + p + "features", "0 or 1 in columns c (5) and b (6), the calibration and low-sensitivity flags",
                   std::to_string(x[i]) + " at " + Checker::index_text(fs, i));
        }
      }
      c.dataset(ep, p + "norms", DType::kFloat64, {T, 4}, "(T, 4)", tsz, "response norms");
      c.columns(ep, p + "norms", kNormColumns);
      c.dataset(ep, p + "selected_visual", DType::kInt32, {T, -1}, "(T, k_vis)", tsz, "ablated visual positions");
      c.dataset(ep, p + "selected_language", DType::kInt32, {T, -1}, "(T, k_lang)", tsz, "ablated language positions");
      c.dataset(ep, p + "ok", DType::kUInt8, {T}, "(T,)", tsz, "0 where the probe met non-finite values");
    }

    // baselines/ (tcp always; the five inputs of the baselines when present or asked for)
    if (!ep.has_group("baselines"))
      c.fail(ep_path + "/baselines", "a group holding at least tcp (every reader reads baselines/tcp)", "nothing (missing)");
    c.dataset(ep, "baselines/tcp", DType::kFloat32, {T, 3}, "(T, 3)", tsz, "end-effector position at each chunk step");
    bool have_all = true;
    for (const char* d : kBaselineDatasets)
      if (!ep.exists(std::string("baselines/") + d)) {
        if (have_all && baselines_missing.empty()) baselines_missing = ep_path + "/baselines/" + d;
        have_all = false;
      }
    auto same_step = [&](const std::string& rel, const std::vector<I>& shape) {
      const std::vector<I> step(shape.begin() + 1, shape.end());
      auto it = common.step_shape.find(rel);
      if (it == common.step_shape.end()) {
        common.step_shape[rel] = step;
      } else if (it->second != step) {
        std::vector<I> want{T};
        want.insert(want.end(), it->second.begin(), it->second.end());
        c.fail(ep_path + "/" + rel, "shape " + shape_text(want) + ", the step shape of " + common.first +
                                        " (steps have one shape in every episode)",
               "shape " + shape_text(shape));
      }
    };
    if (need_baselines || have_all) {
      const std::string why = need_baselines ? "needed by --methods" : "present, so checked";
      auto e = c.dataset(ep, "baselines/prefix_embedding", DType::kFloat32, {T, -1}, "(T, E)", tsz,
                         "pooled prefix embedding; " + why);
      c.finite(ep, "baselines/prefix_embedding", e, false);
      same_step("baselines/prefix_embedding", e);
      auto pv = c.dataset(ep, "baselines/pre_velocity", DType::kFloat32, {T, -1, -1}, "(T, K, W)", tsz,
                          "expert output before the velocity projection, chunk mean, per flow step; " + why);
      c.finite(ep, "baselines/pre_velocity", pv, false);
      same_step("baselines/pre_velocity", pv);
      auto ex = c.dataset(ep, "baselines/executed_chunk", DType::kFloat32, {T, -1, 4}, "(T, H, 4)", tsz,
                          "the executed chunk, simulator actions; " + why);
      c.finite(ep, "baselines/executed_chunk", ex, false);
      same_step("baselines/executed_chunk", ex);
      const I H = ex[1];
      const std::string hsz = tsz + ", H = " + std::to_string(H) + " (baselines/executed_chunk)";
      auto sc = c.dataset(ep, "baselines/sampled_chunks", DType::kFloat32, {T, -1, H, 4}, "(T, B, H, 4)", hsz,
                          "extra chunks from independent noise; " + why);
      c.finite(ep, "baselines/sampled_chunks", sc, false);
      same_step("baselines/sampled_chunks", sc);
      const I B = sc[1];
      auto se = c.dataset(ep, "baselines/sampled_ee", DType::kFloat32, {T, B, H, 3}, "(T, B, H, 3)",
                          hsz + ", B = " + std::to_string(B) + " (baselines/sampled_chunks)",
                          "end-effector positions of the sampled chunks; " + why);
      c.finite(ep, "baselines/sampled_ee", se, false);
      if (need_samples && B < 1)
        c.fail(ep_path + "/baselines/sampled_chunks",
               std::string("at least one sampled chunk (B >= 1; ") + need_samples->name + " reads " + need_samples->reads + ")",
               "shape " + shape_text(sc));
      if (!sum.baselines && have_all) {
        sum.embed_dim = e[1];
        sum.flow_steps = pv[1];
        sum.expert_width = pv[2];
        sum.horizon = H;
        sum.n_samples = B;
      }
    } else {
      // some of the five, none required: each present one must still be well formed
      const struct {
        const char* name;
        std::vector<I> shape;
        const char* label;
      } parts[] = {{"prefix_embedding", {T, -1}, "(T, E)"},
                   {"pre_velocity", {T, -1, -1}, "(T, K, W)"},
                   {"executed_chunk", {T, -1, 4}, "(T, H, 4)"},
                   {"sampled_chunks", {T, -1, -1, 4}, "(T, B, H, 4)"},
                   {"sampled_ee", {T, -1, -1, 3}, "(T, B, H, 3)"}};
      for (const auto& part : parts) {
        const std::string rel = std::string("baselines/") + part.name;
        if (!ep.exists(rel)) continue;
        const auto sh = c.dataset(ep, rel, DType::kFloat32, part.shape, part.label, tsz, "a baselines' input; present, so checked");
        c.finite(ep, rel, sh, false);
        same_step(rel, sh);
      }
    }
    all_baselines = all_baselines && have_all;

    c.dataset(ep, "timing_ms", DType::kFloat64, {T, 5}, "(T, 5)", tsz, "stage timings: sim, encode, sample_saliency, probe, baselines");
    if (ep.exists("monitor")) {
      if (!ep.has_group("monitor")) c.fail(ep_path + "/monitor", "a group (the online monitor's outputs)", "a dataset");
      c.dataset(ep, "monitor/q", DType::kFloat64, {T}, "(T,)", tsz, "score q_t");
      c.dataset(ep, "monitor/tau", DType::kFloat64, {T}, "(T,)", tsz, "band tau_t, NaN while calibrating");
      c.dataset(ep, "monitor/alarm", DType::kUInt8, {T}, "(T,)", tsz, "1 where q_t > tau_t");
      c.int_attr(ep.open_group("monitor"), "stopped_on_alarm", 0, 1, "1 when the episode ended at its first alarm");
    }
    if (ep.exists("obs")) {
      const auto a = c.dataset(ep, "obs/agentview_rgb", DType::kUInt8, {T, -1, -1, 3}, "(T, S, S, 3)", tsz, "camera frames");
      if (a[1] != a[2]) c.fail(ep_path + "/obs/agentview_rgb", "square frames (T, S, S, 3)", "shape " + shape_text(a));
      c.dataset(ep, "obs/eye_in_hand_rgb", DType::kUInt8, {T, a[1], a[1], 3}, "(T, S, S, 3)",
                tsz + ", S = " + std::to_string(a[1]) + " (obs/agentview_rgb)", "camera frames");
    }

    if (!common.set) {
      common.set = true;
      common.first = ep_path;
      common.variants = variants;
    }
    ++sum.episodes;
    sum.successes += static_cast<int>(success);
    auto& ts = tasks[task_id];
    ts.task_id = static_cast<int>(task_id);
    ts.name = task_name;
    ++ts.episodes;
    ts.successes += static_cast<int>(success);
  }
  if (need_baselines && !all_baselines) c.fail(baselines_missing, "the dataset (needed by --methods)", "nothing (missing)");
  sum.baselines = all_baselines;
  if (!all_baselines) sum.embed_dim = sum.flow_steps = sum.expert_width = sum.horizon = sum.n_samples = 0;
  sum.variants = common.variants;
  for (auto& kv : tasks) sum.tasks.push_back(kv.second);
  for (const auto& m : table) {
    if (m.baselines && !all_baselines) {
      sum.unfed[m.name] = "no baselines' inputs (" + baselines_missing + " is missing)";
    } else if (m.samples && sum.n_samples < 1) {
      sum.unfed[m.name] = std::string("no sampled chunks (B = 0); it reads ") + m.reads;
    } else if (m.baselines && std::string(m.reads).find("prefix_embedding") != std::string::npos && sum.embed_dim < 1) {
      sum.unfed[m.name] = "zero-width baselines/prefix_embedding (E = 0: recorded without the policy's features)";
    } else if (m.baselines && std::string(m.reads).find("pre_velocity") != std::string::npos &&
               (sum.flow_steps < 1 || sum.expert_width < 1)) {
      sum.unfed[m.name] = "zero-width baselines/pre_velocity (K = " + std::to_string(sum.flow_steps) + ", W = " +
                          std::to_string(sum.expert_width) + ": recorded without the policy's features)";
    } else {
      sum.methods.push_back(m.name);
    }
  }
  for (const auto* m : wanted)
    if (sum.unfed.count(m->name))
      throw RolloutSchemaError(path + ": --methods " + m->name + ": expected a file that feeds it, found " +
                               sum.unfed.at(m->name));
  return sum;
}

std::string RolloutCheckSummary::text() const {
  std::ostringstream os;
  const int failures = episodes - successes;
  os << path << ": a guard rollout file, schema version " << version << "\n";
  os << "episodes: " << episodes << " (" << successes << " successes, " << failures << " failures)";
  if (skipped) os << "; " << skipped << " incomplete ep_* groups skipped";
  os << "\n";
  os << "tasks: " << tasks.size() << "\n";
  for (const auto& t : tasks)
    os << "  " << t.task_id << " " << t.name << ": " << t.episodes << " episodes, " << t.successes << " successes, "
       << (t.episodes - t.successes) << " failures\n";
  os << "variants: " << join(variants) << "\n";
  if (baselines)
    os << "baselines' inputs: embedding E = " << embed_dim << ", pre_velocity K = " << flow_steps << " x W = " << expert_width
       << ", executed chunk H = " << horizon << ", sampled chunks B = " << n_samples << "\n";
  else
    os << "baselines' inputs: not in every episode\n";
  os << "methods it can feed: " << join(methods) << "\n";
  std::map<std::string, std::vector<std::string>> by_reason;  // one line per reason, methods in table order
  for (const auto& m : rollout_check_methods())
    if (unfed.count(m)) by_reason[unfed.at(m)].push_back(m);
  for (const auto& kv : by_reason) os << "cannot feed " << join(kv.second) << ": " << kv.first << "\n";
  return os.str();
}

}  // namespace guard::rollout
