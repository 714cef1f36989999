// The acceptance check: every task's scripted expert succeeds on at
// least 95 % of seeded nominal resets (30 per task here; docs/sim.md lists
// the 200-episode rates).
#include <gtest/gtest.h>

#include <cmath>
#include <cstdio>

#include "guard/sim/expert.h"

using namespace guard::sim;

class ExpertRate : public ::testing::TestWithParam<std::string> {};

TEST_P(ExpertRate, AtLeast95PercentOnNominalResets) {
  EnvConfig c;
  c.task_id = GetParam();
  c.render = false;
  Env env(c);
  auto expert = make_expert(c.task_id);
  const int n = 30;
  int ok = 0;
  for (int i = 0; i < n; ++i) ok += run_expert_episode(env, *expert, static_cast<std::uint64_t>(i), false).success;
  std::printf("%s: %d/%d\n", c.task_id.c_str(), ok, n);
  EXPECT_GE(ok, static_cast<int>(std::ceil(0.95 * n))) << c.task_id;
}

INSTANTIATE_TEST_SUITE_P(AllTasks, ExpertRate, ::testing::ValuesIn(task_ids()),
                         [](const ::testing::TestParamInfo<std::string>& i) { return i.param; });
INSTANTIATE_TEST_SUITE_P(GoalTasks, ExpertRate, ::testing::ValuesIn(task_ids("tabletop-goal")),
                         [](const ::testing::TestParamInfo<std::string>& i) { return i.param; });
