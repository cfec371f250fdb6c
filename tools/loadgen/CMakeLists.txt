# The load generator: its client code and echo floor as a library shared
# with bench_query, and the robocse_load program.
add_library(robocse_loadgen STATIC loadgen.cc)
target_include_directories(robocse_loadgen PUBLIC ${PROJECT_SOURCE_DIR}/tools)
target_link_libraries(robocse_loadgen
  PUBLIC robocse_protocol robocse_client nlohmann_json::nlohmann_json
  PRIVATE robocse_snapshot cppzmq msgpackc-cxx robocse_build_flags)

add_executable(robocse_load main.cc)
target_link_libraries(robocse_load PRIVATE robocse_loadgen CLI11::CLI11 robocse_build_flags)
