# guard_policies: SmolVLA in C++ (VLM prefix, action expert, checkpoints,
# tokenizer, training, FLOP counts). Sources are listed explicitly; config.cpp
# and checkpoint_config.cpp are torch-free (the fuzz build compiles them too).
add_library(guard_policies STATIC
  smolvla/layers.cpp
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
