// The environment: determinism, rendering, control, errors and counters.
#include <gtest/gtest.h>

#include <cmath>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <set>

#include <mujoco/mujoco.h>

#include "guard/sim/env.h"
#include "guard/sim/expert.h"
#include "scratch_dir.h"

using namespace guard::sim;
namespace fs = std::filesystem;

namespace {

Env make_env(const std::string& task, bool render = true, int size = 64) {
  EnvConfig c;
  c.task_id = task;
  c.render = render;
  c.image_size = size;
  return Env(c);
}

std::string temp_path(const std::string& name) {
  return (guard::testing::scratch_dir("guard_test_sim_") / name).string();
}

const std::uint8_t* pixel(const std::vector<std::uint8_t>& img, int size, int r, int c) {
  return img.data() + (static_cast<std::size_t>(r) * size + c) * 3;
}

}  // namespace

// Same seed and actions: identical observations, bit for bit (images included).
TEST(Env, DeterministicBitForBit) {
  EnvConfig c;
  c.task_id = "stack_cubes";
  c.variation = VariationConfig::harder();  // colour/light jitter and action noise are seeded too
  Env a(c), b(c);
  Observation oa = a.reset(42), ob = b.reset(42);
  EXPECT_EQ(oa.agentview_rgb, ob.agentview_rgb);
  auto expert = make_expert("stack_cubes");
  expert->reset();
  for (int t = 0; t < 40; ++t) {
    const Action act = expert->act(a.world_state());
    oa = a.step(act);
    ob = b.step(act);
    ASSERT_EQ(oa.robot_state, ob.robot_state) << "step " << t;
    ASSERT_EQ(oa.agentview_rgb, ob.agentview_rgb) << "step " << t;
    ASSERT_EQ(oa.eye_in_hand_rgb, ob.eye_in_hand_rgb) << "step " << t;
  }
  // a reset to the same seed replays the same episode in the same Env
  Observation first = a.reset(42);
  Observation again = b.reset(42);
  EXPECT_EQ(first.agentview_rgb, again.agentview_rgb);
  Observation other = b.reset(43);
  EXPECT_NE(first.agentview_rgb, other.agentview_rgb);
  EXPECT_NE(first.robot_state, other.robot_state);
}

TEST(Env, SuccessIsFalseAtResetForEveryTask) {
  for (const auto& id : task_ids()) {
    Env env = make_env(id, /*render=*/false);
    for (std::uint64_t seed = 0; seed < 20; ++seed) {
      env.reset(seed);
      EXPECT_FALSE(env.success()) << id << " seed " << seed;
      EXPECT_FALSE(env.done()) << id;
      for (bool g : env.task().subgoals(env.world_state())) EXPECT_FALSE(g) << id << " seed " << seed;
    }
    env.reset(0);
    for (int k = 0; k < 5; ++k) env.step({0, 0, 0, -1});  // idling does not solve a task
    EXPECT_FALSE(env.success()) << id;
  }
}

// The robot state is [tcp xyz, opening, tcp velocity xyz, opening velocity],
// and one full step of +x moves the commanded tcp by kActionScale.
TEST(Env, RobotStateLayoutAndActionScale) {
  Env env = make_env("press_button", /*render=*/false);
  Observation o = env.reset(5);
  WorldState ws = env.world_state();
  for (int k = 0; k < 3; ++k) EXPECT_FLOAT_EQ(o.robot_state[k], static_cast<float>(ws.tcp_pos[k]));
  EXPECT_FLOAT_EQ(o.robot_state[3], static_cast<float>(ws.gripper_opening));
  EXPECT_NEAR(ws.gripper_opening, 0.1, 1e-9);  // starts fully open
  const double x0 = ws.tcp_pos[0];
  for (int k = 0; k < 4; ++k) o = env.step({1, 0, 0, -1});
  // 4 steps of 1.5 cm; the tcp trails the mocap target by < 2 mm after 50 ms
  EXPECT_NEAR(o.robot_state[0] - x0, 4 * kActionScale, 0.002);
  EXPECT_GT(o.robot_state[4], 0.005f);  // still moving in +x at the end of the step
  for (int k = 0; k < 10; ++k) o = env.step({0, 0, 0, -1});
  EXPECT_NEAR(o.robot_state[0] - x0, 4 * kActionScale, 0.001);  // settled
  EXPECT_NEAR(o.robot_state[4], 0.0, 0.01);
  for (int k = 0; k < 6; ++k) o = env.step({0, 0, 0, 1});  // close
  EXPECT_LT(o.robot_state[3], 0.002f);
  // out-of-range actions are clipped: 5 behaves like 1
  Env a = make_env("press_button", false), b = make_env("press_button", false);
  a.reset(9);
  b.reset(9);
  const Observation pa = a.step({5, -7, 3, 9}), pb = b.step({1, -1, 1, 1});
  EXPECT_EQ(pa.robot_state, pb.robot_state);
}

