guard_add_test(test_probe TORCH
  SOURCES test_saliency.cpp test_selection.cpp test_ablation.cpp test_diagnostics.cpp
          test_calibration.cpp test_guard_probe.cpp
  LIBS guard_core LABELS unit)
