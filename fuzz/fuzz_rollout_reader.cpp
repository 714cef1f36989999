// libFuzzer target: the rollout-file reader guard::rollout::read_episode
// (src/rollout/episode_record.cpp over guard_io's HDF5 wrapper).
//
// Structure-aware: raw bytes are never handed to libhdf5 (its own parser is not
// ours). FuzzedDataProvider chooses an episode (dimensions T, N, variants, k_vis,
// k_lang, embed/flow/expert widths, samples, horizon, images), write_episode
// writes it into a fresh HDF5 file in /dev/shm (the wrapper opens files by path
// only), and then up to 8 fuzz-chosen edits are made with the HDF5 C API:
//   * delete an attribute, or rewrite it with another type or value (int64
//     extremes, doubles incl. NaN, strings, int32/uint8/float scalars, arrays);
//   * delete a dataset or group, replace a dataset by one of another dtype
//     (incl. int16, uint16, int8, strings), rank (0-4) and shape, or by a group,
//     replace a group by a dataset;
//   * declare huge extents (chunked, unlimited, no chunk written: a file of a
//     few KB that claims up to 2^64 elements);
//   * rewrite the "variants" list (duplicates, empty names, paths, unknown names).
// Then read_episode runs on the group. It must either return a record whose
// problems() is empty or throw guard::io::Hdf5Error. Findings (abort): any other
// exception (std::bad_alloc included), a returned record with problems(), a crash,
// an ASan/UBSan report, a leak, or an allocation over libFuzzer's -malloc_limit_mb.
// With GUARD_FUZZ_STRICT=1 in the environment it also checks that the record's
// counters equal the file's attributes (no silent narrowing of int64 to int).
#include <fuzzer/FuzzedDataProvider.h>
#include <hdf5.h>
#include <unistd.h>

#include <cmath>
#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <exception>
#include <limits>
#include <string>
#include <vector>

#include "guard/io/hdf5.h"
#include "guard/rollout/episode_record.h"

