# Helpers shared by every area's CMakeLists.

# guard_warnings(target): the project's warning set, on our own sources only.
function(guard_warnings target)
  target_compile_options(${target} PRIVATE -Wall -Wextra -Wno-unused-parameter)
endfunction()

# guard_torch_pch(target): reuse the precompiled <torch/torch.h> built by
# guard_core (saves 10-20 s per translation unit). Falls back to nothing when
# GUARD_USE_PCH is OFF.
function(guard_torch_pch target)
  if(GUARD_USE_PCH AND NOT "${target}" STREQUAL "guard_core")
    target_precompile_headers(${target} REUSE_FROM guard_core)
  endif()
endfunction()

# guard_add_test(name [TORCH] SOURCES ... LIBS ... LABELS ... [TIMEOUT s]): one
# GoogleTest binary, its cases discovered by CTest and labelled (unit: fast,
# slow: > 30 s). TORCH reuses the precompiled torch header. Tests include
# "guard_test_config.h" for GUARD_SOURCE_DIR and friends.
function(guard_add_test name)
  cmake_parse_arguments(T "TORCH" "TIMEOUT" "SOURCES;LIBS;LABELS" ${ARGN})
  add_executable(${name} ${T_SOURCES})
  target_link_libraries(${name} PRIVATE ${T_LIBS} GTest::gtest GTest::gtest_main)
  target_include_directories(${name} PRIVATE ${PROJECT_SOURCE_DIR}/tests ${PROJECT_BINARY_DIR}/tests)
  guard_warnings(${name})
  if(T_TORCH)
    guard_torch_pch(${name})
  endif()
  if(NOT T_LABELS)
    set(T_LABELS unit)
  endif()
  if(NOT T_TIMEOUT)
    set(T_TIMEOUT 300)
  endif()
  gtest_discover_tests(${name}
    PROPERTIES LABELS "${T_LABELS}" TIMEOUT ${T_TIMEOUT}
    DISCOVERY_TIMEOUT 60)
endfunction()
