cmake_minimum_required(VERSION 3.22)
project(robocse VERSION 0.1.0 LANGUAGES CXX)

set(CMAKE_CXX_STANDARD 20)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
set(CMAKE_CXX_EXTENSIONS OFF)
set(CMAKE_EXPORT_COMPILE_COMMANDS ON)

if(NOT CMAKE_BUILD_TYPE AND NOT CMAKE_CONFIGURATION_TYPES)
  set(CMAKE_BUILD_TYPE Release CACHE STRING "Build type" FORCE)
endif()

option(ROBOCSE_WERROR "Treat compiler warnings as errors" OFF)
option(ROBOCSE_SANITIZE "Build with AddressSanitizer and UndefinedBehaviorSanitizer" OFF)
option(ROBOCSE_BUILD_TESTS "Build the test suite" ON)
option(ROBOCSE_BUILD_BENCHMARKS "Build the benchmarks in tools/bench" ON)
option(ROBOCSE_BUILD_FUZZERS "Build libFuzzer targets (needs clang)" OFF)
# Sanitizer builds check the portable code: GCC 12 reports false
# uninitialized-use errors inside its AVX-512 intrinsics under the sanitizers.
if(ROBOCSE_SANITIZE)
  set(robocse_native_default OFF)
else()
  set(robocse_native_default ON)
endif()
option(ROBOCSE_NATIVE "Tune for this machine's CPU (-march=native); turn off for binaries that must run on other CPUs" ${robocse_native_default})

set(CMAKE_RUNTIME_OUTPUT_DIRECTORY ${CMAKE_BINARY_DIR}/bin)
set(ROBOCSE_DATA_DIR "${PROJECT_SOURCE_DIR}/../shared/data" CACHE PATH
    "Folder holding the shared datasets (umls, wn18rr, robocse-thor-icra2019, ...), read by tests and benchmarks")

find_package(Threads REQUIRED)
find_package(Eigen3 3.3 REQUIRED NO_MODULE)
find_package(RocksDB REQUIRED)
find_package(cppzmq REQUIRED)
find_package(msgpackc-cxx REQUIRED CONFIG NAMES msgpack)
find_package(spdlog REQUIRED)
find_package(CLI11 REQUIRED)
find_package(nlohmann_json 3 REQUIRED)
find_package(Catch2 2 REQUIRED)
# robocsed's Prometheus endpoint (prometheus-cpp's pull exposer; only the
# daemon links it).
find_package(prometheus-cpp CONFIG REQUIRED)
# Debian's cnats CMake config names a static library the package does not
# ship, so the C client is found through pkg-config.
find_package(PkgConfig REQUIRED)
pkg_check_modules(NATS REQUIRED IMPORTED_TARGET libnats)

# Per-target warning and sanitizer settings, applied through one interface
# target instead of global flag edits.
add_library(robocse_build_flags INTERFACE)
target_compile_options(robocse_build_flags INTERFACE -Wall -Wextra)
# GCC 12 reports -Wrestrict inside libstdc++ for `"literal" + std::string`
# at -O2 and above, a false positive (GCC bug 105651, fixed in GCC 13).
if(CMAKE_CXX_COMPILER_ID STREQUAL "GNU" AND CMAKE_CXX_COMPILER_VERSION VERSION_LESS 13)
  target_compile_options(robocse_build_flags INTERFACE -Wno-restrict)
endif()
# The scoring and training kernels are Eigen expressions and GEMMs: built for
# the CPU at hand they use its widest vector units (AVX2/AVX-512, FMA).
if(ROBOCSE_NATIVE)
  target_compile_options(robocse_build_flags INTERFACE -march=native)
  # GCC 12 reports -Wmaybe-uninitialized inside its own AVX-512 intrinsics
  # (avx512fintrin.h) as Eigen instantiates them, a false positive (GCC bug
  # 105593, fixed in GCC 13).
  if(CMAKE_CXX_COMPILER_ID STREQUAL "GNU" AND CMAKE_CXX_COMPILER_VERSION VERSION_LESS 13)
    target_compile_options(robocse_build_flags INTERFACE -Wno-maybe-uninitialized)
  endif()
endif()
if(ROBOCSE_WERROR)
  target_compile_options(robocse_build_flags INTERFACE -Werror)
endif()
if(ROBOCSE_SANITIZE)
  target_compile_options(robocse_build_flags INTERFACE
    -fsanitize=address,undefined -fno-omit-frame-pointer -fno-sanitize-recover=undefined)
  target_link_options(robocse_build_flags INTERFACE -fsanitize=address,undefined)
  # The sanitizers' instrumentation makes GCC's flow analysis report
  # -Wmaybe-uninitialized inside libstdc++ (<regex>, used by Catch2).
  if(CMAKE_CXX_COMPILER_ID STREQUAL "GNU")
    target_compile_options(robocse_build_flags INTERFACE -Wno-maybe-uninitialized)
  endif()
endif()

add_subdirectory(src)
add_subdirectory(tools)

if(ROBOCSE_BUILD_TESTS)
  enable_testing()
  add_subdirectory(tests)
endif()
# libFuzzer targets, and the replay of their corpora as tests.
if((ROBOCSE_BUILD_TESTS OR ROBOCSE_BUILD_FUZZERS) AND EXISTS ${PROJECT_SOURCE_DIR}/tests/fuzz/CMakeLists.txt)
  add_subdirectory(tests/fuzz)
endif()