namespace {

using guard::io::Hdf5Error;
using guard::io::Hdf5File;
using guard::rollout::EpisodeRecord;
using I = std::int64_t;

// What the harness did to the current input's file (printed with a finding).
std::vector<std::string> g_trace;

[[noreturn]] void finding(const std::string& what) {
  for (const auto& t : g_trace) std::fprintf(stderr, "fuzz_rollout_reader: edit: %s\n", t.c_str());
  std::fprintf(stderr, "fuzz_rollout_reader: FINDING: %s\n", what.c_str());
  std::fflush(stderr);
  std::abort();
}

const std::string& temp_path() {
  static const std::string path = [] {
    const char* env = std::getenv("GUARD_FUZZ_TMPDIR");  // scripts/fuzz.sh: its work dir in /dev/shm
    const char* dir = env && *env ? env : access("/dev/shm", W_OK) == 0 ? "/dev/shm" : "/tmp";
    return std::string(dir) + "/guard_fuzz_rollout_" + std::to_string(getpid()) + ".h5";
  }();
  return path;
}

struct TempFileRemover {
  ~TempFileRemover() { std::remove(temp_path().c_str()); }
} remover;

const bool kStrict = [] {
  const char* s = std::getenv("GUARD_FUZZ_STRICT");
  return s && *s && *s != '0';
}();

// ------------------------------------------------------------------ the record

EpisodeRecord make_record(FuzzedDataProvider& p) {
  EpisodeRecord r;
  r.global_index = p.ConsumeIntegralInRange<int>(0, 99999);
  r.task_name = p.ConsumeRandomLengthString(12);
  r.task_id = p.ConsumeIntegralInRange<int>(-2, 12);
  r.instruction = p.ConsumeRandomLengthString(24);
  r.seed = p.ConsumeIntegral<std::uint64_t>();
  r.success = p.ConsumeBool();
  r.length = p.ConsumeIntegralInRange<int>(0, 400);
  const int T = p.ConsumeIntegralInRange<int>(0, 4);
  r.n_chunks = T;
  r.n_action_steps = p.ConsumeIntegralInRange<int>(0, 8);
  const int N = p.ConsumeIntegralInRange<int>(0, 6);
  r.n_positions = N;
  r.kinds.assign(static_cast<std::size_t>(N), 0);
  for (int i = 0; i < N; ++i) r.kinds[static_cast<std::size_t>(i)] = static_cast<std::uint8_t>(i % 3);
  r.saliency.assign(static_cast<std::size_t>(T * N), 0.25f);
  if (p.ConsumeBool()) r.embedding_saliency.assign(static_cast<std::size_t>(T * N), 0.5f);
  static const char* const kNames[] = {"top", "random", "least", "top_s1", "a b", "x"};
  const int n_var = p.ConsumeIntegralInRange<int>(0, 2);
  for (int v = 0; v < n_var; ++v) {
    guard::rollout::VariantStream s;
    s.name = kNames[p.ConsumeIntegralInRange<int>(0, 5)];
    bool dup = false;
    for (const auto& o : r.variants) dup = dup || o.name == s.name;
    if (dup) continue;
    s.k_vis = p.ConsumeIntegralInRange<int>(0, 3);
    s.k_lang = p.ConsumeIntegralInRange<int>(0, 3);
    s.features.assign(static_cast<std::size_t>(T * 7), 1.0);
    s.norms.assign(static_cast<std::size_t>(T * 4), 2.0);
    s.selected_visual.assign(static_cast<std::size_t>(T * s.k_vis), 1);
    s.selected_language.assign(static_cast<std::size_t>(T * s.k_lang), 2);
    s.ok.assign(static_cast<std::size_t>(T), 1);
    s.warnings.nonfinite_cache = p.ConsumeIntegralInRange<int>(0, 2);
    r.variants.push_back(std::move(s));
  }
  r.embed_dim = p.ConsumeIntegralInRange<int>(0, 4);
  r.flow_steps = p.ConsumeIntegralInRange<int>(0, 3);
  r.expert_width = p.ConsumeIntegralInRange<int>(0, 3);
  r.n_samples = p.ConsumeIntegralInRange<int>(0, 2);
  r.horizon = p.ConsumeIntegralInRange<int>(0, 3);
  r.prefix_embedding.assign(static_cast<std::size_t>(T * r.embed_dim), 0.1f);
  r.pre_velocity.assign(static_cast<std::size_t>(T * r.flow_steps * r.expert_width), 0.2f);
  r.sampled_chunks.assign(static_cast<std::size_t>(T * r.n_samples * r.horizon * 4), 0.3f);
  r.sampled_ee.assign(static_cast<std::size_t>(T * r.n_samples * r.horizon * 3), 0.4f);
  r.executed_chunk.assign(static_cast<std::size_t>(T * r.horizon * 4), 0.5f);
  r.tcp.assign(static_cast<std::size_t>(T * 3), 0.6f);
  r.timing_ms.assign(static_cast<std::size_t>(T * guard::rollout::kNumTimings), 1.5);
  r.image_size = p.ConsumeIntegralInRange<int>(0, 3);
  if (p.ConsumeBool()) {
    const auto n = static_cast<std::size_t>(T * r.image_size * r.image_size * 3);
    r.agentview_rgb.assign(n, 7);
    r.eye_in_hand_rgb.assign(n, 9);
  }
  r.sim_nonfinite_actions = p.ConsumeIntegralInRange<I>(0, 3);
  r.sim_physics_warnings = p.ConsumeIntegralInRange<I>(0, 3);
  return r;
}

// ------------------------------------------------------------------ raw edits

// Objects addressed by the edits, relative to the episode group.
std::vector<std::string> object_paths(const EpisodeRecord& r) {
  std::vector<std::string> out = {".",
                                  "guard",
                                  "guard/kinds",
                                  "guard/saliency",
                                  "guard/embedding_saliency",
                                  "baselines",
                                  "baselines/prefix_embedding",
                                  "baselines/pre_velocity",
                                  "baselines/sampled_chunks",
                                  "baselines/sampled_ee",
                                  "baselines/executed_chunk",
                                  "baselines/tcp",
                                  "timing_ms",
                                  "obs",
                                  "obs/agentview_rgb",
                                  "obs/eye_in_hand_rgb"};
  std::vector<std::string> names;
  for (const auto& v : r.variants) names.push_back(v.name);
  if (names.empty()) names.push_back("top");
  for (const auto& n : names)
    for (const char* leaf : {"", "/features", "/norms", "/selected_visual", "/selected_language", "/ok"})
      out.push_back("guard/" + n + leaf);
  return out;
}

const char* const kAttrNames[] = {"global_index", "task_name",     "task_id",  "instruction",
                                  "seed",         "success",       "length",   "n_chunks",
                                  "n_action_steps", "image_size",  "sim_nonfinite_actions",
                                  "sim_physics_warnings", "complete", "variants", "warnings", "columns"};

I pick_int64(FuzzedDataProvider& p) {
  static const I kValues[] = {0, 1, -1, 2, 3, 7, 255, 256, 65535, 2147483647, 2147483648LL, -2147483648LL,
                              -2147483649LL, 4294967296LL, 4294967297LL, std::numeric_limits<I>::max(),
                              std::numeric_limits<I>::min()};
  if (p.ConsumeBool()) return p.PickValueInArray(kValues);
  return p.ConsumeIntegral<I>();
}

std::uint64_t pick_extent(FuzzedDataProvider& p, bool huge) {
  if (!huge) return p.ConsumeIntegralInRange<std::uint64_t>(0, 6);
  static const std::uint64_t kValues[] = {0, 1, 2, 3, 7, 1ull << 20, 1ull << 31, 1ull << 32, (1ull << 32) + 1,
                                          1ull << 33, 1ull << 40, 1ull << 62, 0xAAAAAAAAAAAAAAABull,
                                          0xFFFFFFFFFFFFFFFEull};
  if (p.ConsumeBool()) return p.PickValueInArray(kValues);
  return p.ConsumeIntegral<std::uint64_t>();
}

struct H {  // minimal owner for raw ids in the harness
  hid_t id;
  void (*close)(hid_t);
  ~H() {
    if (id >= 0) close(id);
  }
};
void close_type(hid_t id) { H5Tclose(id); }
void close_space(hid_t id) { H5Sclose(id); }
void close_plist(hid_t id) { H5Pclose(id); }
void close_attr(hid_t id) { H5Aclose(id); }
void close_dset(hid_t id) { H5Dclose(id); }
void close_group(hid_t id) { H5Gclose(id); }

// The dtype (0 f32, 1 f64, 2 i32, 4 u8) and rank read_episode expects at a path; false for groups.
bool expected(const std::string& path, int* type, int* rank) {
  auto ends = [&](const char* leaf) {
    const std::string l = leaf;
    return path.size() >= l.size() && path.compare(path.size() - l.size(), l.size(), l) == 0;
  };
  struct E { const char* leaf; int type, rank; } table[] = {
      {"guard/kinds", 4, 1}, {"saliency", 0, 2}, {"/features", 1, 2}, {"/norms", 1, 2},
      {"/selected_visual", 2, 2}, {"/selected_language", 2, 2}, {"/ok", 4, 1},
      {"prefix_embedding", 0, 2}, {"pre_velocity", 0, 3}, {"sampled_chunks", 0, 4}, {"sampled_ee", 0, 4},
      {"executed_chunk", 0, 3}, {"tcp", 0, 2}, {"timing_ms", 1, 2}, {"_rgb", 4, 4}};
  for (const auto& e : table)
    if (ends(e.leaf)) {
      *type = e.type;
      *rank = e.rank;
      return true;
    }
  return false;
}

// A fuzz-chosen stored type (the five the wrapper reads, and some it does not);
// `prefer` (0-10, or -1) is the expected one, picked half of the time.
hid_t pick_type(FuzzedDataProvider& p, bool* owned, int prefer) {
  *owned = false;
  const int choice = prefer >= 0 && p.ConsumeBool() ? prefer : p.ConsumeIntegralInRange<int>(0, 10);
  switch (choice) {
    case 0: return H5T_IEEE_F32LE;
    case 1: return H5T_IEEE_F64LE;
    case 2: return H5T_STD_I32LE;
    case 3: return H5T_STD_I64LE;
    case 4: return H5T_STD_U8LE;
    case 5: return H5T_STD_I16LE;
    case 6: return H5T_STD_U16LE;
    case 7: return H5T_STD_I8LE;
    case 8: return H5T_IEEE_F32BE;
    case 9: return H5T_STD_U64LE;
    default: {
      hid_t s = H5Tcopy(H5T_C_S1);
      H5Tset_size(s, H5T_VARIABLE);
      *owned = true;
      return s;
    }
  }
}

void set_attr(hid_t group, const std::string& obj, const std::string& name, FuzzedDataProvider& p) {
  H5Adelete_by_name(group, obj.c_str(), name.c_str(), H5P_DEFAULT);
  const int kind = p.ConsumeIntegralInRange<int>(0, 6);
  static const char* const kKinds[] = {"int64", "float64", "vlen string", "fixed string", "int32", "float32",
                                       "int64 array"};
  g_trace.push_back("attr " + obj + " @" + name + " := " + kKinds[kind]);
  H space{kind == 6 ? -1 : H5Screate(H5S_SCALAR), close_space};
  if (kind == 6) {  // a 1-d array of int64 where a scalar is expected
    const hsize_t n = p.ConsumeIntegralInRange<hsize_t>(0, 3);
    space.id = n == 0 ? H5Screate(H5S_NULL) : H5Screate_simple(1, &n, nullptr);
  }
  auto write = [&](hid_t ftype, hid_t mtype, const void* v) {
    H a{H5Acreate_by_name(group, obj.c_str(), name.c_str(), ftype, space.id, H5P_DEFAULT, H5P_DEFAULT, H5P_DEFAULT),
        close_attr};
    if (a.id >= 0 && v) H5Awrite(a.id, mtype, v);
  };
  switch (kind) {
    case 0: {
      const I v = pick_int64(p);
      g_trace.back() += " " + std::to_string(v);
      write(H5T_STD_I64LE, H5T_NATIVE_INT64, &v);
      break;
    }
    case 1: {
      static const double kD[] = {0.0, -1.0, 1.5, 1e300, -1e300, NAN, INFINITY, -INFINITY, 2147483648.0, 9.3e18};
      const double v = p.ConsumeBool() ? p.PickValueInArray(kD) : p.ConsumeFloatingPoint<double>();
      write(H5T_IEEE_F64LE, H5T_NATIVE_DOUBLE, &v);
      break;
    }
    case 2: {
      static const char* const kS[] = {"", ",", "top", "top,top", "top,,random", "/", ".", "..", "/data",
                                       "guard", "top/features", "random,top", "a b,x", "none"};
      std::string s = p.ConsumeBool() ? std::string(p.PickValueInArray(kS)) : p.ConsumeRandomLengthString(20);
      H t{H5Tcopy(H5T_C_S1), close_type};
      H5Tset_size(t.id, H5T_VARIABLE);
      H5Tset_cset(t.id, H5T_CSET_UTF8);
      const char* c = s.c_str();
      write(t.id, t.id, &c);
      break;
    }
    case 3: {  // fixed-length string
      std::string s = p.ConsumeRandomLengthString(8);
      H t{H5Tcopy(H5T_C_S1), close_type};
      H5Tset_size(t.id, s.size() + 1);
      write(t.id, t.id, s.c_str());
      break;
    }
    case 4: {
      const std::int32_t v = static_cast<std::int32_t>(pick_int64(p));
      write(H5T_STD_I32LE, H5T_NATIVE_INT32, &v);
      break;
    }
    case 5: {
      const float v = p.ConsumeFloatingPoint<float>();
      write(H5T_IEEE_F32LE, H5T_NATIVE_FLOAT, &v);
      break;
    }
    case 6: {
      const I v[3] = {pick_int64(p), 1, 2};
      write(H5T_STD_I64LE, H5T_NATIVE_INT64, v);
      break;
    }
  }
}

// Replaces (or creates) the object at path by a dataset of fuzz-chosen type and shape.
void put_dataset(hid_t group, const std::string& path, FuzzedDataProvider& p) {
  H5Ldelete(group, path.c_str(), H5P_DEFAULT);
  int want_type = -1, want_rank = -1;
  expected(path, &want_type, &want_rank);
  bool owned = false;
  const hid_t ftype = pick_type(p, &owned, want_type);
  H type_owner{owned ? ftype : -1, close_type};
  const int rank = want_rank >= 0 && p.ConsumeBool() ? want_rank : p.ConsumeIntegralInRange<int>(0, 4);
  const bool huge = p.ConsumeIntegralInRange<int>(0, 3) == 0;  // sparse, declared extents only
  std::vector<hsize_t> dims(static_cast<std::size_t>(rank));
  for (auto& d : dims) d = pick_extent(p, huge);
  if (huge)
    for (auto& d : dims)
      if (d >= H5S_UNLIMITED) d = H5S_UNLIMITED - 1;
  H space{rank == 0 ? H5Screate(H5S_SCALAR) : -1, close_space};
  H dcpl{H5Pcreate(H5P_DATASET_CREATE), close_plist};
  if (rank > 0) {
    std::vector<hsize_t> maxdims(dims.size(), huge ? H5S_UNLIMITED : 0);
    if (!huge) maxdims = dims;
    space.id = H5Screate_simple(rank, dims.data(), maxdims.data());
    if (huge) {
      std::vector<hsize_t> chunk(dims.size(), 1);
      H5Pset_chunk(dcpl.id, rank, chunk.data());
    }
  }
  H lcpl{H5Pcreate(H5P_LINK_CREATE), close_plist};
  H5Pset_create_intermediate_group(lcpl.id, 1);
  H ds{H5Dcreate2(group, path.c_str(), ftype, space.id, lcpl.id, dcpl.id, H5P_DEFAULT), close_dset};
  {
    std::string d;
    for (auto x : dims) d += (d.empty() ? "" : ", ") + std::to_string(x);
    char tn[16];
    std::snprintf(tn, sizeof tn, "%zu-byte", H5Tget_size(ftype));
    g_trace.push_back("dataset " + path + ": " + (owned ? "string" : tn) + " class " +
                      std::to_string(static_cast<int>(H5Tget_class(ftype))) + " shape [" + d + "]" +
                      (huge ? " sparse (chunked, nothing written)" : "") + (ds.id < 0 ? " (HDF5 refused it)" : ""));
  }
  if (ds.id < 0 || huge || owned) return;  // strings and sparse datasets: no data written
  std::size_t n = 1;
  for (auto d : dims) n *= static_cast<std::size_t>(d);
  const std::size_t bytes = n * H5Tget_size(ftype);
  std::vector<std::uint8_t> buf(bytes);
  const auto fill = p.ConsumeBytes<std::uint8_t>(std::min<std::size_t>(bytes, 64));
  for (std::size_t i = 0; i < bytes && !fill.empty(); ++i) buf[i] = fill[i % fill.size()];
  if (n > 0) H5Dwrite(ds.id, ftype, H5S_ALL, H5S_ALL, H5P_DEFAULT, buf.data());
}

void edit(hid_t group, const EpisodeRecord& r, FuzzedDataProvider& p) {
  const auto paths = object_paths(r);
  const std::string path = paths[p.ConsumeIntegralInRange<std::size_t>(0, paths.size() - 1)];
  int op = p.ConsumeIntegralInRange<int>(0, 7);
  if (op >= 6) op = 4;  // replacing datasets is the richest edit: 3 of 8
  static const char* const kOps[] = {"delete attr", "rewrite attr", "rewrite episode attr", "delete link",
                                     "replace by dataset", "replace by group"};
  g_trace.push_back(std::string(kOps[op]) + " at " + path);
  switch (op) {
    case 0:  // delete an attribute
      H5Adelete_by_name(group, path.c_str(), p.PickValueInArray(kAttrNames), H5P_DEFAULT);
      break;
    case 1:  // rewrite an attribute of an object
      set_attr(group, path, p.PickValueInArray(kAttrNames), p);
      break;
    case 2:  // rewrite an episode attribute (the most used edit: mostly on ".")
      set_attr(group, ".", p.PickValueInArray(kAttrNames), p);
      break;
    case 3:  // delete a link
      if (path != ".") H5Ldelete(group, path.c_str(), H5P_DEFAULT);
      break;
    case 4:  // a dataset of another type/rank/shape (or in place of a group)
      if (path != ".") put_dataset(group, path, p);
      break;
    case 5: {  // a group in place of a dataset
      if (path == ".") break;
      H5Ldelete(group, path.c_str(), H5P_DEFAULT);
      H lcpl{H5Pcreate(H5P_LINK_CREATE), close_plist};
      H5Pset_create_intermediate_group(lcpl.id, 1);
      H g{H5Gcreate2(group, path.c_str(), lcpl.id, H5P_DEFAULT, H5P_DEFAULT), close_group};
      break;
    }
  }
  H5Eclear2(H5E_DEFAULT);
}

// Reads an int64 attribute with the wrapper, or returns false.
bool file_attr(const guard::io::Hdf5Group& g, const char* key, I* out) {
  try {
    if (!g.has_attr(key)) return false;
    *out = g.attr_int64(key);
    return true;
  } catch (const Hdf5Error&) {
    return false;
  }
}

}  // namespace

