// libFuzzer target: the LeRobot checkpoint-folder parser, torch-free
// (src/policies/smolvla/checkpoint_config.cpp and config.cpp, compiled into
// this binary on their own): read_smolvla_config (config.json, the
// model.safetensors header and metadata), read_normalizer_stats (the
// processor files and their normaliser state files) and find_tokenizer_file
// (the tokenizer step of policy_preprocessor.json).
//
// Input: up to six sections separated by the line "%%" ("\n%%\n"), in order
//   0 config.json                          (text, written as is)
//   1 model.safetensors                    (a spec, see below)
//   2 policy_preprocessor.json             (text)
//   3 policy_preprocessor_step_0_normalizer_processor.safetensors     (a spec)
//   4 policy_postprocessor.json            (text)
//   5 policy_postprocessor_step_0_unnormalizer_processor.safetensors  (a spec)
// A missing section is a missing file. A safetensors spec is either the file's
// raw bytes, or (when it parses as a JSON object) a header whose entries may
// leave out "data_offsets": the harness then lays the tensors out one after
// another (product(shape) x dtype size, when that is computable), writes an
// entry's optional "data" array (numbers, or "nan"/"inf"/"-inf") as F32 values,
// and extends the file with zeros to the end of the data (sparse, at most
// 64 MiB for the model, 1 MiB for a state file; past that the file is cut short).
// Keys starting with "$V." / "$E." stand for "model.vlm_with_expert.vlm.model." /
// "model.vlm_with_expert.lm_expert.". Anything else in an entry (wrong dtypes,
// shapes of any JSON type, explicit offsets) is passed through to the reader.
//
// Findings (abort):
//   * any exception other than std::runtime_error (io::SafetensorsError is one):
//     both functions document one-line runtime_errors naming the file and field;
//   * an accepted config with problems(), or with a size outside [1, 2^20]
//     (0 allowed for n_cameras and self_attn_every_n_layers; the bound every
//     size of config.json and the metadata has);
//   * accepted normaliser statistics with problems(), or a declared
//     (non-IDENTITY) state/action feature without that mode and statistics of
//     the config's dimension;
//   * with GUARD_FUZZ_STRICT=1 also an error message that is not one line;
// GUARD_FUZZ_VERBOSE=1 prints every error message (what a seed exercises).
//   * crashes, ASan/UBSan reports, leaks, timeouts (libFuzzer -timeout).
// The processor files are read under the accepted config, or, when the config
// is refused, under a fixed one (the shipped policy's keys and sizes), so they
// are fuzzed either way.
#include <fcntl.h>
#include <unistd.h>

#include <nlohmann/json.hpp>

#include <cmath>
#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <exception>
#include <filesystem>
#include <limits>
#include <stdexcept>
#include <string>
#include <vector>

#include "guard/io/safetensors.h"
#include "guard/policies/smolvla/checkpoint_config.h"
#include "guard/policies/smolvla/config.h"

