// The tabletop-goal suite: shared scenes in which only the instruction decides
// the target and the goal. Template coverage, the held-out part, the shared
// scene distribution, the per-episode wording, and the exclusive predicates
// (a wrong object at the goal fails the task and ends the episode).
#include <gtest/gtest.h>

#include <algorithm>
#include <cstdio>
#include <map>
#include <set>
#include <string>
#include <vector>

#include "guard/sim/demos.h"
#include "guard/io/hdf5.h"
#include "guard/sim/expert.h"
#include "guard/sim/grounding.h"
#include "guard/sim/tasks.h"
#include "scratch_dir.h"

using namespace guard::sim;

namespace {

const char* kColours[4] = {"red", "green", "blue", "yellow"};

std::string colour_of(Object o) {
  const std::string n = object_name(o);
  return n.substr(0, n.find('_'));
}

// The words of a sub-goal's place, independent of the wording ("bowl", "right plate", "on blue").
std::string place_key(const Subgoal& g) {
  switch (g.kind) {
    case Subgoal::Kind::kOnPlate: return fixture_name(g.fixture);
    case Subgoal::Kind::kStackedOn: return "on " + colour_of(g.base);
    default: return std::to_string(static_cast<int>(g.kind));
  }
}

// A composition: the skill and its (object, place) pairs, wording aside.
std::string composition(const TaskSpec& t) {
  std::string c = t.skill;
  for (const Subgoal& g : t.goals) c += "|" + (g.moves_object() ? colour_of(g.object) : std::string("-")) + "@" + place_key(g);
  return c;
}

std::set<std::string> words(const std::string& s) {
  std::set<std::string> w;
  std::string cur;
  for (char ch : s + " ") {
    if (ch == ' ') {
      if (!cur.empty()) w.insert(cur);
      cur.clear();
    } else {
      cur += ch;
    }
  }
  return w;
}

WorldState scene_with(std::initializer_list<Fixture> fixtures) {
  WorldState ws;
  for (Fixture f : fixtures) ws.fixtures[static_cast<std::size_t>(f)].active = true;
  ws.fixtures[static_cast<std::size_t>(Fixture::kBowl)].pos = {0, 0.13, 0};
  ws.fixtures[static_cast<std::size_t>(Fixture::kPlateLeft)].pos = {-0.19, 0.12, 0};
  ws.fixtures[static_cast<std::size_t>(Fixture::kPlateRight)].pos = {0.19, 0.12, 0};
  for (std::size_t i = 0; i < 4; ++i) {  // the four cubes in a front row
    ws.objects[i].active = true;
    ws.objects[i].pos = {-0.2 + 0.13 * static_cast<double>(i), -0.07, 0.02};
  }
  return ws;
}

void place(WorldState& ws, Object o, const Vec3& p) { ws.objects[static_cast<std::size_t>(o)].pos = p; }

}  // namespace

TEST(GoalSuite, AtLeastFortyCompositionsOverThreeFamiliesAndEverySkill) {
  const auto& tasks = suite_tasks("tabletop-goal");
  std::set<std::string> ids, families, skills, compositions;
  for (const auto& t : tasks) {
    EXPECT_TRUE(ids.insert(t.id).second) << t.id;
    EXPECT_EQ(t.suite, "tabletop-goal");
    EXPECT_TRUE(t.exclusive) << t.id;
    EXPECT_EQ(t.n_subgoals, static_cast<int>(t.goals.size())) << t.id;
    EXPECT_EQ(t.instruction, t.instructions.front()) << t.id;
    EXPECT_FALSE(t.success_rule.empty()) << t.id;
    families.insert(t.family);
    skills.insert(t.skill);
    if (t.split != "held_out_wording") EXPECT_TRUE(compositions.insert(composition(t)).second) << t.id;
  }
  EXPECT_GE(compositions.size(), 40u);
  EXPECT_EQ(compositions.size(), 43u);
  EXPECT_EQ(families, (std::set<std::string>{"cabinet", "containers", "table"}));
  EXPECT_EQ(skills, (std::set<std::string>{"close_drawer", "open_drawer", "pick_place", "press_button", "push", "stack", "two_step"}));
  // the two suites are one registry: the tabletop suite keeps indices 0-9
  EXPECT_EQ(task_index("two_plates"), 9);
  EXPECT_EQ(task_index(tasks.front().id), 10);
  EXPECT_EQ(all_tasks().size(), 10u + tasks.size());
}

