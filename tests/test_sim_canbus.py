"""CAN timing model: frame lengths from the actual bits, arbitration, lateness, load, drops,
and the two firmware transports (direct deques, python-can virtual)."""
import os
import struct

import pytest
from hypothesis import given, strategies as st

from sim_hil import canbus, kernels
from sim_hil.errors import SimError

from _can_reference import bitstring, count_stuff, crc_by_division, reference_length

def test_crc_register_matches_polynomial_division():
    for can_id, data in [(0x200, bytes(8)), (0x201, b"\xff" * 8), (0x7FF, b""), (0x123, b"\x01")]:
        bits = bitstring(can_id, data)
        assert kernels._crc15_step(0, int(bits, 2), len(bits)) == crc_by_division(bits)


def test_hand_computed_all_zero_and_all_ones_frames():
    # ID 0x200, DLC 8, data all 0x00. Header: SOF 0 | 01000000000 | 000 | 1000.
    # Runs before the data: "00" "1" then 9+3 = 12 zeros -> stuff after 5 and after 5 more
    # (2 stuff bits, 2 zeros left), DLC "1" breaks the run, then 3 + 64 = 67 zeros ->
    # 13 stuff bits (67 = 13*5 + 2). 15 stuff bits before the CRC.
    bits = bitstring(0x200, bytes(8))
    assert count_stuff(bits) == 15
    crc = crc_by_division(bits)
    tail = count_stuff(bits + format(crc, "015b")) - 15
    assert canbus.frame_bits(0x200, bytes(8)) == 19 + 64 + 15 + 15 + tail + 13
    # All 0xFF: the header gives the same 2 stuff bits, then "1" "000" and 64 ones ->
    # 12 stuff bits (64 = 12*5 + 4): 14 before the CRC.
    bits = bitstring(0x200, b"\xff" * 8)
    assert count_stuff(bits) == 14
    crc = crc_by_division(bits)
    tail = count_stuff(bits + format(crc, "015b")) - 14
    assert canbus.frame_bits(0x200, b"\xff" * 8) == 19 + 64 + 15 + 14 + tail + 13
    # The literal values (computed once from the lines above, fixed here as golden numbers).
    assert canbus.frame_bits(0x200, bytes(8)) == 126
    assert canbus.frame_bits(0x200, b"\xff" * 8) == 125
    assert canbus.frame_bits(0x1FF, bytes(8)) == reference_length(0x1FF, bytes(8))


@given(st.integers(0, 0x7FF), st.binary(min_size=0, max_size=8))
def test_frame_length_matches_reference(can_id, data):
    n = canbus.frame_bits(can_id, data)
    assert n == reference_length(can_id, data)
    unstuffed = 19 + 8 * len(data) + 15 + 13
    assert unstuffed <= n <= unstuffed + (19 + 8 * len(data) + 15 - 1) // 4


def test_eight_byte_frames_span_111_to_135_bits():
    lengths = {canbus.frame_bits(0x201 + (i % 6), os.urandom(8)) for i in range(3000)}
    assert min(lengths) >= 111 and max(lengths) <= 135
    assert 19 + 64 + 15 + 13 == 111
    assert 111 + (98 - 1) // 4 == 135


def test_bad_frames_are_refused():
    with pytest.raises(ValueError, match="can_id"):
        canbus.frame_bits(0x800, b"")
    with pytest.raises(ValueError, match="at most 8 bytes"):
        canbus.frame_bits(0x200, bytes(9))
    port = canbus.DirectPort()
    with pytest.raises(SimError, match="at most 8 bytes"):
        port.send(0x200, bytes(9))
    with pytest.raises(SimError, match="can_id"):
        port.send(-1, bytes(8))


def test_arbitration_lowest_id_first_and_durations():
    bus = canbus.CanBusTiming()
    frames = [(0x206, b"\x01" * 8), (0x1FF, bytes(8)), (0x203, b"\x55" * 8), (0x200, bytes(8)),
              (0x201, b"\xaa" * 8)]
    for i, (cid, data) in enumerate(frames):
        bus.queue(0.0, cid, data, "x", mailbox=None)
    done = bus.run_until(1000.0)
    assert [d[1] for d in done] == [0x1FF, 0x200, 0x201, 0x203, 0x206]
    t = 0.0
    for done_us, cid, data, _ in done:
        t += canbus.frame_bits(cid, data)           # 1 bit = 1 us at 1 Mbit/s
        assert done_us == pytest.approx(t)


