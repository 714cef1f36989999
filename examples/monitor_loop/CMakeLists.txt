# A program outside GUARD's tree that monitors a policy online through the
# installed package:
#   cmake --install build --prefix /opt/guard
#   cmake -S examples/monitor_loop -B build-example -DCMAKE_PREFIX_PATH=/opt/guard
#   cmake --build build-example && build-example/monitor_loop POLICY_DIR DETECTOR_DIR
cmake_minimum_required(VERSION 3.21)
project(guard_monitor_loop LANGUAGES C CXX)
set(CMAKE_CXX_STANDARD 17)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
if(NOT CMAKE_BUILD_TYPE)
  set(CMAKE_BUILD_TYPE Release)
endif()

find_package(guard 0.1 REQUIRED)

add_executable(monitor_loop main.cpp)
target_link_libraries(monitor_loop PRIVATE guard::guard)
