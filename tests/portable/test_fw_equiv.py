"""The firmware's outputs on scripted scenarios are pinned (CPython and MicroPython alike).

``_fw_equiv.run`` drives the core open loop through random feedback, IMU samples, refused
sends and host frames (saturating TORQUE / JOINT_PD / CARTESIAN commands, config changes,
e-stops, faults, bad frames) and streams every output: CAN frames, host bytes and the exact
float64 bits of the currents, torques and leg scales each tick. The digests below were
first those of the firmware before the tick-speed work (commit 114e252, CPython 3.11 and
MicroPython 1.29 agree), re-pinned for the host session rules (a session ends on DISARM,
the watchdog trip and host silence, and ARM then needs a HELLO: the scenario sends one
before re-arming); a change of any output bit changes them. A deliberate behaviour change
re-pins them (``python tests/fw_equiv_compare.py --base OLD_TREE`` shows what changed).
"""
import _fw_equiv

PINNED = {
    1: "74993630db14f467571ab5665e455c30acdf1f0f0e2947af993877f63cce3133",
    2: "30568425cb5c4c3ed053e931be2e0142aeb193c16108e8d8418cfb4302ad8a8b",
    3: "e99ff283537b3f4e16efce3b998d1db91ff55cfa417b4284ee6123bbdadcb3a5",
}


def test_scripted_scenarios_produce_the_pinned_outputs():
    for seed in (1, 2, 3):
        assert _fw_equiv.digest(seed, 1500) == PINNED[seed], seed


def test_buses_with_recv_many_give_the_same_outputs():
    assert _fw_equiv.digest(2, 1500, recv_many=True) == PINNED[2]


def test_the_scenarios_exercise_saturation_faults_and_every_mode():
    acc = [0, 0]                        # mode bits, status bits seen over the ticks

    def sink(b):
        if b[0] == 3 and len(b) == 9:
            acc[0] |= 1 << (b[5] | (b[6] << 8))
            acc[1] |= b[7] | (b[8] << 8)
    for seed in (1, 2, 3):
        _fw_equiv.run(seed, 1500, sink)
    assert acc[0] == 0x1F, acc[0]        # IDLE DAMPING TORQUE JOINT_PD CARTESIAN_IMPEDANCE
    # ARMED ESTOP WATCHDOG FEEDBACK_LOST POSITION_LIMIT CURRENT_LIMIT THERMAL IMU LEG_SATURATED
    # CAN_TX_ERROR CONFIG_ERROR
    for bit in (1, 2, 4, 8, 16, 32, 64, 256, 512, 1024, 2048):
        assert acc[1] & bit, (bit, acc[1])


def test_a_different_firmware_output_changes_the_digest():
    import hashlib
    ha = hashlib.sha256()
    hb = hashlib.sha256()
    n = [0]

    def both(x):
        ha.update(x)
        n[0] += 1
        hb.update(x if n[0] != 150 else x[:-1] + bytes([x[-1] ^ 1]))   # one bit of one record
    _fw_equiv.run(1, 200, both)
    assert n[0] > 150
    assert ha.digest() != hb.digest()
