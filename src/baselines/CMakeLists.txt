# guard_baselines: the competing runtime failure detectors behind one
# FailureScorer interface (SAFE-MLP/LSTM, k-NN, Mahalanobis, PCA-KMeans, LogpZO,
# FIPER, STAC, STAC-single) plus the adapter that makes GUARD's Detector a scorer.
file(GLOB GUARD_BASELINES_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/*.cpp)
add_library(guard_baselines STATIC ${GUARD_BASELINES_SOURCES})
add_library(guard::baselines ALIAS guard_baselines)
target_include_directories(guard_baselines PUBLIC ${PROJECT_SOURCE_DIR}/include PRIVATE ${PROJECT_SOURCE_DIR}/src)
target_link_libraries(guard_baselines PUBLIC guard_detect guard_io nlohmann_json::nlohmann_json)
guard_torch_pch(guard_baselines)
guard_warnings(guard_baselines)
