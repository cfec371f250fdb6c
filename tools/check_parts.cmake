# The part graph of DESIGN.md, checked on every build: a part's sources and
# public headers may include the public headers of the part itself and of
# the parts its CMake target links directly (robocse_part's DEPS in
# src/CMakeLists.txt), and no others; every public header belongs to one
# part. A violation fails the build with the file, the header and the parts
# that may be used.
#
#   cmake -DROOT=<source dir> -DPARTS="name:dep,dep:header,header;..." -P tools/check_parts.cmake
cmake_minimum_required(VERSION 3.20)

set(owner_of_headers "")
foreach(entry IN LISTS PARTS)
  string(REPLACE ":" ";" fields "${entry}")
  list(GET fields 0 part)
  list(GET fields 2 headers)
  string(REPLACE "," ";" headers "${headers}")
  foreach(h IN LISTS headers)
    if(DEFINED owner_${h})
      message(FATAL_ERROR "include/robocse/${h} is listed by two parts: ${owner_${h}} and ${part}")
    endif()
    set(owner_${h} ${part})
  endforeach()
endforeach()

file(GLOB public_headers RELATIVE ${ROOT}/include/robocse ${ROOT}/include/robocse/*.h)
set(errors "")
foreach(h IN LISTS public_headers)
  if(NOT DEFINED owner_${h})
    string(APPEND errors "\n  include/robocse/${h} belongs to no part (list it in HEADERS of its robocse_part in src/CMakeLists.txt)")
  endif()
endforeach()

foreach(entry IN LISTS PARTS)
  string(REPLACE ":" ";" fields "${entry}")
  list(GET fields 0 part)
  list(GET fields 1 deps)
  list(GET fields 2 headers)
  string(REPLACE "," ";" deps "${deps}")
  string(REPLACE "," ";" headers "${headers}")
  set(allowed ${part} ${deps})
  file(GLOB files ${ROOT}/src/${part}/*.cc ${ROOT}/src/${part}/*.h)
  foreach(h IN LISTS headers)
    list(APPEND files ${ROOT}/include/robocse/${h})
  endforeach()
  foreach(f IN LISTS files)
    file(STRINGS ${f} includes REGEX "^#include \"robocse/[^\"]+\"")
    foreach(line IN LISTS includes)
      string(REGEX REPLACE "^#include \"robocse/([^\"]+)\".*" "\\1" inc "${line}")
      if(NOT DEFINED owner_${inc})
        continue()  # reported above, or not a public header
      endif()
      if(NOT owner_${inc} IN_LIST allowed)
        file(RELATIVE_PATH rel ${ROOT} ${f})
        list(JOIN allowed ", " may)
        string(APPEND errors "\n  ${rel} includes robocse/${inc} of part '${owner_${inc}}'; part '${part}' may use: ${may}")
      endif()
    endforeach()
  endforeach()
endforeach()

if(errors)
  message(FATAL_ERROR "The part graph (DESIGN.md, src/CMakeLists.txt) is broken:${errors}")
endif()
