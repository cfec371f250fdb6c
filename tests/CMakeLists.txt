include(Catch)


add_library(robocse_test_main STATIC test_main.cc)
target_link_libraries(robocse_test_main PUBLIC Catch2::Catch2 PRIVATE robocse_build_flags)

# robocse_tests(PART LIBS ...): tests/PART/*_test.cc into one binary,
# robocse_PART_tests, whose cases ctest discovers one by one.
function(robocse_tests part)
  cmake_parse_arguments(ARG "" "" "LIBS" ${ARGN})
  file(GLOB sources CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/${part}/*_test.cc)
  if(NOT sources)
    return()
  endif()
  set(target robocse_${part}_tests)
  add_executable(${target} ${sources})
  target_include_directories(${target} PRIVATE ${PROJECT_SOURCE_DIR}/src ${PROJECT_SOURCE_DIR}/tools ${CMAKE_CURRENT_SOURCE_DIR})
  target_link_libraries(${target} PRIVATE ${ARG_LIBS} robocse_test_main robocse_build_flags)
  target_compile_definitions(${target} PRIVATE
    ROBOCSE_DATA_DIR="${ROBOCSE_DATA_DIR}"
    ROBOCSE_BIN_DIR="${CMAKE_RUNTIME_OUTPUT_DIRECTORY}"
    ROBOCSE_SOURCE_DIR="${PROJECT_SOURCE_DIR}")
  catch_discover_tests(${target} TEST_PREFIX "${part}/" PROPERTIES TIMEOUT 300)
endfunction()

robocse_tests(common LIBS robocse_common)
if(TARGET robocse_model)
  robocse_tests(model LIBS robocse_model)
endif()
if(TARGET robocse_snapshot)
  robocse_tests(snapshot LIBS robocse_snapshot)
endif()
if(TARGET robocse_eval)
  robocse_tests(eval LIBS robocse_eval robocse_train)
endif()
if(TARGET robocse_train)
  robocse_tests(train LIBS robocse_train)
endif()
if(TARGET robocse_store)
  robocse_tests(store LIBS robocse_store)
endif()
if(TARGET robocse_protocol)
  robocse_tests(protocol LIBS robocse_protocol)
endif()
if(TARGET robocse_server)
  robocse_tests(server LIBS robocse_server robocse_train)
endif()
# The client against real servers in the process (tests/server/test_util.h).
if(TARGET robocse_client AND TARGET robocse_server)
  robocse_tests(client LIBS robocse_client robocse_server)
endif()
# Tests that drive the built programs (robocse, robocsed) as a user would.
robocse_tests(tools LIBS robocse_common)
foreach(prog robocse robocsed)
  if(TARGET robocse_tools_tests AND TARGET ${prog})
    add_dependencies(robocse_tools_tests ${prog})
  endif()
endforeach()
# The server tests also run the robocsed binary as a process.
if(TARGET robocse_server_tests AND TARGET robocsed)
  add_dependencies(robocse_server_tests robocsed)
endif()
# The fault tests (kill -9, vanishing clients, snapshot swaps under load)
# run the robocsed binary as a process.
if(TARGET robocse_server)
  robocse_tests(fault LIBS robocse_server)
endif()
if(TARGET robocse_fault_tests AND TARGET robocsed)
  add_dependencies(robocse_fault_tests robocsed)
endif()

# The Python client and the robocse tool against a real daemon, run with
# Debian's /usr/bin/python3 (python3-zmq, python3-msgpack, python3-numpy; python3-h5py for
# the PyTorch-BigGraph checkpoints).
find_program(ROBOCSE_DEBIAN_PYTHON NAMES python3 PATHS /usr/bin NO_DEFAULT_PATH)
if(ROBOCSE_DEBIAN_PYTHON AND TARGET robocsed)
  foreach(pytest client cli schema retention examples pbg lkge fleet)
    add_test(NAME python/${pytest}
      COMMAND ${ROBOCSE_DEBIAN_PYTHON} ${CMAKE_CURRENT_SOURCE_DIR}/python/${pytest}_test.py
              ${CMAKE_RUNTIME_OUTPUT_DIRECTORY} ${PROJECT_SOURCE_DIR})
    set_tests_properties(python/${pytest} PROPERTIES TIMEOUT 300)
  endforeach()
  # Trains three methods over five snapshots: minutes under the sanitizers.
  set_tests_properties(python/lkge PROPERTIES TIMEOUT 900)
  # Three NATS servers and three daemons on loopback, with kills and
  # restarts: its own ports, run alone so that the takeover is not timed on
  # a machine busy with other tests.
  set_tests_properties(python/fleet PROPERTIES TIMEOUT 900 RUN_SERIAL TRUE)
endif()

# robocsed's Prometheus endpoint: promtool checks the exposition and a real
# Prometheus server scrapes it. Skipped (exit 77) only when Debian's
# prometheus package, which holds both programs, is not installed.
if(ROBOCSE_DEBIAN_PYTHON AND TARGET robocsed)
  add_test(NAME python/metrics
    COMMAND ${ROBOCSE_DEBIAN_PYTHON} ${CMAKE_CURRENT_SOURCE_DIR}/python/metrics_test.py
            ${CMAKE_RUNTIME_OUTPUT_DIRECTORY} ${PROJECT_SOURCE_DIR})
  set_tests_properties(python/metrics PROPERTIES TIMEOUT 120 SKIP_RETURN_CODE 77)
endif()

# robocse_load: its echo floor, and a short mixed load on a real robocsed.
if(ROBOCSE_DEBIAN_PYTHON AND TARGET robocsed AND TARGET robocse_load)
  add_test(NAME python/load
    COMMAND ${ROBOCSE_DEBIAN_PYTHON} ${CMAKE_CURRENT_SOURCE_DIR}/python/load_test.py
            ${CMAKE_RUNTIME_OUTPUT_DIRECTORY} ${PROJECT_SOURCE_DIR})
  set_tests_properties(python/load PROPERTIES TIMEOUT 120)
endif()

# bench_soak in small form: a growing world streamed while clients query,
# with retention folding the raw log; fails on any error, or when the log
# is not folded to its horizon (plus what the last minute may hold).
if(TARGET bench_soak)
  add_test(NAME bench/soak-smoke
    COMMAND bench_soak --observations 150000 --entities-start 1000 --entities-end 3000 --rate 15000
            --report-every 50000 --epochs 2 --max-log-records 90000
            --daemon-arg=--retention-observations=30000 --daemon-arg=--retention-every-seconds=0.5
            --daemon-arg=--persist-every-seconds=0.5
            --out ${CMAKE_CURRENT_BINARY_DIR}/soak-smoke)
  set_tests_properties(bench/soak-smoke PROPERTIES TIMEOUT 300)
endif()
