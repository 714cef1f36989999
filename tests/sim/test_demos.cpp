// Demonstration files: layout and round trip (read back in C++ and by h5py),
// crash safety (a SIGKILLed collection resumes to the same file content as an
// uninterrupted one), incomplete groups, and bad-input errors.
#include <gtest/gtest.h>

#include <signal.h>
#include <sys/wait.h>
#include <unistd.h>

#include <chrono>
#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <memory>
#include <thread>

#include "guard/io/hdf5.h"
#include "guard/sim/demos.h"
#include "guard/sim/image_io.h"
#include "guard_test_config.h"
#include "scratch_dir.h"
#include "h5py_holder.h"

using namespace guard::sim;
namespace fs = std::filesystem;

namespace {

// Threads of this process (/proc/self/task). fork() copies only the calling thread, so a
// child forked after earlier tests started worker threads (the renderer's, libgomp's) can
// deadlock on a lock one of them held.
std::size_t thread_count() {
  std::size_t n = 0;
  for (const auto& e : fs::directory_iterator("/proc/self/task")) n += e.is_directory();
  return n;
}

const std::filesystem::path& scratch_dir() { return guard::testing::scratch_dir("guard_test_demos_"); }

std::string temp_path(const std::string& name) {
  const fs::path dir = scratch_dir();
  fs::create_directories(dir);
  const fs::path p = dir / name;
  fs::remove_all(p);
  return p.string();
}

DemoCollectConfig small_config(const std::string& out) {
  DemoCollectConfig c;
  c.tasks = {"press_button", "close_drawer"};
  c.episodes_per_task = 2;
  c.out_path = out;
  c.seed = 5;
  return c;
}

}  // namespace

TEST(Demos, RoundTripLayoutAndReplay) {
  const std::string out = temp_path("demos.h5");
  const std::string video = temp_path("video");
  DemoCollectConfig cfg = small_config(out);
  cfg.video_dir = video;
  int calls = 0;
  const DemoCollectResult r = collect_demos(cfg, [&](const DemoProgress& p) {
    ++calls;
    EXPECT_LE(p.total_demos, p.total_target);
  });
  EXPECT_EQ(r.written, 4);
  ASSERT_EQ(r.tasks.size(), 2u);
  for (const auto& t : r.tasks) {
    EXPECT_EQ(t.demos, 2);
    EXPECT_GE(t.attempts, 2);
  }
  EXPECT_GE(calls, 4);
  const auto names = list_demos(out);
  ASSERT_EQ(names, (std::vector<std::string>{"demo_0", "demo_1", "demo_2", "demo_3"}));

  // read back and replay: the stored actions reproduce the stored observations
  const DemoEpisode d = read_demo(out, "demo_2");
  EXPECT_EQ(d.task_id, "close_drawer");
  EXPECT_EQ(d.instruction, "close the drawer");
  EXPECT_EQ(d.seed, 5u + 100000u * 4u + static_cast<std::uint64_t>(d.attempt));
  EXPECT_EQ(d.height, 64);
  ASSERT_GT(d.steps, 5);
  EXPECT_EQ(d.dones.back(), 1);
  EXPECT_EQ(d.dones.front(), 0);
  EXPECT_FLOAT_EQ(d.rewards.back(), 1.f);
  EnvConfig ec = EnvConfig::from_json(d.env_config);
  EXPECT_EQ(ec.task_id, "close_drawer");
  Env env(ec);
  Observation o = env.reset(d.seed);
  const std::size_t frame = 64 * 64 * 3;
  for (int t = 0; t < d.steps; ++t) {
    ASSERT_TRUE(std::equal(o.agentview_rgb.begin(), o.agentview_rgb.end(), d.agentview_rgb.begin() + static_cast<std::ptrdiff_t>(t * frame)))
        << "step " << t;
    ASSERT_TRUE(std::equal(o.robot_state.begin(), o.robot_state.end(), d.robot_state.begin() + t * 8)) << "step " << t;
    Action a;
    std::copy(d.actions.begin() + t * 4, d.actions.begin() + t * 4 + 4, a.begin());
    o = env.step(a);
  }
  EXPECT_TRUE(env.success());

  // video: one contact sheet and the frames of the first episode of each task
  const RgbImage sheet = read_png(video + "/press_button_demo_0.png");
  EXPECT_EQ(sheet.height % 64, 0);
  EXPECT_EQ(sheet.width, 4 * 128);
  EXPECT_TRUE(fs::exists(video + "/close_drawer_demo_2/frame_0000.png"));

  // an independent reader: h5py sees the robomimic layout
  const std::string script = temp_path("check_demos.py");
  std::ofstream(script) << R"(import sys, json, h5py, numpy as np
f = h5py.File(sys.argv[1], 'r')
data = f['data']
demos = sorted(data.keys(), key=lambda k: int(k.split('_')[1]))
assert demos == ['demo_0', 'demo_1', 'demo_2', 'demo_3'], demos
total = 0
for k in demos:
    g = data[k]
    T = g['actions'].shape[0]
    total += T
    assert g['obs/agentview_rgb'].shape == (T, 64, 64, 3) and g['obs/agentview_rgb'].dtype == np.uint8
    assert g['obs/eye_in_hand_rgb'].shape == (T, 64, 64, 3)
    assert g['obs/robot_state'].shape == (T, 8) and g['obs/robot_state'].dtype == np.float32
    assert g['actions'].dtype == np.float32 and np.abs(g['actions'][()]).max() <= 1.0
    d = g['dones'][()]
    assert d[-1] == 1 and d[:-1].sum() == 0
    assert int(g.attrs['num_samples']) == T and int(g.attrs['complete']) == 1
    cfg = json.loads(g.attrs['env_config'])
    assert cfg['task_id'] == g.attrs['task_id'], cfg
    # the wrist and front views differ and are not blank
    a = g['obs/agentview_rgb'][0].astype(int)
    assert a.std() > 10 and (a != g['obs/eye_in_hand_rgb'][0]).any()
assert int(data.attrs['total']) == total, (int(data.attrs['total']), total)
args = json.loads(data.attrs['env_args'])
assert args['image_size'] == 64 and args['env_name'] == 'guard_tabletop'
print('ok')
)";
  if (std::system(GUARD_SYSTEM_PYTHON " -c 'import h5py' 2>/dev/null") == 0) {
    const std::string cmd = std::string(GUARD_SYSTEM_PYTHON) + " " + script + " " + out;
    EXPECT_EQ(std::system(cmd.c_str()), 0) << cmd;
  }
}

