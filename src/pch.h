// Precompiled header shared by every libtorch translation unit (see
// cmake/GuardHelpers.cmake). Only heavy, stable third-party headers go here.
#pragma once
#include <torch/torch.h>
