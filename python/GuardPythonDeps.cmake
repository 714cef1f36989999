# Finds what the Python module needs, without failing the configure:
# pybind11 (CONFIG), a Python 3 interpreter with its headers, that Python's
# torch, and libtorch_python next to the libtorch being linked. Sets
# GUARD_PYTHON_OK (TRUE/FALSE) and GUARD_PYTHON_WHY (what is missing).
#
# The interpreter: Python3_EXECUTABLE when given (setup.py passes the one
# running pip); otherwise /usr/bin/python3 when libtorch is Debian's (its
# python3-torch is the one whose ABI matches), else the first python3 found.
set(GUARD_PYTHON_OK FALSE)
set(GUARD_PYTHON_WHY "")

if(NOT DEFINED Python3_EXECUTABLE AND TORCH_INSTALL_PREFIX STREQUAL "/usr" AND EXISTS /usr/bin/python3)
  set(Python3_EXECUTABLE /usr/bin/python3)
endif()
find_package(Python3 QUIET COMPONENTS Interpreter Development.Module)
if(NOT Python3_FOUND)
  set(GUARD_PYTHON_WHY "no Python 3 interpreter with headers (python3-dev)")
  return()
endif()
find_package(pybind11 2.6 CONFIG QUIET)
if(NOT pybind11_FOUND)
  set(GUARD_PYTHON_WHY "no pybind11 (pybind11-dev)")
  return()
endif()
execute_process(COMMAND ${Python3_EXECUTABLE} -c "import torch; print(torch.__version__.split('+')[0])"
                OUTPUT_VARIABLE GUARD_PYTHON_TORCH_VERSION OUTPUT_STRIP_TRAILING_WHITESPACE
                RESULT_VARIABLE guard_rc ERROR_QUIET)
if(NOT guard_rc EQUAL 0)
  set(GUARD_PYTHON_WHY "${Python3_EXECUTABLE} cannot import torch (python3-torch)")
  return()
endif()
find_library(GUARD_TORCH_PYTHON_LIBRARY torch_python HINTS "${TORCH_INSTALL_PREFIX}/lib")
find_path(GUARD_TORCH_PYTHON_INCLUDE torch/csrc/utils/pybind.h HINTS ${TORCH_INCLUDE_DIRS})
if(NOT GUARD_TORCH_PYTHON_LIBRARY OR NOT GUARD_TORCH_PYTHON_INCLUDE)
  set(GUARD_PYTHON_WHY "no libtorch_python or torch/csrc/utils/pybind.h beside libtorch (${TORCH_INSTALL_PREFIX})")
  return()
endif()
# The module links libtorch_python and is imported next to the interpreter's torch:
# both must be the same build (a 1.13 module under a 2.x torch fails at import).
string(REGEX MATCH "^[0-9]+\\.[0-9]+" guard_py_mm "${GUARD_PYTHON_TORCH_VERSION}")
string(REGEX MATCH "^[0-9]+\\.[0-9]+" guard_cxx_mm "${Torch_VERSION}")
if(guard_cxx_mm AND NOT guard_py_mm STREQUAL guard_cxx_mm)
  set(GUARD_PYTHON_WHY "${Python3_EXECUTABLE}'s torch is ${GUARD_PYTHON_TORCH_VERSION}, libtorch is ${Torch_VERSION} (pass -DTorch_DIR from torch.utils.cmake_prefix_path)")
  return()
endif()
set(GUARD_PYTHON_OK TRUE)
