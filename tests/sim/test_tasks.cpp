// Task registry, variation config and initial-state sampling.
#include <gtest/gtest.h>

#include <algorithm>
#include <cmath>
#include <string>
#include <vector>
#include <set>

#include "guard/sim/env.h"
#include "guard/sim/tasks.h"

using namespace guard::sim;

TEST(Tasks, RegistryHasTenDistinctTasksWithThreeTwoStepOnes) {
  const auto& tasks = tabletop_tasks();
  ASSERT_EQ(tasks.size(), 10u);
  std::set<std::string> ids, instructions;
  int two_step = 0;
  for (const auto& t : tasks) {
    ids.insert(t.id);
    instructions.insert(t.instruction);
    EXPECT_FALSE(t.success_rule.empty()) << t.id;
    EXPECT_GT(t.max_steps, 0) << t.id;
    if (t.n_subgoals == 2) ++two_step;
  }
  EXPECT_EQ(ids.size(), 10u);
  EXPECT_EQ(instructions.size(), 10u);
  EXPECT_GE(two_step, 3);
  EXPECT_EQ(task_ids().front(), tasks.front().id);
  EXPECT_EQ(task_index("two_plates"), 9);
}

TEST(Tasks, UnknownTaskIdNamesTheKnownOnes) {
  try {
    find_task("pick_place_moon");
    FAIL() << "expected SimError";
  } catch (const SimError& e) {
    const std::string msg = e.what();
    EXPECT_NE(msg.find("unknown task id 'pick_place_moon'"), std::string::npos) << msg;
    EXPECT_NE(msg.find("open_drawer"), std::string::npos) << msg;
  }
  EXPECT_THROW(resolve_task_list("open_drawer,nope"), SimError);
  EXPECT_THROW(resolve_task_list("open_drawer,open_drawer"), SimError);
  EXPECT_THROW(resolve_task_list(" , "), SimError);
  // an empty id anywhere (doubled or trailing comma) is an error, not skipped
  for (const char* bad : {"press_button,", "press_button,,open_drawer", ",press_button", "press_button, "})
    EXPECT_THROW(resolve_task_list(bad), SimError) << bad;
  EXPECT_EQ(resolve_task_list("all").size(), 10u);
  EXPECT_EQ(resolve_task_list("press_button, open_drawer"), (std::vector<std::string>{"press_button", "open_drawer"}));
  EnvConfig c;
  c.task_id = "nope";
  c.image_size = 50;
  const auto p = c.problems();
  ASSERT_EQ(p.size(), 2u);
  EXPECT_NE(p[0].find("task_id"), std::string::npos);
  EXPECT_NE(p[1].find("image_size must be 64, 96 or 128, got 50"), std::string::npos);
}

TEST(Tasks, VariationValidationAndJsonRoundTrip) {
  EXPECT_TRUE(VariationConfig::nominal().problems().empty());
  EXPECT_TRUE(VariationConfig::harder().problems().empty());
  // The evaluation setting lies between the two: wider ranges and a distractor, no jitter.
  const VariationConfig e = VariationConfig::evaluation();
  EXPECT_TRUE(e.problems().empty());
  EXPECT_TRUE(VariationConfig::from_json(e.to_json()) == e);
  EXPECT_GT(e.position_range_scale, VariationConfig::nominal().position_range_scale);
  EXPECT_LT(e.position_range_scale, VariationConfig::harder().position_range_scale);
  EXPECT_EQ(e.n_distractors, 1);
  EXPECT_EQ(e.color_jitter, 0.0);
  EXPECT_EQ(e.action_noise, VariationConfig::harder().action_noise);
  VariationConfig bad;
  bad.n_distractors = 4;
  bad.color_jitter = -1;
  bad.action_noise = std::nan("");
  bad.action_push = 1.5;
  EXPECT_EQ(bad.problems().size(), 4u);
  EXPECT_THROW(bad.validate(), SimError);
  const VariationConfig h = VariationConfig::harder();
  EXPECT_TRUE(VariationConfig::from_json(h.to_json()) == h);
  // action_push is written only when used (files from before it resume unchanged)
  EXPECT_EQ(h.to_json().find("action_push"), std::string::npos);
  VariationConfig pushed = h;
  pushed.action_push = 0.03;
  EXPECT_NE(pushed.to_json().find("\"action_push\":0.03"), std::string::npos);
  EXPECT_TRUE(VariationConfig::from_json(pushed.to_json()) == pushed);
  EXPECT_FALSE(pushed == h);
  EXPECT_THROW(VariationConfig::from_json("{\"colour_jitter\": 1}"), SimError);
  EXPECT_THROW(VariationConfig::from_json("{\"n_distractors\": 1.5}"), SimError);
  EnvConfig c;
  c.task_id = "stack_cubes";
  c.image_size = 96;
  c.variation = h;
  c.max_steps = 17;
  const EnvConfig back = EnvConfig::from_json(c.to_json());
  EXPECT_EQ(back.task_id, "stack_cubes");
  EXPECT_EQ(back.image_size, 96);
  EXPECT_EQ(back.max_steps, 17);
  EXPECT_TRUE(back.variation == h);
}

