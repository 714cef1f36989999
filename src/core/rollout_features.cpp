// Rollout feature streams: sizes, validation, prefixes, subsets and splits.
#include "guard/core/rollout_features.h"

#include <algorithm>
#include <cmath>
#include <random>
#include <set>
#include <sstream>
#include <stdexcept>

namespace guard {

namespace {
std::string shape_str(const std::vector<std::int64_t>& s) {
  std::ostringstream o;
  o << "(";
  for (std::size_t i = 0; i < s.size(); ++i) o << (i ? ", " : "") << s[i];
  o << ")";
  return o.str();
}
}  // namespace

std::size_t FeatureStream::step_size() const {
  if (step_shape.empty()) return 0;
  std::size_t n = 1;
  for (auto d : step_shape) {
    if (d <= 0) return 0;
    n *= static_cast<std::size_t>(d);
  }
  return n;
}

std::size_t FeatureStream::length() const {
  const std::size_t s = step_size();
  return s ? data.size() / s : 0;
}

std::size_t RolloutFeatures::length() const { return streams.empty() ? 0 : streams.begin()->second.length(); }

const FeatureStream& RolloutFeatures::stream(const std::string& name) const {
  auto it = streams.find(name);
  if (it == streams.end())
    throw std::invalid_argument("rollout " + id + ": missing stream \"" + name + "\"");
  return it->second;
}

std::vector<std::string> RolloutFeatures::problems() const {
  std::vector<std::string> p;
  const std::string who = "rollout " + id;
  if (streams.empty()) p.push_back(who + ": no streams");
  const std::size_t T = length();
  for (const auto& [name, s] : streams) {
    const std::size_t n = s.step_size();
    if (n == 0) {
      p.push_back(who + ": stream \"" + name + "\": step shape " + shape_str(s.step_shape) + " must be non-empty and positive");
      continue;
    }
    if (s.data.size() % n != 0)
      p.push_back(who + ": stream \"" + name + "\": " + std::to_string(s.data.size()) +
                  " values is not a multiple of the step size " + std::to_string(n));
    if (s.length() != T)
      p.push_back(who + ": stream \"" + name + "\": " + std::to_string(s.length()) + " steps, expected " +
                  std::to_string(T) + " like the other streams");
    for (std::size_t i = 0; i < s.data.size(); ++i)
      if (!std::isfinite(s.data[i])) {
        p.push_back(who + ": stream \"" + name + "\": non-finite value at step " + std::to_string(i / n));
        break;
      }
  }
  if (!lse.empty() && lse.size() != T)
    p.push_back(who + ": lse: " + std::to_string(lse.size()) + " flags, expected T = " + std::to_string(T));
  if (!calib.empty()) {
    if (calib.size() != T)
      p.push_back(who + ": calib: " + std::to_string(calib.size()) + " flags, expected T = " + std::to_string(T));
    for (auto c : calib)
      if (c > 1) {
        p.push_back(who + ": calib: flags must be 0 or 1");
        break;
      }
  }
  return p;
}

RolloutFeatures RolloutFeatures::prefix(std::size_t n) const {
  RolloutFeatures out;
  out.id = id;
  out.task_id = task_id;
  out.failed = failed;
  const std::size_t T = length();
  if (n > T) n = T;
  if (!calib.empty()) out.calib.assign(calib.begin(), calib.begin() + static_cast<std::ptrdiff_t>(std::min(n, calib.size())));
  if (!lse.empty()) out.lse.assign(lse.begin(), lse.begin() + static_cast<std::ptrdiff_t>(std::min(n, lse.size())));
  for (const auto& [name, s] : streams) {
    FeatureStream c;
    c.step_shape = s.step_shape;
    c.data.assign(s.data.begin(), s.data.begin() + static_cast<std::ptrdiff_t>(n * s.step_size()));
    out.streams.emplace(name, std::move(c));
  }
  return out;
}

std::vector<std::string> RolloutSet::problems() const {
  std::vector<std::string> p;
  std::set<std::string> ids;
  std::map<std::string, std::vector<std::int64_t>> shapes;
  for (const auto& r : rollouts) {
    for (auto& q : r.problems()) p.push_back(std::move(q));
    if (!ids.insert(r.id).second) p.push_back("rollout " + r.id + ": duplicate id");
    for (const auto& [name, s] : r.streams) {
      auto it = shapes.find(name);
      if (it == shapes.end()) shapes.emplace(name, s.step_shape);
      else if (it->second != s.step_shape)
        p.push_back("rollout " + r.id + ": stream \"" + name + "\": step shape " + shape_str(s.step_shape) +
                    ", expected " + shape_str(it->second) + " like earlier rollouts");
    }
  }
  return p;
}

void RolloutSet::validate(const std::string& what) const {
  const auto p = problems();
  if (p.empty()) return;
  std::string msg = what + ":";
  for (const auto& q : p) msg += " " + q + ";";
  throw std::invalid_argument(msg);
}

std::vector<int> RolloutSet::labels() const {
  std::vector<int> y;
  for (const auto& r : rollouts) y.push_back(r.failed ? 1 : 0);
  return y;
}

std::vector<std::size_t> RolloutSet::all_indices() const {
  std::vector<std::size_t> i(rollouts.size());
  for (std::size_t k = 0; k < i.size(); ++k) i[k] = k;
  return i;
}

std::vector<std::size_t> RolloutSet::with_label(const std::vector<std::size_t>& indices, bool want_failed) const {
  std::vector<std::size_t> out;
  for (auto i : indices)
    if (rollouts.at(i).failed == want_failed) out.push_back(i);
  return out;
}

std::vector<std::size_t> RolloutSet::indices_of_tasks(const std::vector<int>& tasks) const {
  std::vector<std::size_t> out;
  for (std::size_t i = 0; i < rollouts.size(); ++i)
    if (std::find(tasks.begin(), tasks.end(), rollouts[i].task_id) != tasks.end()) out.push_back(i);
  return out;
}

RolloutSet RolloutSet::subset(const std::vector<std::size_t>& indices) const {
  RolloutSet out;
  out.rollouts.reserve(indices.size());
  for (std::size_t i : indices) {
    if (i >= rollouts.size())
      throw std::out_of_range("rollout set subset: index " + std::to_string(i) + " >= size " +
                              std::to_string(rollouts.size()));
    out.rollouts.push_back(rollouts[i]);
  }
  return out;
}

std::pair<std::vector<std::size_t>, std::vector<std::size_t>> stratified_split(
    const RolloutSet& set, const std::vector<std::size_t>& indices, double second_fraction, std::uint64_t seed) {
  if (!(second_fraction >= 0.0 && second_fraction < 1.0))
    throw std::invalid_argument("stratified_split: second_fraction must be in [0, 1), got " +
                                std::to_string(second_fraction));
  std::mt19937_64 rng(seed);
  std::vector<std::size_t> first, second;
  for (int label = 0; label <= 1; ++label) {
    std::vector<std::size_t> group;
    for (std::size_t i : indices) {
      if (i >= set.size()) throw std::out_of_range("stratified_split: index out of range");
      if (static_cast<int>(set.rollouts[i].failed) == label) group.push_back(i);
    }
    std::shuffle(group.begin(), group.end(), rng);
    std::size_t n2 = static_cast<std::size_t>(std::llround(second_fraction * static_cast<double>(group.size())));
    if (second_fraction > 0.0 && n2 == 0 && group.size() >= 2) n2 = 1;
    if (n2 >= group.size() && group.size() >= 2) n2 = group.size() - 1;
    second.insert(second.end(), group.begin(), group.begin() + static_cast<std::ptrdiff_t>(n2));
    first.insert(first.end(), group.begin() + static_cast<std::ptrdiff_t>(n2), group.end());
  }
  std::sort(first.begin(), first.end());
  std::sort(second.begin(), second.end());
  return {first, second};
}

void require_streams(const RolloutSet& set, const std::vector<std::size_t>& indices,
                     const std::vector<std::string>& names, const std::string& who) {
  if (indices.empty()) throw std::invalid_argument(who + ": empty rollout selection");
  for (const auto& name : names) {
    const std::vector<std::int64_t>* first = nullptr;
    for (auto i : indices) {
      if (i >= set.size())
        throw std::invalid_argument(who + ": rollout index " + std::to_string(i) + " out of range (set has " +
                                    std::to_string(set.size()) + ")");
      const auto& r = set.rollouts[i];
      const auto& s = r.stream(name);
      if (s.step_size() == 0 || s.data.size() % s.step_size() != 0)
        throw std::invalid_argument(who + ": rollout " + r.id + ": stream \"" + name + "\": malformed (step shape " +
                                    shape_str(s.step_shape) + ", " + std::to_string(s.data.size()) + " values)");
      if (!first) first = &s.step_shape;
      else if (*first != s.step_shape)
        throw std::invalid_argument(who + ": rollout " + r.id + ": stream \"" + name + "\": step shape " +
                                    shape_str(s.step_shape) + ", expected " + shape_str(*first));
    }
  }
}

}  // namespace guard
