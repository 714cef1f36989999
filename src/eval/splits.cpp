#include "guard/eval/splits.h"

#include <algorithm>
#include <cmath>
#include <map>
#include <random>
#include <set>
#include <stdexcept>

namespace guard::eval {

namespace {

// n choose k as a double (enough to compare with a split count).
double choose(int n, int k) {
  double c = 1;
  for (int i = 1; i <= k; ++i) c = c * (n - k + i) / i;
  return c;
}

// The held-out unit sets of every split (see make_splits).
std::vector<std::set<int>> unseen_sets(const std::vector<int>& units, const SplitConfig& cfg) {
  std::mt19937_64 rng(cfg.seed);
  std::vector<int> order = units;
  for (std::size_t i = order.size(); i > 1; --i) std::swap(order[i - 1], order[rng() % i]);
  const int n_blocks = static_cast<int>((order.size() + cfg.n_unseen - 1) / cfg.n_unseen);
  std::vector<std::set<int>> out;
  auto fresh = [&out](const std::set<int>& s) { return std::find(out.begin(), out.end(), s) == out.end(); };
  for (int s = 0; s < std::min(cfg.n_splits, n_blocks); ++s) {
    std::set<int> u;
    for (int k = 0; k < cfg.n_unseen; ++k) u.insert(order[static_cast<std::size_t>(s * cfg.n_unseen + k) % order.size()]);
    if (fresh(u)) out.push_back(u);
  }
  while (static_cast<int>(out.size()) < cfg.n_splits) {
    std::vector<int> pick = units;
    for (std::size_t i = pick.size(); i > 1; --i) std::swap(pick[i - 1], pick[rng() % i]);
    std::set<int> u(pick.begin(), pick.begin() + cfg.n_unseen);
    if (fresh(u)) out.push_back(u);
  }
  return out;
}

}  // namespace

std::vector<TaskSplit> make_splits(const RolloutSet& set, const SplitConfig& cfg) {
  std::set<int> task_set;
  for (const auto& r : set.rollouts) task_set.insert(r.task_id);
  std::vector<int> tasks(task_set.begin(), task_set.end());
  // The units held out: every task alone, or the tasks of each group (groups in name order).
  std::vector<std::vector<int>> units;
  if (cfg.task_groups.empty()) {
    for (int t : tasks) units.push_back({t});
  } else {
    std::map<std::string, std::vector<int>> by_group;
    for (int t : tasks) {
      const auto it = cfg.task_groups.find(t);
      if (it == cfg.task_groups.end())
        throw std::invalid_argument("splits: task " + std::to_string(t) + " has no group in task_groups");
      by_group[it->second].push_back(t);
    }
    for (auto& [name, members] : by_group) units.push_back(members);
  }
  const int n_units = static_cast<int>(units.size());
  const std::string unit_word = cfg.task_groups.empty() ? " tasks" : " task groups";
  if (cfg.n_splits < 1 || cfg.n_unseen < 1 || n_units <= cfg.n_unseen)
    throw std::invalid_argument("splits: " + std::to_string(n_units) + unit_word + " cannot hold out " +
                                std::to_string(cfg.n_unseen) + " per split (need more" + unit_word + " than held out)");
  if (!(cfg.train_fraction > 0 && cfg.selection_fraction > 0 && cfg.train_fraction + cfg.selection_fraction < 1))
    throw std::invalid_argument("splits: train_fraction and selection_fraction must be > 0 and leave a seen-test share (sum < 1), got " +
                                std::to_string(cfg.train_fraction) + " and " + std::to_string(cfg.selection_fraction));
  if (static_cast<double>(cfg.n_splits) > choose(n_units, cfg.n_unseen))
    throw std::invalid_argument("splits: " + std::to_string(cfg.n_splits) + " distinct splits asked for, but " +
                                std::to_string(n_units) + unit_word + " have only " +
                                std::to_string(static_cast<long long>(choose(n_units, cfg.n_unseen))) + " sets of " +
                                std::to_string(cfg.n_unseen));
  std::vector<int> unit_ids(units.size());
  for (std::size_t u = 0; u < units.size(); ++u) unit_ids[u] = static_cast<int>(u);
  std::vector<std::set<int>> held_out;
  for (const auto& picked : unseen_sets(unit_ids, cfg)) {
    std::set<int> ts;
    for (int u : picked) ts.insert(units[static_cast<std::size_t>(u)].begin(), units[static_cast<std::size_t>(u)].end());
    held_out.push_back(ts);
  }

  std::vector<TaskSplit> out;
  for (int s = 0; s < cfg.n_splits; ++s) {
    TaskSplit sp;
    sp.index = s;
    const std::set<int>& unseen = held_out[static_cast<std::size_t>(s)];
    for (int t : tasks) (unseen.count(t) ? sp.unseen_tasks : sp.seen_tasks).push_back(t);
    // per (task, label) stratum: shuffle, then train | selection | seen-test
    std::map<std::pair<int, bool>, std::vector<std::size_t>> strata;
    for (std::size_t i = 0; i < set.rollouts.size(); ++i) {
      const auto& r = set.rollouts[i];
      if (unseen.count(r.task_id))
        sp.unseen.push_back(i);
      else
        strata[{r.task_id, r.failed}].push_back(i);
    }
    std::mt19937_64 srng(cfg.seed * 1000003 + static_cast<std::uint64_t>(s) + 1);
    for (auto& [key, idx] : strata) {
      for (std::size_t i = idx.size(); i > 1; --i) std::swap(idx[i - 1], idx[srng() % i]);
      const auto n = idx.size();
      auto n_train = static_cast<std::size_t>(std::lround(cfg.train_fraction * static_cast<double>(n)));
      auto n_sel = static_cast<std::size_t>(std::lround(cfg.selection_fraction * static_cast<double>(n)));
      if (n >= 3) {
        n_train = std::clamp<std::size_t>(n_train, 1, n - 2);
        n_sel = std::clamp<std::size_t>(n_sel, 1, n - 1 - n_train);
      } else {
        n_train = std::min(n_train, n);
        n_sel = std::min(n_sel, n - n_train);
      }
      for (std::size_t j = 0; j < n; ++j)
        (j < n_train ? sp.train : j < n_train + n_sel ? sp.selection : sp.seen_test).push_back(idx[j]);
    }
    for (auto* part : {&sp.train, &sp.selection, &sp.seen_test}) std::sort(part->begin(), part->end());
    out.push_back(std::move(sp));
  }
  return out;
}

}  // namespace guard::eval
