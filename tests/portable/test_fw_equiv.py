"""The firmware's outputs on scripted scenarios are pinned (CPython and MicroPython alike).

``_fw_equiv.run`` drives the core open loop through random feedback, IMU samples, refused
sends and host frames (saturating TORQUE / JOINT_PD / CARTESIAN commands, config changes,
e-stops, faults, bad frames) and streams every output: CAN frames, host bytes and the exact
float64 bits of the currents, torques and leg scales each tick. The digests below were
pinned with protocol 1.1 and the host session rules: TELEMETRY's feedback counters; turn
counts lost across silent motors refuse ARM until the script's SET_CONFIG re-homes them; a
session ends on DISARM, the watchdog trip and host silence, and ARM then needs a HELLO (the
scenario sends one before re-arming); q net of the gearbox wind-up, the stuck-encoder band
without drift. CPython 3.11 and MicroPython 1.29 agree; a change of
any output bit changes them. A deliberate behaviour change
re-pins them (``python tests/fw_equiv_compare.py --base OLD_TREE`` shows what changed).
"""
import _fw_equiv

PINNED = {
    1: "65c0455f5fd3cf712ba68a28d7139408d7ed1c9a2c7d5f7126486c80b52cb24a",
    2: "8d2bdae9a3f74e54d9da7609be01024b8013e93dafabd555e450f13ae2dfea3d",
    3: "a0cca44932b0a829617ebb5a08d2efa794b564e7f45e295186188c9e7db0b737",
}


def test_scripted_scenarios_produce_the_pinned_outputs():
    for seed in (1, 2, 3):
        assert _fw_equiv.digest(seed, 1500) == PINNED[seed], seed


def test_buses_with_recv_into_give_the_same_outputs():
    assert _fw_equiv.digest(2, 1500, recv_into=True) == PINNED[2]


def test_the_scenarios_exercise_saturation_faults_and_every_mode():
    acc = [0, 0]                        # mode bits, status bits seen over the ticks

    def sink(b):
        if b[0] == 3 and len(b) == 9:
            acc[0] |= 1 << (b[5] | (b[6] << 8))
            acc[1] |= b[7] | (b[8] << 8)
    for seed in (1, 2, 3, 4, 5):
        _fw_equiv.run(seed, 1500, sink)
    assert acc[0] == 0x1F, acc[0]        # IDLE DAMPING TORQUE JOINT_PD CARTESIAN_IMPEDANCE
    # ARMED ESTOP WATCHDOG FEEDBACK_LOST POSITION_LIMIT CURRENT_LIMIT THERMAL IMU LEG_SATURATED
    # CAN_TX_ERROR CONFIG_ERROR TURN_COUNT_LOST
    for bit in (1, 2, 4, 8, 16, 32, 64, 256, 512, 1024, 2048, 4096):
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