// Layouts are deterministic in the seed, inside the widened ranges, and
// overlap-free (cube footprints at least 0.1 m apart).
TEST(Tasks, SamplingIsDeterministicInRangeAndOverlapFree) {
  for (const auto& t : tabletop_tasks()) {
    for (std::uint64_t seed = 0; seed < 30; ++seed) {
      const InitialState a = sample_initial_state(t, VariationConfig::nominal(), seed);
      const InitialState b = sample_initial_state(t, VariationConfig::nominal(), seed);
      EXPECT_EQ(a.object_pos, b.object_pos);
      EXPECT_EQ(a.fixture_pos, b.fixture_pos);
      EXPECT_EQ(a.tcp_start, b.tcp_start);
      for (const auto& p : t.placements) {
        const Vec3 pos = p.is_fixture ? a.fixture_pos[static_cast<std::size_t>(p.item)] : a.object_pos[static_cast<std::size_t>(p.item)];
        EXPECT_GE(pos[0], p.x.lo - 1e-12) << t.id;
        EXPECT_LE(pos[0], p.x.hi + 1e-12) << t.id;
        EXPECT_GE(pos[1], p.y.lo - 1e-12) << t.id;
        EXPECT_LE(pos[1], p.y.hi + 1e-12) << t.id;
      }
      for (std::size_t i = 0; i < kNumObjects; ++i)
        for (std::size_t j = i + 1; j < kNumObjects; ++j)
          if (a.object_active[i] && a.object_active[j])
            EXPECT_GE(std::hypot(a.object_pos[i][0] - a.object_pos[j][0], a.object_pos[i][1] - a.object_pos[j][1]), 0.1)
                << t.id << " seed " << seed;
    }
    const InitialState s0 = sample_initial_state(t, VariationConfig::nominal(), 0);
    const InitialState s1 = sample_initial_state(t, VariationConfig::nominal(), 1);
    EXPECT_NE(s0.object_pos, s1.object_pos) << t.id;
  }
}

TEST(Tasks, HarderVariationAddsDistractorsAndWidensRanges) {
  const TaskSpec& t = find_task("pick_place_bowl");
  const VariationConfig h = VariationConfig::harder();
  double nominal_span = 0, harder_span = 0;
  double lo_n = 1, hi_n = -1, lo_h = 1, hi_h = -1;
  for (std::uint64_t seed = 0; seed < 200; ++seed) {
    const InitialState n = sample_initial_state(t, VariationConfig::nominal(), seed);
    const InitialState s = sample_initial_state(t, h, seed);
    const int distractors = s.object_active[4] + s.object_active[5] + s.object_active[6];
    EXPECT_EQ(distractors, 2);
    EXPECT_EQ(n.object_active[4] + n.object_active[5] + n.object_active[6], 0);
    const double xn = n.fixture_pos[static_cast<std::size_t>(Fixture::kBowl)][0];
    const double xh = s.fixture_pos[static_cast<std::size_t>(Fixture::kBowl)][0];
    lo_n = std::min(lo_n, xn), hi_n = std::max(hi_n, xn), lo_h = std::min(lo_h, xh), hi_h = std::max(hi_h, xh);
  }
  nominal_span = hi_n - lo_n;
  harder_span = hi_h - lo_h;
  // nominal bowl x range is [0.08, 0.2]; the harder one is 1.5x as wide
  EXPECT_GT(harder_span, 1.3 * nominal_span);
  EXPECT_LE(nominal_span, 0.12 + 1e-9);
}

// The largest |offset| from a 4 cm half-width square's centre over n uniform draws: it comes
// within 4 % of the edge (> 3.84 cm) under nominal resets with probability 1 - 0.96^n
// (n = 400, two axes: 1 - 8e-8; n = 200, one axis: 1 - 3e-4), stays inside the square, and under
// evaluation()'s 1.25x widening goes past it but stays within 5 cm.
namespace {
void expect_fills_the_square(double nominal_max, double eval_max, const std::string& what) {
  EXPECT_GT(nominal_max, 0.04 * 0.96) << what;
  EXPECT_LE(nominal_max, 0.04 + 1e-12) << what;
  EXPECT_GT(eval_max, 0.04 + 1e-3) << what;
  EXPECT_LE(eval_max, 0.05 + 1e-12) << what;
}
}  // namespace