// A collection killed with SIGKILL in the middle of an episode resumes to a
// file with the same demos (seeds, actions, images) as an uninterrupted run.
TEST(Demos, KilledCollectionResumesToTheSameFile) {
  const std::string killed = temp_path("killed.h5");
  const std::string reference = temp_path("reference.h5");
  DemoCollectConfig cfg = small_config(killed);
  cfg.tasks = {"press_button"};
  cfg.episodes_per_task = 6;
  if (thread_count() > 1)
    GTEST_SKIP() << "fork() needs a single-threaded process and " << thread_count()
                 << " threads run here; ctest runs this test in a process of its own";

  int pipefd[2];
  ASSERT_EQ(pipe(pipefd), 0);
  const pid_t child = fork();
  ASSERT_GE(child, 0);
  if (child == 0) {  // the collection to be killed: reports each finished episode on the pipe
    close(pipefd[0]);
    try {
      collect_demos(cfg, [&](const DemoProgress& p) {
        if (p.last_success) {
          const char c = 'x';
          if (write(pipefd[1], &c, 1) != 1) _exit(3);
        }
      });
    } catch (...) {
      _exit(2);
    }
    _exit(0);
  }
  close(pipefd[1]);
  int seen = 0;
  char c;
  while (seen < 3 && read(pipefd[0], &c, 1) == 1) ++seen;
  std::this_thread::sleep_for(std::chrono::milliseconds(40));  // inside the next episode
  kill(child, SIGKILL);
  int status = 0;
  waitpid(child, &status, 0);
  close(pipefd[0]);
  ASSERT_EQ(seen, 3);
  ASSERT_TRUE(WIFSIGNALED(status)) << "the child finished before it was killed";

  const auto partial = list_demos(killed);
  EXPECT_GE(partial.size(), 3u);
  EXPECT_LT(partial.size(), 6u);

  // without --resume an existing file is refused
  try {
    collect_demos(cfg);
    FAIL() << "expected SimError";
  } catch (const SimError& e) {
    EXPECT_NE(std::string(e.what()).find("--resume"), std::string::npos) << e.what();
  }
  cfg.resume = true;
  const DemoCollectResult r = collect_demos(cfg);
  EXPECT_EQ(r.written, 6 - static_cast<int>(partial.size()));
  EXPECT_EQ(r.tasks.at(0).demos, 6);

  DemoCollectConfig ref = small_config(reference);
  ref.tasks = {"press_button"};
  ref.episodes_per_task = 6;
  collect_demos(ref);
  const auto a = list_demos(killed), b = list_demos(reference);
  ASSERT_EQ(a, b);
  for (const auto& name : a) {
    const DemoEpisode x = read_demo(killed, name), y = read_demo(reference, name);
    EXPECT_EQ(x.seed, y.seed) << name;
    EXPECT_EQ(x.actions, y.actions) << name;
    EXPECT_EQ(x.agentview_rgb, y.agentview_rgb) << name;
    EXPECT_EQ(x.eye_in_hand_rgb, y.eye_in_hand_rgb) << name;
  }
}

