# The guard CLI: main.cpp plus one cmd_*.cpp per subcommand (self-registering).
find_package(CLI11 REQUIRED)
file(GLOB GUARD_CLI_COMMANDS CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/cmd_*.cpp)
add_executable(guard_cli main.cpp ${GUARD_CLI_COMMANDS})
set_target_properties(guard_cli PROPERTIES OUTPUT_NAME guard)
target_link_libraries(guard_cli PRIVATE guard::guard guard_testing CLI11::CLI11)
# guard demo's default policies (one per suite): the checkpoints shipped in the source tree.
target_link_libraries(guard_cli PRIVATE ${CMAKE_DL_LIBS})
target_compile_definitions(guard_cli PRIVATE
  GUARD_VERSION="${PROJECT_VERSION}"
  GUARD_DEFAULT_POLICY_DIR="${PROJECT_SOURCE_DIR}/assets/policy/smolvla_tabletop_small"
  GUARD_DEFAULT_GOAL_POLICY_DIR="${PROJECT_SOURCE_DIR}/assets/policy/smolvla_goal_small")
guard_warnings(guard_cli)
install(TARGETS guard_cli RUNTIME DESTINATION ${CMAKE_INSTALL_BINDIR})