namespace {

namespace fs = std::filesystem;
using json = nlohmann::json;
using namespace guard::smolvla;

[[noreturn]] void finding(const std::string& what) {
  std::fprintf(stderr, "fuzz_lerobot_config: FINDING: %s\n", what.c_str());
  std::fflush(stderr);
  std::abort();
}

bool env_flag(const char* name) {
  const char* s = std::getenv(name);
  return s && *s && std::string(s) != "0";
}
const bool kStrict = env_flag("GUARD_FUZZ_STRICT");
const bool kVerbose = env_flag("GUARD_FUZZ_VERBOSE");  // print each error (to read what a seed exercises)

const std::string& folder() {
  // Never destroyed (the remover below runs at exit, after function statics are gone).
  static const std::string* path = [] {
    const char* env = std::getenv("GUARD_FUZZ_TMPDIR");  // scripts/fuzz.sh: its work dir in /dev/shm
    const char* dir = env && *env ? env : access("/dev/shm", W_OK) == 0 ? "/dev/shm" : "/tmp";
    auto* p = new std::string(std::string(dir) + "/guard_fuzz_lerobot_" + std::to_string(getpid()));
    fs::create_directories(*p);
    return p;
  }();
  return *path;
}

struct FolderRemover {
  ~FolderRemover() {
    std::error_code ec;
    fs::remove_all(folder(), ec);
  }
} remover;

const char* const kFiles[] = {"config.json",
                              "model.safetensors",
                              "policy_preprocessor.json",
                              "policy_preprocessor_step_0_normalizer_processor.safetensors",
                              "policy_postprocessor.json",
                              "policy_postprocessor_step_0_unnormalizer_processor.safetensors"};
constexpr int kNumFiles = 6;

std::vector<std::string> split_sections(const std::string& in) {
  static const std::string sep = "\n%%\n";
  std::vector<std::string> out;
  std::size_t pos = 0;
  while (static_cast<int>(out.size()) < kNumFiles) {
    const std::size_t next = in.find(sep, pos);
    if (next == std::string::npos) {
      out.push_back(in.substr(pos));
      break;
    }
    out.push_back(in.substr(pos, next - pos));
    pos = next + sep.size();
  }
  return out;
}

void write_file(const std::string& path, const std::string& bytes, std::uint64_t length) {
  const int fd = ::open(path.c_str(), O_WRONLY | O_CREAT | O_TRUNC, 0600);
  if (fd < 0) finding("harness: cannot create " + path);
  const std::size_t n = std::min<std::uint64_t>(bytes.size(), length);
  if (n > 0 && ::write(fd, bytes.data(), n) != static_cast<ssize_t>(n)) finding("harness: cannot write " + path);
  if (::ftruncate(fd, static_cast<off_t>(length)) != 0) finding("harness: cannot extend " + path);
  ::close(fd);
}

std::string expand_key(const std::string& k) {
  if (k.rfind("$V.", 0) == 0) return "model.vlm_with_expert.vlm.model." + k.substr(3);
  if (k.rfind("$E.", 0) == 0) return "model.vlm_with_expert.lm_expert." + k.substr(3);
  return k;
}

// product(shape) x dtype size when shape is an array of non-negative integers
// and the dtype is known, without overflow past 2^50; false otherwise.
bool entry_bytes(const json& e, std::uint64_t* out) {
  if (!e.contains("shape") || !e["shape"].is_array()) return false;
  const std::string dtype = e.contains("dtype") && e["dtype"].is_string() ? e["dtype"].get<std::string>() : "F32";
  std::uint64_t n = guard::io::st_dtype_size(dtype);
  if (n == 0) return false;
  for (const auto& d : e["shape"]) {
    if (!d.is_number_unsigned()) {
      if (d.is_number_integer() && d.get<std::int64_t>() == 0) {
        n = 0;
        continue;
      }
      return false;
    }
    const std::uint64_t v = d.get<std::uint64_t>();
    if (v == 0) {
      n = 0;
      continue;
    }
    if (n != 0 && v > (std::uint64_t{1} << 50) / n) return false;
    n *= v;
  }
  *out = n;
  return true;
}

float data_value(const json& v) {
  if (v.is_number()) return v.get<float>();
  if (v.is_string()) {
    const std::string s = v.get<std::string>();
    if (s == "nan") return std::numeric_limits<float>::quiet_NaN();
    if (s == "inf") return std::numeric_limits<float>::infinity();
    if (s == "-inf") return -std::numeric_limits<float>::infinity();
  }
  return 0.0f;
}

// Writes a safetensors spec (see the top of the file) to path.
void write_safetensors_spec(const std::string& path, const std::string& spec, std::uint64_t max_data) {
  json j = json::parse(spec, nullptr, /*allow_exceptions=*/false);
  if (j.is_discarded() || !j.is_object()) {
    write_file(path, spec, spec.size());
    return;
  }
  json header = json::object();
  std::string data;
  std::uint64_t end = 0;
  for (auto it = j.begin(); it != j.end(); ++it) {
    if (it.key() == "__metadata__") {
      header[it.key()] = it.value();
      continue;
    }
    json e = it.value();
    if (e.is_object() && !e.contains("data_offsets")) {
      std::uint64_t bytes = 0;
      if (!entry_bytes(e, &bytes)) bytes = 0;
      e["data_offsets"] = json::array({end, end + bytes});
      if (e.contains("data") && e["data"].is_array() && end + bytes <= max_data) {
        const std::string dtype = e.contains("dtype") && e["dtype"].is_string() ? e["dtype"].get<std::string>() : "F32";
        if (dtype == "F32") {
          data.resize(end + bytes, '\0');
          std::size_t i = 0;
          for (const auto& v : e["data"]) {
            if ((i + 1) * 4 > bytes) break;
            const float f = data_value(v);
            std::memcpy(&data[end + 4 * i], &f, 4);
            ++i;
          }
        }
      }
      end += bytes;
    }
    if (e.is_object()) e.erase("data");
    header[expand_key(it.key())] = e;
  }
  std::string text = header.dump(-1, ' ', false, json::error_handler_t::replace);
  text.append((8 - text.size() % 8) % 8, ' ');
  std::string bytes(8, '\0');
  const std::uint64_t n = text.size();
  for (int i = 0; i < 8; ++i) bytes[i] = static_cast<char>((n >> (8 * i)) & 0xff);
  bytes += text;
  const std::uint64_t data_len = std::min(end, max_data);
  data.resize(std::min<std::uint64_t>(data.size(), data_len));
  bytes += data;
  write_file(path, bytes, bytes.size() - data.size() + data_len);
}

// Runs f; true on success, false on std::runtime_error; anything else is a finding.
template <class F>
bool run(const char* entry, F&& f) {
  try {
    f();
    return true;
  } catch (const std::runtime_error& e) {
    const std::string m = e.what();
    if (kVerbose) std::fprintf(stderr, "%s: %s\n", entry, m.c_str());
    if (kStrict && m.find('\n') != std::string::npos) finding(std::string(entry) + ": a message of several lines: " + m);
    if (m.empty()) finding(std::string(entry) + ": an empty error message");
    return false;
  } catch (const std::exception& e) {
    finding(std::string(entry) + " threw a non-runtime_error exception: " + e.what());
  } catch (...) {
    finding(std::string(entry) + " threw a non-std exception");
  }
}

void check_size(const char* name, std::int64_t v, std::int64_t lo = 1) {
  if (v < lo || v > (std::int64_t{1} << 20))
    finding(std::string("accepted config: ") + name + " = " + std::to_string(v) + " outside [" + std::to_string(lo) +
            ", 2^20]");
}

void check_config(const SmolVLAConfig& c) {
  const auto p = c.problems();
  if (!p.empty()) finding("accepted config has problems(): " + p[0]);
  const auto& v = c.prefix.vision;
  const auto& t = c.prefix.text;
  const auto& e = c.expert;
  check_size("vision.image_size", v.image_size);
  check_size("vision.patch_size", v.patch_size);
  check_size("vision.width", v.width);
  check_size("vision.n_layers", v.n_layers);
  check_size("vision.n_heads", v.n_heads);
  check_size("vision.mlp_dim", v.mlp_dim);
  check_size("vision.scale_factor", v.scale_factor);
  check_size("vision.tokens_per_camera()", v.tokens_per_camera());
  check_size("text.width", t.width);
  check_size("text.n_layers", t.n_layers);
  check_size("text.n_heads", t.n_heads);
  check_size("text.n_kv_heads", t.n_kv_heads);
  check_size("text.head_dim", t.head_dim);
  check_size("text.mlp_dim", t.mlp_dim);
  check_size("text.vocab_size", t.vocab_size);
  check_size("prefix.n_cameras", c.prefix.n_cameras, 0);
  check_size("prefix.max_state_dim", c.prefix.max_state_dim);
  check_size("expert.n_layers", e.n_layers);
  check_size("expert.width", e.width);
  check_size("expert.n_heads", e.n_heads);
  check_size("expert.mlp_dim", e.mlp_dim);
  check_size("expert.chunk_size", e.chunk_size);
  check_size("expert.max_action_dim", e.max_action_dim);
  check_size("expert.self_attn_every_n_layers", e.self_attn_every_n_layers, 0);
  check_size("num_steps", c.num_steps);
  check_size("n_action_steps", c.n_action_steps);
  check_size("tokenizer_max_length", c.tokenizer_max_length);
  for (double x : {v.layer_norm_eps, t.rms_norm_eps, e.rms_norm_eps, e.min_period, e.max_period})
    if (!std::isfinite(x) || !(x > 0)) finding("accepted config: a non-positive or non-finite epsilon or period");
}

void check_stats(const NormalizerStats& s, const SmolVLAConfig& c, const json& mapping) {
  const auto p = s.problems();
  if (!p.empty()) finding("accepted normaliser statistics have problems(): " + p[0]);
  auto check = [&](const char* type, const std::string& key, NormMode declared, std::int64_t dim) {
    if (!(mapping.is_object() && mapping.contains(type)) || declared == NormMode::kIdentity) return;
    auto it = s.features.find(key);
    if (it == s.features.end() || it->second.mode != declared)
      finding(std::string("accepted normaliser statistics: ") + type + " feature '" + key + "' is declared " +
              norm_mode_name(declared) + " but not normalised so");
    for (const auto& st : it->second.stats)
      if ((st.first == "mean" || st.first == "std" || st.first == "min" || st.first == "max" || st.first == "q01" ||
           st.first == "q99") &&
          static_cast<std::int64_t>(st.second.size()) != dim)
        finding("accepted normaliser statistic '" + key + "." + st.first + "' has " + std::to_string(st.second.size()) +
                " values for a dimension of " + std::to_string(dim));
  };
  check("STATE", c.state_key, c.state_norm, c.state_dim);
  check("ACTION", c.action_key, c.action_norm, c.action_dim);
}

// The shipped policy's keys and sizes: the config the processor files are
// read under when config.json or model.safetensors is refused.
SmolVLAConfig fallback_config() {
  SmolVLAConfig c = SmolVLAConfig::tiny();
  c.state_dim = 4;
  c.action_dim = 4;
  return c;
}

}  // namespace

