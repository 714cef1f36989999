// Internal: typed access to the JSON files of a policy folder (LeRobot's
// config.json, the processor files, tokenizer.json) with one error contract:
// every failure is one std::runtime_error line
//   "<file>: <json.path>: expected <what>, found <type> <value>"
// e.g. "config.json: input_features.observation.state.shape: expected an array
// of integers, found string \"4\"". nlohmann's own type errors never escape.
// Torch-free and header-only (the fuzz targets build it without libtorch).
#pragma once

#include <nlohmann/json.hpp>

#include <cstdint>
#include <fstream>
#include <limits>
#include <sstream>
#include <stdexcept>
#include <string>
#include <utility>
#include <vector>

#include "guard/io/file_kind.h"

namespace guard {
namespace smolvla {
namespace json_fields {

using json = nlohmann::json;

// The JSON type name and (shortened) value of v, for "found ..." in messages.
inline std::string describe(const json& v) {
  const char* type = "value";
  switch (v.type()) {
    case json::value_t::null: return "null";
    case json::value_t::object: type = "object"; break;
    case json::value_t::array: type = "array"; break;
    case json::value_t::string: type = "string"; break;
    case json::value_t::boolean: type = "boolean"; break;
    case json::value_t::number_integer:
    case json::value_t::number_unsigned: type = "integer"; break;
    case json::value_t::number_float: type = "number"; break;
    default: return "binary data";
  }
  // dump() without indentation is one line (control characters are escaped);
  // invalid UTF-8 is replaced instead of throwing.
  std::string text = v.dump(-1, ' ', false, json::error_handler_t::replace);
  if (text.size() > 40) text = text.substr(0, 37) + "...";
  return std::string(type) + " " + text;
}

// A path that exists but is not a regular file is refused before it is opened (io/file_kind.h).
inline void require_regular_file(const std::string& path) {
  if (const char* kind = io::non_regular_file_kind(path))
    throw std::runtime_error(path + ": expected a regular file, found " + kind);
}

// The whole text of a regular file; one-line errors naming the path.
inline std::string read_text_file(const std::string& path) {
  require_regular_file(path);
  std::ifstream f(path, std::ios::binary);
  if (!f) throw std::runtime_error(path + ": cannot open the file");
  std::stringstream ss;
  ss << f.rdbuf();
  if (f.bad()) throw std::runtime_error(path + ": read error");
  return ss.str();
}

// Parses JSON text; `file` names it in the error.
inline json parse_json(const std::string& text, const std::string& file) {
  try {
    return json::parse(text);
  } catch (const std::exception& e) {
    throw std::runtime_error(file + ": not valid JSON (" + std::string(e.what()) + ")");
  }
}

// One value inside a parsed file, with its path from the top ("a.b[2].c").
class Field {
 public:
  Field(const json& value, std::string file, std::string path = "")
      : v_(&value), file_(std::move(file)), path_(std::move(path)) {}

  const json& value() const { return *v_; }
  const std::string& path() const { return path_; }
  const std::string& file() const { return file_; }
  // "<file>: <path>" (or just "<file>" at the top level), the prefix of every message.
  std::string where() const { return path_.empty() ? file_ : file_ + ": " + path_; }

  [[noreturn]] void fail(const std::string& expected) const {
    throw std::runtime_error(where() + ": expected " + expected + ", found " + describe(*v_));
  }
  [[noreturn]] void fail_message(const std::string& message) const { throw std::runtime_error(where() + ": " + message); }

  bool is_null() const { return v_->is_null(); }
  const Field& require_object() const {
    if (!v_->is_object()) fail("an object");
    return *this;
  }
  const Field& require_array() const {
    if (!v_->is_array()) fail("an array");
    return *this;
  }

  // True when this (an object) has `key` with a non-null value.
  bool has(const std::string& key) const {
    require_object();
    auto it = v_->find(key);
    return it != v_->end() && !it->is_null();
  }
  // The member `key` of this object; an error names it when absent (or null).
  Field at(const std::string& key, const std::string& expected = "a value") const {
    require_object();
    auto it = v_->find(key);
    if (it == v_->end() || it->is_null())
      throw std::runtime_error(where() + (path_.empty() ? ": " : ".") + key + ": missing, expected " + expected);
    return Field(*it, file_, child_path(key));
  }

