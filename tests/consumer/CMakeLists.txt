# SPDX-License-Identifier: Apache-2.0
cmake_minimum_required(VERSION 3.18)
project(kse_consumer LANGUAGES CXX)
set(CMAKE_CXX_STANDARD 17)
option(KSE_CONSUMER_TORCH "Ask for the torch component and link kse::torch" OFF)

if(KSE_CONSUMER_TORCH)
  # An application of the TorchScript component: finds libtorch through the package.
  find_package(kse 0.1 REQUIRED COMPONENTS torch)
  if(NOT TARGET kse::torch)
    message(FATAL_ERROR "find_package(kse COMPONENTS torch) gave no kse::torch")
  endif()
  add_executable(kse_consumer main_torch.cc)
  target_link_libraries(kse_consumer PRIVATE kse::torch)
  return()
endif()

# An application of libkse alone: needs Eigen and OpenCV, never torch.
find_package(kse 0.1 REQUIRED)
if(TARGET kse::torch OR DEFINED Torch_FOUND)
  message(FATAL_ERROR "find_package(kse) without components loaded the torch component")
endif()
add_executable(kse_consumer main.cc)
target_link_libraries(kse_consumer PRIVATE kse::kse)

# The repo's own command-line programs, built the way a user would: against the installed kse.
if(KSE_APPS_DIR)
  file(GLOB apps ${KSE_APPS_DIR}/*.cc)
  foreach(src ${apps})
    get_filename_component(name ${src} NAME_WE)
    add_executable(installed_${name} ${src})
    target_link_libraries(installed_${name} PRIVATE kse::kse)
  endforeach()
endif()
