# Tests of the torch-free file formats (guard_io).
if(TARGET guard_io)
  guard_add_test(test_io_hdf5 SOURCES test_hdf5.cpp LIBS guard::io LABELS unit)
endif()
if(TARGET guard_io)
  guard_add_test(test_io_safetensors SOURCES test_safetensors.cpp LIBS guard::io LABELS unit)
endif()
