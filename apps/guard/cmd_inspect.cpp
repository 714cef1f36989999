// guard inspect CHECKPOINT_DIR: what a SmolVLA or Pi0 checkpoint folder holds (the
// config, parameter count, stored dtypes, normalisation and the modality
// layout of its prefix KV cache), read from config.json, the header of
// model.safetensors and the processor files, without building the model.
#include <cstdio>
#include <fstream>
#include <map>
#include <memory>
#include <nlohmann/json.hpp>
#include <string>

#include "command.h"
#include "guard/io/safetensors.h"
#include "guard/policies/pi0/checkpoint.h"
#include "guard/policies/pi0/flops.h"
#include "guard/policies/smolvla/checkpoint.h"

namespace {

struct Options {
  std::string dir;
  bool json = false;
};

// config.json's "type" ("" when unreadable: the SmolVLA reader then names the problem).
std::string folder_type(const std::string& dir) {
  std::ifstream f(dir + "/config.json");
  const auto j = nlohmann::json::parse(f, nullptr, /*allow_exceptions=*/false);
  return j.is_object() && j.contains("type") && j["type"].is_string() ? j["type"].get<std::string>() : "";
}

// Parameters of a safetensors header: the total, tensors per dtype, parameters per part
// (part_of(key) names a key's part).
struct ParameterCounts {
  std::int64_t total = 0;
  std::map<std::string, std::int64_t> dtypes, by_part;
};
template <class Header, class PartOf>
ParameterCounts count_parameters(const Header& header, PartOf part_of) {
  ParameterCounts c;
  for (const auto& kv : header) {
    std::int64_t n = 1;
    for (auto d : kv.second.shape) n *= d;
    c.total += n;
    ++c.dtypes[kv.second.dtype];
    c.by_part[part_of(kv.first)] += n;
  }
  return c;
}

// A Pi0 folder: config from config.json + tensor shapes, parameters by part,
// the cache layout (no state position: Pi0's state is in the expert's suffix), FLOPs.
void run_pi0(const Options& o) {
  using namespace guard::pi0;
  const Pi0Config c = read_pi0_config(o.dir);
  const auto header = guard::io::read_safetensors_header(o.dir + "/model.safetensors");
  const auto counts = count_parameters(header, [](const std::string& k) -> std::string {
    return k.find("vision_tower") != std::string::npos           ? "vision"
           : k.find("multi_modal_projector") != std::string::npos ? "projector"
           : k.find("paligemma.") != std::string::npos            ? "text"
           : k.find("gemma_expert") != std::string::npos          ? "expert"
                                                                  : "heads";
  });
  const auto& [n_params, dtypes, by_part] = counts;
  const auto T = c.vision.n_patches(), L0 = c.n_cameras * T;
  nlohmann::json layout = nlohmann::json::array();
  for (std::int64_t cam = 0; cam < c.n_cameras; ++cam)
    layout.push_back({{"kind", "visual"}, {"feature", c.camera_keys[cam]}, {"begin", cam * T}, {"end", (cam + 1) * T}});
  layout.push_back({{"kind", "language"}, {"begin", L0}, {"end", L0 + c.tokenizer_max_length}});
  const auto f = pi0_flops(c);
  std::string tokenizer;
  try {
    tokenizer = find_pi0_tokenizer(o.dir);
  } catch (const std::runtime_error&) {
    tokenizer = std::string("none (hub: ") + kPaligemmaTokenizerName + ")";
  }
  auto gemma = [](const GemmaConfig& g) {
    return nlohmann::json{{"width", g.width},       {"layers", g.n_layers}, {"heads", g.n_heads},
                          {"kv_heads", g.n_kv_heads}, {"head_dim", g.head_dim}, {"mlp", g.mlp_dim}};
  };
  const auto& v = c.vision;
  nlohmann::json out = {
      {"checkpoint", o.dir},
      {"type", "pi0"},
      {"parameters", n_params},
      {"parameters_by_part", by_part},
      {"tensors", header.size()},
      {"dtypes", dtypes},
      {"vision", {{"image_size", v.image_size}, {"patch_size", v.patch_size}, {"width", v.width}, {"layers", v.n_layers},
                  {"heads", v.n_heads}, {"mlp", v.mlp_dim}, {"tokens_per_camera", T}}},
      {"text", gemma(c.text)},
      {"vocab", c.vocab_size},
      {"expert", gemma(c.expert)},
      {"chunk_size", c.chunk_size},
      {"num_steps", c.num_steps},
      {"n_action_steps", c.n_action_steps},
      {"state", {{"feature", c.state_key}, {"dim", c.state_dim}, {"padded_to", c.max_state_dim},
                 {"normalization", guard::smolvla::norm_mode_name(c.state_norm)}, {"in", "suffix (not the cache)"}}},
      {"action", {{"feature", c.action_key}, {"dim", c.action_dim}, {"padded_to", c.max_action_dim},
                  {"normalization", guard::smolvla::norm_mode_name(c.action_norm)}}},
      {"tokenizer", tokenizer},
      {"cache", {{"layers", c.text.n_layers}, {"kv_heads", c.text.n_kv_heads}, {"head_dim", c.text.head_dim},
                 {"positions", c.prefix_positions()}, {"layout", layout}}},
      {"flops", {{"vision", f.vision}, {"prefix", f.prefix}, {"expert_step", f.expert_step}, {"generation", f.generation()},
                 {"with_guard", f.with_guard()}}},
  };
  if (o.json) {
    std::printf("%s\n", out.dump(2).c_str());
    return;
  }
  std::printf("Pi0 checkpoint %s\n", o.dir.c_str());
  std::printf("  parameters   %lld in %zu tensors (", static_cast<long long>(n_params), header.size());
  bool first = true;
  for (const auto& d : dtypes) {
    std::printf("%s%s x %lld", first ? "" : ", ", d.first.c_str(), static_cast<long long>(d.second));
    first = false;
  }
  std::printf(")\n");
  for (const auto& p : by_part) std::printf("    %-10s %lld\n", p.first.c_str(), static_cast<long long>(p.second));
  std::printf("  vision       %lldx%lld, patch %lld, width %lld, %lld layers, %lld heads, MLP %lld -> %lld tokens/camera\n",
              (long long)v.image_size, (long long)v.image_size, (long long)v.patch_size, (long long)v.width,
              (long long)v.n_layers, (long long)v.n_heads, (long long)v.mlp_dim, (long long)T);
  auto print_gemma = [](const char* name, const GemmaConfig& g) {
    std::printf("  %-12s width %lld, %lld layers, %lld/%lld heads x %lld, MLP %lld\n", name, (long long)g.width,
                (long long)g.n_layers, (long long)g.n_heads, (long long)g.n_kv_heads, (long long)g.head_dim,
                (long long)g.mlp_dim);
  };
  print_gemma("text", c.text);
  print_gemma("expert", c.expert);
  std::printf("  vocab        %lld, tokenizer %s, %lld language slots\n", (long long)c.vocab_size, tokenizer.c_str(),
              (long long)c.tokenizer_max_length);
  std::printf("  state        %s: %lld -> %lld (%s), the first suffix token\n", c.state_key.c_str(), (long long)c.state_dim,
              (long long)c.max_state_dim, guard::smolvla::norm_mode_name(c.state_norm));
  std::printf("  action       %s: %lld <- %lld (%s), chunk %lld, %lld steps\n", c.action_key.c_str(), (long long)c.action_dim,
              (long long)c.max_action_dim, guard::smolvla::norm_mode_name(c.action_norm), (long long)c.chunk_size,
              (long long)c.num_steps);
  std::printf("  KV cache     %lld layers x [B, %lld, %lld, %lld]\n", (long long)c.text.n_layers, (long long)c.text.n_kv_heads,
              (long long)c.prefix_positions(), (long long)c.text.head_dim);
  for (const auto& l : layout)
    std::printf("    [%4lld, %4lld) %-8s %s\n", l["begin"].get<long long>(), l["end"].get<long long>(),
                l["kind"].get<std::string>().c_str(), l.value("feature", std::string()).c_str());
  std::printf("  FLOPs        %s\n", guard::smolvla::describe(f).c_str());
}

void run(const Options& o) {
  if (folder_type(o.dir) == "pi0") return run_pi0(o);
  using namespace guard::smolvla;
  const SmolVLAConfig c = read_smolvla_config(o.dir);
  std::map<std::string, std::string> meta;
  const auto header = guard::io::read_safetensors_header(o.dir + "/model.safetensors", &meta);
  const auto counts = count_parameters(header, [](const std::string& k) -> std::string {
    return k.find("vision_model") != std::string::npos ? "vision"
           : k.find("connector") != std::string::npos  ? "connector"
           : k.find("text_model") != std::string::npos ? "text"
           : k.find("lm_expert") != std::string::npos  ? "expert"
                                                       : "heads";
  });
  const auto& [n_params, dtypes, params_by_part] = counts;
  const auto T = c.prefix.vision.tokens_per_camera();
  nlohmann::json layout = nlohmann::json::array();
  for (std::int64_t cam = 0; cam < c.prefix.n_cameras; ++cam)
    layout.push_back({{"kind", "visual"}, {"feature", c.camera_keys[cam]}, {"begin", cam * T}, {"end", (cam + 1) * T}});
  const auto L0 = c.prefix.n_cameras * T;
  layout.push_back({{"kind", "language"}, {"begin", L0}, {"end", L0 + c.tokenizer_max_length}});
  layout.push_back({{"kind", "other"}, {"feature", c.state_key + " (state token)"}, {"begin", L0 + c.tokenizer_max_length},
                    {"end", L0 + c.tokenizer_max_length + 1}});
  const auto& v = c.prefix.vision;
  const auto& t = c.prefix.text;
  const auto& e = c.expert;
  nlohmann::json out = {
      {"checkpoint", o.dir},
      {"type", "smolvla"},
      {"parameters", n_params},
      {"parameters_by_part", params_by_part},
      {"tensors", header.size()},
      {"dtypes", dtypes},
      {"vision", {{"image_size", v.image_size}, {"patch_size", v.patch_size}, {"width", v.width}, {"layers", v.n_layers},
                  {"heads", v.n_heads}, {"mlp", v.mlp_dim}, {"pixel_shuffle", v.scale_factor}, {"tokens_per_camera", T}}},
      {"text", {{"width", t.width}, {"layers", t.n_layers}, {"heads", t.n_heads}, {"kv_heads", t.n_kv_heads},
                {"head_dim", t.head_dim}, {"mlp", t.mlp_dim}, {"vocab", t.vocab_size}}},
      {"expert", {{"width", e.width}, {"layers", e.n_layers}, {"heads", e.n_heads}, {"kv_heads", e.n_kv_heads},
                  {"mlp", e.mlp_dim}, {"self_attn_every_n_layers", e.self_attn_every_n_layers},
                  {"chunk_size", e.chunk_size}, {"max_action_dim", e.max_action_dim}}},
      {"num_steps", c.num_steps},
      {"n_action_steps", c.n_action_steps},
      {"state", {{"feature", c.state_key}, {"dim", c.state_dim}, {"padded_to", c.prefix.max_state_dim},
                 {"normalization", norm_mode_name(c.state_norm)}}},
      {"action", {{"feature", c.action_key}, {"dim", c.action_dim}, {"padded_to", e.max_action_dim},
                  {"normalization", norm_mode_name(c.action_norm)}}},
      {"cache", {{"layers", t.n_layers}, {"kv_heads", t.n_kv_heads}, {"head_dim", t.head_dim},
                 {"positions", L0 + c.tokenizer_max_length + 1}, {"layout", layout}}},
  };
  if (o.json) {
    std::printf("%s\n", out.dump(2).c_str());
    return;
  }
  std::printf("SmolVLA checkpoint %s\n", o.dir.c_str());
  std::printf("  parameters   %lld in %zu tensors (", static_cast<long long>(n_params), header.size());
  bool first = true;
  for (const auto& d : dtypes) {
    std::printf("%s%s x %lld", first ? "" : ", ", d.first.c_str(), static_cast<long long>(d.second));
    first = false;
  }
  std::printf(")\n");
  for (const auto& p : params_by_part)
    std::printf("    %-10s %lld\n", p.first.c_str(), static_cast<long long>(p.second));
  std::printf("  vision       %lldx%lld, patch %lld, width %lld, %lld layers, %lld heads, MLP %lld, shuffle %lld -> %lld tokens/camera\n",
              (long long)v.image_size, (long long)v.image_size, (long long)v.patch_size, (long long)v.width,
              (long long)v.n_layers, (long long)v.n_heads, (long long)v.mlp_dim, (long long)v.scale_factor, (long long)T);
  std::printf("  text         width %lld, %lld layers, %lld/%lld heads x %lld, MLP %lld, vocab %lld\n", (long long)t.width,
              (long long)t.n_layers, (long long)t.n_heads, (long long)t.n_kv_heads, (long long)t.head_dim,
              (long long)t.mlp_dim, (long long)t.vocab_size);
  std::printf("  expert       width %lld, %lld layers (self-attention every %lld), MLP %lld, chunk %lld, %lld steps\n",
              (long long)e.width, (long long)e.n_layers, (long long)e.self_attn_every_n_layers, (long long)e.mlp_dim,
              (long long)e.chunk_size, (long long)c.num_steps);
  std::printf("  state        %s: %lld -> %lld (%s)\n", c.state_key.c_str(), (long long)c.state_dim,
              (long long)c.prefix.max_state_dim, norm_mode_name(c.state_norm));
  std::printf("  action       %s: %lld <- %lld (%s)\n", c.action_key.c_str(), (long long)c.action_dim,
              (long long)e.max_action_dim, norm_mode_name(c.action_norm));
  std::printf("  KV cache     %lld layers x [B, %lld, %lld, %lld]\n", (long long)t.n_layers, (long long)t.n_kv_heads,
              (long long)(L0 + c.tokenizer_max_length + 1), (long long)t.head_dim);
  for (const auto& l : layout)
    std::printf("    [%4lld, %4lld) %-8s %s\n", l["begin"].get<long long>(), l["end"].get<long long>(),
                l["kind"].get<std::string>().c_str(), l.value("feature", std::string()).c_str());
}

void setup(CLI::App& root) {
  auto opts = std::make_shared<Options>();
  auto* cmd = root.add_subcommand("inspect", "Print a SmolVLA or Pi0 checkpoint's config, parameters, dtypes and cache layout");
  cmd->add_option("checkpoint", opts->dir, "LeRobot-layout checkpoint folder")->required();
  cmd->add_flag("--json", opts->json, "Print JSON");
  cmd->callback([opts] { run(*opts); });
}

}  // namespace

GUARD_REGISTER_COMMAND(setup);
