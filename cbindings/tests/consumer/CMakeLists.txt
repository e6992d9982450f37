# A user's project: finds an installed nexo and links it with one line.
cmake_minimum_required(VERSION 3.16)
project(nexo_consumer C)
find_package(nexo 0.1 REQUIRED)
add_executable(consumer main.c)
target_link_libraries(consumer PRIVATE nexo::nexo_static)
target_compile_options(consumer PRIVATE -Wall -Wextra -Werror -pedantic)
