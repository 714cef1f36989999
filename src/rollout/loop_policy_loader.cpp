#include "guard/rollout/loop_policy_loader.h"

#include <filesystem>
#include <fstream>
#include <nlohmann/json.hpp>
#include <sstream>
#include <stdexcept>

#include "guard/rollout/pi0_loop_policy.h"
#include "guard/rollout/smolvla_loop_policy.h"

namespace guard::rollout {

std::string policy_folder_type(const std::string& dir) {
  const std::string file = (std::filesystem::path(dir) / "config.json").string();
  const std::string expected = std::string("expected \"") + kPolicyTypeSmolVla + "\" or \"" + kPolicyTypePi0 + "\"";
  std::ifstream in(file);
  if (!in) throw std::runtime_error(file + ": cannot read the policy's config (a LeRobot checkpoint folder has one)");
  std::stringstream text;
  text << in.rdbuf();
  const auto j = nlohmann::json::parse(text.str(), nullptr, /*allow_exceptions=*/false);
  if (j.is_discarded()) throw std::runtime_error(file + ": not valid JSON (" + expected + " in field 'type')");
  if (!j.is_object()) throw std::runtime_error(file + ": expected a JSON object with field 'type' (" + expected + ")");
  if (!j.contains("type")) throw std::runtime_error(file + ": field 'type' is missing, " + expected);
  const auto& t = j["type"];
  if (!t.is_string() || (t.get<std::string>() != kPolicyTypeSmolVla && t.get<std::string>() != kPolicyTypePi0))
    throw std::runtime_error(file + ": field 'type' = " + t.dump() + ", " + expected);
  return t.get<std::string>();
}

std::unique_ptr<LoopPolicy> load_loop_policy(const std::string& dir, int n_action_steps, GripperMode gripper) {
  if (policy_folder_type(dir) == kPolicyTypePi0) return Pi0LoopPolicy::load(dir, n_action_steps, gripper);
  return SmolVlaLoopPolicy::load(dir, n_action_steps, gripper);
}

}  // namespace guard::rollout
