# guard_testing: synthetic data for tests and benchmarks (synthetic rollout files, synthetic
# baseline streams). Built for the tests, the benchmarks and the CLI's `guard bench`
# commands; not part of guard::guard and not installed.
if(NOT TARGET guard_eval)
  return()
endif()
add_library(guard_testing STATIC synthetic_rollouts.cpp synthetic_features.cpp)
target_include_directories(guard_testing PUBLIC ${PROJECT_SOURCE_DIR}/include PRIVATE ${PROJECT_SOURCE_DIR}/src)
target_link_libraries(guard_testing PUBLIC guard_eval guard_baselines guard_rollout guard_io nlohmann_json::nlohmann_json)
guard_torch_pch(guard_testing)
guard_warnings(guard_testing)
