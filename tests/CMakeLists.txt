# SPDX-License-Identifier: Apache-2.0
find_package(GTest REQUIRED)
include(GoogleTest)
file(GLOB KSE_TEST_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/cpp/*_test.cc)
add_executable(kse_tests ${KSE_TEST_SOURCES})
target_link_libraries(kse_tests PRIVATE kse GTest::gtest GTest::gtest_main)
# The private headers of libkse (cpp/src/detail/*.h) for the tests of its internals; they are
# not installed.
target_include_directories(kse_tests PRIVATE ${PROJECT_SOURCE_DIR}/cpp/src)
target_compile_options(kse_tests PRIVATE ${KSE_WARNINGS})
gtest_discover_tests(kse_tests DISCOVERY_TIMEOUT 60)

if(TARGET kse_torch)
  file(GLOB KSE_TORCH_TEST_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/cpp/torch/*_test.cc)
  if(KSE_TORCH_TEST_SOURCES)
    add_executable(kse_torch_tests ${KSE_TORCH_TEST_SOURCES})
    target_link_libraries(kse_torch_tests PRIVATE kse_torch GTest::gtest GTest::gtest_main)
    gtest_discover_tests(kse_torch_tests DISCOVERY_TIMEOUT 60
                         PROPERTIES ENVIRONMENT "KSE_SOURCE_DIR=${PROJECT_SOURCE_DIR}")
  endif()
endif()

# A C++ application that finds the *installed* package with find_package(kse): one linking only
# kse::kse (configures with no torch and no Python to be found), and, where kse::torch is built,
# one that asks for COMPONENTS torch and links kse::torch.
if(NOT KSE_SANITIZE)
  set(KSE_CONSUMER_ARGS
      -DKSE_BUILD_DIR=${CMAKE_BINARY_DIR}
      -DKSE_CONSUMER_SRC=${CMAKE_CURRENT_SOURCE_DIR}/consumer
      -DKSE_PYTHON=${Python_EXECUTABLE}
      -DKSE_GENERATOR=${CMAKE_GENERATOR}
      -DCMAKE_MAKE_PROGRAM=${CMAKE_MAKE_PROGRAM}
      -DKSE_CXX_COMPILER=${CMAKE_CXX_COMPILER})
  add_test(NAME consumer_project
           COMMAND ${CMAKE_COMMAND} ${KSE_CONSUMER_ARGS}
                   -DKSE_WORK=${CMAKE_BINARY_DIR}/consumer-test
                   -DKSE_APPS_DIR=${PROJECT_SOURCE_DIR}/apps
                   -P ${CMAKE_CURRENT_SOURCE_DIR}/consumer/run_consumer.cmake)
  if(TARGET kse_torch)
    add_test(NAME consumer_project_torch
             COMMAND ${CMAKE_COMMAND} ${KSE_CONSUMER_ARGS}
                     -DKSE_WORK=${CMAKE_BINARY_DIR}/consumer-torch-test
                     -DKSE_CONSUMER_TORCH=ON
                     -P ${CMAKE_CURRENT_SOURCE_DIR}/consumer/run_consumer.cmake)
  endif()
endif()

# pytest against the build-tree extension (python/ sources + ${CMAKE_BINARY_DIR}/python/kse/_core).
if(KSE_BUILD_PYTHON AND KSE_PYTEST)
  add_test(NAME pytest
           COMMAND ${Python_EXECUTABLE} -m pytest -q ${PROJECT_SOURCE_DIR}/tests/python
           WORKING_DIRECTORY ${PROJECT_SOURCE_DIR})
  set_tests_properties(pytest PROPERTIES
    ENVIRONMENT "PYTHONPATH=${PROJECT_SOURCE_DIR}/python:${CMAKE_BINARY_DIR}/python;KSE_BUILD_DIR=${CMAKE_BINARY_DIR}"
    TIMEOUT 3000)
endif()

# The stubs python/kse/_core.pyi (generated: scripts/gen_stubs.py, `make stubs`) against the
# build-tree extension (mypy.stubtest: every stub name exists at runtime with the same kind and
# metaclass, and every public runtime name has a stub); tests/python/test_stubs.py checks that
# the checked-in file is what the generator gives.
if(KSE_BUILD_PYTHON AND KSE_PYTEST)
  add_test(NAME stubtest
           COMMAND ${Python_EXECUTABLE} -m mypy.stubtest kse._core
                   --mypy-config-file ${PROJECT_SOURCE_DIR}/pyproject.toml
                   --allowlist ${CMAKE_CURRENT_SOURCE_DIR}/stubtest_allowlist.txt
           WORKING_DIRECTORY ${PROJECT_SOURCE_DIR})
  set_tests_properties(stubtest PROPERTIES
    ENVIRONMENT "MYPYPATH=${PROJECT_SOURCE_DIR}/python;PYTHONPATH=${PROJECT_SOURCE_DIR}/python:${CMAKE_BINARY_DIR}/python"
    TIMEOUT 600)
endif()
