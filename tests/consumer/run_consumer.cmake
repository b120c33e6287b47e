# SPDX-License-Identifier: Apache-2.0
# Install libkse from KSE_BUILD_DIR into a private prefix, then configure, build and run a
# separate project that uses find_package(kse) -- what a C++ application does. The installed
# tree must hold the public headers only (no cpp/src/detail header).
file(REMOVE_RECURSE ${KSE_WORK})
execute_process(COMMAND ${CMAKE_COMMAND} --install ${KSE_BUILD_DIR} --prefix ${KSE_WORK}/prefix
                        --component cpp RESULT_VARIABLE rc)
if(NOT rc EQUAL 0)
  message(FATAL_ERROR "install failed")
endif()
file(GLOB_RECURSE private_headers ${KSE_WORK}/prefix/include/*_internal.h
     ${KSE_WORK}/prefix/include/*/detail/*)
if(private_headers)
  message(FATAL_ERROR "private headers installed: ${private_headers}")
endif()
# KSE_CONSUMER_TORCH=ON: the consumer asks for COMPONENTS torch and gets KSE_PYTHON (a Python
# with torch). Otherwise it gets no KSE_PYTHON, torch's own config is disabled and the first
# python3 / python on PATH is one that cannot import anything: configuring must not look for
# torch at all (KseFindTorch would fail on that Python).
if(KSE_CONSUMER_TORCH)
  set(consumer_args -DKSE_CONSUMER_TORCH=ON -DKSE_PYTHON=${KSE_PYTHON})
  set(consumer_env)
else()
  set(consumer_args -DCMAKE_DISABLE_FIND_PACKAGE_Torch=ON -DKSE_APPS_DIR=${KSE_APPS_DIR})
  set(fake_bin ${KSE_WORK}/no-torch-bin)
  foreach(py python3 python)
    file(WRITE ${fake_bin}/${py} "#!/bin/sh\necho 'no python here' >&2\nexit 1\n")
    file(CHMOD ${fake_bin}/${py} PERMISSIONS OWNER_READ OWNER_WRITE OWNER_EXECUTE)
  endforeach()
  set(consumer_env ${CMAKE_COMMAND} -E env --unset=Python_EXECUTABLE --unset=Torch_DIR
                   --unset=KSE_PYTHON "PATH=${fake_bin}:$ENV{PATH}" --)
endif()
execute_process(COMMAND ${consumer_env} ${CMAKE_COMMAND} -S ${KSE_CONSUMER_SRC} -B ${KSE_WORK}/build
                        -DCMAKE_PREFIX_PATH=${KSE_WORK}/prefix -DCMAKE_BUILD_TYPE=Release
                        -DCMAKE_MAKE_PROGRAM=${CMAKE_MAKE_PROGRAM} -G ${KSE_GENERATOR}
                        -DCMAKE_CXX_COMPILER=${KSE_CXX_COMPILER} ${consumer_args}
                RESULT_VARIABLE rc)
if(NOT rc EQUAL 0)
  message(FATAL_ERROR "consumer configure failed")
endif()
execute_process(COMMAND ${consumer_env} ${CMAKE_COMMAND} --build ${KSE_WORK}/build RESULT_VARIABLE rc)
if(NOT rc EQUAL 0)
  message(FATAL_ERROR "consumer build failed")
endif()
execute_process(COMMAND ${KSE_WORK}/build/kse_consumer RESULT_VARIABLE rc OUTPUT_VARIABLE out)
message(STATUS "${out}")
if(NOT rc EQUAL 0)
  message(FATAL_ERROR "consumer run failed")
endif()
