cmake_minimum_required(VERSION 3.21)
project(guard VERSION 0.1.0 LANGUAGES C CXX)

# GUARD: runtime failure monitor for flow-matching VLA policies.
# The library is split into one static target per area of the data flow
# (simulator -> policy -> probe -> diagnostic stream -> detector -> report);
# guard::guard links all of them.

set(CMAKE_CXX_STANDARD 17)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
set(CMAKE_CXX_EXTENSIONS OFF)
set(CMAKE_EXPORT_COMPILE_COMMANDS ON)
if(NOT CMAKE_BUILD_TYPE AND NOT CMAKE_CONFIGURATION_TYPES)
  set(CMAKE_BUILD_TYPE Release CACHE STRING "Build type" FORCE)
endif()

option(GUARD_BUILD_TESTS "Build the GoogleTest suite" ${PROJECT_IS_TOP_LEVEL})
option(GUARD_BUILD_BENCH "Build the Google Benchmark programs" ${PROJECT_IS_TOP_LEVEL})
option(GUARD_BUILD_APPS "Build the guard command-line tool" ${PROJECT_IS_TOP_LEVEL})
option(GUARD_SANITIZE "Build with AddressSanitizer and UndefinedBehaviorSanitizer" OFF)
option(GUARD_USE_PCH "Precompile <torch/torch.h> once and reuse it" ON)
set(GUARD_GL_BACKEND "EGL" CACHE STRING "Offscreen OpenGL for MuJoCo rendering: EGL or OSMESA (never both in one binary)")
set_property(CACHE GUARD_GL_BACKEND PROPERTY STRINGS EGL OSMESA)

list(APPEND CMAKE_MODULE_PATH ${CMAKE_CURRENT_SOURCE_DIR}/cmake)
include(GuardHelpers)

# lld links in a fraction of ld.bfd's time when it is there.
include(CheckCXXSourceCompiles)
find_program(GUARD_LLD ld.lld)
if(GUARD_LLD)
  add_link_options(-fuse-ld=lld)
endif()

if(GUARD_SANITIZE)
  add_compile_options(-fsanitize=address,undefined -fno-omit-frame-pointer)
  add_link_options(-fsanitize=address,undefined)
endif()

find_package(Torch REQUIRED)
find_package(nlohmann_json 3.9 REQUIRED)

# The Python module `guard` (python/, docs/python.md): on where pybind11, Python's
# headers and a torch for that Python are found, quietly off otherwise. The static
# libraries link into a shared extension, so everything is compiled -fPIC then
# (one flag for libraries and executables alike: they share one torch PCH).
option(GUARD_BUILD_PYTHON "Build the Python module guard (pybind11)" ON)
if(GUARD_BUILD_PYTHON AND GUARD_SANITIZE)
  message(STATUS "guard python module: off (GUARD_SANITIZE: the extension would need the ASan runtime preloaded)")
  set(GUARD_BUILD_PYTHON OFF)
endif()
if(GUARD_BUILD_PYTHON)
  include(python/GuardPythonDeps.cmake)
  if(GUARD_PYTHON_OK)
    add_compile_options(-fPIC)
  elseif(GUARD_REQUIRE_PYTHON)  # set by setup.py (pip install .): a missing piece is an error there
    message(FATAL_ERROR "guard python module: ${GUARD_PYTHON_WHY}")
  else()
    message(STATUS "guard python module: off (${GUARD_PYTHON_WHY})")
    set(GUARD_BUILD_PYTHON OFF)
  endif()
endif()

# One static library per area; an area is built when its folder exists.
set(GUARD_AREAS core probe io sim detect policies baselines rollout eval)
set(GUARD_AREA_TARGETS)
foreach(area IN LISTS GUARD_AREAS)
  if(EXISTS ${CMAKE_CURRENT_SOURCE_DIR}/src/${area}/CMakeLists.txt)
    add_subdirectory(src/${area})
    if(TARGET guard_${area})
      list(APPEND GUARD_AREA_TARGETS guard_${area})
    endif()
  endif()
endforeach()

add_library(guard INTERFACE)
add_library(guard::guard ALIAS guard)
target_link_libraries(guard INTERFACE ${GUARD_AREA_TARGETS})

