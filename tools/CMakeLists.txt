# The robocse command-line tool: tools/robocse/main.cc plus one cmd_*.cc per
# group of subcommands; each registers itself (see tools/robocse/command.h).
file(GLOB robocse_cli_sources CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/robocse/*.cc)
add_executable(robocse ${robocse_cli_sources})
target_include_directories(robocse PRIVATE ${PROJECT_SOURCE_DIR}/src ${CMAKE_CURRENT_SOURCE_DIR})
target_link_libraries(robocse PRIVATE robocse_common CLI11::CLI11 nlohmann_json::nlohmann_json
  spdlog::spdlog robocse_build_flags)
# HDF5's C library reads and writes PyTorch-BigGraph checkpoints (pbg.cc);
# only this tool links it. FindHDF5 test-compiles a C file, hence C here.
enable_language(C)
find_package(HDF5 REQUIRED COMPONENTS C)
if(TARGET hdf5::hdf5)
  target_link_libraries(robocse PRIVATE hdf5::hdf5)
else()
  target_include_directories(robocse SYSTEM PRIVATE ${HDF5_C_INCLUDE_DIRS} ${HDF5_INCLUDE_DIRS})
  target_compile_definitions(robocse PRIVATE ${HDF5_C_DEFINITIONS} ${HDF5_DEFINITIONS})
  target_link_libraries(robocse PRIVATE ${HDF5_C_LIBRARIES})
endif()
foreach(part model snapshot store eval train protocol client)
  if(TARGET robocse_${part})
    target_link_libraries(robocse PRIVATE robocse_${part})
  endif()
endforeach()

add_subdirectory(loadgen)
if(ROBOCSE_BUILD_BENCHMARKS AND EXISTS ${CMAKE_CURRENT_SOURCE_DIR}/bench/CMakeLists.txt)
  add_subdirectory(bench)
endif()

if(EXISTS ${CMAKE_CURRENT_SOURCE_DIR}/crash_test/CMakeLists.txt)
  add_subdirectory(crash_test)
endif()
