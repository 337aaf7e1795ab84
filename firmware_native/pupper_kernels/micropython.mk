# pupper_kernels: the firmware tick's float kernels (make-based ports: qemu, mimxrt).
# Build with USER_C_MODULES=<repo>/firmware_native.
PUPPER_KERNELS_DIR := $(USERMOD_DIR)
SRC_USERMOD_C += $(PUPPER_KERNELS_DIR)/pupper_kernels.c
# bit-for-bit equality with the Python references: no fused multiply-add
CFLAGS_USERMOD += -ffp-contract=off
