# guard_io: file formats shared by every area (HDF5 episode/demo stores,
# safetensors). Torch-free on purpose, so the simulator does not pull libtorch.
find_package(HDF5 REQUIRED COMPONENTS C)
file(GLOB GUARD_IO_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/*.cpp)
if(GUARD_IO_SOURCES)
  add_library(guard_io STATIC ${GUARD_IO_SOURCES})
  add_library(guard::io ALIAS guard_io)
  target_include_directories(guard_io PUBLIC ${PROJECT_SOURCE_DIR}/include PRIVATE ${PROJECT_SOURCE_DIR}/src)
  target_include_directories(guard_io SYSTEM PUBLIC ${HDF5_INCLUDE_DIRS})
  target_link_libraries(guard_io PUBLIC ${HDF5_C_LIBRARIES} nlohmann_json::nlohmann_json)
  set_target_properties(guard_io PROPERTIES POSITION_INDEPENDENT_CODE ON)
  guard_warnings(guard_io)
endif()