// Each instruction names exactly one task: no wording is shared, within a family or across it,
// so in a shared scene the words alone decide what to do; each names its cubes' colours.
TEST(GoalSuite, EveryWordingNamesOneTaskAndItsCubes) {
  std::map<std::string, std::string> owner;
  for (const auto& t : suite_tasks("tabletop-goal")) {
    EXPECT_GE(t.instructions.size(), 1u) << t.id;
    for (const auto& ins : t.instructions) {
      const auto [it, fresh] = owner.emplace(ins, t.id);
      EXPECT_TRUE(fresh) << "'" << ins << "' is said by " << it->second << " and " << t.id;
      const auto w = words(ins);
      for (const Subgoal& g : t.goals) {
        if (g.moves_object()) EXPECT_TRUE(w.count(colour_of(g.object))) << ins;
        if (g.kind == Subgoal::Kind::kStackedOn) EXPECT_TRUE(w.count(colour_of(g.base))) << ins;
      }
      // colours that the task does not move are not named
      int named = 0;
      for (const char* c : kColours) named += static_cast<int>(w.count(c));
      int moved = 0;
      for (const Subgoal& g : t.goals) moved += g.moves_object() + (g.kind == Subgoal::Kind::kStackedOn);
      EXPECT_EQ(named, moved) << ins;
    }
  }
}

// The held-out part: nine colour-goal pairings no training task has (the colour is moved by
// some training task, the place is a training place of the same skill), and reworded copies of training compositions whose
// wordings share no sentence with training and use a verb no training wording uses.
TEST(GoalSuite, HeldOutCompositionsAndWordingsAreNewButBuiltFromTrainedParts) {
  std::set<std::string> train_compositions, train_instructions, train_words, train_colour_place, train_places;
  std::set<std::string> train_colours;
  for (const auto& t : suite_tasks("tabletop-goal")) {
    if (t.split != "train") continue;
    train_compositions.insert(composition(t));
    for (const auto& ins : t.instructions) {
      train_instructions.insert(ins);
      for (const auto& w : words(ins)) train_words.insert(w);
    }
    for (const Subgoal& g : t.goals) {
      if (!g.moves_object()) continue;
      train_places.insert(t.skill + place_key(g));
      train_colours.insert(colour_of(g.object));
    }
  }
  int held_compositions = 0, held_wordings = 0;
  for (const auto& t : suite_tasks("tabletop-goal")) {
    if (t.split == "held_out_composition") {
      ++held_compositions;
      EXPECT_FALSE(train_compositions.count(composition(t))) << t.id;
      for (const Subgoal& g : t.goals) {
        if (!g.moves_object()) continue;
        EXPECT_TRUE(train_places.count(t.skill + place_key(g))) << t.id << ": its place is never trained";
        EXPECT_TRUE(train_colours.count(colour_of(g.object))) << t.id << ": its colour is never moved in training";
      }
    } else if (t.split == "held_out_wording") {
      ++held_wordings;
      EXPECT_TRUE(train_compositions.count(composition(t))) << t.id << ": a reworded task repeats a trained composition";
      EXPECT_EQ(t.id.substr(t.id.size() - 9), "_reworded");
      for (const auto& ins : t.instructions) {
        EXPECT_FALSE(train_instructions.count(ins)) << ins;
        int new_words = 0;
        for (const auto& w : words(ins)) new_words += !train_words.count(w);
        EXPECT_GE(new_words, 1) << "'" << ins << "' uses only trained words";
      }
    } else {
      EXPECT_EQ(t.split, "train") << t.id;
    }
  }
  EXPECT_EQ(held_compositions, 9);
  EXPECT_EQ(held_wordings, 7);
  EXPECT_EQ(resolve_task_list("train", "tabletop-goal").size(), suite_tasks("tabletop-goal").size() - 16);
  EXPECT_EQ(resolve_task_list("held_out", "tabletop-goal").size(), 16u);
  EXPECT_THROW(resolve_task_list("train"), SimError);  // the tabletop suite has no held-out part
  EXPECT_EQ(resolve_task_list("all", "tabletop-goal"), task_ids("tabletop-goal"));
  EXPECT_EQ(suite_of({"goal_push_red", "goal_open_drawer"}), "tabletop-goal");
  EXPECT_THROW(suite_of({"goal_push_red", "open_drawer"}), SimError);
  EXPECT_THROW(suite_tasks("libero"), SimError);
}