  // Members of an object in key order (nlohmann::json keeps objects sorted), as fields.
  std::vector<std::pair<std::string, Field>> items() const {
    require_object();
    std::vector<std::pair<std::string, Field>> out;
    for (auto it = v_->begin(); it != v_->end(); ++it) out.emplace_back(it.key(), Field(it.value(), file_, child_path(it.key())));
    return out;
  }
  // Elements of an array, as fields.
  std::vector<Field> elements() const {
    require_array();
    std::vector<Field> out;
    for (std::size_t i = 0; i < v_->size(); ++i) out.emplace_back((*v_)[i], file_, path_ + "[" + std::to_string(i) + "]");
    return out;
  }

  std::string str() const {
    if (!v_->is_string()) fail("a string");
    return v_->get<std::string>();
  }
  bool boolean() const {
    if (!v_->is_boolean()) fail("true or false");
    return v_->get<bool>();
  }
  // An integer in [lo, hi] (a float such as 10.5 is refused, as is a value beyond int64).
  std::int64_t int64(std::int64_t lo = std::numeric_limits<std::int64_t>::min(),
                     std::int64_t hi = std::numeric_limits<std::int64_t>::max()) const {
    bool ok = v_->is_number_integer();
    if (ok && v_->is_number_unsigned()) {  // nlohmann parses every non-negative integer as unsigned
      const auto u = v_->get<std::uint64_t>();
      ok = hi >= 0 && u <= static_cast<std::uint64_t>(hi) && (lo <= 0 || u >= static_cast<std::uint64_t>(lo));
    } else if (ok) {
      const auto i = v_->get<std::int64_t>();
      ok = i >= lo && i <= hi;
    }
    if (!ok) fail(range_text("an integer", lo, hi));
    return v_->is_number_unsigned() ? static_cast<std::int64_t>(v_->get<std::uint64_t>()) : v_->get<std::int64_t>();
  }
  // A finite number (integers accepted).
  double number() const {
    if (!v_->is_number()) fail("a number");
    const double x = v_->get<double>();
    if (!(x == x) || x - x != 0) fail("a finite number");
    return x;
  }
  // An array of integers, each in [lo, hi].
  std::vector<std::int64_t> int_array(std::int64_t lo = std::numeric_limits<std::int64_t>::min(),
                                      std::int64_t hi = std::numeric_limits<std::int64_t>::max()) const {
    const std::string expected = "an array of integers";
    if (!v_->is_array()) fail(expected);
    std::vector<std::int64_t> out;
    for (const auto& e : elements()) {
      if (!e.value().is_number_integer()) fail(expected);
      out.push_back(e.int64(lo, hi));
    }
    return out;
  }

  // Optional members: the fallback when absent or null, else checked as above.
  std::string str_or(const std::string& key, const std::string& fallback) const {
    return has(key) ? at(key).str() : fallback;
  }
  std::int64_t int64_or(const std::string& key, std::int64_t fallback,
                        std::int64_t lo = std::numeric_limits<std::int64_t>::min(),
                        std::int64_t hi = std::numeric_limits<std::int64_t>::max()) const {
    return has(key) ? at(key).int64(lo, hi) : fallback;
  }
  double number_or(const std::string& key, double fallback) const { return has(key) ? at(key).number() : fallback; }
  bool bool_or(const std::string& key, bool fallback) const { return has(key) ? at(key).boolean() : fallback; }

 private:
  std::string child_path(const std::string& key) const { return path_.empty() ? key : path_ + "." + key; }
  static std::string range_text(const char* what, std::int64_t lo, std::int64_t hi) {
    const bool no_lo = lo == std::numeric_limits<std::int64_t>::min();
    const bool no_hi = hi == std::numeric_limits<std::int64_t>::max();
    if (no_lo && no_hi) return std::string(what) + " (within int64)";
    if (no_hi) return std::string(what) + " >= " + std::to_string(lo);
    if (no_lo) return std::string(what) + " <= " + std::to_string(hi);
    return std::string(what) + " in [" + std::to_string(lo) + ", " + std::to_string(hi) + "]";
  }

  const json* v_;
  std::string file_;
  std::string path_;
};

}  // namespace json_fields
}  // namespace smolvla
}  // namespace guard
