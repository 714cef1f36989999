// Scripted experts: a few seeded nominal episodes of every task succeed (the
// larger >= 95 % check is test_sim_expert_slow), and experts are deterministic.
#include <gtest/gtest.h>

#include <string>
#include <vector>

#include "guard/sim/expert.h"

using namespace guard::sim;

class ExpertTask : public ::testing::TestWithParam<std::string> {};

TEST_P(ExpertTask, SucceedsOnSeededNominalResets) {
  EnvConfig c;
  c.task_id = GetParam();
  c.render = false;
  Env env(c);
  auto expert = make_expert(c.task_id);
  // four resets per tabletop task, one per tabletop-goal task (50 of them; the slow test runs 30 of each)
  const std::uint64_t n = find_task(c.task_id).suite == "tabletop" ? 4 : 1;
  for (std::uint64_t seed = 1000; seed < 1000 + n; ++seed) {
    const ExpertEpisode ep = run_expert_episode(env, *expert, seed, false);
    EXPECT_TRUE(ep.success) << c.task_id << " seed " << seed << " stopped in phase " << expert->phase();
    EXPECT_LE(ep.steps, env.max_steps());
    // every sub-goal holds at the end
    if (ep.success)
      for (bool g : env.task().subgoals(env.world_state())) EXPECT_TRUE(g);
  }
  EXPECT_EQ(env.counters().physics_warnings, 0);
  EXPECT_EQ(env.counters().nonfinite_actions, 0);
}

INSTANTIATE_TEST_SUITE_P(AllTasks, ExpertTask, ::testing::ValuesIn(task_ids()),
                         [](const ::testing::TestParamInfo<std::string>& i) { return i.param; });
INSTANTIATE_TEST_SUITE_P(GoalTasks, ExpertTask, ::testing::ValuesIn(task_ids("tabletop-goal")),
                         [](const ::testing::TestParamInfo<std::string>& i) { return i.param; });

TEST(Expert, DeterministicActions) {
  EnvConfig c;
  c.task_id = "basket_two_cubes";
  c.render = false;
  Env a(c), b(c);
  auto ea = make_expert(c.task_id), eb = make_expert(c.task_id);
  const ExpertEpisode x = run_expert_episode(a, *ea, 77, true);
  const ExpertEpisode y = run_expert_episode(b, *eb, 77, true);
  ASSERT_EQ(x.actions.size(), y.actions.size());
  EXPECT_EQ(x.actions, y.actions);
  EXPECT_EQ(x.steps, static_cast<int>(x.actions.size()));
  EXPECT_EQ(x.observations.size(), x.actions.size());
  for (const auto& act : x.actions)
    for (float v : act) EXPECT_TRUE(v >= -1.f && v <= 1.f);
}

TEST(Expert, UnknownTaskIsRejected) { EXPECT_THROW(make_expert("nope"), SimError); }

// An expert that is not stepped does not solve anything: the success
// predicate is not trivially true after max_steps of zero actions.
TEST(Expert, ZeroActionsFailEveryTask) {
  std::vector<std::string> ids = task_ids();
  for (const auto& id : task_ids("tabletop-goal")) ids.push_back(id);
  for (const auto& id : ids) {
    EnvConfig c;
    c.task_id = id;
    c.render = false;
    c.max_steps = 30;
    Env env(c);
    env.reset(3);
    while (!env.done()) env.step({0, 0, 0, 0});
    EXPECT_FALSE(env.success()) << id;
    EXPECT_FALSE(env.wrong_object_at_goal()) << id;
  }
}
