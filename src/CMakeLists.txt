# One static library per part of DESIGN.md. Each part lists the parts it may
# use; a part never links a part it "must not know about".
#
#   robocse_part(NAME DEPS ... )  builds src/NAME/*.cc into robocse_NAME.
function(robocse_part name)
  cmake_parse_arguments(ARG "" "" "DEPS" ${ARGN})
  file(GLOB sources CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/${name}/*.cc)
  if(NOT sources)
    return()
  endif()
  add_library(robocse_${name} STATIC ${sources})
  target_include_directories(robocse_${name}
    PUBLIC ${PROJECT_SOURCE_DIR}/include
    PRIVATE ${PROJECT_SOURCE_DIR}/src)
  target_link_libraries(robocse_${name} PUBLIC ${ARG_DEPS} PRIVATE robocse_build_flags)
endfunction()

robocse_part(common   DEPS Threads::Threads)
robocse_part(model    DEPS robocse_common Eigen3::Eigen)
robocse_part(store    DEPS robocse_common RocksDB::rocksdb-shared msgpackc-cxx)
robocse_part(snapshot DEPS robocse_common robocse_model robocse_store msgpackc-cxx spdlog::spdlog)
robocse_part(eval     DEPS robocse_common robocse_model nlohmann_json::nlohmann_json)
robocse_part(train    DEPS robocse_common robocse_model robocse_eval robocse_snapshot robocse_store spdlog::spdlog)
robocse_part(protocol DEPS robocse_common msgpackc-cxx cppzmq)
robocse_part(server   DEPS robocse_common robocse_protocol robocse_snapshot robocse_store cppzmq spdlog::spdlog)
robocse_part(client   DEPS robocse_common robocse_protocol cppzmq)

# The daemon's main stays out of the libraries.
if(EXISTS ${CMAKE_CURRENT_SOURCE_DIR}/daemon/main.cc)
  file(GLOB daemon_sources CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/daemon/*.cc)
  add_executable(robocsed ${daemon_sources})
  target_include_directories(robocsed PRIVATE ${PROJECT_SOURCE_DIR}/src)
  target_link_libraries(robocsed PRIVATE robocse_server robocse_train CLI11::CLI11 nlohmann_json::nlohmann_json
    spdlog::spdlog prometheus-cpp::pull robocse_build_flags)
endif()