// A reader holding the file while demos are collected (h5py, as a notebook would) costs no
// demo: the writer waits for it and the file equals a collection alone; held past busy_wait_s,
// the collection stops with an error naming the file and --resume, the demos written so far
// kept, and --resume then completes it to the same file.
TEST(Demos, AReaderHoldingTheFileCostsNoDemo) {
  if (!guard::testing::have_h5py()) GTEST_SKIP() << "h5py is not installed for " GUARD_SYSTEM_PYTHON;
  const std::string held = temp_path("held.h5"), alone = temp_path("held_alone.h5"), stuck = temp_path("held_stuck.h5");
  collect_demos(small_config(alone));
  std::unique_ptr<guard::testing::H5pyHolder> holder;
  std::thread releaser;
  struct JoinAtExit {  // joined on every way out (a throwing collection would otherwise terminate)
    std::thread& t;
    ~JoinAtExit() {
      if (t.joinable()) t.join();
    }
  } join_at_exit{releaser};
  collect_demos(small_config(held), [&](const DemoProgress& p) {
    if (p.last_success && p.total_demos == 1) {  // held from the first demo on, let go 1.5 s later
      holder = std::make_unique<guard::testing::H5pyHolder>(held);
      releaser = std::thread([&] {
        std::this_thread::sleep_for(std::chrono::milliseconds(1500));
        holder->release();
      });
    }
  });
  ASSERT_TRUE(releaser.joinable()) << "the holder never started";
  releaser.join();
  auto same_files = [&](const std::string& a_path, const std::string& b_path) {
    const auto a = list_demos(a_path), b = list_demos(b_path);
    ASSERT_EQ(a, b);
    ASSERT_EQ(a.size(), 4u);
    for (const auto& name : a) {
      const DemoEpisode x = read_demo(a_path, name), y = read_demo(b_path, name);
      EXPECT_EQ(x.seed, y.seed) << name;
      EXPECT_EQ(x.actions, y.actions) << name;
      EXPECT_EQ(x.agentview_rgb, y.agentview_rgb) << name;
    }
  };
  same_files(held, alone);

  auto cfg = small_config(stuck);
  cfg.busy_wait_s = 1;
  std::unique_ptr<guard::testing::H5pyHolder> stays;
  try {
    collect_demos(cfg, [&](const DemoProgress& p) {
      if (p.last_success && p.total_demos == 2) stays = std::make_unique<guard::testing::H5pyHolder>(stuck);
    });
    ADD_FAILURE() << "expected an error naming the held file";
  } catch (const SimError& e) {
    const std::string msg = e.what();
    EXPECT_NE(msg.find(stuck + ": held by another process for 1 s; 2 demos are in it"), std::string::npos) << msg;
    EXPECT_NE(msg.find("--resume"), std::string::npos) << msg;
  }
  stays.reset();
  EXPECT_EQ(list_demos(stuck).size(), 2u);
  cfg.resume = true;
  EXPECT_EQ(collect_demos(cfg).written, 2);
  same_files(stuck, alone);
  auto bad = small_config(stuck);
  bad.busy_wait_s = -1;
  EXPECT_FALSE(bad.problems().empty());
}

