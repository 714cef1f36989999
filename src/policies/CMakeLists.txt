# guard_policies: SmolVLA in C++ (VLM prefix, action expert, checkpoints,
# tokenizer, training, FLOP counts). Sources are listed explicitly; config.cpp
# and checkpoint_config.cpp are torch-free (the fuzz build compiles them too).
add_library(guard_policies STATIC
  smolvla/expert.cpp
  smolvla/vlm.cpp
  smolvla/config.cpp
  smolvla/policy.cpp
  smolvla/checkpoint_config.cpp
  smolvla/checkpoint.cpp
  smolvla/flops.cpp
  smolvla/tokenizer.cpp
  smolvla/preprocess.cpp
  smolvla/train.cpp
  smolvla/train_batch.cpp
  smolvla/vlm_stage.cpp
  smolvla/overhead.cpp
  tensor_io.cpp
)
add_library(guard::policies ALIAS guard_policies)
target_include_directories(guard_policies
  PUBLIC ${PROJECT_SOURCE_DIR}/include
  PRIVATE ${PROJECT_SOURCE_DIR}/src)
target_link_libraries(guard_policies PUBLIC guard_core guard_io nlohmann_json::nlohmann_json)
# The reused PCH must see the same PIC/PIE flags as guard_core's own compile.
get_target_property(GUARD_CORE_PIC guard_core POSITION_INDEPENDENT_CODE)
if(GUARD_CORE_PIC)
  set_target_properties(guard_policies PROPERTIES POSITION_INDEPENDENT_CODE ON)
endif()
guard_torch_pch(guard_policies)
guard_warnings(guard_policies)

# Pi0 (guard/policies/pi0) and the private building blocks the policies share
# (src/policies/common); Pi0's tokenizer links Debian's libsentencepiece.
target_sources(guard_policies PRIVATE
  common/layers.cpp
  pi0/config.cpp
  pi0/prefix.cpp
  pi0/expert.cpp
  pi0/policy.cpp
  pi0/checkpoint.cpp
  pi0/tokenizer.cpp
  pi0/preprocess.cpp
  pi0/flops.cpp
  pi0/overhead.cpp
  pi0/train.cpp
)
# Debian's libsentencepiece carries its own copy of protobuf with exported
# symbols, which clash with the libprotobuf that libtorch loads (a crash in
# static initialisers). So sentencepiece lives in a small shared shim with a C
# interface, loaded at run time with RTLD_LOCAL | RTLD_DEEPBIND (pi0/tokenizer.cpp),
# and nothing that links libtorch links sentencepiece.
find_library(GUARD_SENTENCEPIECE_LIB sentencepiece REQUIRED)
find_library(GUARD_SENTENCEPIECE_TRAIN_LIB sentencepiece_train REQUIRED)
find_path(GUARD_SENTENCEPIECE_INCLUDE sentencepiece_processor.h REQUIRED)
add_library(guard_spm_shim SHARED pi0/spm_shim.cpp)
target_include_directories(guard_spm_shim PRIVATE ${GUARD_SENTENCEPIECE_INCLUDE} ${PROJECT_SOURCE_DIR}/src)
target_link_libraries(guard_spm_shim PRIVATE ${GUARD_SENTENCEPIECE_TRAIN_LIB} ${GUARD_SENTENCEPIECE_LIB})
add_dependencies(guard_policies guard_spm_shim)
# cmake --install puts the shim beside the static libraries; an installed consumer loads it from there.
include(GNUInstallDirs)
install(TARGETS guard_spm_shim LIBRARY DESTINATION ${CMAKE_INSTALL_LIBDIR})
set_source_files_properties(pi0/tokenizer.cpp PROPERTIES
  COMPILE_DEFINITIONS "GUARD_SPM_SHIM_PATH=\"$<TARGET_FILE:guard_spm_shim>\";GUARD_SPM_SHIM_INSTALLED=\"${CMAKE_INSTALL_FULL_LIBDIR}/$<TARGET_FILE_NAME:guard_spm_shim>\"")
target_link_libraries(guard_policies PRIVATE ${CMAKE_DL_LIBS})
