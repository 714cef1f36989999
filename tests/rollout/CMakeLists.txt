if(NOT TARGET guard_rollout OR NOT TARGET guard_policies)
  return()
endif()
guard_add_test(test_rollout TORCH
  SOURCES test_rollout.cpp
  LIBS guard_rollout guard_policies ${CMAKE_DL_LIBS} LABELS unit TIMEOUT 600)

# Pi0 in the closed loop (a tiny random pi0 folder); also runs `guard rollout --policy` on it.
guard_add_test(test_pi0_loop TORCH
  SOURCES test_pi0_loop.cpp
  LIBS guard_rollout guard_policies guard_eval ${CMAKE_DL_LIBS} LABELS unit TIMEOUT 600)
target_compile_definitions(test_pi0_loop PRIVATE GUARD_CLI_PATH="$<TARGET_FILE:guard_cli>")
add_dependencies(test_pi0_loop guard_cli)

# The rollout-file checker (guard check-rollouts): torch-free, on synthetic files.
guard_add_test(test_rollout_schema
  SOURCES test_rollout_schema.cpp
  LIBS guard_rollout guard_testing guard_baselines LABELS unit TIMEOUT 120)
