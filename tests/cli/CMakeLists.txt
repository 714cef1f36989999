# The guard command line: bad flag values are one-line errors naming the flag, before any work.
add_test(NAME Cli.BadFlagValuesAreOneLineErrors
         COMMAND bash ${CMAKE_CURRENT_SOURCE_DIR}/bad_flags.sh $<TARGET_FILE:guard_cli>)
set_tests_properties(Cli.BadFlagValuesAreOneLineErrors PROPERTIES LABELS unit TIMEOUT 120)
# guard check-rollouts: a good file's summary, and each defect one line naming file, path, expected, found.
add_test(NAME Cli.CheckRollouts
         COMMAND bash ${CMAKE_CURRENT_SOURCE_DIR}/check_rollouts.sh $<TARGET_FILE:guard_cli> /usr/bin/python3)
set_tests_properties(Cli.CheckRollouts PROPERTIES LABELS unit TIMEOUT 120)
# guard tasks: the suites' tasks as JSON and as a table; an unknown suite is one line.
add_test(NAME Cli.TasksListing
         COMMAND bash ${CMAKE_CURRENT_SOURCE_DIR}/tasks.sh $<TARGET_FILE:guard_cli> /usr/bin/python3)
set_tests_properties(Cli.TasksListing PROPERTIES LABELS unit TIMEOUT 120)
# guard bench train: 1, 2 and 3 worker threads take the same training steps.
add_test(NAME Cli.BenchTrainThreadsTakeTheSameSteps
         COMMAND bash ${CMAKE_CURRENT_SOURCE_DIR}/bench_train.sh $<TARGET_FILE:guard_cli> /usr/bin/python3)
set_tests_properties(Cli.BenchTrainThreadsTakeTheSameSteps PROPERTIES LABELS unit TIMEOUT 120)
