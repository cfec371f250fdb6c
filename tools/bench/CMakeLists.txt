# Benchmarks: each tools/bench/*.cc is one program, build/bin/bench_<name>,
# that prints its figures (text, and JSON with --json where it has it).
file(GLOB bench_sources CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/*.cc)
foreach(src ${bench_sources})
  get_filename_component(name ${src} NAME_WE)
  add_executable(bench_${name} ${src})
  target_include_directories(bench_${name} PRIVATE ${PROJECT_SOURCE_DIR}/src ${PROJECT_SOURCE_DIR}/tools)
  target_link_libraries(bench_${name} PRIVATE robocse_common CLI11::CLI11 nlohmann_json::nlohmann_json
    spdlog::spdlog robocse_build_flags)
  foreach(part model snapshot store eval train protocol server client)
    if(TARGET robocse_${part})
      target_link_libraries(bench_${name} PRIVATE robocse_${part})
    endif()
  endforeach()
endforeach()
