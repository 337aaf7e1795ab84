# USER_C_MODULES=<repo>/firmware_native/micropython.cmake for CMake-based ports.
include(${CMAKE_CURRENT_LIST_DIR}/pupper_kernels/micropython.cmake)