// Nothing in the scene names the task: every task of a family samples the same scene for the
// same seed, under nominal and evaluation variation; only the wording index differs.
// What a VLM stage's colour renaming must leave alone: every held-out wording (compositions and
// rewordings) and no training one; the two-plates wordings (two moved cubes) and not a stacking
// or drawer task (one moved cube each).
TEST(GoalSuite, WordingsARenamingMustLeaveAlone) {
  const auto held = held_out_wordings(), multi = multi_object_wordings();
  auto has = [](const std::vector<std::string>& v, const std::string& w) { return std::find(v.begin(), v.end(), w) != v.end(); };
  EXPECT_TRUE(has(held, "put the green cube on the right plate"));
  EXPECT_TRUE(has(held, "move the red cube into the bowl"));
  std::size_t n_held = 0;
  for (const auto& t : suite_tasks("tabletop-goal")) {  // (a tabletop task may share a held-out wording)
    for (const auto& w : t.instructions) EXPECT_EQ(has(held, w), t.split != "train") << t.id << ": " << w;
    if (t.split != "train") n_held += t.instructions.size();
  }
  EXPECT_EQ(held.size(), n_held);
  EXPECT_TRUE(has(multi, "put the red cube on the left plate and the green cube on the right plate"));
  EXPECT_FALSE(has(multi, "stack the red cube on the blue cube"));
  EXPECT_FALSE(has(multi, "open the drawer and put the red cube in it"));
  EXPECT_FALSE(has(multi, "put the red cube in the bowl"));
}

TEST(GoalSuite, TasksOfOneFamilyShareTheirScene) {
  std::map<std::string, std::vector<const TaskSpec*>> by_family;
  for (const auto& t : suite_tasks("tabletop-goal")) by_family[t.family].push_back(&t);
  for (const auto& [family, tasks] : by_family) {
    ASSERT_GE(tasks.size(), 7u) << family;
    for (const auto& v : {VariationConfig::nominal(), VariationConfig::evaluation()})
      for (std::uint64_t seed = 0; seed < 20; ++seed) {
        const InitialState a = sample_initial_state(*tasks.front(), v, seed);
        for (const TaskSpec* t : tasks) {
          const InitialState b = sample_initial_state(*t, v, seed);
          EXPECT_EQ(a.object_active, b.object_active) << t->id;
          EXPECT_EQ(a.object_pos, b.object_pos) << t->id << " seed " << seed;
          EXPECT_EQ(a.object_yaw, b.object_yaw) << t->id;
          EXPECT_EQ(a.fixture_active, b.fixture_active) << t->id;
          EXPECT_EQ(a.fixture_pos, b.fixture_pos) << t->id;
          EXPECT_EQ(a.drawer_opening, b.drawer_opening) << t->id;
          EXPECT_EQ(a.tcp_start, b.tcp_start) << t->id;
        }
      }
  }
}

// The four cubes are shuffled over the family's four slots: over 200 seeds every colour stands
// in every slot (each of the 16 cells is missed with probability (3/4)^200 ~ 1e-25), always
// inside the slot's range, and the permutation is a permutation.
TEST(GoalSuite, CubesAreShuffledOverTheSlots) {
  for (const char* id : {"goal_put_red_bowl", "goal_push_red", "goal_open_drawer"}) {
    const TaskSpec& t = find_task(id);
    ASSERT_EQ(t.slots.size(), 4u);
    std::set<std::pair<int, int>> seen;
    for (std::uint64_t seed = 0; seed < 200; ++seed) {
      const InitialState s = sample_initial_state(t, VariationConfig::nominal(), seed);
      std::set<int> used;
      for (int c = 0; c < 4; ++c) {
        ASSERT_TRUE(s.object_active[static_cast<std::size_t>(c)]);
        const Vec3& p = s.object_pos[static_cast<std::size_t>(c)];
        int slot = -1;
        for (int k = 0; k < 4; ++k) {
          const Placement& q = t.slots[static_cast<std::size_t>(k)];
          if (p[0] >= q.x.lo && p[0] <= q.x.hi && p[1] >= q.y.lo && p[1] <= q.y.hi) slot = k;
        }
        ASSERT_GE(slot, 0) << id << " seed " << seed << ": cube " << c << " outside every slot";
        used.insert(slot);
        seen.insert({c, slot});
      }
      EXPECT_EQ(used.size(), 4u) << id << " seed " << seed;
    }
    EXPECT_EQ(seen.size(), 16u) << id;
  }
}