def test_frame_ready_later_waits_for_the_bus_and_then_arbitrates():
    bus = canbus.CanBusTiming()
    bus.queue(0.0, 0x205, bytes(8), "a")
    bus.queue(10.0, 0x201, bytes(8), "b")           # arrives while 0x205 is on the wire
    bus.queue(10.0, 0x204, bytes(8), "c")
    done = bus.run_until(1000.0)
    assert [d[1] for d in done] == [0x205, 0x201, 0x204]
    # An idle bus starts a frame at its ready time.
    bus.queue(1500.0, 0x202, bytes(8), "d")
    done = bus.run_until(2000.0)
    assert done[0][0] == pytest.approx(1500.0 + canbus.frame_bits(0x202, bytes(8)))


def test_frames_that_do_not_fit_arrive_in_the_next_millisecond_and_count_late():
    bus = canbus.CanBusTiming()
    ids = list(range(0x201, 0x20A))                 # 9 frames, > 1000 bits
    for cid in ids:
        bus.queue(0.0, cid, bytes(8), "fb")
    first = bus.run_until(1000.0)
    second = bus.run_until(2000.0)
    assert [d[1] for d in first + second] == ids
    assert all(d[0] <= 1000.0 for d in first) and all(d[0] > 1000.0 for d in second)
    assert len(second) >= 1
    assert bus.stats()["late_frames"] == len(second)
    assert bus.stats()["peak_window_load"] == pytest.approx(1.0)


def test_mailbox_keeps_only_the_newest_frame():
    bus = canbus.CanBusTiming()
    for cid in range(0x201, 0x20A):
        bus.queue(0.0, cid, bytes(8), "fb", mailbox=cid)
    first = bus.run_until(1000.0)
    assert 0x209 not in [d[1] for d in first]        # 9 zero frames need > 1000 bits
    assert bus.pending_count() >= 1
    bus.queue(1000.0, 0x209, b"\x11" * 8, "fb", mailbox=0x209)
    out = bus.run_until(2000.0)
    got = [d for d in out if d[1] == 0x209]
    assert [d[2] for d in got] == [b"\x11" * 8]
    assert bus.stats()["overwritten_frames"] == 1


def _pupper_bus_ms(bus, t0, k):
    """One millisecond of one Pupper bus: 2 command frames + 6 C610 feedback frames."""
    cmd = struct.pack(">hhhh", 800 + k % 50, -1200, 300, 40)
    bus.queue(t0, 0x200, cmd, "cmd")
    bus.queue(t0, 0x1FF, struct.pack(">hhhh", -500, 900, 0, 0), "cmd")
    for esc in range(1, 7):
        data = struct.pack(">HhhH", (k * 37 + esc * 1000) % 8192, 150 - esc * 40,
                           700 - esc * 250, 0)
        bus.queue(t0, 0x200 + esc, data, "fb", mailbox=esc)
    return bus.run_until(t0 + 1000.0)


def test_six_motors_per_bus_at_1khz_load_above_90_percent():
    bus = canbus.CanBusTiming()
    for k in range(1000):
        _pupper_bus_ms(bus, k * 1000.0, k)
    s = bus.stats()
    print("CAN load, 6 C610s + 2 command frames per bus at 1 kHz: %.1f %% (peak ms %.1f %%)"
          % (100 * s["load"], 100 * s["peak_window_load"]))
    assert s["frames"] == 8000
    assert 0.90 < s["load"] <= 1.0
    assert s["bits"] == pytest.approx(s["load"] * 1e6)


def test_random_drop_rate_is_seeded_and_close_to_target():
    def run(seed):
        bus = canbus.CanBusTiming(seed=seed)
        bus.set_drop_rate(0.1)
        got = []
        for k in range(500):
            got += [(d[1], round(d[0])) for d in _pupper_bus_ms(bus, k * 1000.0, k)]
        return got, bus.stats()
    a, sa = run(3)
    b, _ = run(3)
    c, _ = run(4)
    assert a == b and a != c
    assert 300 <= sa["dropped_frames"] <= 500         # 10 % of 4000, generous bounds
    assert len(a) + sa["dropped_frames"] == sa["frames"]
    with pytest.raises(SimError, match="drop rate"):
        canbus.CanBusTiming().set_drop_rate(1.5)


