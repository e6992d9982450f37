# C and C++ consumers of nexo, and the CMake package a user's project finds with
# find_package(nexo).
#
#   cmake -S cbindings -B build && cmake --build build      # builds nexo with cargo (profile dist), then the examples
#   cmake --install build --prefix /opt/nexo               # headers, libnexo.a/.so, nexoConfig.cmake
cmake_minimum_required(VERSION 3.16)
project(nexo_cbindings VERSION 0.1.0 LANGUAGES C CXX)

get_filename_component(NEXO_ROOT "${CMAKE_CURRENT_SOURCE_DIR}/.." ABSOLUTE)
set(NEXO_CARGO_PROFILE "dist" CACHE STRING "cargo profile whose library to use: dist (LTO, stripped: what users link), release or debug")
option(NEXO_RUN_CARGO "build the nexo library with cargo as part of this build" ON)
option(NEXO_EMBED_NETWORKS "embed the shipped networks in the library (3.3 MB; OFF: networks come from files or model_data)" ON)
set(NEXO_LIB_DIR "${NEXO_ROOT}/target/${NEXO_CARGO_PROFILE}" CACHE PATH "where libnexo.a / libnexo.so are")

if(NEXO_RUN_CARGO)
  find_program(CARGO cargo REQUIRED)
  if(NEXO_CARGO_PROFILE STREQUAL "debug")
    set(_profile_flag)
  else()
    set(_profile_flag --profile ${NEXO_CARGO_PROFILE})
  endif()
  if(NOT NEXO_EMBED_NETWORKS)
    list(APPEND _profile_flag --no-default-features --features pool-allocator)
  endif()
  string(JOIN " " _profile_text ${_profile_flag})
  add_custom_target(nexo_cargo ALL
    COMMAND ${CARGO} build --lib ${_profile_flag}
    WORKING_DIRECTORY "${NEXO_ROOT}"
    BYPRODUCTS "${NEXO_LIB_DIR}/libnexo.a" "${NEXO_LIB_DIR}/libnexo.so"
    COMMENT "cargo build --lib ${_profile_text}"
    USES_TERMINAL)
endif()

# The Rust static library needs these system libraries.
set(NEXO_SYSTEM_LIBS pthread dl m rt)

add_library(nexo_static STATIC IMPORTED GLOBAL)
set_target_properties(nexo_static PROPERTIES
  IMPORTED_LOCATION "${NEXO_LIB_DIR}/libnexo.a"
  INTERFACE_INCLUDE_DIRECTORIES "${NEXO_ROOT}/include"
  INTERFACE_LINK_LIBRARIES "${NEXO_SYSTEM_LIBS}"
  INTERFACE_LINK_OPTIONS "-Wl,-z,noexecstack")
add_library(nexo_shared SHARED IMPORTED GLOBAL)
set_target_properties(nexo_shared PROPERTIES
  IMPORTED_LOCATION "${NEXO_LIB_DIR}/libnexo.so"
  IMPORTED_NO_SONAME TRUE
  INTERFACE_INCLUDE_DIRECTORIES "${NEXO_ROOT}/include")
add_library(nexo::nexo_static ALIAS nexo_static)
add_library(nexo::nexo ALIAS nexo_shared)

set(NEXO_WARNINGS -Wall -Wextra -Werror -pedantic)

function(nexo_example name source lib)
  add_executable(${name} ${source})
  target_link_libraries(${name} PRIVATE ${lib})
  target_compile_options(${name} PRIVATE ${NEXO_WARNINGS})
  if(NEXO_RUN_CARGO)
    add_dependencies(${name} nexo_cargo)
  endif()
endfunction()

nexo_example(infer_c examples/infer.c nexo::nexo_static)
set_property(TARGET infer_c PROPERTY C_STANDARD 11)
target_link_libraries(infer_c PRIVATE m)
nexo_example(infer_cpp examples/infer.cpp nexo::nexo_static)
set_property(TARGET infer_cpp PROPERTY CXX_STANDARD 17)
nexo_example(infer_c_shared examples/infer.c nexo::nexo)
set_property(TARGET infer_c_shared PROPERTY C_STANDARD 11)
target_link_libraries(infer_c_shared PRIVATE m)
nexo_example(sidecar_client examples/sidecar_client.cpp nexo::nexo_static)
set_property(TARGET sidecar_client PROPERTY CXX_STANDARD 17)
nexo_example(bad_input tests/bad_input.c nexo::nexo_static)
set_property(TARGET bad_input PROPERTY C_STANDARD 11)
target_link_libraries(bad_input PRIVATE m)

# Installation: the package a user's project finds with find_package(nexo).
include(GNUInstallDirs)
include(CMakePackageConfigHelpers)
install(FILES "${NEXO_ROOT}/include/nexo.h" "${NEXO_ROOT}/include/nexo.hpp" DESTINATION ${CMAKE_INSTALL_INCLUDEDIR})
install(FILES "${NEXO_LIB_DIR}/libnexo.a" "${NEXO_LIB_DIR}/libnexo.so" DESTINATION ${CMAKE_INSTALL_LIBDIR})
configure_package_config_file(cmake/nexoConfig.cmake.in "${CMAKE_CURRENT_BINARY_DIR}/nexoConfig.cmake"
  INSTALL_DESTINATION ${CMAKE_INSTALL_LIBDIR}/cmake/nexo
  PATH_VARS CMAKE_INSTALL_INCLUDEDIR CMAKE_INSTALL_LIBDIR)
write_basic_package_version_file("${CMAKE_CURRENT_BINARY_DIR}/nexoConfigVersion.cmake"
  VERSION ${PROJECT_VERSION} COMPATIBILITY SameMinorVersion)
install(FILES "${CMAKE_CURRENT_BINARY_DIR}/nexoConfig.cmake" "${CMAKE_CURRENT_BINARY_DIR}/nexoConfigVersion.cmake"
  DESTINATION ${CMAKE_INSTALL_LIBDIR}/cmake/nexo)
