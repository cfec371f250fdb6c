# Fuzz targets of the request decoder, the snapshot loader and the client's
# reply decoding (README.md).
#
#   ROBOCSE_BUILD_FUZZERS=ON (clang only): fuzz_request, fuzz_snapshot and
#     fuzz_reply, libFuzzer binaries. The whole build folder is then
#     instrumented for coverage and built with ASan + UBSan, so the libraries
#     the targets call are explored and checked too.
#   ROBOCSE_BUILD_TESTS=ON (any compiler): fuzz_request_replay,
#     fuzz_snapshot_replay and fuzz_reply_replay, the same targets with a
#     plain main that replays the seed corpus and the kept regression inputs,
#     as ctest cases; and fuzz_make_corpus, which writes the seed corpora.

set(fuzz_dir ${CMAKE_CURRENT_SOURCE_DIR})
# target -> its entry point file and the libraries it calls.
set(fuzz_request_sources ${fuzz_dir}/request_fuzz.cc)
set(fuzz_request_libs robocse_server robocse_protocol)
set(fuzz_snapshot_sources ${fuzz_dir}/snapshot_fuzz.cc)
set(fuzz_snapshot_libs robocse_snapshot)
set(fuzz_reply_sources ${fuzz_dir}/reply_fuzz.cc)
set(fuzz_reply_libs robocse_client)

function(robocse_fuzz_executable target)
  add_executable(${target} ${ARGN})
  target_include_directories(${target} PRIVATE ${PROJECT_SOURCE_DIR}/src ${fuzz_dir})
  target_link_libraries(${target} PRIVATE robocse_build_flags)
endfunction()

if(ROBOCSE_BUILD_FUZZERS)
  if(NOT CMAKE_CXX_COMPILER_ID STREQUAL "Clang")
    message(FATAL_ERROR "ROBOCSE_BUILD_FUZZERS needs clang (libFuzzer), not ${CMAKE_CXX_COMPILER_ID}: "
                        "tools/setup --fuzz, then configure a fresh build folder with "
                        "CC=clang-14 CXX=clang++-14")
  endif()
  # Coverage instrumentation and the sanitizers for every target of this
  # build folder: the libraries are what the fuzzers explore. Assertions
  # stay on as further checks.
  target_compile_options(robocse_build_flags INTERFACE
    -fsanitize=fuzzer-no-link,address,undefined -fno-sanitize-recover=undefined
    -fno-omit-frame-pointer -g -UNDEBUG)
  target_link_options(robocse_build_flags INTERFACE -fsanitize=address,undefined)
  foreach(name fuzz_request fuzz_snapshot fuzz_reply)
    robocse_fuzz_executable(${name} ${${name}_sources})
    target_link_libraries(${name} PRIVATE ${${name}_libs})
    target_link_options(${name} PRIVATE -fsanitize=fuzzer)
  endforeach()
endif()

if(ROBOCSE_BUILD_TESTS)
  foreach(name fuzz_request fuzz_snapshot fuzz_reply)
    robocse_fuzz_executable(${name}_replay ${${name}_sources} ${fuzz_dir}/replay_main.cc)
    target_link_libraries(${name}_replay PRIVATE ${${name}_libs})
  endforeach()
  add_test(NAME fuzz/request_corpus
    COMMAND fuzz_request_replay ${fuzz_dir}/corpus/request ${fuzz_dir}/regressions/request)
  add_test(NAME fuzz/snapshot_corpus
    COMMAND fuzz_snapshot_replay ${fuzz_dir}/corpus/snapshot ${fuzz_dir}/regressions/snapshot)
  add_test(NAME fuzz/reply_corpus
    COMMAND fuzz_reply_replay ${fuzz_dir}/corpus/reply ${fuzz_dir}/regressions/reply)
  set_tests_properties(fuzz/request_corpus fuzz/snapshot_corpus fuzz/reply_corpus PROPERTIES TIMEOUT 120)

  robocse_fuzz_executable(fuzz_make_corpus ${fuzz_dir}/make_corpus.cc)
  target_link_libraries(fuzz_make_corpus PRIVATE robocse_protocol robocse_snapshot)
endif()