extern "C" int LLVMFuzzerTestOneInput(const std::uint8_t* data, std::size_t size) {
  const std::string input(reinterpret_cast<const char*>(data), size);
  const auto sections = split_sections(input);
  const std::string& dir = folder();
  for (int i = 0; i < kNumFiles; ++i) {
    const std::string path = dir + "/" + kFiles[i];
    std::error_code ec;
    fs::remove(path, ec);
    if (i >= static_cast<int>(sections.size())) continue;
    if (i == 1)
      write_safetensors_spec(path, sections[i], std::uint64_t{64} << 20);
    else if (i == 3 || i == 5)
      write_safetensors_spec(path, sections[i], std::uint64_t{1} << 20);
    else
      write_file(path, sections[i], sections[i].size());
  }

  SmolVLAConfig config;
  const bool accepted = run("read_smolvla_config", [&] { config = read_smolvla_config(dir); });
  if (accepted) check_config(config);
  if (!accepted) config = fallback_config();

  // What config.json declares (as check_declared_normalization reads it).
  json mapping;
  if (!sections.empty()) {
    const json j = json::parse(sections[0], nullptr, false);
    if (!j.is_discarded() && j.is_object() && j.contains("normalization_mapping")) mapping = j["normalization_mapping"];
  }
  NormalizerStats stats;
  if (run("read_normalizer_stats", [&] { stats = read_normalizer_stats(dir, config); })) check_stats(stats, config, mapping);
  // The tokenizer lookup reads the preprocessor's tokenizer step (section 2); the harness
  // writes no tokenizer, so a path it returns must at least exist.
  std::string tokenizer;
  if (run("find_tokenizer_file", [&] { tokenizer = find_tokenizer_file(dir); })) {
    std::error_code ec;
    if (!std::filesystem::exists(tokenizer, ec)) finding("find_tokenizer_file returned a missing file: " + tokenizer);
  }
  return 0;
}
