# pupper_kernels: the firmware tick's float kernels (CMake-based ports).
add_library(usermod_pupper_kernels INTERFACE)
target_sources(usermod_pupper_kernels INTERFACE ${CMAKE_CURRENT_LIST_DIR}/pupper_kernels.c)
target_include_directories(usermod_pupper_kernels INTERFACE ${CMAKE_CURRENT_LIST_DIR})
# bit-for-bit equality with the Python references: no fused multiply-add
target_compile_options(usermod_pupper_kernels INTERFACE -ffp-contract=off)
target_link_libraries(usermod INTERFACE usermod_pupper_kernels)
