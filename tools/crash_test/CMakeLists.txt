# store_crash: the long form of the store's crash test (the short form is a
# ctest case in tests/store/crash_test.cc sharing tools/harness/crash_harness.h).
if(TARGET robocse_store)
  add_executable(store_crash store_crash.cc)
  target_include_directories(store_crash PRIVATE ${PROJECT_SOURCE_DIR}/src ${PROJECT_SOURCE_DIR}/tools)
  target_link_libraries(store_crash PRIVATE robocse_store CLI11::CLI11 nlohmann_json::nlohmann_json
    robocse_build_flags)
endif()
# daemon_chaos: the long form of the daemon's fault tests (the short forms
# are ctest cases in tests/fault/, sharing tools/harness/chaos_harness.h):
# kill -9 cycles and snapshot swaps under load against the robocsed binary.
if(TARGET robocse_store AND TARGET robocse_snapshot AND TARGET robocse_protocol
   AND EXISTS ${CMAKE_CURRENT_SOURCE_DIR}/daemon_chaos.cc)
  add_executable(daemon_chaos daemon_chaos.cc)
  target_include_directories(daemon_chaos PRIVATE ${PROJECT_SOURCE_DIR}/src ${PROJECT_SOURCE_DIR}/tools)
  target_link_libraries(daemon_chaos PRIVATE robocse_store robocse_snapshot robocse_protocol cppzmq CLI11::CLI11
    nlohmann_json::nlohmann_json robocse_build_flags)
  if(TARGET robocsed)
    add_dependencies(daemon_chaos robocsed)
  endif()
endif()
