# SPDX-License-Identifier: Apache-2.0
cmake_minimum_required(VERSION 3.18)
project(kse VERSION 0.1.0 LANGUAGES CXX)

option(KSE_BUILD_PYTHON "Build the Python extension kse._core (pybind11)" ON)
option(KSE_BUILD_TESTS "Build the C++ tests (gtest) and register them with ctest" ON)
option(KSE_BUILD_APPS "Build the command-line programs in apps/" ON)
option(KSE_WITH_TORCH "Build kse::torch, TorchScript inference against the torch wheel's libtorch" OFF)
option(KSE_WERROR "Treat compiler warnings as errors" ON)
option(KSE_SANITIZE "Build with AddressSanitizer and UndefinedBehaviorSanitizer" OFF)

set(CMAKE_CXX_STANDARD 17)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
set(CMAKE_CXX_EXTENSIONS OFF)
set(CMAKE_POSITION_INDEPENDENT_CODE ON)
if(NOT CMAKE_BUILD_TYPE AND NOT CMAKE_CONFIGURATION_TYPES)
  set(CMAKE_BUILD_TYPE Release CACHE STRING "" FORCE)
endif()
list(APPEND CMAKE_MODULE_PATH ${CMAKE_CURRENT_SOURCE_DIR}/cpp/cmake)

find_package(Eigen3 3.3 REQUIRED NO_MODULE)
include(KseFindOpenCV)  # defines kse_opencv_core / kse_opencv_imgproc (see the file)
find_package(Threads REQUIRED)

set(KSE_WARNINGS -Wall -Wextra -Wpedantic -Wshadow -Wnon-virtual-dtor)
if(KSE_WERROR)
  list(APPEND KSE_WARNINGS -Werror)
endif()
if(KSE_SANITIZE)
  add_compile_options(-fsanitize=address,undefined -fno-omit-frame-pointer -fno-sanitize-recover=all)
  add_link_options(-fsanitize=address,undefined)
endif()

# ---- libkse ------------------------------------------------------------------------------------
# sr_ukf / gsf: the filters; tracker, track_init, track_eval, track_filter: the online runner
# (kse::Tracker), track: run_track over it; gmm*, hpd*: the mixtures (gmm: Gmm1/Gmm2, gmm_dist:
# normal/chi2/tail, gmm_gate: the gates, gmm_batch: the batched calls; hpd: the HPD level,
# hpd_star/hpd_slice: its two quadratures); ctrv, dkpm, names, semantics, version. Private
# headers: cpp/src/detail.
set(KSE_SOURCES
  ctrv.cc dkpm.cc gmm.cc gmm_batch.cc gmm_dist.cc gmm_gate.cc gsf.cc hpd.cc hpd_slice.cc
  hpd_star.cc names.cc semantics.cc sr_ukf.cc track.cc track_eval.cc track_filter.cc
  track_init.cc tracker.cc version.cc)
list(TRANSFORM KSE_SOURCES PREPEND ${CMAKE_CURRENT_SOURCE_DIR}/cpp/src/)
add_library(kse ${KSE_SOURCES})
add_library(kse::kse ALIAS kse)
target_include_directories(kse PUBLIC
  $<BUILD_INTERFACE:${CMAKE_CURRENT_SOURCE_DIR}/cpp/include>
  $<INSTALL_INTERFACE:include>)
target_include_directories(kse PRIVATE ${CMAKE_CURRENT_SOURCE_DIR}/cpp/src)  # detail/*.h
target_link_libraries(kse PUBLIC Eigen3::Eigen kse_opencv_core kse_opencv_imgproc Threads::Threads)
target_compile_options(kse PRIVATE ${KSE_WARNINGS})
target_compile_definitions(kse PUBLIC KSE_VERSION="${PROJECT_VERSION}")
set_target_properties(kse PROPERTIES EXPORT_NAME kse)

