# GUARD's fuzz and sanitizer build: a project of its own, configured into its
# own directory (never build/), with only the torch-free areas:
#
#   CC=clang CXX=clang++ cmake -S fuzz -B build-fuzz -G Ninja
#   cmake --build build-fuzz -j2            # or: bash scripts/fuzz.sh 60 / scripts/sanitize.sh
#
# Everything here is compiled with ASan + UBSan (-fno-sanitize-recover=undefined,
# so every UBSan report is fatal) and SanitizerCoverage for libFuzzer:
#   GUARD_BUILD_FUZZERS   fuzz_safetensors, fuzz_tokenizer, fuzz_rollout_reader,
#                         fuzz_lerobot_config (libFuzzer)
#   GUARD_SANITIZE_TESTS  the torch-free unit tests (tests/io, tests/sim) as CTest
#                         tests labelled "sanitize" (ctest -L sanitize)
# No libtorch code is compiled: src/io and src/sim are added as they are, the
# tokenizer, the episode record and the checkpoint-folder parser are compiled
# from their own .cpp files.
cmake_minimum_required(VERSION 3.21)
project(guard_fuzz LANGUAGES C CXX)

option(GUARD_BUILD_FUZZERS "Build the libFuzzer targets" ON)
option(GUARD_SANITIZE_TESTS "Build the torch-free unit tests with ASan+UBSan (label: sanitize)" ON)
option(GUARD_SANITIZE_SIM_TESTS "Include the simulator's tests (MuJoCo, EGL) in the sanitizer leg" ON)
set(GUARD_GL_BACKEND "EGL" CACHE STRING "Offscreen OpenGL for MuJoCo rendering: EGL or OSMESA")

if(NOT CMAKE_CXX_COMPILER_ID MATCHES "Clang")
  message(FATAL_ERROR "the fuzz build needs clang (libFuzzer): CC=clang CXX=clang++ cmake -S fuzz -B build-fuzz")
endif()

set(CMAKE_CXX_STANDARD 17)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
set(CMAKE_CXX_EXTENSIONS OFF)
set(CMAKE_EXPORT_COMPILE_COMMANDS ON)
if(NOT CMAKE_BUILD_TYPE)
  # -O1 -g: the usual fuzzing trade-off (fast enough, exact stack traces).
  set(CMAKE_BUILD_TYPE RelWithDebInfo CACHE STRING "Build type" FORCE)
endif()
set(CMAKE_CXX_FLAGS_RELWITHDEBINFO "-O1 -g")
set(CMAKE_C_FLAGS_RELWITHDEBINFO "-O1 -g")

# The area CMakeLists (src/io, src/sim, tests/...) address the repository through
# PROJECT_SOURCE_DIR: point it at the repository root, not at fuzz/.
get_filename_component(GUARD_ROOT ${CMAKE_CURRENT_SOURCE_DIR}/.. ABSOLUTE)
set(PROJECT_SOURCE_DIR ${GUARD_ROOT})
list(APPEND CMAKE_MODULE_PATH ${GUARD_ROOT}/cmake)
include(GuardHelpers)

find_program(GUARD_LLD ld.lld)
if(GUARD_LLD)
  add_link_options(-fuse-ld=lld)
endif()

# Every object of this build: ASan + UBSan, fatal on the first report, plus
# libFuzzer's coverage instrumentation (harmless in the test binaries).
set(GUARD_SAN_FLAGS -fsanitize=address,undefined -fno-sanitize-recover=undefined -fno-omit-frame-pointer)
add_compile_options(${GUARD_SAN_FLAGS} -fsanitize=fuzzer-no-link)
add_link_options(-fsanitize=address,undefined)

find_package(nlohmann_json 3.9 REQUIRED)
add_subdirectory(${GUARD_ROOT}/src/io ${CMAKE_BINARY_DIR}/src/io)   # guard_io (HDF5, safetensors)
if(GUARD_SANITIZE_TESTS AND GUARD_SANITIZE_SIM_TESTS)
  add_subdirectory(${GUARD_ROOT}/src/sim ${CMAKE_BINARY_DIR}/src/sim)  # guard_sim (MuJoCo)
