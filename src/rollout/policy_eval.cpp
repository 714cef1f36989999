#include "guard/rollout/policy_eval.h"

#include <ATen/Parallel.h>
#include <torch/torch.h>

#include <algorithm>
#include <chrono>
#include <cmath>
#include <limits>
#include <cstdio>
#include <nlohmann/json.hpp>
#include <map>
#include <sstream>
#include <stdexcept>

#include "guard/core/flow_sampler.h"
#include "guard/rollout/closed_loop.h"
#include "guard/rollout/runner.h"
#include "guard/sim/demos.h"
#include "rollout/episode_pool.h"

namespace guard::rollout {

namespace {
// A task's first object sub-goal (the cube its instruction names first), nullptr when none.
const sim::Subgoal* first_object_goal(const sim::TaskSpec& t) {
  for (const auto& g : t.goals)
    if (g.moves_object()) return &g;
  return nullptr;
}
// The object of that sub-goal, -1 when none.
int named_object(const sim::TaskSpec& t) {
  const sim::Subgoal* g = first_object_goal(t);
  return g ? static_cast<int>(g->object) : -1;
}
// How far above its start the named cube must be once to count as lifted (m).
constexpr double kLiftedM = 0.02;
}  // namespace

const std::vector<std::string>& failure_phases() {
  static const std::vector<std::string> p = {"wrong object at a goal", "first step met, second not", "first step never met",
                                             "goal not reached",       "another object grasped first", "named cube never touched",
                                             "pushed, not on the target", "touched, never grasped", "grasped, never lifted",
                                             "lifted, not placed"};
  return p;
}

std::string failure_phase(const sim::TaskSpec& task, const PlainEpisode& e) {
  const auto& p = failure_phases();
  if (e.success) return "";
  if (e.wrong_object) return p[0];
  if (task.n_subgoals > 1 && !e.subgoals_ever.empty() && e.subgoals_ever[0]) return p[1];
  const sim::Subgoal* named = first_object_goal(task);
  if (!named) return p[3];
  if (task.n_subgoals > 1 && !task.goals.front().moves_object()) return p[2];
  if (e.first_grasped >= 0 && e.first_grasped != static_cast<int>(named->object)) return p[4];
  if (!e.named_touched) return p[5];
  if (named->kind == sim::Subgoal::Kind::kOnTarget) return p[6];
  if (!e.named_grasped) return p[7];
  if (!e.named_lifted) return p[8];
  return p[9];
}

PlainEpisode run_plain_episode(LoopPolicy& policy, const RolloutConfig& cfg, int global_index) {
  torch::NoGradGuard no_grad;
  sim::Env env(episode_env_config(cfg, global_index));
  PlainEpisode e;
  e.global_index = global_index;
  const auto& task = env.task();
  e.subgoals_ever.assign(static_cast<std::size_t>(task.n_subgoals), false);
  auto track = [&](const sim::WorldState& ws) {
    const auto now = task.subgoals(ws);
    for (std::size_t k = 0; k < now.size() && k < e.subgoals_ever.size(); ++k)
      if (now[k]) e.subgoals_ever[k] = true;
    return now;
  };
  // the plain loop's observer: the executed chunks and the sub-goals met on the way
  struct Plain : LoopObserver {
    PlainEpisode& e;
    const sim::TaskSpec& task;
    std::function<std::vector<bool>(const sim::WorldState&)> track;
    Plain(PlainEpisode& ep, const sim::TaskSpec& ts, std::function<std::vector<bool>(const sim::WorldState&)> tr)
        : e(ep), task(ts), track(std::move(tr)) {}
    bool before_execute(ChunkStep& step) override {
      for (const auto& a : step.actions) e.executed_chunk.insert(e.executed_chunk.end(), a.begin(), a.end());
      return true;
    }
    void after_action(const sim::Env& env) override {
      const auto ws = env.world_state();  // one per control step, for the sub-goals and the grasps
      if (task.n_subgoals > 1) track(ws);
      if (e.first_grasped < 0) {
        for (std::size_t k = 0; k < sim::kNumObjects; ++k)
          if (ws.objects[k].active && ws.objects[k].grasped()) {
            e.first_grasped = static_cast<int>(k);
            break;
          }
      }
      if (named >= 0) {
        const auto& c = ws.objects[static_cast<std::size_t>(named)];
        if (first_step) start_z = c.pos[2];  // after one action: still where the reset put it
        first_step = false;
        e.named_touched = e.named_touched || c.touching_left || c.touching_right;
        e.named_grasped = e.named_grasped || c.grasped();
        e.named_lifted = e.named_lifted || c.pos[2] > start_z + kLiftedM;
      }
    }
    int named = -1;
    bool first_step = true;
    double start_z = 0;
  } plain(e, task, track);
  plain.named = named_object(task);
  e.n_chunks = run_closed_loop(policy, env, reset_seed(cfg, global_index), {&plain}).n_chunks;
  e.end_state = env.world_state();
  e.subgoals_end = track(e.end_state);
  e.length = env.steps();
  e.success = env.success();
  e.instruction = env.instruction();
  e.wrong_object = env.wrong_object_at_goal();
  return e;
}

PolicyEvalResult evaluate_policy(LoopPolicy& policy, const RolloutConfig& cfg,
                                 const std::function<void(int, int, int)>& on_episode, int jobs) {
  cfg.validate();
  const auto t0 = std::chrono::steady_clock::now();
  PolicyEvalResult res;
  for (const auto& t : cfg.tasks) {
    TaskSuccess ts;
    ts.task = t;
    const auto n = static_cast<std::size_t>(sim::find_task(t).n_subgoals);
    ts.subgoal_end.assign(n, 0);
    ts.subgoal_ever.assign(n, 0);
    res.tasks.push_back(ts);
  }
  std::vector<int> mine;
  for (int i = 0; i < cfg.total_episodes(); ++i)
    if (i % cfg.shard_count == cfg.shard_index) mine.push_back(i);
  const int total = static_cast<int>(mine.size());
  std::vector<double> length_sum(cfg.tasks.size(), 0.0);
  detail::run_episode_pool(
      mine, jobs,
      [&, threads = at::get_num_threads()](int i) {
        at::set_num_threads(threads);  // per-thread OpenMP setting: workers use the caller's
        return run_plain_episode(policy, cfg, i);
      },
      [&](int i, const PlainEpisode& e) {
        const auto slot = static_cast<std::size_t>(i / cfg.episodes_per_task);
        auto& ts = res.tasks[slot];
        length_sum[slot] += e.length;
        ++ts.episodes;
        ts.mean_length = length_sum[slot] / ts.episodes;
        ts.successes += e.success;
        for (std::size_t k = 0; k < ts.subgoal_end.size() && k < e.subgoals_end.size(); ++k) {
          ts.subgoal_end[k] += e.subgoals_end[k];
          ts.subgoal_ever[k] += e.subgoals_ever[k];
        }
        ++res.episodes;
        res.successes += e.success;
        EpisodeOutcome o{ts.task, reset_seed(cfg, e.global_index), e};
        o.episode.executed_chunk = {};
        res.outcomes.push_back(std::move(o));
        if (on_episode) on_episode(res.episodes, total, res.successes);
      });
  std::sort(res.outcomes.begin(), res.outcomes.end(),
            [](const EpisodeOutcome& a, const EpisodeOutcome& b) { return a.episode.global_index < b.episode.global_index; });
  res.wall_s = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  return res;
}

namespace {
struct SplitTotal {
  int episodes = 0, successes = 0, wrong_object = 0;
};
// Totals per tabletop-goal split (train, held_out_composition, held_out_wording), in that order;
// empty when no episode is of that suite.
std::vector<std::pair<std::string, SplitTotal>> split_totals(const std::vector<EpisodeOutcome>& outcomes) {
  std::vector<std::pair<std::string, SplitTotal>> out = {{"train", {}}, {"held_out_composition", {}}, {"held_out_wording", {}}};
  bool any = false;
  for (const auto& o : outcomes) {
    const auto& t = sim::find_task(o.task);
    if (t.suite != "tabletop-goal") continue;
    any = true;
    for (auto& [name, tot] : out)
      if (name == t.split) {
        ++tot.episodes;
        tot.successes += o.episode.success;
        tot.wrong_object += o.episode.wrong_object;
      }
  }
  if (!any) return {};
  std::vector<std::pair<std::string, SplitTotal>> kept;
  for (auto& p : out)
    if (p.second.episodes > 0) kept.push_back(p);
  return kept;
}
}  // namespace

namespace {
// The place key of a task's first object sub-goal (skill, kind, plate, base): tasks that differ
// only in the colour they name share it.
std::string place_key(const sim::TaskSpec& t) {
  const sim::Subgoal* g = first_object_goal(t);
  if (!g) return "";
  return t.family + "|" + t.skill + "|" + std::to_string(static_cast<int>(g->kind)) + "|" +
         std::to_string(static_cast<int>(g->fixture)) + "|" + std::to_string(t.goals.size()) +
         (g->kind == sim::Subgoal::Kind::kStackedOn ? "|" + std::to_string(static_cast<int>(g->base)) : "");
}
}  // namespace

nlohmann::json PolicyEvalResult::grounding_json(int episodes_per_task) const {
  // first grasps of the tabletop-goal episodes whose instruction names a cube
  struct Acc {
    int episodes = 0, grasped = 0, named = 0;
  };
  std::map<std::string, Acc> by_split;
  bool any = false;
  for (const auto& o : outcomes) {
    const auto& t = sim::find_task(o.task);
    const int named = named_object(t);
    if (t.suite != "tabletop-goal" || named < 0) continue;
    any = true;
    Acc& a = by_split[t.split];
    ++a.episodes;
    a.grasped += o.episode.first_grasped >= 0;
    a.named += o.episode.first_grasped == named;
  }
  if (!any) return nlohmann::json();
  nlohmann::json j;
  j["first_grasp_is_the_named_cube"] = nlohmann::json::object();
  for (const auto& [split, a] : by_split)
    j["first_grasp_is_the_named_cube"][split] = {{"episodes", a.episodes}, {"grasped_any", a.grasped}, {"named", a.named},
                                                 {"rate_of_grasps", a.grasped ? static_cast<double>(a.named) / a.grasped : 0.0}};
  j["chance_rate_of_grasps"] = 0.25;  // four cubes on the table (distractors aside)
  if (episodes_per_task > 0) {
    // paired scenes: episode k of two tasks that name different cubes for the same place ran on
    // one scene; how often does the second follow its words when the first followed its own?
    std::map<std::string, std::map<int, std::vector<std::pair<int, int>>>> scenes;  // place -> k -> (named, grasped)
    for (const auto& o : outcomes) {
      const auto& t = sim::find_task(o.task);
      const int named = named_object(t);
      if (t.suite != "tabletop-goal" || named < 0) continue;
      scenes[place_key(t)][o.episode.global_index % episodes_per_task].emplace_back(named, o.episode.first_grasped);
    }
    int pairs = 0, both = 0;
    for (const auto& [place, by_k] : scenes)
      for (const auto& [k, runs] : by_k)
        for (std::size_t a = 0; a < runs.size(); ++a)
          for (std::size_t b = 0; b < runs.size(); ++b)
            if (a != b && runs[a].first != runs[b].first && runs[a].second == runs[a].first) {
              ++pairs;
              both += runs[b].second == runs[b].first;
            }
    j["swapped_colour"] = {{"pairs_where_the_first_followed", pairs},
                           {"second_followed_its_colour", both},
                           {"rate", pairs ? static_cast<double>(both) / pairs : 0.0}};
  }
  return j;
}

nlohmann::json PolicyEvalResult::failure_phases_json() const {
  std::vector<std::string> skills;
  std::map<std::string, std::map<std::string, int>> counts;  // skill ("all") -> phase ("failures") -> n
  for (const auto& o : outcomes) {
    const auto& t = sim::find_task(o.task);
    if (!counts.count(t.skill)) skills.push_back(t.skill);
    auto& c = counts[t.skill];  // a skill without failures still gets its row
    const std::string ph = failure_phase(t, o.episode);
    if (ph.empty()) continue;
    ++c["failures"];
    ++c[ph];
    ++counts["all"]["failures"];
    ++counts["all"][ph];
  }
  skills.push_back("all");
  nlohmann::json j;
  j["phases"] = failure_phases();
  j["by_skill"] = nlohmann::json::object();
  for (const auto& sk : skills) {
    nlohmann::json row = {{"failures", counts[sk]["failures"]}};
    for (const auto& ph : failure_phases()) row[ph] = counts[sk][ph];
    if (sk == "all")
      j["all"] = row;
    else
      j["by_skill"][sk] = row;
  }
  j["skill_order"] = std::vector<std::string>(skills.begin(), skills.end() - 1);
  return j;
}

std::string PolicyEvalResult::to_json() const {
  nlohmann::json j;
  j["tasks"] = nlohmann::json::array();
  for (const auto& t : tasks)
    j["tasks"].push_back({{"task", t.task},
                          {"episodes", t.episodes},
                          {"successes", t.successes},
                          {"success_rate", t.rate()},
                          {"mean_length", t.mean_length},
                          {"subgoals_end", t.subgoal_end},
                          {"subgoals_ever", t.subgoal_ever}});
  const auto splits = split_totals(outcomes);
  if (!splits.empty()) {
    j["splits"] = nlohmann::json::object();
    for (const auto& [name, t] : splits)
      j["splits"][name] = {{"episodes", t.episodes}, {"successes", t.successes},
                           {"success_rate", t.episodes ? static_cast<double>(t.successes) / t.episodes : 0.0},
                           {"wrong_object", t.wrong_object}};
  }
  j["overall"] = {{"episodes", episodes}, {"successes", successes}, {"success_rate", rate()}};
  j["failure_phases"] = failure_phases_json();
  j["wall_s"] = wall_s;
  return j.dump(2);
}

namespace {

// 0.1 mm: enough to tell where things ended, short lines
double round4(double x) { return std::round(x * 1e4) / 1e4; }

nlohmann::json vec3(const sim::Vec3& v) { return {round4(v[0]), round4(v[1]), round4(v[2])}; }

nlohmann::json world_json(const sim::WorldState& ws) {
  nlohmann::json objects = nlohmann::json::object(), fixtures = nlohmann::json::object();
  for (std::size_t k = 0; k < sim::kNumObjects; ++k) {
    const auto& o = ws.objects[k];
    if (o.active) objects[sim::object_name(static_cast<sim::Object>(k))] = {{"pos", vec3(o.pos)}, {"grasped", o.grasped()}};
  }
  for (std::size_t k = 0; k < sim::kNumFixtures; ++k) {
    const auto& f = ws.fixtures[k];
    if (f.active) fixtures[sim::fixture_name(static_cast<sim::Fixture>(k))] = {{"pos", vec3(f.pos)}};
  }
  return {{"tcp", vec3(ws.tcp_pos)},
          {"gripper_opening", round4(ws.gripper_opening)},
          {"drawer_opening", round4(ws.drawer_opening)},
          {"button_depth", round4(ws.button_depth)},
          {"objects", objects},
          {"fixtures", fixtures}};
}

}  // namespace

std::string PolicyEvalResult::episodes_jsonl() const {
  std::string out;
  for (const auto& o : outcomes) {
    const PlainEpisode& e = o.episode;
    const std::string phase = failure_phase(sim::find_task(o.task), e);
    nlohmann::json j = {{"global_index", e.global_index}, {"task", o.task},         {"instruction", e.instruction},
                        {"seed", o.seed},                 {"success", e.success},   {"wrong_object", e.wrong_object},
                        {"failure_phase", phase.empty() ? nlohmann::json() : nlohmann::json(phase)},
                        {"first_grasped", e.first_grasped >= 0 ? nlohmann::json(sim::object_name(static_cast<sim::Object>(e.first_grasped))) : nlohmann::json()},
                        {"named_touched", e.named_touched}, {"named_grasped", e.named_grasped}, {"named_lifted", e.named_lifted},
                        {"length", e.length},             {"n_chunks", e.n_chunks},
                        {"subgoals_end", e.subgoals_end}, {"subgoals_ever", e.subgoals_ever},
                        {"end", world_json(e.end_state)}};
    out += j.dump() + "\n";
  }
  return out;
}

std::string PolicyEvalResult::to_markdown() const {
  std::ostringstream os;
  os << "| task | successes | success rate | mean length (steps) | sub-goals met at the end (at some step) |\n"
        "|---|---|---|---|---|\n";
  char buf[256];
  for (const auto& t : tasks) {
    std::string goals;
    if (t.subgoal_end.size() > 1)
      for (std::size_t k = 0; k < t.subgoal_end.size(); ++k)
        goals += (k ? ", " : "") + std::to_string(k + 1) + ": " + std::to_string(t.subgoal_end[k]) + " (" +
                 std::to_string(t.subgoal_ever[k]) + ")";
    std::snprintf(buf, sizeof buf, "| `%s` | %d/%d | %.0f %% | %.0f | %s |\n", t.task.c_str(), t.successes, t.episodes,
                  100.0 * t.rate(), t.mean_length, goals.c_str());
    os << buf;
  }
  for (const auto& [name, t] : split_totals(outcomes)) {
    std::snprintf(buf, sizeof buf, "| *%s* | %d/%d | %.0f %% | | wrong object at a goal: %d |\n", name.c_str(), t.successes,
                  t.episodes, t.episodes ? 100.0 * t.successes / t.episodes : 0.0, t.wrong_object);
    os << buf;
  }
  std::snprintf(buf, sizeof buf, "| **all** | %d/%d | %.0f %% | | |\n", successes, episodes, 100.0 * rate());
  os << buf;
  // where the failures stopped: the phases that occur, one row per skill
  const auto fp = failure_phases_json();
  std::vector<std::string> cols;
  for (const auto& ph : failure_phases())
    if (fp["all"][ph].get<int>() > 0) cols.push_back(ph);
  if (!cols.empty()) {
    os << "\nWhere the failures stopped (failure_phase in episodes.jsonl):\n\n| skill | failures |";
    for (const auto& c : cols) os << " " << c << " |";
    os << "\n|---|---|";
    for (std::size_t k = 0; k < cols.size(); ++k) os << "---|";
    os << "\n";
    auto row = [&](const std::string& name, const nlohmann::json& r) {
      os << "| " << name << " | " << r["failures"].get<int>() << " |";
      for (const auto& c : cols) os << " " << r[c].get<int>() << " |";
      os << "\n";
    };
    for (const auto& sk : fp["skill_order"]) row("`" + sk.get<std::string>() + "`", fp["by_skill"][sk.get<std::string>()]);
    row("**all**", fp["all"]);
  }
  return os.str();
}

namespace {

// Running sums of the open-loop check for one task (or all).
struct OpenLoopAcc {
  int frames = 0, steps = 0, grip_ok = 0, other_steps = 0;
  double move = 0, move_first = 0, expert = 0, move_other = 0;
};

// The observation of demo d at step t, with the camera frames of demo `cams` at its step tc
// (tc = t, cams = d: the demo's own frames).
sim::Observation demo_observation(const sim::DemoEpisode& d, int t, const sim::DemoEpisode& cams, int tc) {
  sim::Observation obs;
  const std::size_t frame = static_cast<std::size_t>(d.height) * d.width * 3;
  obs.height = d.height, obs.width = d.width, obs.instruction = d.instruction;
  obs.agentview_rgb.assign(cams.agentview_rgb.begin() + tc * frame, cams.agentview_rgb.begin() + (tc + 1) * frame);
  obs.eye_in_hand_rgb.assign(cams.eye_in_hand_rgb.begin() + tc * frame, cams.eye_in_hand_rgb.begin() + (tc + 1) * frame);
  for (std::size_t k = 0; k < obs.robot_state.size(); ++k)
    obs.robot_state[k] = d.robot_state[static_cast<std::size_t>(t) * obs.robot_state.size() + k];
  return obs;
}

// Mean squared error of the move components (x, y, z) of action p against the expert's e.
double move_sq_error(const sim::Action& p, const float* e) {
  double se = 0;
  for (int k = 0; k < 3; ++k) {
    const double diff = static_cast<double>(p[k]) - e[k];
    se += diff * diff;
  }
  return se / 3;
}

OpenLoopTaskError summarize(const std::string& task, const OpenLoopAcc& x) {
  OpenLoopTaskError r;
  r.task = task;
  r.frames = x.frames;
  if (x.steps) r.mse_move = x.move / x.steps, r.grip_agreement = static_cast<double>(x.grip_ok) / x.steps,
               r.expert_move_sq = x.expert / x.steps;
  if (x.frames) r.mse_move_first = x.move_first / x.frames;
  r.mse_move_other_images = x.other_steps ? x.move_other / x.other_steps : std::numeric_limits<double>::quiet_NaN();
  return r;
}

}  // namespace

OpenLoopResult open_loop_error(LoopPolicy& policy, const std::string& demos_path, int stride, std::uint64_t seed,
                               int max_demos_per_task) {
  if (stride < 1) throw std::invalid_argument("open-loop check: stride must be >= 1");
  torch::NoGradGuard no_grad;
  const auto names = sim::list_demos(demos_path);
  if (names.empty()) throw std::runtime_error(demos_path + ": no complete demos (data/demo_<i> groups)");
  const int K = policy.n_flow_steps(), n_exec = policy.n_action_steps();
  const auto H = policy.chunk_size(), A = policy.action_dim();
  // demos grouped by task (first-appearance order) from the attributes: demos beyond
  // max_demos_per_task are never read
  std::vector<std::string> order;
  std::map<std::string, std::vector<std::string>> by_task;
  for (const auto& name : names) {
    const auto task = sim::read_demo_task_id(demos_path, name);
    auto& list = by_task[task];
    if (list.empty()) order.push_back(task);
    if (max_demos_per_task <= 0 || static_cast<int>(list.size()) < max_demos_per_task) list.push_back(name);
  }
  std::map<std::string, OpenLoopAcc> acc;
  OpenLoopAcc total;
  std::uint64_t frame_index = 0;
  for (const auto& task : order) {
    std::vector<sim::DemoEpisode> demos;
    for (const auto& name : by_task[task]) demos.push_back(sim::read_demo(demos_path, name));
    auto& a = acc[task];
    for (std::size_t j = 0; j < demos.size(); ++j) {
      const auto& d = demos[j];
      // the next demo of the task (cyclically) lends its frames at the same progress
      const sim::DemoEpisode* other = demos.size() > 1 ? &demos[(j + 1) % demos.size()] : nullptr;
      if (other && (other->height != d.height || other->width != d.width))
        throw std::runtime_error(demos_path + ": demos of task '" + task + "' differ in frame size");
      for (int t = 0; t < d.steps; t += stride, ++frame_index) {
        const auto noise = chunk_noise(seed, static_cast<int>(frame_index), H, A);
        auto actions_for = [&](const sim::Observation& obs) {
          const auto enc = policy.encode(obs);
          return policy.to_env_actions(sample_flow(policy.head_for(enc), enc.cache, noise, K), n_exec);
        };
        const auto actions = actions_for(demo_observation(d, t, d, t));
        std::vector<sim::Action> swapped;
        if (other) {
          const int tc = d.steps > 1 ? static_cast<int>(std::lround(static_cast<double>(t) * (other->steps - 1) / (d.steps - 1))) : 0;
          swapped = actions_for(demo_observation(d, t, *other, tc));
        }
        const int n = std::min<int>(n_exec, d.steps - t);
        for (int i = 0; i < n; ++i) {
          const float* e = d.actions.data() + static_cast<std::size_t>(t + i) * 4;
          const auto& p = actions[static_cast<std::size_t>(i)];
          const double se = move_sq_error(p, e), ee = (double(e[0]) * e[0] + double(e[1]) * e[1] + double(e[2]) * e[2]) / 3;
          const double so = other ? move_sq_error(swapped[static_cast<std::size_t>(i)], e) : 0.0;
          for (OpenLoopAcc* x : {&a, &total}) {
            x->move += se, x->expert += ee, ++x->steps;
            x->grip_ok += (p[3] > 0) == (e[3] > 0);
            if (i == 0) x->move_first += se;
            if (other) x->move_other += so, ++x->other_steps;
          }
        }
        ++a.frames, ++total.frames;
      }
    }
  }
  OpenLoopResult res;
  res.n_action_steps = n_exec;
  for (const auto& t : order) res.tasks.push_back(summarize(t, acc[t]));
  res.all = summarize("all", total);
  return res;
}

namespace {
nlohmann::json open_loop_row(const OpenLoopTaskError& t) {
  nlohmann::json j = {{"task", t.task},         {"frames", t.frames},
                      {"mse_move", t.mse_move}, {"mse_move_first", t.mse_move_first},
                      {"grip_agreement", t.grip_agreement}, {"expert_move_sq", t.expert_move_sq}};
  // null when the task has a single demo (no other demo to lend its frames)
  j["mse_move_other_images"] = std::isfinite(t.mse_move_other_images) ? nlohmann::json(t.mse_move_other_images) : nlohmann::json();
  return j;
}
}  // namespace

std::string OpenLoopResult::to_json() const {
  nlohmann::json j;
  j["n_action_steps"] = n_action_steps;
  j["tasks"] = nlohmann::json::array();
  for (const auto& t : tasks) j["tasks"].push_back(open_loop_row(t));
  j["all"] = open_loop_row(all);
  return j.dump(2);
}

std::string OpenLoopResult::to_markdown() const {
  std::ostringstream os;
  os << "| task | frames | move MSE (executed " << n_action_steps
     << ") | move MSE (first) | move MSE, another demo's frames | expert mean move^2 | grip sign agreement |\n"
     << "|---|---|---|---|---|---|---|\n";
  auto row = [&](const OpenLoopTaskError& t, const std::string& label) {
    char buf[256], other[32] = "-";
    if (std::isfinite(t.mse_move_other_images)) std::snprintf(other, sizeof other, "%.4f", t.mse_move_other_images);
    std::snprintf(buf, sizeof buf, "| %s | %d | %.4f | %.4f | %s | %.4f | %.1f %% |\n", label.c_str(), t.frames, t.mse_move,
                  t.mse_move_first, other, t.expert_move_sq, 100.0 * t.grip_agreement);
    os << buf;
  };
  for (const auto& t : tasks) row(t, "`" + t.task + "`");
  row(all, "**all**");
  return os.str();
}

}  // namespace guard::rollout
