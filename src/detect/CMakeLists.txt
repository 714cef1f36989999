# guard_detect: from diagnostic streams to alarms (paper 3.6, 4.3, appendix
# "Functional Conformal Prediction"): the rollout's feature stream as input
# (feature_layout), targets, windows, normalisation, classifiers, training, search,
# dense scores, conformal band, alarms, metrics, the saved Detector and the online
# MonitorState. Works on any feature dimension F.
file(GLOB GUARD_DETECT_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/*.cpp)
add_library(guard_detect STATIC ${GUARD_DETECT_SOURCES})
add_library(guard::detect ALIAS guard_detect)
target_include_directories(guard_detect PUBLIC ${PROJECT_SOURCE_DIR}/include PRIVATE ${PROJECT_SOURCE_DIR}/src)
target_link_libraries(guard_detect PUBLIC guard_core guard_io nlohmann_json::nlohmann_json)
guard_torch_pch(guard_detect)
guard_warnings(guard_detect)
