if(NOT TARGET guard_eval)
  return()
endif()
guard_add_test(test_eval TORCH
  SOURCES test_eval.cpp test_overlay.cpp test_deploy.cpp
  LIBS guard_eval guard_testing LABELS unit TIMEOUT 900)
