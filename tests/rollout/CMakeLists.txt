if(NOT TARGET guard_rollout OR NOT TARGET guard_policies)
  return()
endif()
guard_add_test(test_rollout TORCH
  SOURCES test_rollout.cpp
  LIBS guard_rollout guard_policies ${CMAKE_DL_LIBS} LABELS unit TIMEOUT 600)

# The rollout-file checker (guard check-rollouts): torch-free, on synthetic files.
guard_add_test(test_rollout_schema
  SOURCES test_rollout_schema.cpp
  LIBS guard_rollout guard_testing guard_baselines LABELS unit TIMEOUT 120)