// The wording is drawn per episode from the seed, on its own stream: every wording of a task
// turns up over 60 seeds (a wording of 3 is missed with probability 3 (2/3)^60 ~ 1e-10), the
// observation carries it, and the tabletop suite's single instruction is unchanged.
TEST(GoalSuite, EachEpisodeGetsOneOfItsWordings) {
  EnvConfig c;
  c.task_id = "goal_put_red_bowl";
  c.render = false;
  Env env(c);
  std::set<std::string> got;
  for (std::uint64_t seed = 0; seed < 60; ++seed) {
    const Observation o = env.reset(seed);
    EXPECT_EQ(o.instruction, env.instruction());
    EXPECT_EQ(o.instruction, env.task().instructions[static_cast<std::size_t>(env.initial_state().instruction)]);
    got.insert(o.instruction);
  }
  EXPECT_EQ(got, std::set<std::string>(env.task().instructions.begin(), env.task().instructions.end()));
  EnvConfig old;
  old.task_id = "pick_place_bowl";
  old.render = false;
  Env e2(old);
  EXPECT_EQ(e2.reset(5).instruction, "put the red cube in the bowl");
}

// The exclusive predicates, on hand-built states: the right cube at the goal succeeds; a wrong
// cube there fails the task (with or without the right one) and is flagged; the tabletop suite's
// predicates ignore other cubes as before.
TEST(GoalSuite, AWrongObjectAtTheGoalFails) {
  const TaskSpec& red_bowl = find_task("goal_put_red_bowl");
  WorldState ws = scene_with({Fixture::kBowl, Fixture::kPlateLeft, Fixture::kPlateRight});
  EXPECT_FALSE(red_bowl.success(ws));
  EXPECT_FALSE(red_bowl.wrong_object_at_goal(ws));
  place(ws, Object::kRedCube, {0.01, 0.13, 0.03});
  EXPECT_TRUE(red_bowl.success(ws));
  EXPECT_FALSE(red_bowl.wrong_object_at_goal(ws));
  place(ws, Object::kGreenCube, {-0.01, 0.12, 0.03});  // a second cube in the bowl
  EXPECT_FALSE(red_bowl.success(ws));
  EXPECT_TRUE(red_bowl.wrong_object_at_goal(ws));
  EXPECT_EQ(red_bowl.subgoals(ws), std::vector<bool>{false});
  place(ws, Object::kRedCube, {-0.2, -0.07, 0.02});  // only the wrong one
  EXPECT_FALSE(red_bowl.success(ws));
  EXPECT_TRUE(red_bowl.wrong_object_at_goal(ws));
  // a distractor (not a cube) in the bowl is a wrong object too
  WorldState wd = scene_with({Fixture::kBowl});
  wd.objects[static_cast<std::size_t>(Object::kOrangeBox)].active = true;
  place(wd, Object::kOrangeBox, {0, 0.13, 0.02});
  EXPECT_TRUE(red_bowl.wrong_object_at_goal(wd));
  // the tabletop task with the same goal ignores the second cube, as before
  const TaskSpec& old = find_task("pick_place_bowl");
  place(ws, Object::kRedCube, {0.01, 0.13, 0.03});
  EXPECT_TRUE(old.success(ws));
  EXPECT_FALSE(old.wrong_object_at_goal(ws));

  // two plates: each plate has its own cube; swapped cubes fail the other ordering
  const TaskSpec& rg = find_task("goal_plates_red_green");
  const TaskSpec& gr = find_task("goal_plates_green_red");
  WorldState wp = scene_with({Fixture::kBowl, Fixture::kPlateLeft, Fixture::kPlateRight});
  place(wp, Object::kRedCube, {-0.19, 0.12, 0.025});
  EXPECT_EQ(rg.subgoals(wp), (std::vector<bool>{true, false}));
  EXPECT_FALSE(rg.wrong_object_at_goal(wp));
  place(wp, Object::kGreenCube, {0.19, 0.12, 0.025});
  EXPECT_TRUE(rg.success(wp));
  EXPECT_FALSE(gr.success(wp));
  EXPECT_TRUE(gr.wrong_object_at_goal(wp));

  // stacking: the wrong cube on the base cube fails; the named cube on another cube is no success
  const TaskSpec& rb = find_task("goal_stack_red_on_blue");
  WorldState wst = scene_with({Fixture::kTarget, Fixture::kBasket});
  const Vec3 blue = wst.obj(Object::kBlueCube).pos;
  place(wst, Object::kRedCube, {blue[0] + 0.005, blue[1], blue[2] + 0.04});
  EXPECT_TRUE(rb.success(wst));
  place(wst, Object::kRedCube, {-0.2, -0.07, 0.02});
  place(wst, Object::kYellowCube, {blue[0], blue[1] + 0.005, blue[2] + 0.04});
  EXPECT_FALSE(rb.success(wst));
  EXPECT_TRUE(rb.wrong_object_at_goal(wst));
}

