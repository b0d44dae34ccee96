cmake_minimum_required(VERSION 3.18)
project(perceptcore LANGUAGES CXX)

set(CMAKE_CXX_STANDARD 17)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
set(CMAKE_POSITION_INDEPENDENT_CODE ON)
if(NOT CMAKE_BUILD_TYPE)
  set(CMAKE_BUILD_TYPE Release)
endif()

# Eigen and nanoflann come from Debian; say which package to install when one is missing.
find_package(Eigen3 3.3 CONFIG QUIET)
if(NOT Eigen3_FOUND)
  message(FATAL_ERROR "Eigen 3 was not found: install it with `apt-get install libeigen3-dev`.")
endif()
find_package(nanoflann CONFIG QUIET)
if(NOT nanoflann_FOUND)
  message(FATAL_ERROR "nanoflann was not found: install it with `apt-get install libnanoflann-dev`.")
endif()
find_package(Threads REQUIRED)
find_package(Python 3.9 REQUIRED COMPONENTS Interpreter Development.Module)
find_package(pybind11 CONFIG REQUIRED)

# The core is plain C++17 with Eigen and nanoflann: no Python, no torch.
add_library(perceptcore_core STATIC cpp/src/knn.cpp cpp/src/warp.cpp cpp/src/warp_avx512.cpp
            cpp/src/warp_avx2.cpp cpp/src/kalman.cpp)
target_include_directories(perceptcore_core PUBLIC cpp/include)
target_link_libraries(perceptcore_core PUBLIC Eigen3::Eigen nanoflann::nanoflann Threads::Threads ${CMAKE_DL_LIBS})
target_compile_options(perceptcore_core PRIVATE -O3 -Wall -Wextra)

pybind11_add_module(_core cpp/bindings/module.cpp)
target_link_libraries(_core PRIVATE perceptcore_core)
install(TARGETS _core LIBRARY DESTINATION perceptcore)
