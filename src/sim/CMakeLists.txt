# guard_sim: the MuJoCo tabletop suite (scene, tasks, scripted experts,
# offscreen rendering, demonstration files). Torch-free: links MuJoCo, one
# offscreen GL backend (never both, see docs/sim.md), libpng and guard_io.
find_package(mujoco 2.2 CONFIG REQUIRED)   # needs libqhull-dev for its imported target
find_package(PkgConfig REQUIRED)
find_package(PNG REQUIRED)

if(GUARD_GL_BACKEND STREQUAL "EGL")
  pkg_check_modules(GUARD_GL REQUIRED IMPORTED_TARGET egl)
elseif(GUARD_GL_BACKEND STREQUAL "OSMESA")
  pkg_check_modules(GUARD_GL REQUIRED IMPORTED_TARGET osmesa)
else()
  message(FATAL_ERROR "GUARD_GL_BACKEND must be EGL or OSMESA, got '${GUARD_GL_BACKEND}'")
endif()

# The scene is committed as assets/sim/tabletop.xml and embedded in the library
# so that the CLI runs from any directory. A separate build directory can embed a
# variant scene (-DGUARD_SCENE_XML=FILE) to try a change without touching this one.
set(GUARD_SCENE_XML ${PROJECT_SOURCE_DIR}/assets/sim/tabletop.xml CACHE FILEPATH "scene embedded in guard_sim")
set_property(DIRECTORY APPEND PROPERTY CMAKE_CONFIGURE_DEPENDS ${GUARD_SCENE_XML})
file(READ ${GUARD_SCENE_XML} GUARD_SCENE_XML_TEXT)
configure_file(scene_xml.cpp.in ${CMAKE_CURRENT_BINARY_DIR}/scene_xml.cpp @ONLY)

add_library(guard_sim STATIC
  mujoco_runtime.cpp
  renderer.cpp
  tasks.cpp
  env.cpp
  expert.cpp
  grounding.cpp
  demos.cpp
  image_io.cpp
  ${CMAKE_CURRENT_BINARY_DIR}/scene_xml.cpp)
add_library(guard::sim ALIAS guard_sim)
target_include_directories(guard_sim PUBLIC ${PROJECT_SOURCE_DIR}/include PRIVATE ${PROJECT_SOURCE_DIR}/src)
target_link_libraries(guard_sim
  PUBLIC guard::io
  PRIVATE mujoco::mujoco PkgConfig::GUARD_GL PNG::PNG nlohmann_json::nlohmann_json)
target_compile_definitions(guard_sim PRIVATE GUARD_GL_${GUARD_GL_BACKEND}=1)
set_target_properties(guard_sim PROPERTIES POSITION_INDEPENDENT_CODE ON)
guard_warnings(guard_sim)
