# guard_eval: the comparison protocol (task-held-out splits, search on
# selection, the task horizon, paired intervals), results.json, scores.jsonl, report.md and figures.
if(NOT TARGET guard_baselines OR NOT TARGET guard_rollout)
  message(STATUS "guard_eval: skipped (needs the baselines and rollout areas)")
  return()
endif()
add_library(guard_eval STATIC
  rollout_dataset.cpp
  splits.cpp
  statistics.cpp
  protocol.cpp
  report.cpp
  figures.cpp
  gnuplot.cpp
  saliency_overlay.cpp
  deploy.cpp
)
add_library(guard::eval ALIAS guard_eval)
target_include_directories(guard_eval PUBLIC ${PROJECT_SOURCE_DIR}/include PRIVATE ${PROJECT_SOURCE_DIR}/src)
target_link_libraries(guard_eval PUBLIC guard_baselines guard_detect guard_rollout guard_io)
guard_torch_pch(guard_eval)
guard_warnings(guard_eval)