// Per-task counts: a task collected with another count than the rest keeps that many demos,
// and they are the same episodes (seeds, actions) a collection of that task alone gives.
TEST(Demos, PerTaskCountsKeepThoseEpisodes) {
  const std::string out = temp_path("per_task.h5");
  const std::string alone = temp_path("alone.h5");
  DemoCollectConfig cfg = small_config(out);  // press_button, close_drawer
  cfg.episodes_per_task = 1;
  cfg.episodes_for = {{"close_drawer", 3}};
  const DemoCollectResult r = collect_demos(cfg);
  ASSERT_EQ(r.tasks.size(), 2u);
  EXPECT_EQ(r.tasks[0].demos, 1);
  EXPECT_EQ(r.tasks[1].demos, 3);
  DemoCollectConfig ref = small_config(alone);
  ref.tasks = {"close_drawer"};
  ref.episodes_per_task = 3;
  collect_demos(ref);
  const auto names = list_demos(out), ref_names = list_demos(alone);
  ASSERT_EQ(names.size(), 4u);
  ASSERT_EQ(ref_names.size(), 3u);
  EXPECT_EQ(read_demo(out, names[0]).task_id, "press_button");
  for (std::size_t k = 0; k < 3; ++k) {
    const DemoEpisode x = read_demo(out, names[k + 1]), y = read_demo(alone, ref_names[k]);
    EXPECT_EQ(x.task_id, "close_drawer");
    EXPECT_EQ(x.seed, y.seed);
    EXPECT_EQ(x.actions, y.actions);
  }
  DemoCollectConfig bad = small_config(out);
  bad.episodes_for = {{"open_drawer", 3}, {"close_drawer", 0}};  // not collected; count < 1
  const auto p = bad.problems();
  ASSERT_EQ(p.size(), 2u);
  const std::string both = p[0] + " | " + p[1];
  EXPECT_NE(both.find("'open_drawer' is not among"), std::string::npos) << both;
  EXPECT_NE(both.find("for 'close_drawer', got 0"), std::string::npos) << both;
}

// A group without the commit marker (the episode in flight when a run died)
// is invisible to readers and deleted by resume.
TEST(Demos, IncompleteGroupIsIgnoredAndRemovedOnResume) {
  const std::string out = temp_path("incomplete.h5");
  DemoCollectConfig cfg = small_config(out);
  cfg.tasks = {"press_button"};
  cfg.episodes_per_task = 1;
  collect_demos(cfg);
  {
    auto f = guard::io::Hdf5File::open(out, guard::io::FileMode::kReadWrite);
    auto g = f.create_group("data/demo_1");
    g.write("actions", std::vector<float>{0, 0, 0, 0}, {1, 4});
    g.set_attr("task_id", "press_button");
  }
  EXPECT_EQ(list_demos(out), std::vector<std::string>{"demo_0"});
  EXPECT_THROW(read_demo(out, "demo_1"), guard::io::Hdf5Error);
  cfg.resume = true;
  cfg.episodes_per_task = 2;
  const DemoCollectResult r = collect_demos(cfg);
  EXPECT_EQ(r.removed_incomplete, 1);
  EXPECT_EQ(r.written, 1);
  EXPECT_EQ(list_demos(out), (std::vector<std::string>{"demo_0", "demo_1"}));
  EXPECT_GT(read_demo(out, "demo_1").steps, 0);
}

