# Builds the same csrc/ into a plain shared library, libghoststereo_ops, for programs that use the
# ops without the Python package (a C++/libtorch program, or torch.ops.load_library):
#   cmake -S . -B build-cmake -DCMAKE_PREFIX_PATH="$(python -c 'import torch.utils; print(torch.utils.cmake_prefix_path)')"
#   cmake --build build-cmake
#   python -c "import torch; torch.ops.load_library('build-cmake/libghoststereo_ops.so')"
# It registers the ops' schemas and CPU kernels (forward and backward ops) only: no autograd (a
# backward through torch.ops.ghoststereo.* gives no gradient) and no fake kernels (torch.compile
# cannot trace them); ghoststereo.ops adds both in Python, so Python users import that instead.
# One build per process: the one loaded second registers nothing (the extension's import raises
# RuntimeError; this library prints one line on stderr), see docs/INSTALL.md.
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
