# Tests of guard_detect. test_detect_data: torch-free parts (rollouts as detector input, HDF5, targets,
# windows, normalisation, conformal band, alarms, metrics). test_detect_model: the
# libtorch parts (classifiers, training, search, detector save/load, online monitor).
guard_add_test(test_detect_data
  SOURCES test_feature_layout.cpp test_metrics.cpp test_conformal.cpp
  LIBS guard_detect guard_io LABELS unit)
guard_add_test(test_detect_model TORCH
  SOURCES test_classifier.cpp test_monitor.cpp
  LIBS guard_detect LABELS unit)
