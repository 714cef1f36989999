guard_add_test(test_core TORCH
  SOURCES test_kv_cache.cpp test_flow_sampler.cpp
  LIBS guard_core LABELS unit)