// Detours (variation.action_push): with probability 1 a push starts at once and
// overrides x/y of the next 4 executed actions with one direction of magnitude
// 0.4-1, so a commanded standstill moves the tcp 2.4-6 cm in a straight line;
// z and the gripper command are the caller's; the seed fixes the direction.
TEST(Env, DetoursMoveTheTcpStraightAndKeepZAndGripper) {
  auto run = [](std::uint64_t seed, double push, std::vector<std::array<double, 3>>* path) {
    EnvConfig c;
    c.task_id = "press_button";
    c.render = false;
    c.variation.action_push = push;
    Env env(c);
    env.reset(seed);
    path->push_back(env.world_state().tcp_pos);
    Observation o;
    for (int k = 0; k < 4; ++k) {
      o = env.step({0, 0, 0, 1});  // stand still, close the gripper
      path->push_back(env.world_state().tcp_pos);
    }
    return o;
  };
  std::vector<std::array<double, 3>> p, q, r, still;
  const Observation o = run(3, 1.0, &p);
  run(3, 1.0, &q);
  run(4, 1.0, &r);
  run(3, 0.0, &still);
  EXPECT_EQ(p, q);  // seeded
  const double dx = p[4][0] - p[0][0], dy = p[4][1] - p[0][1];
  const double d = std::hypot(dx, dy);
  // the tcp trails its mocap target by < 2 mm after a 50 ms step
  EXPECT_GT(d, 4 * 0.4 * kActionScale - 0.003);
  EXPECT_LT(d, 4 * 1.0 * kActionScale + 0.003);
  EXPECT_NEAR(p[4][2], p[0][2], 0.002);
  // straight: every intermediate point lies on the line from start to end
  for (int k = 1; k < 4; ++k) {
    const double ex = p[k][0] - p[0][0], ey = p[k][1] - p[0][1];
    EXPECT_LT(std::abs(ex * dy - ey * dx) / d, 0.002) << "step " << k;
  }
  EXPECT_LT(o.robot_state[3], 0.01f);  // the gripper closed as commanded
  const double rd = std::hypot(r[4][0] - r[0][0], r[4][1] - r[0][1]);
  EXPECT_GT(std::abs((r[4][0] - r[0][0]) * dy - (r[4][1] - r[0][1]) * dx) / (rd * d), 0.01);  // another direction
  for (const auto& s : still) EXPECT_NEAR(std::hypot(s[0] - still[0][0], s[1] - still[0][1]), 0.0, 0.001);
}

TEST(Env, NonFiniteActionsAreCountedNotFatal) {
  Env env = make_env("open_drawer", /*render=*/false);
  env.reset(1);
  const Observation o = env.step({std::nanf(""), INFINITY, 0, 0});
  EXPECT_EQ(env.counters().nonfinite_actions, 2);
  for (float v : o.robot_state) EXPECT_TRUE(std::isfinite(v));
  EXPECT_EQ(env.counters().physics_warnings, 0);
}

