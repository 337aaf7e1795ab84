"""The numeric kernels of the tick: the C module ``pupper_kernels`` where the image has
it, else their Python references (portable).

A MicroPython image built with ``USER_C_MODULES=firmware_native`` (the qemu Cortex-M7 and
Teensy images) has ``pupper_kernels``: the same functions in C, with the same arithmetic
in the same order, so the results are equal bit for bit (``tests/portable/
test_fw_kernels.py`` pins every kernel to its reference on random inputs wherever the
module is importable). Under CPython, the unix port and a stock MicroPython the Python
references run, unchanged. With the C module a tick makes no float object: the kernels
read lists, tuples or arrays and write the core's preallocated ``array('d')`` state in
place, and return integer bit masks for the Python policy around them.

- ``damping``, ``torque``, ``joint_pd``, ``cartesian_prepare``, ``cartesian_impedance``,
  ``limit_positions``: ``firmware_py.control``;
- ``all_currents``: ``firmware_py.actuator``;
- ``decode_feedback`` (C610 feedback frames: turn count, stuck encoder, accounting),
  ``joint_state`` (counts to q, dq, current), ``command_frames_into``: ``firmware_py.c610``;
- ``attitude_update``: ``firmware_py.estimator``;
- ``outside_band``, ``thermal_update``: ``firmware_py.safety`` (over-current and I^2t
  monitors; the policy stays in Python);
- ``pack_fields_into``, ``frame_into``: ``firmware_py.packing`` (host frames);
- ``unstuff_frame_into``: ``protocol.framing`` (a whole host frame unstuffed and
  CRC-checked); ``unpack_f32le_into``, ``first_outside``: ``firmware_py.command_decoding``
  (a motion command's float32 fields into arrays, its accept bounds in one pass);
- ``stdin_read_into``: ``firmware_py.stdin_read`` (the bytes stdin has now, without
  waiting: the MicroPython board's USB CDC host stream).
"""
from firmware_py import (actuator, c610, command_decoding, control, estimator, packing, safety,
                         stdin_read)
from protocol import framing

try:
    import pupper_kernels as native
except ImportError:
    native = None

NATIVE = native is not None


def _pick(name, reference):
    return getattr(native, name, reference) if NATIVE else reference


damping = _pick("damping", control.damping)
torque = _pick("torque", control.torque)
joint_pd = _pick("joint_pd", control.joint_pd)
cartesian_prepare = _pick("cartesian_prepare", control.cartesian_prepare)
cartesian_impedance = _pick("cartesian_impedance", control.cartesian_impedance)
limit_positions = _pick("limit_positions", control.limit_positions)
all_currents = _pick("all_currents", actuator.all_currents)
command_frames_into = _pick("command_frames_into", c610.command_frames_into)
joint_state = _pick("joint_state", c610.joint_state)
decode_feedback = _pick("decode_feedback", c610.decode_feedback)
attitude_update = _pick("attitude_update", estimator.attitude_update)
outside_band = _pick("outside_band", safety.outside_band)
thermal_update = _pick("thermal_update", safety.thermal_update)
pack_fields_into = _pick("pack_fields_into", packing.pack_fields_into)
frame_into = _pick("frame_into", packing.frame_into)
unstuff_frame_into = _pick("unstuff_frame_into", framing.unstuff_frame_into)
unpack_f32le_into = _pick("unpack_f32le_into", command_decoding.unpack_f32le_into)
first_outside = _pick("first_outside", command_decoding.first_outside)
stdin_read_into = _pick("stdin_read_into", stdin_read.stdin_read_into)
del _pick