def test_direct_port_queue_limits():
    t = canbus.DirectTransport(n_buses=1, tx_capacity=3, rx_capacity=2)
    port = t.firmware_buses[0]
    assert [port.send(0x200, bytes(8)) for _ in range(4)] == [True, True, True, False]
    assert port.tx_rejected == 1
    assert len(t.take_sent(0)) == 3 and t.take_sent(0) == ()
    for k in range(3):
        t.deliver(0, 0x201, bytes([k]) * 8)
    assert port.rx_overflow == 1
    assert port.recv() == (0x201, b"\x01" * 8)
    assert port.recv() == (0x201, b"\x02" * 8)
    assert port.recv() is None


@pytest.mark.parametrize("kind", ["direct", "virtual"])
def test_transport_round_trip(kind):
    t = canbus.make_transport(kind, 2)
    try:
        fw0, fw1 = t.firmware_buses
        assert fw0.send(0x200, b"\x01\x02\x03\x04\x05\x06\x07\x08")
        assert fw1.send(0x1FF, bytes(8))
        assert t.take_sent(0) == [(0x200, b"\x01\x02\x03\x04\x05\x06\x07\x08")]
        assert t.take_sent(1) == [(0x1FF, bytes(8))]
        assert t.take_sent(0) == ()
        t.deliver(1, 0x203, b"\xaa" * 8)
        assert fw0.recv() is None                   # buses are separate
        assert fw1.recv() == (0x203, b"\xaa" * 8)
        assert fw1.recv() is None
    finally:
        t.close()


def test_unknown_transport_name_is_refused():
    with pytest.raises(SimError, match="can"):
        canbus.make_transport("socketcan")


@pytest.mark.parametrize("kind", ["direct", "virtual"])
def test_recv_into_returns_what_recv_would_in_order_and_at_most_limit(kind):
    t = canbus.make_transport(kind, 1)
    try:
        port = t.firmware_buses[0]
        got = [None] * 8
        assert port.recv_into(got, 8) == 0 and got == [None] * 8
        frames = [(0x201 + k, bytes([k, 255 - k]) * 4) for k in range(6)]
        for f in frames:
            t.deliver(0, *f)
        assert port.recv_into(got, 4) == 4 and got[:4] == frames[:4]
        assert port.recv_into(got, 4) == 2 and got[:2] == frames[4:]
        assert port.recv_into(got, 4) == 0 and port.recv() is None
        t.deliver_many(0, frames[:3])
        assert port.recv_into(got, 0) == 0
        assert port.recv_into(got, 3) == 3 and got[:3] == frames[:3]
    finally:
        t.close()


@pytest.mark.parametrize("kind", ["direct", "virtual"])
def test_firmware_takes_the_batch_read_with_the_same_result(kind):
    """Same emulator run, ports with and without recv_into: identical telemetry."""
    from sim_hil.runner import Emulator
    from sim_hil.scripts import StandController
    from sim_hil.sdk_port import lockstep_client
    out = []
    for batch in (True, False):
        emu = Emulator(scene="flat", seed=4, can=kind, firmware="cpython", link="queue",
                       initial="lying")
        try:
            core = emu.firmware
            assert core._recv_into[0] is not None      # the port offers it
            if not batch:
                core._recv_into = [None] * len(core._recv_into)
        except BaseException:
            emu.close()
            raise
        got = []
        with lockstep_client(emu) as robot:
            robot.on_telemetry(lambda t: got.append(
                (t.seq, t.tick, int(t.mode), t.status, t.last_cmd_seq, t.q.tolist(),
                 t.dq.tolist(), t.current.tolist(), t.tau.tolist(), repr(t.feedback))))
            StandController(stand_s=0.2).run(robot, 0.4 - emu.sim_time_s)
        out.append(got)
    assert len(out[0]) > 300 and out[0] == out[1]