// Every cube an instruction names starts in its own 8 cm square (LIBERO-style
// initialisation regions): the sampled positions fill that square under nominal
// resets, stay inside the 1.25x square (10 cm) under evaluation(), and two named
// cubes of one task never share a region.
TEST(Tasks, NamedCubesStartInTheirOwnSmallRegions) {
  int named_total = 0;
  for (const auto& t : tabletop_tasks()) {
    std::vector<const Placement*> named;
    for (const auto& p : t.placements) {
      if (p.is_fixture) continue;
      std::string colour = object_name(static_cast<Object>(p.item));
      colour = colour.substr(0, colour.find('_'));
      if (t.instruction.find(colour + " cube") != std::string::npos) named.push_back(&p);
    }
    const bool moves_a_cube = t.skill == "pick_place" || t.skill == "stack" || t.skill == "push" || t.skill == "two_step";
    EXPECT_EQ(!named.empty(), moves_a_cube) << t.id;
    for (std::size_t i = 0; i < named.size(); ++i) {
      const Placement& p = *named[i];
      EXPECT_NEAR(p.x.hi - p.x.lo, 0.08, 1e-12) << t.id;
      EXPECT_NEAR(p.y.hi - p.y.lo, 0.08, 1e-12) << t.id;
      for (std::size_t j = i + 1; j < named.size(); ++j) {
        const Placement& q = *named[j];
        const bool disjoint = p.x.hi <= q.x.lo || q.x.hi <= p.x.lo || p.y.hi <= q.y.lo || q.y.hi <= p.y.lo;
        EXPECT_TRUE(disjoint) << t.id;
      }
      const double cx = 0.5 * (p.x.lo + p.x.hi), cy = 0.5 * (p.y.lo + p.y.hi);
      double nominal_max = 0, eval_max = 0;
      for (std::uint64_t seed = 0; seed < 200; ++seed) {
        const Vec3 n = sample_initial_state(t, VariationConfig::nominal(), seed).object_pos[static_cast<std::size_t>(p.item)];
        const Vec3 e = sample_initial_state(t, VariationConfig::evaluation(), seed).object_pos[static_cast<std::size_t>(p.item)];
        nominal_max = std::max({nominal_max, std::abs(n[0] - cx), std::abs(n[1] - cy)});
        eval_max = std::max({eval_max, std::abs(e[0] - cx), std::abs(e[1] - cy)});
      }
      expect_fills_the_square(nominal_max, eval_max, t.id);  // 200 draws x 2 axes
      ++named_total;
    }
  }
  EXPECT_EQ(named_total, 10);  // bowl, plate, push, drawer_put one each; stack, basket, two_plates two each
}

// The push target, like the cubes, has its own 8 cm square (until the second layout change of 2026-12-17 it spanned 20 cm in x);
// in drawer_put_cube the unnamed red cube starts on the far side of the cabinet from the blue cube.
TEST(Tasks, PushTargetSquareAndDrawerPutCubesOnOppositeSides) {
  const TaskSpec& push = find_task("push_to_target");
  const TaskSpec& drawer_put = find_task("drawer_put_cube");
  const auto target = static_cast<std::size_t>(Fixture::kTarget);
  const auto red = static_cast<std::size_t>(Object::kRedCube), blue = static_cast<std::size_t>(Object::kBlueCube);
  double nominal_max_x = 0, eval_max_x = 0;
  for (std::uint64_t seed = 0; seed < 200; ++seed) {
    const auto n = sample_initial_state(push, VariationConfig::nominal(), seed);
    const auto e = sample_initial_state(push, VariationConfig::evaluation(), seed);
    ASSERT_TRUE(n.fixture_active[target]);
    EXPECT_GE(n.fixture_pos[target][1], 0.06 - 1e-12);
    EXPECT_LE(n.fixture_pos[target][1], 0.14 + 1e-12);
    nominal_max_x = std::max(nominal_max_x, std::abs(n.fixture_pos[target][0]));
    eval_max_x = std::max(eval_max_x, std::abs(e.fixture_pos[target][0]));
    for (const auto& v : {VariationConfig::nominal(), VariationConfig::evaluation(), VariationConfig::harder()}) {
      const auto s = sample_initial_state(drawer_put, v, seed);
      ASSERT_TRUE(s.object_active[red] && s.object_active[blue]);
      EXPECT_LE(s.object_pos[red][0], -0.17 + 1e-9) << "seed " << seed;  // left of the cabinet (its centre: -0.12 .. 0 at 1.5x)
      EXPECT_GE(s.object_pos[blue][0], 0.11 - 1e-9) << "seed " << seed;   // right of it
    }
  }
  expect_fills_the_square(nominal_max_x, eval_max_x, "push target x");  // 200 draws x 1 axis
}
