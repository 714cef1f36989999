// Demonstration collection and reading (layout in include/guard/sim/demos.h).
#include "guard/sim/demos.h"

#include <nlohmann/json.hpp>

#include <algorithm>
#include <chrono>
#include <cstdio>
#include <filesystem>
#include <map>
#include <thread>

#include "guard/io/hdf5.h"
#include "guard/io/record_store.h"
#include "guard/sim/expert.h"
#include "guard/sim/image_io.h"

namespace guard::sim {

namespace fs = std::filesystem;
using io::FileMode;
using io::Hdf5File;
using io::Hdf5Group;

namespace {

constexpr std::int64_t kFormatVersion = 2;  // 2: /data records the collection seed

// demo_<n> -> n, or -1 when the name has another form
long demo_number(const std::string& name) {
  if (name.rfind("demo_", 0) != 0 || name.size() == 5) return -1;
  long n = 0;
  for (std::size_t i = 5; i < name.size(); ++i) {
    if (name[i] < '0' || name[i] > '9') return -1;
    n = n * 10 + (name[i] - '0');
  }
  return n;
}

std::string env_args_json(const DemoCollectConfig& cfg) {
  nlohmann::json j = {{"env_name", "guard_tabletop"},
                      {"type", "mujoco"},
                      {"suite", cfg.suite},
                      {"image_size", cfg.env.image_size},
                      {"variation", nlohmann::json::parse(cfg.env.variation.to_json())},
                      {"scene_path", cfg.env.scene_path},
                      {"action_scale", kActionScale},
                      {"control_hz", 1.0 / (0.002 * kSubsteps)}};
  return j.dump();
}

std::string tasks_json(const std::string& suite) {
  nlohmann::json arr = nlohmann::json::array();
  for (const auto& t : suite_tasks(suite)) {
    nlohmann::json j = {{"id", t.id}, {"instruction", t.instruction}, {"max_steps", t.max_steps}, {"n_subgoals", t.n_subgoals}};
    if (t.suite != "tabletop") {  // the tabletop suite's list stays as files before the second suite wrote it
      j["instructions"] = t.instructions;
      j["family"] = t.family;
      j["split"] = t.split;
    }
    arr.push_back(j);
  }
  return arr.dump();
}

// The content of one demo's group.
void fill_episode(Hdf5Group& g, const std::string& task_id, const std::string& instruction, std::uint64_t seed,
                  int attempt, const std::string& env_config, const ExpertEpisode& ep, int size, int gzip, bool takeover) {
  const std::int64_t T = static_cast<std::int64_t>(ep.actions.size());
  const std::size_t frame = static_cast<std::size_t>(size) * size * 3;
  std::vector<std::uint8_t> agent(static_cast<std::size_t>(T) * frame), wrist(static_cast<std::size_t>(T) * frame);
  std::vector<float> state(static_cast<std::size_t>(T) * kRobotStateDim), actions(static_cast<std::size_t>(T) * 4);
  for (std::int64_t t = 0; t < T; ++t) {
    const Observation& o = ep.observations[static_cast<std::size_t>(t)];
    std::copy(o.agentview_rgb.begin(), o.agentview_rgb.end(), agent.begin() + static_cast<std::ptrdiff_t>(t * static_cast<std::int64_t>(frame)));
    std::copy(o.eye_in_hand_rgb.begin(), o.eye_in_hand_rgb.end(), wrist.begin() + static_cast<std::ptrdiff_t>(t * static_cast<std::int64_t>(frame)));
    std::copy(o.robot_state.begin(), o.robot_state.end(), state.begin() + t * kRobotStateDim);
    std::copy(ep.actions[static_cast<std::size_t>(t)].begin(), ep.actions[static_cast<std::size_t>(t)].end(), actions.begin() + t * 4);
  }
  io::DatasetOptions img;
  img.gzip_level = gzip;
  if (gzip >= 0) img.chunk = {std::min<std::int64_t>(std::max<std::int64_t>(T, 1), 16), size, size, 3};
  g.write("obs/agentview_rgb", agent, {T, size, size, 3}, img);
  g.write("obs/eye_in_hand_rgb", wrist, {T, size, size, 3}, img);
  g.write("obs/robot_state", state, {T, kRobotStateDim});
  g.write("actions", actions, {T, 4});
  if (!ep.grounding.empty()) {
    std::vector<float> ground(static_cast<std::size_t>(T) * kGroundingDims);
    for (std::int64_t t = 0; t < T; ++t)
      std::copy(ep.grounding[static_cast<std::size_t>(t)].begin(), ep.grounding[static_cast<std::size_t>(t)].end(),
                ground.begin() + t * kGroundingDims);
    g.write("obs/grounding", ground, {T, kGroundingDims});
  }
  std::vector<float> rewards(static_cast<std::size_t>(T), 0.f);
  std::vector<std::int64_t> dones(static_cast<std::size_t>(T), 0);
  if (T > 0) {
    rewards.back() = 1.f;
    dones.back() = 1;
  }
  g.write("rewards", rewards, {T});
  g.write("dones", dones, {T});
  g.set_attr("task_id", task_id);
  g.set_attr("instruction", instruction);
  g.set_attr("seed", static_cast<std::int64_t>(seed));
  g.set_attr("attempt", static_cast<std::int64_t>(attempt));
  g.set_attr("num_samples", T);
  g.set_attr("env_config", env_config);
  g.set_attr("success", std::int64_t{1});
  if (takeover) g.set_attr("handover", static_cast<std::int64_t>(ep.handover));
}

// Writes one episode as data/<name>, crash-consistently (io::append_record), and
// adds its samples to data's "total" in the same session.
void write_episode(Hdf5File& f, const std::string& name, const std::string& task_id, const std::string& instruction,
                   std::uint64_t seed, int attempt, const std::string& env_config, const ExpertEpisode& ep, int size,
                   int gzip, bool takeover) {
  Hdf5Group data = f.open_group("data");
  const std::int64_t n_samples = static_cast<std::int64_t>(ep.actions.size());
  io::append_record(data, name, [&](Hdf5Group& g) {
    fill_episode(g, task_id, instruction, seed, attempt, env_config, ep, size, gzip, takeover);
  });
  data.set_attr("total", (data.has_attr("total") ? data.attr_int64("total") : 0) + n_samples);
}

void write_video(const std::string& dir, const std::string& stem, const ExpertEpisode& ep, int size) {
  const fs::path frames = fs::path(dir) / stem;
  fs::create_directories(frames);
  std::vector<RgbImage> sheet;
  const std::size_t n = ep.observations.size();
  const std::size_t every = std::max<std::size_t>(1, (n + 15) / 16);
  for (std::size_t t = 0; t < n; ++t) {
    const Observation& o = ep.observations[t];
    RgbImage both = hstack({RgbImage{size, size, o.agentview_rgb}, RgbImage{size, size, o.eye_in_hand_rgb}});
    char name[32];
    std::snprintf(name, sizeof(name), "frame_%04zu.png", t);
    write_png((frames / name).string(), upscale(both, size < 128 ? 2 : 1));
    if (t % every == 0 || t + 1 == n) sheet.push_back(both);
  }
  if (!sheet.empty()) write_png((fs::path(dir) / (stem + ".png")).string(), grid(sheet, 4));
}

}  // namespace

std::vector<std::string> DemoCollectConfig::problems() const {
  std::vector<std::string> out;
  const auto& suites = suite_names();
  const bool known_suite = std::find(suites.begin(), suites.end(), suite) != suites.end();
  if (!known_suite) out.push_back("suite: unknown suite '" + suite + "' (expected tabletop or tabletop-goal)");
  if (tasks.empty()) out.push_back("tasks: expected at least one task id");
  for (const auto& t : tasks) {
    try {
      if (known_suite && find_task(t).suite != suite)
        out.push_back("tasks: task '" + t + "' belongs to the " + find_task(t).suite + " suite, not " + suite);
    } catch (const std::exception& e) {
      out.push_back(std::string("tasks: ") + e.what());
    }
  }
  if (episodes_per_task < 1 || episodes_per_task > 50000)
    out.push_back("episodes: expected 1..50000 per task, got " + std::to_string(episodes_per_task));
  for (const auto& [task, n] : episodes_for) {
    if (std::find(tasks.begin(), tasks.end(), task) == tasks.end())
      out.push_back("episodes_for: task '" + task + "' is not among the tasks collected");
    if (n < 1 || n > 50000)
      out.push_back("episodes_for: expected 1..50000 episodes for '" + task + "', got " + std::to_string(n));
  }
  if (out_path.empty()) out.push_back("out: expected an output file path");
  if (gzip_level < -1 || gzip_level > 9) out.push_back("gzip_level: expected -1..9, got " + std::to_string(gzip_level));
  if (video_episodes < 0) out.push_back("video_episodes: expected >= 0, got " + std::to_string(video_episodes));
  if (!(busy_wait_s >= 0)) out.push_back("busy_wait_s: expected >= 0 seconds, got " + std::to_string(busy_wait_s));
  if (!env.render) out.push_back("env.render: demonstrations need rendered images (render = true)");
  if (lead) {
    const auto j = nlohmann::json::parse(lead_json, nullptr, /*allow_exceptions=*/false);
    if (j.is_discarded() || !j.is_object()) out.push_back("lead_json: expected a JSON object naming the lead, got '" + lead_json + "'");
  }
  EnvConfig e = env;
  if (!tasks.empty()) e.task_id = tasks.front();
  for (const auto& p : e.problems())
    if (p.rfind("task_id", 0) != 0) out.push_back("env." + p);
  return out;
}

void DemoCollectConfig::validate() const {
  const auto p = problems();
  if (p.empty()) return;
  std::string msg = "invalid demo collection config: ";
  for (std::size_t i = 0; i < p.size(); ++i) msg += (i ? "; " : "") + p[i];
  throw SimError(msg);
}

DemoCollectResult collect_demos(const DemoCollectConfig& cfg, const std::function<void(const DemoProgress&)>& progress) {
  cfg.validate();
  const auto t0 = std::chrono::steady_clock::now();
  DemoCollectResult result;
  const std::string& path = cfg.out_path;
  const bool exists = fs::exists(path);
  if (exists && !cfg.resume)
    throw SimError(path + ": the file exists; pass --resume to continue it or remove it first");

  // existing demos: per task, count and last attempt index
  std::map<std::string, int> have, next_attempt;
  long next_index = 0;
  {
    Hdf5File f = Hdf5File::open(path, FileMode::kCreateOrAppend);
    Hdf5Group data = f.require_group("data");
    const std::string args = env_args_json(cfg);
    if (data.has_attr("env_args")) {
      const auto want = nlohmann::json::parse(args), got = nlohmann::json::parse(data.attr_string("env_args"));
      for (const char* key : {"suite", "image_size", "variation", "scene_path", "action_scale"})
        if (got.value(key, nlohmann::json()) != want.value(key, nlohmann::json()))
          throw SimError(path + ": /data: env_args field '" + key + "' is " + got.value(key, nlohmann::json()).dump() +
                         " in the file but " + want.value(key, nlohmann::json()).dump() + " was requested; resume with the same settings");
      // attempt seeds derive from the collection seed: another seed would append duplicates
      if (!data.has_attr("seed"))
        throw SimError(path + ": /data/seed: missing (a file written before demo files recorded their seed): --resume cannot "
                       "check that it continues the same collection; collect into a new --out");
      const auto stored = static_cast<std::uint64_t>(data.attr_int64("seed"));
      if (stored != cfg.seed)
        throw SimError(path + ": --resume refused: the file was collected with --seed " + std::to_string(stored) +
                       ", this run has " + std::to_string(cfg.seed) + "; resume with the file's seed or collect into a new --out");
      const std::string lead_stored = data.has_attr("lead") ? data.attr_string("lead") : std::string();
      if (lead_stored != (cfg.lead ? cfg.lead_json : std::string()))
        throw SimError(path + ": /data/lead: the file's episodes were started by " +
                       (lead_stored.empty() ? std::string("the expert") : lead_stored) + ", this run's by " +
                       (cfg.lead ? cfg.lead_json : std::string("the expert")) + "; resume with the same lead or collect into a new --out");
    } else {
      data.set_attr("suite", cfg.suite);
      data.set_attr("env_args", args);
      data.set_attr("tasks", tasks_json(cfg.suite));
      data.set_attr("format_version", kFormatVersion);
      data.set_attr("seed", static_cast<std::int64_t>(cfg.seed));
      data.set_attr("total", std::int64_t{0});
      if (cfg.lead) data.set_attr("lead", cfg.lead_json);
    }
    // what a killed writer left (the file's journal already restored its last committed state)
    result.removed_incomplete = static_cast<int>(io::sweep_incomplete(data).removed.size());
    for (const std::string& name : data.list_links()) next_index = std::max(next_index, demo_number(name) + 1);
    std::int64_t total = 0;
    for (const std::string& name : io::list_records(data, "demo_")) {
      Hdf5Group g = data.open_group(name);
      const std::string task = g.attr_string("task_id");
      ++have[task];
      next_attempt[task] = std::max(next_attempt[task], static_cast<int>(g.attr_int64("attempt")) + 1);
      total += g.attr_int64("num_samples");
    }
    data.set_attr("total", total);
    f.close();
  }

  int total_target = 0, total_done = 0;
  for (const auto& t : cfg.tasks) {
    total_target += cfg.episodes_of(t);
    total_done += std::min(have[t], cfg.episodes_of(t));
  }

  for (const std::string& task_id : cfg.tasks) {
    const int ti = task_index(task_id);
    EnvConfig ec = cfg.env;
    ec.task_id = task_id;
    const std::string env_config = ec.to_json();
    TaskDemoStats stats;
    stats.task_id = task_id;
    stats.demos = have[task_id];
    stats.attempts = next_attempt[task_id];
    const int wanted = cfg.episodes_of(task_id);
    if (stats.demos < wanted) {
      Env env(ec);
      auto expert = make_expert(task_id);
      int videos = 0;
      while (stats.demos < wanted) {
        if (stats.attempts >= cfg.max_attempts(task_id)) {
          if (cfg.lead) break;  // takeover: the lead finished or spoiled too many of them; go on
          throw SimError(path + ": task '" + task_id + "': only " + std::to_string(stats.demos) + " successful episodes in " +
                         std::to_string(stats.attempts) + " attempts (expected " + std::to_string(wanted) + ")");
        }
        const int attempt = stats.attempts++;
        const std::uint64_t seed = cfg.seed + 100000ull * static_cast<std::uint64_t>(ti) + static_cast<std::uint64_t>(attempt);
        ExpertEpisode ep = cfg.lead ? run_takeover_episode(env, *expert, seed, cfg.lead)
                                    : run_expert_episode(env, *expert, seed, /*record=*/true);
        stats.lead_ended += ep.lead_ended ? 1 : 0;
        if (ep.success) {
          const std::string name = "demo_" + std::to_string(next_index++);
          // A reader may hold the file (HDF5's lock): wait for it rather than lose the run.
          const auto wait_start = std::chrono::steady_clock::now();
          for (;;) {
            try {
              Hdf5File f = Hdf5File::open(path, FileMode::kReadWrite);
              write_episode(f, name, task_id, env.instruction(), seed, attempt, env_config, ep, ec.image_size, cfg.gzip_level,
                            static_cast<bool>(cfg.lead));
              f.close();
              break;
            } catch (const io::Hdf5BusyError&) {
              if (std::chrono::duration<double>(std::chrono::steady_clock::now() - wait_start).count() >= cfg.busy_wait_s)
                throw SimError(path + ": held by another process for " + std::to_string(static_cast<int>(cfg.busy_wait_s)) +
                               " s; " + std::to_string(total_done) + " demos are in it, run again with --resume to go on");
              std::this_thread::sleep_for(std::chrono::milliseconds(500));
            }
          }
          ++stats.demos;
          ++total_done;
          ++result.written;
          if (!cfg.video_dir.empty() && videos < cfg.video_episodes) {
            write_video(cfg.video_dir, task_id + "_" + name, ep, ec.image_size);
            ++videos;
          }
        }
        if (progress) {
          DemoProgress p;
          p.task_id = task_id;
          p.task_demos = stats.demos;
          p.task_target = wanted;
          p.task_attempts = stats.attempts;
          p.total_demos = total_done;
          p.total_target = total_target;
          p.elapsed_s = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
          p.last_success = ep.success;
          progress(p);
        }
      }
    }
    result.tasks.push_back(stats);
  }
  return result;
}

std::vector<std::string> list_demos(const std::string& path) {
  Hdf5File f = Hdf5File::open(path, FileMode::kReadOnly);
  Hdf5Group data = f.open_group("data");
  std::vector<std::pair<long, std::string>> named;
  for (const std::string& name : data.list_groups()) {
    const long n = demo_number(name);
    if (n >= 0 && data.open_group(name).is_complete()) named.emplace_back(n, name);
  }
  std::sort(named.begin(), named.end());
  std::vector<std::string> out;
  for (auto& p : named) out.push_back(p.second);
  return out;
}

std::string read_demo_task_id(const std::string& path, const std::string& name) {
  Hdf5File f = Hdf5File::open(path, FileMode::kReadOnly);
  return f.open_group("data/" + name).attr_string("task_id");
}

DemoEpisode read_demo(const std::string& path, const std::string& name) {
  Hdf5File f = Hdf5File::open(path, FileMode::kReadOnly);
  Hdf5Group g = f.open_group("data/" + name);
  if (!g.is_complete())
    throw io::Hdf5Error(path + ": /data/" + name + ": expected a complete demo (commit marker 'complete' = 1 missing)");
  DemoEpisode e;
  e.name = name;
  e.task_id = g.attr_string("task_id");
  e.instruction = g.attr_string("instruction");
  e.env_config = g.attr_string("env_config");
  e.seed = static_cast<std::uint64_t>(g.attr_int64("seed"));
  e.attempt = g.attr_int64("attempt");
  auto agent = g.open_dataset("obs/agentview_rgb", io::DType::kUInt8, 4).read<std::uint8_t>();
  auto wrist = g.open_dataset("obs/eye_in_hand_rgb", io::DType::kUInt8, 4).read<std::uint8_t>();
  auto state = g.open_dataset("obs/robot_state", io::DType::kFloat32, 2).read<float>();
  auto actions = g.open_dataset("actions", io::DType::kFloat32, 2).read<float>();
  auto rewards = g.open_dataset("rewards", io::DType::kFloat32, 1).read<float>();
  auto dones = g.open_dataset("dones", io::DType::kInt64, 1).read<std::int64_t>();
  const std::int64_t T = actions.shape[0];
  auto expect = [&](bool ok, const std::string& ds, const std::string& what) {
    if (!ok) throw io::Hdf5Error(path + ": /data/" + name + "/" + ds + ": expected " + what);
  };
  expect(actions.shape[1] == 4, "actions", "shape (T, 4)");
  expect(state.shape[0] == T && state.shape[1] == kRobotStateDim, "obs/robot_state", "shape (T, 8) with T = " + std::to_string(T));
  expect(agent.shape[0] == T && agent.shape[3] == 3, "obs/agentview_rgb", "shape (T, H, W, 3) with T = " + std::to_string(T));
  expect(wrist.shape == agent.shape, "obs/eye_in_hand_rgb", "the shape of obs/agentview_rgb");
  expect(rewards.shape[0] == T, "rewards", "shape (T)");
  expect(dones.shape[0] == T, "dones", "shape (T)");
  e.steps = static_cast<int>(T);
  e.height = static_cast<int>(agent.shape[1]);
  e.width = static_cast<int>(agent.shape[2]);
  e.agentview_rgb = std::move(agent.data);
  e.eye_in_hand_rgb = std::move(wrist.data);
  e.robot_state = std::move(state.data);
  e.actions = std::move(actions.data);
  e.rewards = std::move(rewards.data);
  e.dones = std::move(dones.data);
  return e;
}

}  // namespace guard::sim
