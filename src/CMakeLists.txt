# One static library per part of DESIGN.md. Each part lists its public
# headers and the parts it may use; a part never links a part it "must not
# know about". tools/check_parts.cmake checks on every build that each
# part's files include only the headers of itself and of the parts it links
# directly.
#
#   robocse_part(NAME HEADERS h.h ... DEPS ...)  builds src/NAME/*.cc into robocse_NAME.
set_property(GLOBAL PROPERTY robocse_parts "")
function(robocse_part name)
  cmake_parse_arguments(ARG "" "" "HEADERS;DEPS" ${ARGN})
  set(part_deps "")
  foreach(dep IN LISTS ARG_DEPS)
    if(dep MATCHES "^robocse_(.+)$")
      list(APPEND part_deps ${CMAKE_MATCH_1})
    endif()
  endforeach()
  list(JOIN part_deps "," part_deps)
  list(JOIN ARG_HEADERS "," part_headers)
  set_property(GLOBAL APPEND PROPERTY robocse_parts "${name}:${part_deps}:${part_headers}")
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

robocse_part(common   HEADERS status.h triples.h thread_priority.h
                      DEPS Threads::Threads)
robocse_part(model    HEADERS model.h scan.h
                      DEPS robocse_common Eigen3::Eigen)
robocse_part(store    HEADERS store.h
                      DEPS robocse_common RocksDB::rocksdb-shared msgpackc-cxx)
robocse_part(snapshot HEADERS snapshot.h publisher.h
                      DEPS robocse_common robocse_model robocse_store msgpackc-cxx spdlog::spdlog)
robocse_part(eval     HEADERS eval.h experiments.h
                      DEPS robocse_common robocse_model nlohmann_json::nlohmann_json)
robocse_part(train    HEADERS train.h online.h trainer_link.h
                      DEPS robocse_common robocse_model robocse_eval robocse_snapshot robocse_store spdlog::spdlog)
robocse_part(protocol HEADERS protocol.h curve_keys.h
                      DEPS robocse_common msgpackc-cxx cppzmq)
robocse_part(server   HEADERS server.h
                      DEPS robocse_common robocse_protocol robocse_snapshot robocse_store cppzmq spdlog::spdlog)
robocse_part(client   HEADERS client.h
                      DEPS robocse_common robocse_protocol cppzmq)
robocse_part(fleet    HEADERS fleet.h
                      DEPS robocse_common robocse_protocol robocse_snapshot robocse_store robocse_client
                           PkgConfig::NATS nlohmann_json::nlohmann_json spdlog::spdlog)

# The check runs before any part compiles.
get_property(parts GLOBAL PROPERTY robocse_parts)
add_custom_target(robocse_part_graph ALL
  COMMAND ${CMAKE_COMMAND} -DROOT=${PROJECT_SOURCE_DIR} "-DPARTS=${parts}" -P ${PROJECT_SOURCE_DIR}/tools/check_parts.cmake
  COMMENT "Checking the part graph"
  VERBATIM)
foreach(entry IN LISTS parts)
  string(REGEX MATCH "^[^:]+" part "${entry}")
  if(TARGET robocse_${part})
    add_dependencies(robocse_${part} robocse_part_graph)
  endif()
endforeach()

# The daemon's main stays out of the libraries.
if(EXISTS ${CMAKE_CURRENT_SOURCE_DIR}/daemon/main.cc)
  file(GLOB daemon_sources CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/daemon/*.cc)
  add_executable(robocsed ${daemon_sources})
  target_include_directories(robocsed PRIVATE ${PROJECT_SOURCE_DIR}/src)
  target_link_libraries(robocsed PRIVATE robocse_server robocse_train robocse_fleet CLI11::CLI11 nlohmann_json::nlohmann_json
    spdlog::spdlog prometheus-cpp::pull robocse_build_flags)
endif()