// A cube's projected centre in the front camera shows the cube's colour, and
// the wrist camera sees the cube right below it once the gripper hovers above.
TEST(Env, CamerasRenderObjectsWhereTheyAre) {
  Env env = make_env("pick_place_bowl", true, 64);
  Observation o = env.reset(3);
  ASSERT_EQ(o.agentview_rgb.size(), 64u * 64u * 3u);
  ASSERT_EQ(o.eye_in_hand_rgb.size(), 64u * 64u * 3u);
  const WorldState ws = env.world_state();
  for (Object obj : {Object::kRedCube, Object::kGreenCube}) {
    const Vec3 top{ws.obj(obj).pos[0], ws.obj(obj).pos[1], ws.obj(obj).pos[2] + 0.015};
    const auto rc = env.project("agentview", top, 64);
    ASSERT_GT(rc[2], 0);
    const int r = static_cast<int>(rc[0]), c = static_cast<int>(rc[1]);
    ASSERT_TRUE(r >= 0 && r < 64 && c >= 0 && c < 64);
    const std::uint8_t* p = pixel(o.agentview_rgb, 64, r, c);
    if (obj == Object::kRedCube) {
      EXPECT_GT(p[0], p[1] + 60) << "red cube pixel " << int(p[0]) << "," << int(p[1]) << "," << int(p[2]);
      EXPECT_GT(p[0], p[2] + 60);
    } else {
      EXPECT_GT(p[1], p[0] + 40) << "green cube pixel " << int(p[0]) << "," << int(p[1]) << "," << int(p[2]);
      EXPECT_GT(p[1], p[2] + 40);
    }
  }
  // the image is not flat: many distinct colours
  std::set<int> colours;
  for (std::size_t i = 0; i < o.agentview_rgb.size(); i += 3)
    colours.insert(o.agentview_rgb[i] << 16 | o.agentview_rgb[i + 1] << 8 | o.agentview_rgb[i + 2]);
  EXPECT_GT(colours.size(), 50u);

  // hover 6 cm above the red cube: the wrist image centre is red
  for (int t = 0; t < 40; ++t) {
    const WorldState s = env.world_state();
    const Vec3 goal{s.obj(Object::kRedCube).pos[0], s.obj(Object::kRedCube).pos[1], 0.08};
    Action a{};
    for (int k = 0; k < 3; ++k) a[k] = static_cast<float>(std::max(-1.0, std::min(1.0, 0.8 * (goal[k] - s.tcp_pos[k]) / kActionScale)));
    a[3] = -1;
    o = env.step(a);
  }
  const WorldState s = env.world_state();
  const auto rc = env.project("eye_in_hand", s.obj(Object::kRedCube).pos, 64);
  ASSERT_GT(rc[2], 0);
  EXPECT_NEAR(rc[0], 32, 6);
  EXPECT_NEAR(rc[1], 32, 6);
  const std::uint8_t* p = pixel(o.eye_in_hand_rgb, 64, static_cast<int>(rc[0]), static_cast<int>(rc[1]));
  EXPECT_GT(p[0], p[1] + 60) << int(p[0]) << "," << int(p[1]) << "," << int(p[2]);
  // and the front view differs from the wrist view
  EXPECT_NE(o.agentview_rgb, o.eye_in_hand_rgb);
}

TEST(Env, RenderingOffGivesNoImages) {
  Env env = make_env("press_button", false);
  const Observation o = env.reset(0);
  EXPECT_TRUE(o.agentview_rgb.empty());
  EXPECT_EQ(o.instruction, "press the button");
  EXPECT_THROW(env.render_camera("agentview", 64), SimError);
}

