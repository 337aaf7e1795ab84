"""The shipped C610 DBC (host_sdk/data/c610.dbc) against the hand-written C610 golden
vectors, the firmware's own frame code, and frames from the emulator, decoded by cantools."""
import functools
import math

import pytest
from hypothesis import given, strategies as st

cantools = pytest.importorskip("cantools")

from firmware_py import c610, robot  # noqa: E402
from host_sdk import candb  # noqa: E402
from sim_hil.runner import Emulator  # noqa: E402
from sim_hil.scripts import StandController  # noqa: E402
from sim_hil.sdk_port import lockstep_client  # noqa: E402


@functools.lru_cache(maxsize=None)
def _db():
    return candb.load()


@pytest.fixture
def db():
    return _db()


def test_messages_ids_and_signals(db):
    ids = sorted(m.frame_id for m in db.messages)
    assert ids == [0x1FF, 0x200] + list(range(0x201, 0x209))
    for m in db.messages:
        assert m.length == 8 and not m.is_extended_frame
    fb = db.get_message_by_frame_id(0x205)
    units = {s.name: (s.unit, s.is_signed, s.length, s.byte_order) for s in fb.signals}
    assert units == {"rotor_angle": ("count", False, 16, "big_endian"),
                     "rotor_speed": ("rpm", True, 16, "big_endian"),
                     "current": ("mA", True, 16, "big_endian")}
    cmd = db.get_message_by_frame_id(0x1FF)
    assert [s.name for s in cmd.signals] == ["setpoint_esc%d" % e for e in (5, 6, 7, 8)]
    assert all(s.unit == "mA" and s.is_signed and s.minimum == -10000 for s in cmd.signals)


def test_golden_vectors(db):
    # the bytes of tests/portable/test_fw_c610.py, written by hand from the C610 format
    data = bytes([0x1F, 0xFF, 0xFF, 0x9C, 0x01, 0xF4, 0x00, 0x00])
    assert db.decode_message(0x203, data) == {"rotor_angle": 8191, "rotor_speed": -100,
                                              "current": 500}
    assert db.encode_message(0x200, {"setpoint_esc1": 1000, "setpoint_esc2": -1000,
                                     "setpoint_esc3": 10000, "setpoint_esc4": -1}) == bytes(
        [0x03, 0xE8, 0xFC, 0x18, 0x27, 0x10, 0xFF, 0xFF])
    assert db.decode_message(0x1FF, bytes([0x27, 0x10, 0x00, 0x01, 0, 0, 0, 0])) == {
        "setpoint_esc5": 10000, "setpoint_esc6": 1, "setpoint_esc7": 0, "setpoint_esc8": 0}


@given(st.integers(0, 8191), st.integers(-32768, 32767), st.integers(-10000, 10000),
       st.integers(1, 8))
def test_feedback_agrees_with_the_firmware_codec(angle, rpm, ma, esc):
    db = _db()
    data = c610.pack_feedback(angle, rpm, ma)
    assert db.decode_message(0x200 + esc, data) == {"rotor_angle": angle, "rotor_speed": rpm,
                                                    "current": ma}
    assert c610.unpack_feedback(data) == (angle, rpm, ma)


def test_emulator_frames_decode_to_what_the_firmware_reads_and_sends(db):
    """Lockstep stand-up: every feedback frame the firmware receives decodes (cantools) to
    the values the firmware's decoder reads, and every command frame it sends decodes to
    its joint currents as set-points (sign * i * 1000 mA, rounded, clamped)."""
    emu = Emulator(firmware="cpython", link="queue", initial="lying", seed=1)
    with lockstep_client(emu) as client:
        ports = list(emu.plant.firmware_buses)
        sent = []
        for b, port in enumerate(ports):
            orig = port.send

            def send(can_id, data, _orig=orig, _b=b):
                sent.append((_b, can_id, bytes(data), list(emu.firmware.current_cmd)))
                return _orig(can_id, data)
            port.send = send
        fb = [0]

        def check_feedback(robot, script):
            # the frames the firmware reads at the next tick
            for port in ports:
                for can_id, data in list(port.rx):
                    got = db.decode_message(can_id, bytes(data))
                    assert (got["rotor_angle"], got["rotor_speed"], got["current"]) == \
                        c610.unpack_feedback(bytes(data))
                    assert 0 <= got["rotor_angle"] <= 8191
                    fb[0] += 1
        StandController(stand_s=0.8).run(client, 1.0 - emu.sim_time_s, check_feedback)
    assert fb[0] > 10000                   # 12 motors x 1 kHz
    moving = 0
    for b, can_id, data, cur in sent:
        got = db.decode_message(can_id, data)
        first = 0 if can_id == 0x200 else 4
        for k in range(4 if can_id == 0x200 else 2):
            j = 6 * b + first + k
            v = robot.DIRECTION_SIGNS[j] * cur[j] * 1000.0
            want = int(math.floor(v + 0.5)) if v >= 0 else -int(math.floor(-v + 0.5))
            want = max(-10000, min(10000, want))
            assert got["setpoint_esc%d" % (first + k + 1)] == want, (b, can_id, k)
            moving += want != 0
    assert moving > 1000                   # the stand-up commanded real currents
