# guard_core: KV cache, action-head interface, flow sampler, reference heads, the
# rollout feature streams every scorer reads (rollout_features.cpp), and the GUARD
# probe (paper sections 3.1-3.5, sources in src/probe).
add_library(guard_core STATIC
  kv_cache.cpp
  flow_sampler.cpp
  analytic_head.cpp
  timing.cpp
  problems.cpp
  rollout_features.cpp
  ${PROJECT_SOURCE_DIR}/src/probe/config.cpp
  ${PROJECT_SOURCE_DIR}/src/probe/saliency.cpp
  ${PROJECT_SOURCE_DIR}/src/probe/selection.cpp
  ${PROJECT_SOURCE_DIR}/src/probe/ablation.cpp
  ${PROJECT_SOURCE_DIR}/src/probe/counterfactual_probe.cpp
  ${PROJECT_SOURCE_DIR}/src/probe/diagnostics.cpp
  ${PROJECT_SOURCE_DIR}/src/probe/calibration.cpp
  ${PROJECT_SOURCE_DIR}/src/probe/guard_probe.cpp
  ${PROJECT_SOURCE_DIR}/src/probe/warnings.cpp
)
add_library(guard::core ALIAS guard_core)
target_include_directories(guard_core
  PUBLIC ${PROJECT_SOURCE_DIR}/include
  PRIVATE ${PROJECT_SOURCE_DIR}/src)
target_link_libraries(guard_core PUBLIC ${TORCH_LIBRARIES})
if(GUARD_USE_PCH)
  target_precompile_headers(guard_core PRIVATE ${PROJECT_SOURCE_DIR}/src/pch.h)
endif()
guard_warnings(guard_core)
