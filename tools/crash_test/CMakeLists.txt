# store_crash: the long form of the store's crash test (the short form is a
# ctest case in tests/store/crash_test.cc sharing tests/store/crash_harness.h).
if(TARGET robocse_store)
  add_executable(store_crash store_crash.cc)
  target_include_directories(store_crash PRIVATE ${PROJECT_SOURCE_DIR}/src ${PROJECT_SOURCE_DIR}/tests)
  target_link_libraries(store_crash PRIVATE robocse_store CLI11::CLI11 nlohmann_json::nlohmann_json
    robocse_build_flags)
endif()