# Synthetic data for the tests, benchmarks and `guard bench` (not installed).
if(GUARD_BUILD_TESTS OR GUARD_BUILD_BENCH OR GUARD_BUILD_APPS)
  add_subdirectory(src/testing)
endif()

# Install and export: `cmake --install build --prefix P` puts the public headers,
# the static libraries and guardConfig.cmake under P; a consumer calls
# find_package(guard) and links guard::guard or an area (guard::detect, ...).
include(GNUInstallDirs)
include(CMakePackageConfigHelpers)
set(GUARD_INSTALL_CMAKEDIR ${CMAKE_INSTALL_LIBDIR}/cmake/guard)
foreach(target IN LISTS GUARD_AREA_TARGETS)
  # in-tree include paths hold only while building; installed, the headers sit under include/
  get_target_property(dirs ${target} INTERFACE_INCLUDE_DIRECTORIES)
  set(exported)
  foreach(dir IN LISTS dirs)
    string(FIND "${dir}" "${PROJECT_SOURCE_DIR}" in_source)
    string(FIND "${dir}" "${PROJECT_BINARY_DIR}" in_binary)
    if(in_source EQUAL 0 OR in_binary EQUAL 0)
      list(APPEND exported "$<BUILD_INTERFACE:${dir}>")
    else()
      list(APPEND exported "${dir}")
    endif()
  endforeach()
  list(APPEND exported "$<INSTALL_INTERFACE:${CMAKE_INSTALL_INCLUDEDIR}>")
  string(REGEX REPLACE "^guard_" "" area ${target})
  set_target_properties(${target} PROPERTIES INTERFACE_INCLUDE_DIRECTORIES "${exported}" EXPORT_NAME ${area})
endforeach()
install(TARGETS guard ${GUARD_AREA_TARGETS} EXPORT guardTargets
        ARCHIVE DESTINATION ${CMAKE_INSTALL_LIBDIR}
        LIBRARY DESTINATION ${CMAKE_INSTALL_LIBDIR}
        INCLUDES DESTINATION ${CMAKE_INSTALL_INCLUDEDIR})
install(DIRECTORY include/guard DESTINATION ${CMAKE_INSTALL_INCLUDEDIR} PATTERN testing EXCLUDE)
install(EXPORT guardTargets NAMESPACE guard:: DESTINATION ${GUARD_INSTALL_CMAKEDIR})
string(TOLOWER "${GUARD_GL_BACKEND}" GUARD_GL_PKG)
configure_package_config_file(cmake/guardConfig.cmake.in ${PROJECT_BINARY_DIR}/guardConfig.cmake
                              INSTALL_DESTINATION ${GUARD_INSTALL_CMAKEDIR})
write_basic_package_version_file(${PROJECT_BINARY_DIR}/guardConfigVersion.cmake COMPATIBILITY SameMinorVersion)
install(FILES ${PROJECT_BINARY_DIR}/guardConfig.cmake ${PROJECT_BINARY_DIR}/guardConfigVersion.cmake
        DESTINATION ${GUARD_INSTALL_CMAKEDIR})

if(GUARD_BUILD_APPS)
  add_subdirectory(apps/guard)
endif()

if(GUARD_BUILD_TESTS)
  enable_testing()
  find_package(GTest REQUIRED)
  include(GoogleTest)
  configure_file(tests/test_config.h.in ${PROJECT_BINARY_DIR}/tests/guard_test_config.h @ONLY)
  foreach(area IN LISTS GUARD_AREAS)
    if(EXISTS ${CMAKE_CURRENT_SOURCE_DIR}/tests/${area}/CMakeLists.txt)
      add_subdirectory(tests/${area})
    endif()
  endforeach()
  if(TARGET guard_cli)
    add_subdirectory(tests/cli)  # the command line itself (bad flags)
    add_subdirectory(tests/slurm)  # guard slurm on a local single-node Slurm cluster (label slurm)
  endif()
endif()

if(GUARD_BUILD_BENCH)
  add_subdirectory(bench)
endif()

if(GUARD_BUILD_PYTHON)
  add_subdirectory(python)  # guard._core and the package around it; tests/python runs under ctest
endif()