// End to end in the simulator: the green cube's expert run on "put the red cube in the bowl"
// delivers the wrong cube; the episode ends there as a failure, long before the step limit.
// The same expert on its own task succeeds from the same scene (the scenes are shared).
TEST(GoalSuite, AWrongCubeDeliveredEndsTheEpisodeAsAFailure) {
  EnvConfig c;
  c.task_id = "goal_put_red_bowl";
  c.render = false;
  Env env(c);
  auto green = make_expert("goal_put_green_bowl");
  const ExpertEpisode ep = run_expert_episode(env, *green, 11, false);
  EXPECT_FALSE(ep.success);
  EXPECT_TRUE(env.wrong_object_at_goal());
  EXPECT_TRUE(env.done());
  EXPECT_LT(ep.steps, env.max_steps());
  EnvConfig g = c;
  g.task_id = "goal_put_green_bowl";
  Env genv(g);
  const ExpertEpisode ok = run_expert_episode(genv, *green, 11, false);
  EXPECT_TRUE(ok.success);
  EXPECT_FALSE(genv.wrong_object_at_goal());
  EXPECT_EQ(ok.steps, ep.steps);  // same scene, same actions: the same step decides both
}

// Demonstrations are collected per suite; a task of the other suite is a one-line problem.
TEST(GoalSuite, DemoCollectionChecksTheSuite) {
  DemoCollectConfig cfg;
  cfg.suite = "tabletop-goal";
  cfg.tasks = {"goal_push_red"};
  cfg.out_path = "/tmp/unused.hdf5";
  EXPECT_TRUE(cfg.problems().empty());
  cfg.tasks = {"goal_push_red", "open_drawer"};
  const auto p = cfg.problems();
  ASSERT_EQ(p.size(), 1u);
  EXPECT_NE(p[0].find("task 'open_drawer' belongs to the tabletop suite, not tabletop-goal"), std::string::npos) << p[0];
  cfg.suite = "libero";
  cfg.tasks = {"goal_push_red"};
  EXPECT_NE(cfg.problems().at(0).find("unknown suite 'libero'"), std::string::npos);
}