TEST(Demos, BadInputGivesClearErrors) {
  DemoCollectConfig cfg;
  cfg.tasks = {"no_such_task"};
  cfg.episodes_per_task = 0;
  cfg.env.image_size = 33;
  const auto p = cfg.problems();
  ASSERT_EQ(p.size(), 4u);  // task, episodes, out, image size
  EXPECT_THROW(cfg.validate(), SimError);

  // resuming with other settings is refused, naming the field
  const std::string out = temp_path("mismatch.h5");
  DemoCollectConfig a = small_config(out);
  a.tasks = {"press_button"};
  a.episodes_per_task = 1;
  collect_demos(a);
  a.resume = true;
  a.env.image_size = 96;
  try {
    collect_demos(a);
    FAIL() << "expected SimError";
  } catch (const SimError& e) {
    EXPECT_NE(std::string(e.what()).find("image_size"), std::string::npos) << e.what();
  }
  // another --seed would append demos of other attempt seeds under the same task (duplicates
  // of nothing the file says): refused, naming both seeds, with the file unchanged
  a.env.image_size = small_config(out).env.image_size;
  a.seed = small_config(out).seed + 1;
  a.episodes_per_task = 2;
  try {
    collect_demos(a);
    FAIL() << "expected SimError";
  } catch (const SimError& e) {
    const std::string msg = e.what();
    EXPECT_NE(msg.find("--seed " + std::to_string(small_config(out).seed)), std::string::npos) << msg;
    EXPECT_NE(msg.find("this run has " + std::to_string(a.seed)), std::string::npos) << msg;
    EXPECT_EQ(msg.find('\n'), std::string::npos) << msg;
  }
  EXPECT_EQ(list_demos(out), std::vector<std::string>{"demo_0"});
  // a dataset with the wrong dtype names the file, the dataset and the dtypes
  {
    auto f = guard::io::Hdf5File::open(out, guard::io::FileMode::kReadWrite);
    f.remove("data/demo_0/dones");
    f.write("data/demo_0/dones", std::vector<float>{1.f});
  }
  try {
    read_demo(out, "demo_0");
    FAIL() << "expected Hdf5Error";
  } catch (const guard::io::Hdf5Error& e) {
    const std::string msg = e.what();
    EXPECT_NE(msg.find("mismatch.h5: /data/demo_0/dones: expected dtype int64, found float32"), std::string::npos) << msg;
  }
  // not an HDF5 file
  const std::string junk = temp_path("junk.h5");
  std::ofstream(junk) << "junk";
  EXPECT_THROW(list_demos(junk), guard::io::Hdf5Error);
}

// Takeover episodes: a lead that is a second copy of the task's expert executes what the
// expert would, so the episode is the expert's own and the recorded part is the expert
// episode from the handover on, action for action. That holds only because the taking-over
// expert was shown every state the lead went through (a fresh expert at the handover would
// start its first skill's first phase again). A lead that never hands over ends the episode
// itself: nothing recorded, not a success.
TEST(Demos, TakeoverByTheExpertItselfRecordsTheExpertEpisodeFromTheHandover) {
  EnvConfig ec;
  ec.task_id = "pick_place_bowl";
  Env env(ec), ref_env(ec);
  const std::uint64_t seed = 11;
  auto ref_expert = make_expert(ec.task_id);
  const ExpertEpisode ref = run_expert_episode(ref_env, *ref_expert, seed, /*record=*/true);
  ASSERT_TRUE(ref.success);
  ASSERT_GT(ref.steps, 40);
  for (const int h : {1, 23, 37}) {
    auto lead_expert = make_expert(ec.task_id), expert = make_expert(ec.task_id);
    const EpisodeLead lead = [&](const Observation&, int step, std::uint64_t) -> std::vector<Action> {
      if (step == 0) lead_expert->reset();
      if (step >= h) return {};
      return {lead_expert->act(env.world_state())};
    };
    const ExpertEpisode ep = run_takeover_episode(env, *expert, seed, lead);
    EXPECT_EQ(ep.handover, h);
    EXPECT_FALSE(ep.lead_ended);
    EXPECT_TRUE(ep.success);
    EXPECT_EQ(ep.steps, ref.steps);
    ASSERT_EQ(ep.actions.size(), static_cast<std::size_t>(ref.steps - h)) << "h " << h;
    for (std::size_t t = 0; t < ep.actions.size(); ++t) {
      ASSERT_EQ(ep.actions[t], ref.actions[t + static_cast<std::size_t>(h)]) << "h " << h << " t " << t;
      ASSERT_EQ(ep.observations[t].robot_state, ref.observations[t + static_cast<std::size_t>(h)].robot_state) << t;
    }
    ASSERT_EQ(ep.grounding.size(), ep.actions.size());
    EXPECT_EQ(ep.grounding.front(), ref.grounding[static_cast<std::size_t>(h)]);
  }
  // a fresh expert at the handover (what the shadowing prevents) is not the expert's episode
  {
    auto lead_expert = make_expert(ec.task_id), expert = make_expert(ec.task_id);
    const int h = 37;
    Observation obs = env.reset(seed);
    lead_expert->reset();
    for (int t = 0; t < h; ++t) obs = env.step(lead_expert->act(env.world_state()));
    expert->reset();
    EXPECT_NE(expert->act(env.world_state()), ref.actions[static_cast<std::size_t>(h)])
        << "the test's handover falls where a fresh expert happens to agree: pick another step";
  }
  // the lead never hands over: it ends the episode (here by the expert's success)
  auto lead_expert = make_expert(ec.task_id), expert = make_expert(ec.task_id);
  const ExpertEpisode all = run_takeover_episode(env, *expert, seed, [&](const Observation&, int step, std::uint64_t) {
    if (step == 0) lead_expert->reset();
    return std::vector<Action>{lead_expert->act(env.world_state())};
  });
  EXPECT_TRUE(all.lead_ended);
  EXPECT_FALSE(all.success);
  EXPECT_TRUE(all.actions.empty());
  EXPECT_EQ(all.handover, ref.steps);
  EXPECT_EQ(all.steps, ref.steps);
}

