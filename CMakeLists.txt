# Builds the same csrc/ into a plain shared library for torch.ops.load_library:
#   cmake -S . -B build-cmake -DCMAKE_PREFIX_PATH="$(python -c 'import torch.utils; print(torch.utils.cmake_prefix_path)')"
#   cmake --build build-cmake
#   python -c "import torch; torch.ops.load_library('build-cmake/libghoststereo_ops.so')"
cmake_minimum_required(VERSION 3.18)
project(ghoststereo_ops LANGUAGES CXX)

set(CMAKE_CXX_STANDARD 17)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
if(NOT CMAKE_BUILD_TYPE)
  set(CMAKE_BUILD_TYPE Release)
endif()

find_package(Torch REQUIRED)
find_package(OpenMP REQUIRED)

file(GLOB GHOSTSTEREO_CPU_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/csrc/cpu/*.cpp)
add_library(ghoststereo_ops SHARED ${CMAKE_CURRENT_SOURCE_DIR}/csrc/ghoststereo.cpp ${GHOSTSTEREO_CPU_SOURCES})
target_include_directories(ghoststereo_ops PRIVATE ${CMAKE_CURRENT_SOURCE_DIR}/csrc)
target_compile_options(ghoststereo_ops PRIVATE -O3 -fno-math-errno)
# Only the library's own symbols are needed; libtorch is already loaded by the importing process.
target_link_libraries(ghoststereo_ops PRIVATE ${TORCH_LIBRARIES} OpenMP::OpenMP_CXX)
