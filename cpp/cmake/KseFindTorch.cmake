# SPDX-License-Identifier: Apache-2.0
# Find the libtorch shipped inside the installed torch wheel (no separate libtorch download).
# Uses Python_EXECUTABLE / KSE_PYTHON, else python3, to ask torch for its CMake prefix.
# With KSE_TORCH_OPTIONAL (the package config's OPTIONAL_COMPONENTS torch) a missing torch
# leaves Torch_FOUND false instead of failing.
if(KSE_TORCH_OPTIONAL)
  set(_kse_torch_mode QUIET)
else()
  set(_kse_torch_mode REQUIRED)
endif()
if(NOT Torch_DIR)
  if(KSE_PYTHON)
    set(_kse_py ${KSE_PYTHON})
  elseif(Python_EXECUTABLE)
    set(_kse_py ${Python_EXECUTABLE})
  else()
    find_program(_kse_py NAMES python3 python)
  endif()
  execute_process(COMMAND ${_kse_py} -c "import torch.utils; print(torch.utils.cmake_prefix_path)"
                  OUTPUT_VARIABLE _kse_torch_prefix OUTPUT_STRIP_TRAILING_WHITESPACE
                  RESULT_VARIABLE _kse_rc ERROR_QUIET)
  if(NOT _kse_rc EQUAL 0)
    if(KSE_TORCH_OPTIONAL)
      set(Torch_FOUND FALSE)
      return()
    endif()
    message(FATAL_ERROR "kse: libtorch needed (KSE_WITH_TORCH=ON or find_package(kse COMPONENTS "
                        "torch)) but '${_kse_py}' cannot import torch; set KSE_PYTHON or Torch_DIR")
  endif()
  list(APPEND CMAKE_PREFIX_PATH ${_kse_torch_prefix})
endif()
find_package(Torch ${_kse_torch_mode})
