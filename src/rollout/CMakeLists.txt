# guard_rollout: the monitored closed loop (simulator -> policy -> probes ->
# recorded streams), HDF5 rollout files, resume, shards and merge.
if(NOT TARGET guard_sim OR NOT TARGET guard_policies)
  message(STATUS "guard_rollout: skipped (no simulator area in this tree)")
  return()
endif()
add_library(guard_rollout STATIC
  rollout_config.cpp
  episode_record.cpp
  rollout_schema.cpp
  embedding_target.cpp
  runner.cpp
  loop_timing.cpp
  closed_loop.cpp
  merge.cpp
  smolvla_loop_policy.cpp
  pi0_loop_policy.cpp
  loop_policy.cpp
  loop_policy_loader.cpp
  policy_eval.cpp
  takeover.cpp
)
add_library(guard::rollout ALIAS guard_rollout)
target_include_directories(guard_rollout PUBLIC ${PROJECT_SOURCE_DIR}/include PRIVATE ${PROJECT_SOURCE_DIR}/src)
target_link_libraries(guard_rollout PUBLIC guard_core guard_detect guard_sim guard_io guard_policies)
guard_torch_pch(guard_rollout)
guard_warnings(guard_rollout)
