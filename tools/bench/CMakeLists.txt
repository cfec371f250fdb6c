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

# bench_freshness and bench_restart run build/bin/robocsed; bench_freshness
# reads its base graph from the shared data folder.
foreach(name freshness restart soak)
  if(TARGET bench_${name} AND TARGET robocsed)
    add_dependencies(bench_${name} robocsed)
  endif()
endforeach()
if(TARGET bench_freshness)
  target_compile_definitions(bench_freshness PRIVATE ROBOCSE_DATA_DIR="${ROBOCSE_DATA_DIR}")
endif()
# bench_query drives robocsed with the load generator's client code.
if(TARGET bench_query AND TARGET robocse_loadgen)
  target_link_libraries(bench_query PRIVATE robocse_loadgen)
  if(TARGET robocsed)
    add_dependencies(bench_query robocsed)
  endif()
endif()
# bench_stream_mrr, bench_disk and bench_stream_curve run build/bin/robocsed on a
# dataset of the shared data folder.
foreach(name stream_mrr disk stream_curve)
  if(TARGET bench_${name} AND TARGET robocsed)
    add_dependencies(bench_${name} robocsed)
  endif()
  if(TARGET bench_${name})
    target_compile_definitions(bench_${name} PRIVATE ROBOCSE_DATA_DIR="${ROBOCSE_DATA_DIR}")
  endif()
endforeach()

# bench_scan_faiss: only where faiss is installed (it is not a dependency).
find_path(FAISS_INCLUDE_DIR faiss/IndexFlat.h)
find_library(FAISS_LIBRARY faiss)
find_package(OpenMP QUIET)
find_package(BLAS QUIET)
find_package(LAPACK QUIET)
if(FAISS_INCLUDE_DIR AND FAISS_LIBRARY AND OpenMP_CXX_FOUND AND BLAS_FOUND AND LAPACK_FOUND)
  add_executable(bench_scan_faiss ${CMAKE_CURRENT_SOURCE_DIR}/faiss/scan_faiss.cc)
  target_include_directories(bench_scan_faiss SYSTEM PRIVATE ${FAISS_INCLUDE_DIR})
  target_link_libraries(bench_scan_faiss PRIVATE robocse_model CLI11::CLI11 ${FAISS_LIBRARY} OpenMP::OpenMP_CXX
    ${LAPACK_LIBRARIES} ${BLAS_LIBRARIES} robocse_build_flags)
endif()
