# Google Benchmark micro-benchmarks (the ratio benchmarks live in `guard bench`).
find_package(benchmark REQUIRED)
file(GLOB GUARD_BENCH_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/bench_*.cpp)
foreach(src IN LISTS GUARD_BENCH_SOURCES)
  get_filename_component(name ${src} NAME_WE)
  add_executable(${name} ${src})
  target_link_libraries(${name} PRIVATE guard::guard benchmark::benchmark)
  guard_torch_pch(${name})
endforeach()
