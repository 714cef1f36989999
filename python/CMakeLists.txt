# The Python package `guard`: the extension guard._core (pybind11 + torch's
# Python bindings, so torch tensors cross without copies) and the pure-Python
# parts (python/guard/*.py: the LeRobot hook, the rollout writer). Both land in
# ${CMAKE_CURRENT_BINARY_DIR}/guard, importable with PYTHONPATH=<build>/python;
# `pip install .` (pyproject.toml + setup.py) builds the same target.
pybind11_add_module(guard_python MODULE NO_EXTRAS
  src/module.cpp
  src/core_bindings.cpp
  src/monitor_bindings.cpp
  src/rollout_bindings.cpp
  src/policy_bindings.cpp)
set_target_properties(guard_python PROPERTIES
  OUTPUT_NAME _core
  LIBRARY_OUTPUT_DIRECTORY ${CMAKE_CURRENT_BINARY_DIR}/guard)
target_include_directories(guard_python PRIVATE ${GUARD_TORCH_PYTHON_INCLUDE})
target_link_libraries(guard_python PRIVATE guard_core guard_detect guard_eval guard_rollout guard_policies
                      ${GUARD_TORCH_PYTHON_LIBRARY})
guard_warnings(guard_python)
# torch's and pybind11's headers are not -Wextra clean
target_compile_options(guard_python PRIVATE -Wno-unused-parameter -Wno-deprecated-declarations)

# The pure-Python modules next to the extension.
file(GLOB GUARD_PY_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/guard/*.py)
set(GUARD_PY_COPIES)
foreach(src IN LISTS GUARD_PY_SOURCES)
  get_filename_component(name ${src} NAME)
  set(dst ${CMAKE_CURRENT_BINARY_DIR}/guard/${name})
  add_custom_command(OUTPUT ${dst} COMMAND ${CMAKE_COMMAND} -E copy ${src} ${dst} DEPENDS ${src} VERBATIM)
  list(APPEND GUARD_PY_COPIES ${dst})
endforeach()
add_custom_target(guard_python_sources ALL DEPENDS ${GUARD_PY_COPIES})
add_dependencies(guard_python guard_python_sources)

# setup.py installs from here: the extension and the .py files of one build.
install(TARGETS guard_python LIBRARY DESTINATION guard COMPONENT python EXCLUDE_FROM_ALL)
install(FILES ${GUARD_PY_SOURCES} DESTINATION guard COMPONENT python EXCLUDE_FROM_ALL)

if(GUARD_BUILD_TESTS)
  # the pytest suite (tests/python), with Debian's python3-pytest and the interpreter the module was built for
  add_test(NAME python.pytest
           COMMAND ${Python3_EXECUTABLE} -m pytest -q -p no:cacheprovider ${PROJECT_SOURCE_DIR}/tests/python)
  set_tests_properties(python.pytest PROPERTIES
    LABELS "unit;python" TIMEOUT 300
    ENVIRONMENT "PYTHONPATH=${CMAKE_CURRENT_BINARY_DIR};GUARD_BUILD_DIR=${PROJECT_BINARY_DIR};GUARD_SOURCE_DIR=${PROJECT_SOURCE_DIR};OMP_NUM_THREADS=1")
endif()