// A takeover collection: each demo starts where the lead handed over (here: the gripper held
// still for 6 steps, then the expert), records the handover and the lead, and a resume must
// name the same lead; an expert file cannot be continued as a takeover one.
TEST(Demos, TakeoverCollectionRecordsTheHandoverAndTheLead) {
  const std::string out = temp_path("takeover.h5");
  DemoCollectConfig cfg = small_config(out);
  cfg.tasks = {"press_button"};
  cfg.lead = [](const Observation&, int step, std::uint64_t) {
    return step < 6 ? std::vector<Action>{Action{0.f, 0.f, 0.f, -1.f}, Action{0.f, 0.f, 0.f, -1.f}} : std::vector<Action>{};
  };
  cfg.lead_json = R"({"lead":"hold still"})";
  const DemoCollectResult r = collect_demos(cfg);
  ASSERT_EQ(r.written, 2);
  EXPECT_EQ(r.tasks.front().lead_ended, 0);
  const auto names = list_demos(out);
  ASSERT_EQ(names.size(), 2u);
  {
    auto f = guard::io::Hdf5File::open(out, guard::io::FileMode::kReadOnly);
    EXPECT_EQ(f.open_group("data").attr_string("lead"), cfg.lead_json);
    for (const auto& n : names) EXPECT_EQ(f.open_group("data/" + n).attr_int64("handover"), 6) << n;
  }
  // the first frame is the state after the 6 held steps, not the reset
  const DemoEpisode d = read_demo(out, names.front());
  Env env(EnvConfig::from_json(d.env_config));
  Observation o = env.reset(d.seed);
  const std::vector<float> reset_state(o.robot_state.begin(), o.robot_state.end());
  for (int t = 0; t < 6; ++t) o = env.step(Action{0.f, 0.f, 0.f, -1.f});
  EXPECT_TRUE(std::equal(o.robot_state.begin(), o.robot_state.end(), d.robot_state.begin()));
  EXPECT_TRUE(std::equal(o.agentview_rgb.begin(), o.agentview_rgb.end(), d.agentview_rgb.begin()));
  // a resume with another lead, or without one, is refused naming /data/lead; the file is unchanged
  for (const std::string other : {std::string(R"({"lead":"another"})"), std::string()}) {
    DemoCollectConfig again = cfg;
    again.resume = true;
    again.episodes_per_task = 3;
    if (other.empty()) again.lead = nullptr;
    else again.lead_json = other;
    try {
      collect_demos(again);
      ADD_FAILURE() << "expected a refusal";
    } catch (const SimError& e) {
      EXPECT_NE(std::string(e.what()).find("/data/lead"), std::string::npos) << e.what();
    }
    EXPECT_EQ(list_demos(out).size(), 2u);
  }
  // a lead needs a JSON object naming it
  DemoCollectConfig bad = cfg;
  bad.lead_json = "hold still";
  EXPECT_NE(bad.problems().back().find("lead_json: expected a JSON object"), std::string::npos);
}
