if(NOT TARGET guard_rollout OR NOT TARGET guard_policies)
  return()
endif()
guard_add_test(test_rollout TORCH
  SOURCES test_rollout.cpp
  LIBS guard_rollout guard_policies ${CMAKE_DL_LIBS} LABELS unit TIMEOUT 600)
