# Tests of the competing failure detectors (guard_baselines).
if(TARGET guard_baselines)
  guard_add_test(test_baselines_closed_form TORCH SOURCES test_closed_form.cpp LIBS guard::baselines LABELS unit)
  guard_add_test(test_baselines_scorers TORCH SOURCES test_scorers.cpp LIBS guard::baselines guard_testing LABELS unit)
endif()
if(TARGET guard_eval)
  guard_add_test(test_baselines_budget TORCH SOURCES test_budget.cpp LIBS guard::eval guard_testing LABELS unit)
endif()