// Grounding rows name the current sub-goal's object, place, colour and kind: for "left red,
// right green" the red cube and the left plate until red is placed, then the green cube and
// the right plate; a state sub-goal (the button) names no colour and points at the button.
TEST(GoalSuite, GroundingLabelsFollowTheCurrentSubgoal) {
  const TaskSpec& rg = find_task("goal_plates_red_green");
  WorldState ws = scene_with({Fixture::kBowl, Fixture::kPlateLeft, Fixture::kPlateRight});
  auto row = grounding_labels(rg, ws);
  EXPECT_FLOAT_EQ(row[kGroundTargetX], static_cast<float>(ws.obj(Object::kRedCube).pos[0] / kGroundingScale));
  EXPECT_FLOAT_EQ(row[kGroundTargetY], static_cast<float>(ws.obj(Object::kRedCube).pos[1] / kGroundingScale));
  EXPECT_FLOAT_EQ(row[kGroundPlaceX], static_cast<float>(-0.19 / kGroundingScale));
  EXPECT_EQ(row[kGroundColour], 0.f);
  EXPECT_EQ(row[kGroundKind], static_cast<float>(static_cast<int>(Subgoal::Kind::kOnPlate)));
  EXPECT_EQ(row[kGroundHeld], 0.f);
  EXPECT_EQ(row[kGroundDrawer], 0.f);
  ws.objects[0].touching_left = ws.objects[0].touching_right = true;  // red held
  EXPECT_EQ(grounding_labels(rg, ws)[kGroundHeld], 1.f);
  ws.objects[0].touching_left = ws.objects[0].touching_right = false;
  place(ws, Object::kRedCube, {-0.19, 0.12, 0.025});  // red placed: now green to the right plate
  row = grounding_labels(rg, ws);
  EXPECT_EQ(row[kGroundColour], 1.f);
  EXPECT_FLOAT_EQ(row[kGroundPlaceX], static_cast<float>(0.19 / kGroundingScale));
  EXPECT_FLOAT_EQ(row[kGroundTargetX], static_cast<float>(ws.obj(Object::kGreenCube).pos[0] / kGroundingScale));
  // every named cube's position, whichever the instruction names; the current one's equals the target
  for (int c = 0; c < kNumNamedCubes; ++c) {
    EXPECT_FLOAT_EQ(row[kGroundCubesX + 2 * c], static_cast<float>(ws.objects[c].pos[0] / kGroundingScale)) << c;
    EXPECT_FLOAT_EQ(row[kGroundCubesX + 2 * c + 1], static_cast<float>(ws.objects[c].pos[1] / kGroundingScale)) << c;
  }
  EXPECT_EQ(row[kGroundCubesX + 2], row[kGroundTargetX]);
  EXPECT_EQ(row[kGroundCubesX + 3], row[kGroundTargetY]);
  ws.objects[3].active = false;  // a parked cube reads (0, 0)
  row = grounding_labels(rg, ws);
  EXPECT_EQ(row[kGroundCubesX + 6], 0.f);
  EXPECT_EQ(row[kGroundCubesX + 7], 0.f);

  const TaskSpec& press = find_task("goal_press_button");
  WorldState wb = scene_with({Fixture::kButton, Fixture::kCabinet});
  wb.fixtures[static_cast<std::size_t>(Fixture::kButton)].pos = {0.17, 0.12, 0};
  wb.drawer_opening = 0.052;
  row = grounding_labels(press, wb);
  EXPECT_EQ(row[kGroundColour], -1.f);
  EXPECT_FLOAT_EQ(row[kGroundTargetX], row[kGroundPlaceX]);
  EXPECT_FLOAT_EQ(row[kGroundPlaceX], static_cast<float>(0.17 / kGroundingScale));
  EXPECT_FLOAT_EQ(row[kGroundDrawer], static_cast<float>(0.052 / 0.13));
}

// Demonstration files carry the rows: obs/grounding of a recorded two-plates demo starts with
// the row of the reset state, names red first and green last.
TEST(GoalSuite, DemosRecordTheGroundingRows) {
  const std::string path = (guard::testing::scratch_dir("guard_test_goal_suite_") / "grounding.h5").string();
  std::remove(path.c_str());
  DemoCollectConfig cfg;
  cfg.suite = "tabletop-goal";
  cfg.tasks = {"goal_plates_red_green"};
  cfg.episodes_per_task = 1;
  cfg.out_path = path;
  collect_demos(cfg);
  auto f = guard::io::Hdf5File::open(path, guard::io::FileMode::kReadOnly);
  auto g = f.open_group("data/demo_0");
  const auto rows = g.read<float>("obs/grounding");
  ASSERT_EQ(rows.shape.size(), 2u);
  ASSERT_EQ(rows.shape[1], kGroundingDims);
  const auto T = rows.shape[0];
  EXPECT_EQ(T, g.read<float>("actions").shape[0]);
  EnvConfig ec;
  ec.task_id = "goal_plates_red_green";
  ec.render = false;
  Env env(ec);
  env.reset(static_cast<std::uint64_t>(g.attr_int64("seed")));
  const auto first = grounding_labels(env.task(), env.world_state());
  for (int k = 0; k < kGroundingDims; ++k) EXPECT_FLOAT_EQ(rows.data[static_cast<std::size_t>(k)], first[static_cast<std::size_t>(k)]) << k;
  EXPECT_EQ(rows.data[kGroundColour], 0.f);
  EXPECT_EQ(rows.data[static_cast<std::size_t>((T - 1) * kGroundingDims + kGroundColour)], 1.f);
  f.close();
}
