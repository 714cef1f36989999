#include "guard/eval/splits.h"

#include <algorithm>
#include <cmath>
#include <map>
#include <random>
#include <set>
#include <stdexcept>

namespace guard::eval {

std::vector<TaskSplit> make_splits(const baselines::RolloutSet& set, const SplitConfig& cfg) {
  std::set<int> task_set;
  for (const auto& r : set.rollouts) task_set.insert(r.task_id);
  std::vector<int> tasks(task_set.begin(), task_set.end());
  if (cfg.n_splits < 1 || cfg.n_unseen < 1 || static_cast<int>(tasks.size()) <= cfg.n_unseen)
    throw std::invalid_argument("splits: " + std::to_string(tasks.size()) + " tasks cannot hold out " +
                                std::to_string(cfg.n_unseen) + " per split (need more tasks than held out)");
  if (!(cfg.train_fraction > 0 && cfg.train_fraction < 1))
    throw std::invalid_argument("splits: train_fraction must be in (0, 1)");
  std::mt19937_64 rng(cfg.seed);
  std::vector<int> order = tasks;
  for (std::size_t i = order.size(); i > 1; --i) std::swap(order[i - 1], order[rng() % i]);

  std::vector<TaskSplit> out;
  for (int s = 0; s < cfg.n_splits; ++s) {
    TaskSplit sp;
    sp.index = s;
    std::set<int> unseen;
    for (int k = 0; k < cfg.n_unseen; ++k)
      unseen.insert(order[static_cast<std::size_t>(s * cfg.n_unseen + k) % order.size()]);
    for (int t : tasks) (unseen.count(t) ? sp.unseen_tasks : sp.seen_tasks).push_back(t);
    // per (task, label) stratum: shuffle, first round(frac * n) to train
    std::map<std::pair<int, bool>, std::vector<std::size_t>> strata;
    for (std::size_t i = 0; i < set.rollouts.size(); ++i) {
      const auto& r = set.rollouts[i];
      if (unseen.count(r.task_id))
        sp.eval_unseen.push_back(i);
      else
        strata[{r.task_id, r.failed}].push_back(i);
    }
    std::mt19937_64 srng(cfg.seed * 1000003 + static_cast<std::uint64_t>(s) + 1);
    for (auto& [key, idx] : strata) {
      for (std::size_t i = idx.size(); i > 1; --i) std::swap(idx[i - 1], idx[srng() % i]);
      auto n_train = static_cast<std::size_t>(std::lround(cfg.train_fraction * static_cast<double>(idx.size())));
      if (idx.size() >= 2) n_train = std::clamp<std::size_t>(n_train, 1, idx.size() - 1);
      for (std::size_t j = 0; j < idx.size(); ++j) (j < n_train ? sp.train : sp.eval_seen).push_back(idx[j]);
    }
    std::sort(sp.train.begin(), sp.train.end());
    std::sort(sp.eval_seen.begin(), sp.eval_seen.end());
    out.push_back(std::move(sp));
  }
  return out;
}

}  // namespace guard::eval