extern "C" int LLVMFuzzerTestOneInput(const std::uint8_t* data, std::size_t size) {
  FuzzedDataProvider p(data, size);
  g_trace.clear();
  const EpisodeRecord rec = make_record(p);
  const std::string group_path = "/data/" + guard::rollout::episode_group_name(rec.global_index);
  try {
    auto f = Hdf5File::open(temp_path(), guard::io::FileMode::kCreate);
    auto d = f.create_group("data");
    guard::rollout::write_episode(d, rec);
    auto g = f.open_group(group_path);
    const int n_edits = p.ConsumeIntegralInRange<int>(0, 8);
    for (int i = 0; i < n_edits && p.remaining_bytes() > 0; ++i) edit(g.id(), rec, p);
    f.close();
  } catch (const std::exception& e) {
    finding(std::string("writing the episode failed (harness or writer): ") + e.what());
  }

  try {
    auto f = Hdf5File::open(temp_path(), guard::io::FileMode::kReadOnly);
    auto g = f.open_group(group_path);
    EpisodeRecord r;
    try {
      r = guard::rollout::read_episode(g);
    } catch (const Hdf5Error&) {
      return 0;  // the documented failure
    } catch (const std::exception& e) {
      finding(std::string("read_episode threw a non-Hdf5Error exception: ") + e.what());
    } catch (...) {
      finding("read_episode threw a non-std exception");
    }
    const auto problems = r.problems();
    if (!problems.empty()) finding("read_episode returned a record with problems: " + problems.front());
    if (kStrict) {
      struct Field { const char* key; I value; } fields[] = {
          {"global_index", r.global_index}, {"task_id", r.task_id}, {"length", r.length},
          {"n_chunks", r.n_chunks}, {"n_action_steps", r.n_action_steps}};
      for (const auto& fl : fields) {
        I v = 0;
        if (file_attr(g, fl.key, &v) && v != fl.value)
          finding(std::string("strict: attribute ") + fl.key + " = " + std::to_string(v) + " read as " +
                  std::to_string(fl.value));
      }
      if (r.n_chunks < 0 || r.length < 0) finding("strict: negative n_chunks or length accepted");
    }
  } catch (const Hdf5Error& e) {
    finding(std::string("reopening the file the harness wrote failed: ") + e.what());
  }
  return 0;
}
