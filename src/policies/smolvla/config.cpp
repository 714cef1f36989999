// The torch-free parts of SmolVLA's configuration (include/guard/policies/smolvla/config.h):
// every config's problems() and validate(), the normalisation modes, and the
// normaliser statistics' checks. Compiled into guard_policies and, on its own,
// into the fuzz build (fuzz/CMakeLists.txt), so it must never include libtorch.
#include "guard/policies/smolvla/config.h"

#include <cmath>
#include <sstream>
#include <stdexcept>
#include <utility>

#include "guard/core/problems.h"

namespace guard {
namespace smolvla {

namespace {

void positive(std::vector<std::string>& out, const char* where, const char* name, std::int64_t v) {
  if (v <= 0) {
    std::ostringstream os;
    os << where << ": " << name << " = " << v << ", expected > 0";
    out.push_back(os.str());
  }
}

}  // namespace

// ---- prefix ----

std::vector<std::string> VisionConfig::problems() const {
  std::vector<std::string> out;
  const char* w = "vision config";
  positive(out, w, "image_size", image_size);
  positive(out, w, "patch_size", patch_size);
  positive(out, w, "width", width);
  positive(out, w, "n_layers", n_layers);
  positive(out, w, "n_heads", n_heads);
  positive(out, w, "mlp_dim", mlp_dim);
  positive(out, w, "scale_factor", scale_factor);
  if (!out.empty()) return out;
  if (image_size % patch_size != 0) out.push_back("vision config: image_size must be a multiple of patch_size");
  if ((image_size / patch_size) % scale_factor != 0)
    out.push_back("vision config: patches per row (image_size / patch_size) must be a multiple of scale_factor");
  if (width % n_heads != 0) out.push_back("vision config: width must be a multiple of n_heads");
  if (!(layer_norm_eps > 0)) out.push_back("vision config: layer_norm_eps must be > 0");
  return out;
}

std::vector<std::string> TextConfig::problems() const {
  std::vector<std::string> out;
  const char* w = "text config";
  positive(out, w, "width", width);
  positive(out, w, "n_layers", n_layers);
  positive(out, w, "n_heads", n_heads);
  positive(out, w, "n_kv_heads", n_kv_heads);
  positive(out, w, "head_dim", head_dim);
  positive(out, w, "mlp_dim", mlp_dim);
  positive(out, w, "vocab_size", vocab_size);
  if (n_heads > 0 && n_kv_heads > 0 && n_heads % n_kv_heads != 0)
    out.push_back("text config: n_heads must be a multiple of n_kv_heads");
  if (head_dim > 0 && head_dim % 2 != 0) out.push_back("text config: head_dim must be even (rotate-half RoPE)");
  if (!(rms_norm_eps > 0)) out.push_back("text config: rms_norm_eps must be > 0");
  if (!(rope_base > 1)) out.push_back("text config: rope_base must be > 1");
  return out;
}

std::vector<std::string> PrefixConfig::problems() const {
  auto out = vision.problems();
  for (auto& p : text.problems()) out.push_back(p);
  positive(out, "prefix config", "n_cameras", n_cameras);
  positive(out, "prefix config", "max_state_dim", max_state_dim);
  return out;
}

void PrefixConfig::validate() const { throw_if_problems(problems()); }

// ---- expert ----

bool ExpertConfig::is_self_attn_layer(std::int64_t layer) const {
  return self_attn_every_n_layers > 0 && layer % self_attn_every_n_layers == 0;
}

std::vector<std::string> ExpertConfig::problems() const {
  std::vector<std::string> out;
  auto positive = [&](const char* name, std::int64_t v) {
    if (v <= 0) {
      std::ostringstream os;
      os << "expert config: " << name << " = " << v << ", expected > 0";
      out.push_back(os.str());
    }
  };
  positive("n_layers", n_layers);
  positive("width", width);
  positive("n_heads", n_heads);
  positive("n_kv_heads", n_kv_heads);
  positive("head_dim", head_dim);
  positive("mlp_dim", mlp_dim);
  positive("chunk_size", chunk_size);
  positive("max_action_dim", max_action_dim);
  if (executed_action_dim < 0 || executed_action_dim > max_action_dim) {
    std::ostringstream os;
    os << "expert config: executed_action_dim = " << executed_action_dim << ", expected 0 (all) .. max_action_dim = "
       << max_action_dim;
    out.push_back(os.str());
  }
  if (n_heads > 0 && n_kv_heads > 0 && n_heads % n_kv_heads != 0) {
    std::ostringstream os;
    os << "expert config: n_heads = " << n_heads << " is not a multiple of n_kv_heads = " << n_kv_heads;
    out.push_back(os.str());
  }
  if (head_dim > 0 && head_dim % 2 != 0) {
    std::ostringstream os;
    os << "expert config: head_dim = " << head_dim << ", expected an even number (rotate-half RoPE)";
    out.push_back(os.str());
  }
  if (width > 0 && width % 2 != 0) {
    std::ostringstream os;
    os << "expert config: width = " << width << ", expected an even number (sin/cos time embedding)";
    out.push_back(os.str());
  }
  if (self_attn_every_n_layers < 0) {
    std::ostringstream os;
    os << "expert config: self_attn_every_n_layers = " << self_attn_every_n_layers
       << ", expected >= 0 (0: every layer is cross-attention)";
    out.push_back(os.str());
  }
  if (!(rms_norm_eps > 0)) out.push_back("expert config: rms_norm_eps must be > 0");
  if (!(rope_base > 1)) out.push_back("expert config: rope_base must be > 1");
  if (!(min_period > 0) || !(max_period > min_period))
    out.push_back("expert config: expected 0 < min_period < max_period for the time embedding");
  return out;
}

void ExpertConfig::validate() const { throw_if_problems(problems()); }

// ---- normalizer ----

NormMode parse_norm_mode(const std::string& s, const std::string& where) {
  if (s == "IDENTITY") return NormMode::kIdentity;
  if (s == "MEAN_STD") return NormMode::kMeanStd;
  if (s == "MIN_MAX") return NormMode::kMinMax;
  if (s == "QUANTILES") return NormMode::kQuantiles;
  throw std::invalid_argument(where + ": normalization mode '" + s +
                              "', expected IDENTITY, MEAN_STD, MIN_MAX or QUANTILES");
}

const char* norm_mode_name(NormMode m) {
  switch (m) {
    case NormMode::kIdentity: return "IDENTITY";
    case NormMode::kMeanStd: return "MEAN_STD";
    case NormMode::kMinMax: return "MIN_MAX";
    case NormMode::kQuantiles: return "QUANTILES";
  }
  return "IDENTITY";
}

std::pair<const char*, const char*> norm_stat_names(NormMode m) {
  switch (m) {
    case NormMode::kMeanStd: return {"mean", "std"};
    case NormMode::kMinMax: return {"min", "max"};
    case NormMode::kQuantiles: return {"q01", "q99"};
    default: return {nullptr, nullptr};
  }
}

std::vector<std::string> NormalizerStats::problems() const {
  std::vector<std::string> out;
  if (!std::isfinite(eps) || eps < 0) out.push_back("normalizer: eps = " + std::to_string(eps) + ", expected a finite number >= 0");
  auto num = [](float v) {
    std::ostringstream os;
    os << v;
    return os.str();
  };
  for (const auto& kv : features) {
    const auto names = norm_stat_names(kv.second.mode);
    if (!names.first) continue;
    bool complete = true;
    for (const char* n : {names.first, names.second}) {
      auto s = kv.second.stats.find(n);
      if (s == kv.second.stats.end()) {
        out.push_back("normalizer: feature '" + kv.first + "' (" + norm_mode_name(kv.second.mode) + ") lacks '" +
                      kv.first + "." + n + "'");
        complete = false;
        continue;
      }
      for (std::size_t i = 0; i < s->second.size(); ++i)
        if (!std::isfinite(s->second[i])) {
          out.push_back("normalizer: " + kv.first + "." + n + "[" + std::to_string(i) + "] = " + num(s->second[i]) +
                        ", expected a finite value");
          complete = false;
          break;
        }
    }
    if (!complete) continue;
    const auto& a = kv.second.stats.at(names.first);
    const auto& b = kv.second.stats.at(names.second);
    if (a.size() != b.size()) {
      out.push_back("normalizer: '" + kv.first + "." + names.first + "' and '" + kv.first + "." + names.second +
                    "' differ in size (" + std::to_string(a.size()) + " and " + std::to_string(b.size()) + ")");
      continue;
    }
    // The divisor of each mode must be positive: std for MEAN_STD, max - min
    // (q99 - q01) for MIN_MAX (QUANTILES); a zero would divide by eps alone.
    for (std::size_t i = 0; i < a.size(); ++i) {
      const std::string at = "[" + std::to_string(i) + "]";
      if (kv.second.mode == NormMode::kMeanStd && !(b[i] > 0)) {
        out.push_back("normalizer: " + kv.first + ".std" + at + " = " + num(b[i]) + ", expected > 0 (MEAN_STD divides by it)");
        break;
      }
      if (kv.second.mode != NormMode::kMeanStd && !(b[i] > a[i])) {
        out.push_back("normalizer: " + kv.first + "." + names.second + at + " = " + num(b[i]) + " is not above " + kv.first +
                      "." + names.first + at + " = " + num(a[i]) + ", expected " + names.second + " > " + names.first +
                      " (" + norm_mode_name(kv.second.mode) + " divides by " + names.second + " - " + names.first + ")");
        break;
      }
    }
  }
  return out;
}

std::map<std::string, std::vector<float>> NormalizerStats::flat() const {
  std::map<std::string, std::vector<float>> out;
  for (const auto& kv : features)
    for (const auto& s : kv.second.stats) out[kv.first + "." + s.first] = s.second;
  return out;
}

// ---- config ----

SmolVLAConfig SmolVLAConfig::smolvla_base(std::int64_t n_cameras) {
  SmolVLAConfig c;
  c.prefix.n_cameras = n_cameras;
  c.camera_keys.clear();
  for (std::int64_t i = 0; i < n_cameras; ++i) c.camera_keys.push_back("observation.images.camera" + std::to_string(i + 1));
  return c;
}

SmolVLAConfig SmolVLAConfig::tiny() {
  SmolVLAConfig c;
  auto& v = c.prefix.vision;
  v.image_size = 32;
  v.patch_size = 8;
  v.width = 32;
  v.n_layers = 2;
  v.n_heads = 2;
  v.mlp_dim = 64;
  v.scale_factor = 2;  // 16 patches -> 4 tokens per camera
  auto& t = c.prefix.text;
  t.width = 64;
  t.n_layers = 4;
  t.n_heads = 4;
  t.n_kv_heads = 2;
  t.head_dim = 16;
  t.mlp_dim = 128;
  t.vocab_size = 64;
  c.prefix.n_cameras = 2;
  c.prefix.max_state_dim = 8;
  auto& e = c.expert;
  e.n_layers = 4;
  e.width = 48;
  e.n_heads = 4;
  e.n_kv_heads = 2;
  e.head_dim = 16;
  e.mlp_dim = 96;
  e.chunk_size = 6;
  e.max_action_dim = 8;
  c.num_steps = 10;
  c.n_action_steps = 6;
  c.tokenizer_max_length = 8;
  c.state_dim = 5;
  c.action_dim = 4;
  return c;
}

std::vector<std::string> SmolVLAConfig::problems() const {
  auto out = prefix.problems();
  for (auto& p : expert.problems()) out.push_back(p);
  auto check = [&](bool ok, const std::string& msg) {
    if (!ok) out.push_back("smolvla config: " + msg);
  };
  const auto& t = prefix.text;
  check(expert.n_layers == t.n_layers, "expert.n_layers (" + std::to_string(expert.n_layers) +
                                           ") must equal the kept VLM layers (" + std::to_string(t.n_layers) + ")");
  check(expert.n_kv_heads == t.n_kv_heads && expert.head_dim == t.head_dim,
        "expert KV heads x head_dim must equal the VLM's (the cache is shared)");
  check(num_steps > 0, "num_steps must be > 0");
  check(n_action_steps > 0 && n_action_steps <= expert.chunk_size, "n_action_steps must be in 1..chunk_size");
  check(tokenizer_max_length > 0, "tokenizer_max_length must be > 0");
  check(state_dim > 0 && state_dim <= prefix.max_state_dim, "state_dim must be in 1..max_state_dim");
  check(action_dim > 0 && action_dim <= expert.max_action_dim, "action_dim must be in 1..max_action_dim");
  check(static_cast<std::int64_t>(camera_keys.size()) == prefix.n_cameras,
        "camera_keys has " + std::to_string(camera_keys.size()) + " names for " + std::to_string(prefix.n_cameras) +
            " cameras");
  return out;
}

void SmolVLAConfig::validate() const { throw_if_problems(problems()); }

std::vector<PrefixBlock> prefix_layout(const SmolVLAConfig& c) {
  std::vector<PrefixBlock> out;
  const std::int64_t T = c.prefix.vision.tokens_per_camera();
  for (std::int64_t cam = 0; cam < c.prefix.n_cameras; ++cam)
    out.push_back({"visual", cam < static_cast<std::int64_t>(c.camera_keys.size()) ? c.camera_keys[cam] : "", cam * T,
                   (cam + 1) * T});
  const std::int64_t L0 = c.prefix.n_cameras * T;
  out.push_back({"language", "", L0, L0 + c.tokenizer_max_length});
  out.push_back({"state", c.state_key, L0 + c.tokenizer_max_length, L0 + c.tokenizer_max_length + 1});
  return out;
}

}  // namespace smolvla
}  // namespace guard
