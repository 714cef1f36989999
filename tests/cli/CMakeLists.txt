# The guard command line: bad flag values are one-line errors naming the flag, before any work.
add_test(NAME Cli.BadFlagValuesAreOneLineErrors
         COMMAND bash ${CMAKE_CURRENT_SOURCE_DIR}/bad_flags.sh $<TARGET_FILE:guard_cli>)
set_tests_properties(Cli.BadFlagValuesAreOneLineErrors PROPERTIES LABELS unit TIMEOUT 120)
