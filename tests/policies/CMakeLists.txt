# Tests of guard_policies (tiny dimensions; the whole area runs in well under two minutes).
# When guard_core is PIC, its torch PCH is too, and clang rejects it in a PIE
# compile ("is pie differs in PCH file"): compile the tests with -fPIC then.
function(policies_test name)
  guard_add_test(${name} TORCH ${ARGN})
  get_target_property(core_pic guard_core POSITION_INDEPENDENT_CODE)
  if(core_pic)
    target_compile_options(${name} PRIVATE -fPIC)
  endif()
endfunction()
policies_test(test_smolvla_expert SOURCES smolvla/test_expert.cpp LIBS guard::policies LABELS unit)
policies_test(test_smolvla_vlm SOURCES smolvla/test_vlm.cpp LIBS guard::policies LABELS unit)
policies_test(test_smolvla_checkpoint SOURCES smolvla/test_checkpoint.cpp LIBS guard::policies LABELS unit)
policies_test(test_smolvla_flops SOURCES smolvla/test_flops.cpp LIBS guard::policies LABELS unit)
policies_test(test_smolvla_text_image SOURCES smolvla/test_text_image.cpp LIBS guard::policies LABELS unit)
policies_test(test_smolvla_train SOURCES smolvla/test_train.cpp LIBS guard::policies LABELS unit)
target_include_directories(test_smolvla_train PRIVATE ${PROJECT_SOURCE_DIR}/src)
# the data-parallel step's helpers are private to guard_policies (src/policies/smolvla/train_batch.h)
policies_test(test_smolvla_train_units SOURCES smolvla/test_train_units.cpp LIBS guard::policies LABELS unit)
target_include_directories(test_smolvla_train_units PRIVATE ${PROJECT_SOURCE_DIR}/src)
policies_test(test_smolvla_lerobot_folder SOURCES smolvla/test_lerobot_folder.cpp LIBS guard::policies LABELS unit)
policies_test(test_bpe_trainer SOURCES smolvla/test_bpe_trainer.cpp LIBS guard::policies LABELS unit)
# guard::sim: the stage's colour words are checked against the simulator's cube names.
policies_test(test_smolvla_vlm_stage SOURCES smolvla/test_vlm_stage.cpp LIBS guard::policies guard::sim LABELS unit)
# Pi0 (tests/policies/pi0); the tokenizer test trains a tiny sentencepiece model.
policies_test(test_pi0_model SOURCES pi0/test_model.cpp LIBS guard::policies LABELS unit)
policies_test(test_pi0_reference SOURCES pi0/test_reference.cpp LIBS guard::policies LABELS unit)
policies_test(test_pi0_checkpoint SOURCES pi0/test_checkpoint.cpp LIBS guard::policies LABELS unit)
# test_pi0_checkpoint also runs `guard inspect` on a Pi0 folder.
target_compile_definitions(test_pi0_checkpoint PRIVATE GUARD_CLI_PATH="$<TARGET_FILE:guard_cli>")
add_dependencies(test_pi0_checkpoint guard_cli)
policies_test(test_pi0_flops SOURCES pi0/test_flops.cpp LIBS guard::policies LABELS unit)
policies_test(test_pi0_tokenizer SOURCES pi0/test_tokenizer.cpp LIBS guard::policies LABELS unit)
policies_test(test_pi0_preprocess SOURCES pi0/test_preprocess.cpp LIBS guard::policies LABELS unit)
# Pi0 training (also runs `guard train-policy --arch pi0` and loads the folder as the closed loop's policy).
policies_test(test_pi0_train SOURCES pi0/test_train.cpp LIBS guard_rollout guard::policies ${CMAKE_DL_LIBS} LABELS unit)
target_compile_definitions(test_pi0_train PRIVATE GUARD_CLI_PATH="$<TARGET_FILE:guard_cli>")
add_dependencies(test_pi0_train guard_cli)
