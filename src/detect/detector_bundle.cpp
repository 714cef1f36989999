// Detector folders (see include/guard/detect/detector_bundle.h).
#include "guard/detect/detector_bundle.h"

#include <cstdio>
#include <filesystem>
#include <fstream>
#include <nlohmann/json.hpp>
#include <sstream>
#include <stdexcept>

namespace guard {
namespace {

namespace fs = std::filesystem;
using json = nlohmann::json;

constexpr const char* kFormat = "guard-detector-bundle";

json probe_json(const ProbeConfig& c) {
  return {{"rho_vis", c.rho_vis},       {"rho_lang", c.rho_lang},     {"selection", selection_mode_name(c.selection)},
          {"lambda_p", c.lambda_p},     {"gamma", c.gamma},           {"mu", c.mu},
          {"calib_start", c.calib_start}, {"calib_end", c.calib_end}, {"eps", c.eps},
          {"n_flow_steps", c.n_flow_steps}, {"saliency_steps", c.saliency_steps}, {"seed", c.seed}};
}

template <class T>
T field(const json& j, const char* key, const std::string& where) {
  if (!j.is_object() || !j.contains(key)) throw std::runtime_error(where + ": field " + key + ": missing");
  try {
    return j.at(key).get<T>();
  } catch (const json::exception&) {
    throw std::runtime_error(where + ": field " + key + ": expected " +
                             (std::is_same_v<T, std::string> ? "a string" : std::is_integral_v<T> ? "an integer" : "a number") +
                             ", found " + j.at(key).type_name());
  }
}

std::string read_text(const fs::path& p) {
  if (!fs::is_regular_file(p)) throw std::runtime_error(p.string() + ": missing (expected a file of a guard fit-detector folder)");
  std::ifstream in(p);
  std::ostringstream os;
  os << in.rdbuf();
  if (!in && !in.eof()) throw std::runtime_error(p.string() + ": cannot read");
  return os.str();
}

void write_text(const fs::path& p, const std::string& text) {
  std::ofstream out(p, std::ios::trunc);
  out << text;
  out.close();
  if (!out) throw std::runtime_error(p.string() + ": cannot write");
}

}  // namespace

std::string probe_config_to_json(const ProbeConfig& c) { return probe_json(c).dump(); }

ProbeConfig probe_config_from_json(const std::string& text, const std::string& where) {
  json j;
  try {
    j = json::parse(text);
  } catch (const json::exception& e) {
    throw std::runtime_error(where + ": not valid JSON (" + std::string(e.what()) + ")");
  }
  if (!j.is_object()) throw std::runtime_error(where + ": expected a JSON object of probe settings");
  const json known = probe_json(ProbeConfig{});
  for (auto it = j.begin(); it != j.end(); ++it)
    if (!known.contains(it.key())) throw std::runtime_error(where + ": field " + it.key() + ": unknown probe setting");
  ProbeConfig c;
  c.rho_vis = field<double>(j, "rho_vis", where);
  c.rho_lang = field<double>(j, "rho_lang", where);
  try {
    c.selection = parse_selection_mode(field<std::string>(j, "selection", where));
  } catch (const std::invalid_argument& e) {
    throw std::runtime_error(where + ": field selection: " + e.what());
  }
  c.lambda_p = field<double>(j, "lambda_p", where);
  c.gamma = field<double>(j, "gamma", where);
  c.mu = field<double>(j, "mu", where);
  c.calib_start = field<int>(j, "calib_start", where);
  c.calib_end = field<int>(j, "calib_end", where);
  c.eps = field<double>(j, "eps", where);
  c.n_flow_steps = field<int>(j, "n_flow_steps", where);
  c.saliency_steps = field<int>(j, "saliency_steps", where);
  c.seed = field<std::uint64_t>(j, "seed", where);
  const auto p = c.problems();
  if (!p.empty()) throw std::runtime_error(where + ": " + p.front());
  return c;
}

std::vector<std::string> DetectorBundle::probe_differences(const ProbeConfig& other) const {
  return guard::probe_differences(probe, other);
}

std::vector<std::string> probe_differences(const ProbeConfig& detector, const ProbeConfig& run) {
  const json a = probe_json(detector), b = probe_json(run);
  std::vector<std::string> out;
  for (auto it = a.begin(); it != a.end(); ++it)
    if (b[it.key()] != it.value())
      out.push_back(it.key() + " (detector " + it.value().dump() + ", this run " + b[it.key()].dump() + ")");
  return out;
}

void save_detector_bundle(const DetectorBundle& b, const std::string& dir, const std::string& model_card) {
  std::error_code ec;
  fs::create_directories(dir, ec);
  if (ec || !fs::is_directory(dir)) throw std::runtime_error(dir + ": cannot create the detector folder");
  json info;
  try {
    info = json::parse(b.info_json);
  } catch (const json::exception& e) {
    throw std::invalid_argument("save_detector_bundle: info_json is not valid JSON (" + std::string(e.what()) + ")");
  }
  b.detector.save((fs::path(dir) / "detector").string());
  const json j = {{"format", kFormat},
                  {"version", kDetectorBundleVersion},
                  {"detector", "detector.json"},
                  {"probe", probe_json(b.probe)},
                  {"policy_identity", b.policy_identity},
                  {"n_action_steps", b.n_action_steps},
                  {"gripper", b.gripper},
                  {"features", {"S", "B", "E", "G", "theta", "c", "b"}},
                  {"info", info}};
  write_text(fs::path(dir) / "guard.json", j.dump(2) + "\n");
  write_text(fs::path(dir) / "model_card.md", model_card);
}

DetectorBundle load_detector_bundle(const std::string& dir) {
  if (!fs::is_directory(dir)) throw std::runtime_error(dir + ": not a folder (expected the --out folder of guard fit-detector)");
  const fs::path gp = fs::path(dir) / "guard.json";
  const std::string where = gp.string();
  json j;
  try {
    j = json::parse(read_text(gp));
  } catch (const json::exception& e) {
    throw std::runtime_error(where + ": not valid JSON (" + std::string(e.what()) + ")");
  }
  if (field<std::string>(j, "format", where) != kFormat)
    throw std::runtime_error(where + ": field format: expected \"" + std::string(kFormat) + "\"");
  const int v = field<int>(j, "version", where);
  if (v != kDetectorBundleVersion)
    throw std::runtime_error(where + ": field version: expected " + std::to_string(kDetectorBundleVersion) + ", found " +
                             std::to_string(v) + " (written by another guard version; fit the detector again)");
  if (!j.contains("probe") || !j["probe"].is_object()) throw std::runtime_error(where + ": field probe: missing object");
  const ProbeConfig probe = probe_config_from_json(j["probe"].dump(), where + ": probe");
  const std::string name = field<std::string>(j, "detector", where);
  if (name.empty() || name.find('/') != std::string::npos || name.size() < 6 || name.substr(name.size() - 5) != ".json")
    throw std::runtime_error(where + ": field detector: expected a file name <name>.json in the folder, found \"" + name + "\"");
  const fs::path dp = fs::path(dir) / name;
  if (!fs::is_regular_file(dp)) throw std::runtime_error(dp.string() + ": missing (named by " + where + ")");
  Detector det = Detector::load((fs::path(dir) / name.substr(0, name.size() - 5)).string());
  if (det.n_features() != 7)
    throw std::runtime_error(dp.string() + ": the classifier reads " + std::to_string(det.n_features()) +
                             " features, a GUARD stream has 7 [S, B, E, G, theta, c, b]");
  DetectorBundle b{std::move(det), probe, field<std::string>(j, "policy_identity", where), field<int>(j, "n_action_steps", where),
                   j.contains("info") ? j["info"].dump() : std::string("{}"), std::string(), std::string()};
  if (b.n_action_steps < 0) throw std::runtime_error(where + ": field n_action_steps: expected >= 0");
  if (j.contains("gripper")) {  // absent in folders written before the field: unknown
    b.gripper = field<std::string>(j, "gripper", where);
    if (!b.gripper.empty() && b.gripper != "continuous" && b.gripper != "binary")
      throw std::runtime_error(where + ": field gripper: expected \"continuous\", \"binary\" or \"\" (unknown), found \"" +
                               b.gripper + "\"");
  }
  std::uint64_t h = 1469598103934665603ull;
  for (const fs::path& p : {gp, dp, fs::path(dir) / "detector.safetensors"}) {
    std::ifstream in(p, std::ios::binary);
    char buf[1 << 16];
    while (in.read(buf, sizeof buf) || in.gcount() > 0) {
      for (std::streamsize i = 0; i < in.gcount(); ++i) h = (h ^ static_cast<unsigned char>(buf[i])) * 1099511628211ull;
      if (!in) break;
    }
  }
  char hex[17];
  std::snprintf(hex, sizeof hex, "%016llx", static_cast<unsigned long long>(h));
  b.digest = std::string("detector-") + hex;
  return b;
}

}  // namespace guard