endif()

if(GUARD_BUILD_FUZZERS)
  # fuzz_<name>(SOURCES ... LIBS ...): one libFuzzer binary.
  function(guard_fuzzer name)
    cmake_parse_arguments(F "" "" "SOURCES;LIBS" ${ARGN})
    add_executable(${name} ${F_SOURCES})
    target_include_directories(${name} PRIVATE ${GUARD_ROOT}/include ${GUARD_ROOT}/src)
    target_link_libraries(${name} PRIVATE ${F_LIBS})
    target_link_options(${name} PRIVATE -fsanitize=fuzzer)
    guard_warnings(${name})
  endfunction()

  guard_fuzzer(fuzz_safetensors SOURCES fuzz_safetensors.cpp LIBS guard_io)
  # tokenizer.cpp is torch-free (nlohmann-json only): compiled here on its own,
  # so guard_policies (libtorch) is never built.
  guard_fuzzer(fuzz_tokenizer
    SOURCES fuzz_tokenizer.cpp ${GUARD_ROOT}/src/policies/smolvla/tokenizer.cpp
    LIBS nlohmann_json::nlohmann_json)
  # episode_record.cpp needs only guard_io and ProbeWarnings (both torch-free).
  guard_fuzzer(fuzz_rollout_reader
    SOURCES fuzz_rollout_reader.cpp ${GUARD_ROOT}/src/rollout/episode_record.cpp
            ${GUARD_ROOT}/src/probe/warnings.cpp
    LIBS guard_io)
  # The LeRobot checkpoint-folder parser: checkpoint_config.cpp (config.json,
  # the model.safetensors header, the processor files) and config.cpp (the
  # configs' problems()) are torch-free, as is throw_if_problems.
  guard_fuzzer(fuzz_lerobot_config
    SOURCES fuzz_lerobot_config.cpp ${GUARD_ROOT}/src/policies/smolvla/checkpoint_config.cpp
            ${GUARD_ROOT}/src/policies/smolvla/config.cpp ${GUARD_ROOT}/src/core/problems.cpp
    LIBS guard_io nlohmann_json::nlohmann_json)
endif()

if(GUARD_SANITIZE_TESTS)
  enable_testing()
  find_package(GTest REQUIRED)
  include(GoogleTest)
  configure_file(${GUARD_ROOT}/tests/test_config.h.in ${PROJECT_BINARY_DIR}/tests/guard_test_config.h @ONLY)
  # The project's guard_add_test, with every test also labelled "sanitize".
  function(guard_add_test name)
    cmake_parse_arguments(T "TORCH" "TIMEOUT" "SOURCES;LIBS;LABELS" ${ARGN})
    if(T_TORCH)
      message(FATAL_ERROR "${name} needs libtorch; the sanitizer build is torch-free")
    endif()
    add_executable(${name} ${T_SOURCES})
    target_link_libraries(${name} PRIVATE ${T_LIBS} GTest::gtest GTest::gtest_main)
    target_include_directories(${name} PRIVATE ${GUARD_ROOT}/tests ${PROJECT_BINARY_DIR}/tests)
    guard_warnings(${name})
    if(NOT T_LABELS)
      set(T_LABELS unit)
    endif()
    if(NOT T_TIMEOUT)
      set(T_TIMEOUT 300)
    endif()
    gtest_discover_tests(${name}
      PROPERTIES LABELS "sanitize;${T_LABELS}" TIMEOUT ${T_TIMEOUT}
      DISCOVERY_TIMEOUT 120 DISCOVERY_MODE PRE_TEST)
  endfunction()
  add_subdirectory(${GUARD_ROOT}/tests/io ${CMAKE_BINARY_DIR}/tests/io)
  if(TARGET guard_sim)
    add_subdirectory(${GUARD_ROOT}/tests/sim ${CMAKE_BINARY_DIR}/tests/sim)
  endif()
endif()
