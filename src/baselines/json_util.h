// Strict JSON config parsing shared by the baselines: every key must be known,
// every value of the expected type; all problems are reported at once.
#pragma once

#include <nlohmann/json.hpp>
#include <set>
#include <stdexcept>
#include <string>
#include <vector>

namespace guard::baselines::detail {

class JsonReader {
 public:
  JsonReader(const nlohmann::json& j, std::string who) : j_(j), who_(std::move(who)) {
    if (!j_.is_object()) problems_.push_back("expected a JSON object, got " + std::string(j_.type_name()));
  }
  // Reads key into out when present (out keeps its value otherwise).
  template <class T>
  void get(const std::string& key, T& out) {
    known_.insert(key);
    if (!j_.is_object() || !j_.contains(key)) return;
    try {
      out = j_.at(key).get<T>();
    } catch (const std::exception& e) {
      problems_.push_back("\"" + key + "\": expected " + expected_name<T>() + ", got " + j_.at(key).dump());
    }
  }
  // The raw value of a key, or null; marks it known.
  const nlohmann::json* raw(const std::string& key) {
    known_.insert(key);
    if (!j_.is_object() || !j_.contains(key)) return nullptr;
    return &j_.at(key);
  }
  // Adds a problem.
  void problem(const std::string& p) { problems_.push_back(p); }
  // Throws std::invalid_argument listing unknown keys, bad values and `extra` problems.
  void finish(const std::vector<std::string>& extra = {}) {
    if (j_.is_object())
      for (auto it = j_.begin(); it != j_.end(); ++it)
        if (!known_.count(it.key())) problems_.push_back("unknown key \"" + it.key() + "\"");
    for (const auto& p : extra) problems_.push_back(p);
    if (problems_.empty()) return;
    std::string msg = who_ + ": invalid config:";
    for (const auto& p : problems_) msg += " " + p + ";";
    throw std::invalid_argument(msg);
  }

 private:
  template <class T>
  static std::string expected_name() {
    if constexpr (std::is_same_v<T, bool>) return "a boolean";
    else if constexpr (std::is_integral_v<T>) return "an integer";
    else if constexpr (std::is_floating_point_v<T>) return "a number";
    else if constexpr (std::is_same_v<T, std::string>) return "a string";
    else return "a list";
  }
  const nlohmann::json& j_;
  std::string who_;
  std::set<std::string> known_;
  std::vector<std::string> problems_;
};

// Throws std::invalid_argument "<who>: invalid config: p1; p2;" when problems is non-empty.
inline void throw_problems(const std::string& who, const std::vector<std::string>& problems) {
  if (problems.empty()) return;
  std::string msg = who + ": invalid config:";
  for (const auto& p : problems) msg += " " + p + ";";
  throw std::invalid_argument(msg);
}

}  // namespace guard::baselines::detail