if(KSE_WITH_TORCH)
  include(KseFindTorch)
  file(GLOB KSE_TORCH_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/cpp/src/torch/*.cc)
endif()
if(KSE_WITH_TORCH AND KSE_TORCH_SOURCES)
  add_library(kse_torch ${KSE_TORCH_SOURCES})
  add_library(kse::torch ALIAS kse_torch)
  target_link_libraries(kse_torch PUBLIC kse ${TORCH_LIBRARIES})
  target_compile_options(kse_torch PRIVATE -Wall -Wextra)
  set_target_properties(kse_torch PROPERTIES EXPORT_NAME torch)
endif()

# ---- Python extension (never links libtorch) ----------------------------------------------------
if(KSE_BUILD_PYTHON)
  find_package(Python 3.11 REQUIRED COMPONENTS Interpreter Development.Module)
  if(NOT pybind11_DIR)
    execute_process(COMMAND ${Python_EXECUTABLE} -m pybind11 --cmakedir
                    OUTPUT_VARIABLE pybind11_DIR OUTPUT_STRIP_TRAILING_WHITESPACE)
  endif()
  find_package(pybind11 CONFIG REQUIRED)
  file(GLOB KSE_BINDING_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/cpp/bindings/*.cc)
  pybind11_add_module(_core ${KSE_BINDING_SOURCES})
  target_link_libraries(_core PRIVATE kse)
  target_compile_options(_core PRIVATE ${KSE_WARNINGS})
  # Build tree: python/kse sources + this folder (kse/__init__.py extends __path__), see README.
  set_target_properties(_core PROPERTIES LIBRARY_OUTPUT_DIRECTORY ${CMAKE_BINARY_DIR}/python/kse)
  install(TARGETS _core LIBRARY DESTINATION . COMPONENT python)
endif()

# ---- apps ----------------------------------------------------------------------------------------
if(KSE_BUILD_APPS)
  file(GLOB KSE_APP_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/apps/*.cc)
  foreach(src ${KSE_APP_SOURCES})
    get_filename_component(name ${src} NAME_WE)
    add_executable(${name} ${src})
    target_link_libraries(${name} PRIVATE kse)
    target_compile_options(${name} PRIVATE ${KSE_WARNINGS})
    install(TARGETS ${name} RUNTIME DESTINATION bin COMPONENT cpp)
  endforeach()
  if(TARGET kse_torch)
    file(GLOB KSE_TORCH_APP_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/apps/torch/*.cc)
    foreach(src ${KSE_TORCH_APP_SOURCES})
      get_filename_component(name ${src} NAME_WE)
      add_executable(${name} ${src})
      target_link_libraries(${name} PRIVATE kse_torch)
      install(TARGETS ${name} RUNTIME DESTINATION bin COMPONENT cpp)
    endforeach()
  endif()
endif()

# ---- install + package config (C++ component only) ----------------------------------------------
include(GNUInstallDirs)
include(CMakePackageConfigHelpers)
install(TARGETS kse EXPORT kseTargets
        ARCHIVE DESTINATION ${CMAKE_INSTALL_LIBDIR} COMPONENT cpp
        LIBRARY DESTINATION ${CMAKE_INSTALL_LIBDIR} COMPONENT cpp)
# The public headers only: libkse's private ones live in cpp/src/detail and are not installed.
install(DIRECTORY cpp/include/kse DESTINATION ${CMAKE_INSTALL_INCLUDEDIR} COMPONENT cpp)
install(EXPORT kseTargets NAMESPACE kse:: DESTINATION ${CMAKE_INSTALL_LIBDIR}/cmake/kse COMPONENT cpp)
# kse::torch has its own export set, loaded only by find_package(kse COMPONENTS torch): an
# application that links only kse::kse needs no torch (and no Python) to configure.
if(TARGET kse_torch)
  install(TARGETS kse_torch EXPORT kseTorchTargets
          ARCHIVE DESTINATION ${CMAKE_INSTALL_LIBDIR} COMPONENT cpp
          LIBRARY DESTINATION ${CMAKE_INSTALL_LIBDIR} COMPONENT cpp)
  install(EXPORT kseTorchTargets NAMESPACE kse:: DESTINATION ${CMAKE_INSTALL_LIBDIR}/cmake/kse
          COMPONENT cpp)
endif()
if(TARGET kse_torch)
  set(KSE_HAS_TORCH ON)
else()
  set(KSE_HAS_TORCH OFF)
endif()
configure_package_config_file(cpp/cmake/kseConfig.cmake.in ${CMAKE_BINARY_DIR}/kseConfig.cmake
  INSTALL_DESTINATION ${CMAKE_INSTALL_LIBDIR}/cmake/kse)
write_basic_package_version_file(${CMAKE_BINARY_DIR}/kseConfigVersion.cmake COMPATIBILITY SameMinorVersion)
install(FILES ${CMAKE_BINARY_DIR}/kseConfig.cmake ${CMAKE_BINARY_DIR}/kseConfigVersion.cmake
              cpp/cmake/KseFindOpenCV.cmake cpp/cmake/KseFindTorch.cmake
        DESTINATION ${CMAKE_INSTALL_LIBDIR}/cmake/kse COMPONENT cpp)

# ---- tests --------------------------------------------------------------------------------------
if(KSE_BUILD_TESTS)
  enable_testing()
  add_subdirectory(tests)
endif()