TEST(Env, MalformedSceneGivesAClearError) {
  const std::string bad = temp_path("malformed.xml");
  std::ofstream(bad) << "<mujoco><worldbody><body name='a'><geom type='box' size='1 1'/></body></worldbody>\n";
  EnvConfig c;
  c.scene_path = bad;
  c.render = false;
  try {
    Env env(c);
    FAIL() << "expected SimError";
  } catch (const SimError& e) {
    const std::string msg = e.what();
    EXPECT_NE(msg.find("malformed.xml: MJCF error"), std::string::npos) << msg;
    EXPECT_EQ(msg.find('\n'), std::string::npos) << msg;
  }
  // a valid MJCF that lacks the task objects
  const std::string empty = temp_path("empty.xml");
  std::ofstream(empty) << "<mujoco><worldbody><geom name='floor' type='plane' size='1 1 1'/></worldbody></mujoco>\n";
  c.scene_path = empty;
  try {
    Env env(c);
    FAIL() << "expected SimError";
  } catch (const SimError& e) {
    const std::string msg = e.what();
    EXPECT_NE(msg.find("empty.xml: the scene lacks"), std::string::npos) << msg;
    EXPECT_NE(msg.find("body 'red_cube'"), std::string::npos) << msg;
  }
  c.scene_path = temp_path("missing.xml");
  EXPECT_THROW({ Env env(c); }, SimError);
  // the committed asset loads from its path too
  c.scene_path = std::string(GUARD_SIM_SCENE);
  Env env(c);
  EXPECT_FALSE(env.success());
}

TEST(Env, UnknownTaskIdIsRejected) {
  EnvConfig c;
  c.task_id = "fly_to_the_moon";
  try {
    Env env(c);
    FAIL() << "expected SimError";
  } catch (const SimError& e) {
    EXPECT_NE(std::string(e.what()).find("unknown task id 'fly_to_the_moon'"), std::string::npos) << e.what();
  }
}

TEST(Env, FatalMujocoErrorsThrowInsteadOfWaitingOnStdin) {
  Env env = make_env("press_button", false);  // installs the handlers
  // mju_error is what MuJoCo calls on an invariant violation
  try {
    mju_error("guard test error");
    FAIL() << "expected SimError";
  } catch (const SimError& e) {
    EXPECT_NE(std::string(e.what()).find("guard test error"), std::string::npos) << e.what();
  }
  // the process goes on: the env still steps
  env.reset(1);
  env.step({0, 0, 0, 0});
  EXPECT_EQ(env.steps(), 1);
}

// Observations render both cameras from one scene update; rendering each
// camera on its own (a second code path) gives the same pixels.
TEST(Env, PairedRenderingMatchesSeparateRendering) {
  for (int size : {64, 96}) {
    Env env = make_env("basket_two_cubes", true, size);
    Observation o = env.reset(4);
    for (int i = 0; i < 5; ++i) o = env.step({0.3f, 0.2f, -0.5f, 0.f});
    EXPECT_EQ(env.render_camera("agentview", size), o.agentview_rgb);
    EXPECT_EQ(env.render_camera("eye_in_hand", size), o.eye_in_hand_rgb);
    EXPECT_EQ(o.agentview_rgb.size(), static_cast<std::size_t>(size * size * 3));
  }
}

// Regression: every reset starts without deep interpenetration (MuJoCo 2.2's
// box-box test once gave cube-table contacts 0.5 m deep, ejecting cubes).
TEST(Env, ResetsStartWithoutDeepContacts) {
  for (const auto& id : task_ids()) {
    Env env = make_env(id, false);
    for (std::uint64_t seed = 0; seed < 60; ++seed) {
      env.reset(seed);
      const auto* m = static_cast<const mjModel*>(env.raw_model());
      const auto* d = static_cast<const mjData*>(env.raw_data());
      for (int i = 0; i < d->ncon; ++i)
        ASSERT_GT(d->contact[i].dist, -0.003) << id << " seed " << seed << ": " << mj_id2name(m, mjOBJ_GEOM, d->contact[i].geom1)
                                              << " - " << mj_id2name(m, mjOBJ_GEOM, d->contact[i].geom2);
      // and objects at rest stay on the table for a step
      env.step({0, 0, 0, -1});
      for (std::size_t o = 0; o < kNumObjects; ++o)
        if (env.initial_state().object_active[o]) ASSERT_LT(env.world_state().objects[o].pos[2], 0.05) << id << " seed " << seed;
    }
  }
}
