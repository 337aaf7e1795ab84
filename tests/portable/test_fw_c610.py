"""C610 driver: golden vectors (written by hand from the C610 wire format), unwrapping."""
import math

from _fw_fakes import assert_close
from firmware_py import c610, robot
from firmware_py.interfaces import FakeBus, FakePlant


def test_command_ids():
    for esc in (1, 2, 3, 4):
        assert c610.command_id(esc) == 0x200
    for esc in (5, 6, 7, 8):
        assert c610.command_id(esc) == 0x1FF
    for bad in (0, 9):
        try:
            c610.command_id(bad)
        except ValueError as e:
            assert str(bad) in str(e)
        else:
            raise AssertionError("no error for esc id %d" % bad)


def test_pack_command_golden():
    # 1000 = 0x03E8, -1000 = 0xFC18, 10000 = 0x2710, -1 = 0xFFFF (big-endian int16)
    assert c610.pack_command(1000, -1000, 10000, -1) == bytes(
        [0x03, 0xE8, 0xFC, 0x18, 0x27, 0x10, 0xFF, 0xFF])
    # clamped to +/-10000 (-10000 = 0xD8F0); 256 = 0x0100
    assert c610.pack_command(12000, -20000, 0, 256) == bytes(
        [0x27, 0x10, 0xD8, 0xF0, 0x00, 0x00, 0x01, 0x00])


def test_command_frames_golden_both_kinds():
    m = c610.MotorArray()
    # joint-side currents (A); bus 0 joints 0..5 have signs -1,-1,+1,-1,+1,-1
    cur = [1.0, 2.0, -0.5, 0.25, 12.0, -0.001] + [0.0, -3.0, 0.004, 0.0, -0.0126, 7.0]
    lo, hi = m.command_frames(0, cur)
    # set-points sign*i*1000: -1000, -2000, -500, -250 | 12000 -> 10000, +1, 0, 0
    assert lo == bytes([0xFC, 0x18, 0xF8, 0x30, 0xFE, 0x0C, 0xFF, 0x06]), lo
    assert hi == bytes([0x27, 0x10, 0x00, 0x01, 0x00, 0x00, 0x00, 0x00]), hi
    lo, hi = m.command_frames(1, cur)
    # bus 1 joints 6..11, same signs: 0, +3000 (0x0BB8), +4, 0 | -12.6 -> -13 (0xFFF3), -7000
    assert lo == bytes([0x00, 0x00, 0x0B, 0xB8, 0x00, 0x04, 0x00, 0x00]), lo
    assert hi == bytes([0xFF, 0xF3, 0xE4, 0xA8, 0x00, 0x00, 0x00, 0x00]), hi


def test_feedback_golden():
    # ESC id 3 on bus 1 = joint 8 (BR knee, direction +1):
    # angle 0x1FFF = 8191, rpm 0xFF9C = -100, current 0x01F4 = 500 mA; q without the wind-up
    # of a 2000 Nm/rad gearbox, 36 * 0.0069 Nm/A * 0.5 A / 2000 Nm/rad = 6.21e-5 rad
    data = bytes([0x1F, 0xFF, 0xFF, 0x9C, 0x01, 0xF4, 0x00, 0x00])
    windup = 36 * 0.0069 * 0.5 / 2000
    assert c610.unpack_feedback(data) == (8191, -100, 500)
    m = c610.MotorArray()
    assert m.feed(1, 0x203, data) == 8
    assert m.total[8] == 8191
    assert_close(m.q[8], 8191 * 2 * math.pi / (8192 * 36) - windup, 1e-12, "q")
    assert_close(m.dq[8], -100 * 2 * math.pi / 60 / 36, 1e-12, "dq")
    assert_close(m.current[8], 0.5, 1e-12, "current")
    # the same frame for ESC 3 on bus 0 = joint 2 (FR knee, +1); ESC 1 bus 0 = joint 0 (-1)
    assert m.feed(0, 0x203, data) == 2
    assert m.feed(0, 0x201, data) == 0
    assert_close(m.q[0], -8191 * 2 * math.pi / (8192 * 36) + windup, 1e-12, "q0")
    assert_close(m.dq[0], 100 * 2 * math.pi / 60 / 36, 1e-12, "dq0")
    assert_close(m.current[0], -0.5, 1e-12, "current0")
    assert m.fresh == (1 << 8) | (1 << 2) | 1
    assert m.take_fresh() == (1 << 8) | (1 << 2) | 1 and m.fresh == 0


def test_feedback_zero_offset_and_unknown_ids():
    zero = [0.0] * 12
    m = c610.MotorArray(zero)
    zero[4] = 0.25
    data = c610.pack_feedback(4096, 0, 0)       # half a rotor turn
    assert m.feed(0, 0x205, data) == 4          # joint 4: FL hip, direction +1
    assert_close(m.q[4], math.pi / 36 - 0.25, 1e-12, "q with zero offset")
    zero[4] = 0.0
    m.requalify()
    assert_close(m.q[4], math.pi / 36, 1e-12, "requalified")
    assert m.feed(0, 0x207, data) == -1          # ESC id 7 is not a Pupper motor
    assert m.feed(0, 0x200, data) == -1          # a command id
    assert m.feed(2, 0x201, data) == -1          # no third bus
    assert m.feed(0, 0x201, b"\x00\x01") == -1   # too short
    assert m.unknown_frames == 4


def _fb(m, count, rpm=0, ma=0, can_id=0x201, bus=0):
    """Feed one frame of ESC ``can_id`` (default joint 0) at ``m.now_us``; its total."""
    j = m.feed(bus, can_id, c610.pack_feedback(count, rpm, ma))
    return m.total[j]


def test_unwrap_many_turns_forward_and_back():
    # no time passes between frames (now_us constant) and rpm 0: the prediction is 0, so
    # each step goes the short way round
    m = c610.MotorArray()
    assert _fb(m, 8000) == 8000
    for k in range(1, 120):                     # +1000 counts per sample: ~14.6 rotor turns
        assert _fb(m, (8000 + 1000 * k) % 8192) == 8000 + 1000 * k
    total = 8000 + 1000 * 119
    for k in range(1, 300):                     # back down 2500 counts per sample (~91 turns)
        assert _fb(m, (total - 2500 * k) % 8192) == total - 2500 * k
    # steps just under half a turn go the short way round, whichever way they wrap
    m = c610.MotorArray()
    _fb(m, 100)
    assert _fb(m, 100 + 4095) == 100 + 4095
    assert _fb(m, 100) == 100
    assert _fb(m, (100 - 4095) % 8192) == 100 - 4095
    assert m.turn_lost == 0 and m.turn_ambiguous == 0


def test_motor_array_unwraps_like_drain():
    m = c610.MotorArray()
    bus = FakeBus()
    counts = []
    c = 5000
    for k in range(200):                        # joint 3 turning backwards ~1.5 turns/sample
        c = (c - 3000) % 8192
        counts.append(c)
        bus.inject(0x204, c610.pack_feedback(c, 0, 0))
    n = m.drain(0, bus, 1000)
    assert n == 200 and bus.recv() is None
    assert m.total[3] == counts[0] - 3000 * 199
    assert m.frames == 200


def test_drain_limit():
    m = c610.MotorArray()
    bus = FakeBus()
    for k in range(10):
        bus.inject(0x201, c610.pack_feedback(k, 0, 0))
    assert m.drain(0, bus, 4) == 4
    assert bus.pending() == 6


def test_plant_round_trip_many_turns():
    # the fake plant's encoder model is the emulator's (floor of counts, mount offsets);
    # the firmware must track it through many rotor turns in both directions.
    buses = [FakeBus(), FakeBus()]
    plant = FakePlant(buses)
    m = c610.MotorArray(list(plant.mount))
    res = 2 * math.pi / (8192 * 36)
    for step in range(400):
        for j in range(12):
            # up to 0.06 rad a sample = 0.34 rotor turn (60 rad/s output at 1 kHz)
            plant.q[j] += (0.02 if j % 2 == 0 else -0.018) * (1 + j % 3)
        for j in range(12):
            buses[robot.joint_bus(j)].inject(0x200 + robot.joint_esc_id(j), plant.feedback(j))
        for b in range(2):
            m.drain(b, buses[b], 64)
        for j in range(12):
            assert abs(m.q[j] - plant.q[j]) <= res * 1.01, (step, j, m.q[j], plant.q[j])
    for j in range(12):
        assert abs(plant.q[j]) > 7.0          # many output radians = dozens of rotor turns


# ---- turn count across gaps (golden values worked by hand from the C610 format) -------
# Rotor counts per microsecond at r rpm: r * 8192 / 60e6; the module's integer form is
# r * dt // 7324. Joint 0 is ESC 1 on bus 0 (direction -1).

def _at(m, t_us, count, rpm=0, ma=0, can_id=0x201):
    m.now_us = t_us
    return _fb(m, count, rpm, ma, can_id)


def test_gap_turn_follows_the_speed_prediction():
    # 10000 rpm for 5 ms = 0.8333 rotor turns = 6826.7 counts: the rotor went from count
    # 1000 to 7827 (1000 + 6827). The shortest step (-1365) would lose a turn; the
    # prediction (10000 * 5000 // 7324 = 6826) takes 6827.
    m = c610.MotorArray()
    assert _at(m, 0, 1000, 10000) == 1000
    assert _at(m, 5000, 7827, 10000) == 7827
    assert_close(m.q[0], -7827 * 2 * math.pi / (8192 * 36), 1e-12, "q")
    # u = 5000^2 // 17044 + 10000 * 1000 // 7324 + 2 = 1466 + 1365 + 2 = 2833 < 4096:
    # determined, and the data (1 count off the prediction) agrees
    assert m.turn_lost == 0 and m.lost_new == 0 and m.turn_ambiguous == 0
    # 5 ms = 5 frame periods: 4 frames missed
    assert m.fb_received == [2, 0] and m.fb_missing == [4, 0]
    # backwards through zero: -15000 rpm for 3 ms = -0.75 turn = -6144 counts
    m2 = c610.MotorArray()
    _at(m2, 0, 100, -15000)
    assert _at(m2, 3000, (100 - 6144) % 8192, -15000) == 100 - 6144
    assert m2.turn_lost == 0 and m2.fb_missing == [2, 0]


def test_gap_lost_when_half_a_turn_fits():
    # at rest (rpm 0) the uncertainty is dt^2 // 17044 + 2 counts (5000 rad/s^2 at the
    # output: 5000 * dt^2 / 4 rad = 4094.x counts at 8.354 ms); half a turn is 4096
    for dt, lost in ((8353, 0), (8354, 1)):
        m = c610.MotorArray()
        _at(m, 0, 10)
        _at(m, dt, 10)
        assert m.turn_lost == lost and m.lost_new == lost, dt
        assert m.lost_us[0] == (dt if lost else 0)
    # at 60 rad/s (20626 rpm) one tick of jitter adds 20626 * 1000 // 7324 = 2816
    # counts: lost once dt^2 // 17044 >= 4096 - 2 - 2816 = 1278, i.e. from 4668 us
    for dt, lost in ((4667, 0), (4668, 1)):
        m = c610.MotorArray()
        _at(m, 0, 0, 20626)
        _at(m, dt, (20626 * dt // 7324) % 8192, 20626)
        assert m.turn_lost == lost, dt
    # a long silence (the 0.5 s) is lost whatever the speeds; ARM must refuse it
    m = c610.MotorArray()
    _at(m, 0, 500)
    _at(m, 500000, 500)
    assert m.turn_lost == 1 and m.lost_us[0] == 500000


def test_gap_ambiguous_choice_is_counted():
    # rpm 0 both ends, 3 ms: u = 9e6 // 17044 + 2 = 530 counts; the count moved 1000
    # (the data contradicts the bounds): the nearest turn is taken and counted
    m = c610.MotorArray()
    _at(m, 0, 4000)
    assert _at(m, 3000, 5000) == 5000
    assert m.turn_ambiguous == 1 and m.turn_lost == 0
    assert _at(m, 6000, 5500) == 5500                # 500 <= 530: not ambiguous
    assert m.turn_ambiguous == 1


def test_clock_wrap_and_late_frames():
    # the clock wraps at 2^30 us: 2^30 - 1000 -> 1000 is a 2 ms gap at 10000 rpm
    m = c610.MotorArray()
    _at(m, (1 << 30) - 1000, 8000, 10000)
    assert _at(m, 1000, (8000 + 2731) % 8192, 10000) == 8000 + 2731   # 10000*2000//7324
    assert m.fb_missing == [1, 0]
    # a second frame of the motor in the same tick was late, not lost: one back
    _at(m, 1000, (8000 + 2731) % 8192, 10000)
    assert m.fb_missing == [0, 0] and m.fb_received == [3, 0]


def test_rehome_clears_a_lost_turn_count_of_changed_offsets_only():
    zero = [0.0] * 12
    m = c610.MotorArray(zero)
    for can_id in (0x201, 0x202):
        _at(m, 0, 10, can_id=can_id)
        _at(m, 100000, 10, can_id=can_id)
    assert m.turn_lost == 0b11
    same = list(zero)
    same[0] = 0.5
    m.rehome(same)
    assert m.turn_lost == 0b10 and m.zero_offset is same
    assert_close(m.q[0], -10 * 2 * math.pi / (8192 * 36) - 0.5, 1e-12, "q re-homed")


def test_stuck_encoder_by_speed_and_by_current():
    # the count stands while the speed reads 1000 rpm (>= 300): stuck once it has stood
    # 10 ms, the turn count lost with it
    m = c610.MotorArray()
    for t in range(0, 10001, 1000):
        _at(m, t, 2000, 1000 if t else 0)
        if t < 10000:
            assert m.stuck == 0, t
    assert m.stuck == 1 and m.turn_lost == 1 and m.stuck_us[0] == 10000
    # a count that stands while the current goes 0.5 A -> 4 A: the bands (mA)
    # 500 -/+ (400 + 500 * 569 // 1024) = [-177, 1177] and 4000 -/+ (400 + 2222) =
    # [1378, 6622] do not overlap from t = 12 ms; stuck once that has lasted 10 ms
    m = c610.MotorArray()
    for t in range(0, 22001, 1000):
        _at(m, t, 77, 0, 500 if t < 12000 else 4000)
        if t < 22000:
            assert m.stuck == 0, t
    assert m.stuck == 1 and m.stuck_us[0] == 22000
    # ... but not when the rotor moves (the count changes) before then
    m = c610.MotorArray()
    for t in range(0, 40001, 1000):
        _at(m, t, 77 if t < 20000 else 78, 0, 500 if t < 12000 else 4000)
    assert m.stuck == 0
    # the edge: 0.5 A -> 3.5 A: 3500 - (400 + 1944) = 1156 <= 1177, a spring torque fits;
    # 0.5 A -> 3.6 A: 3600 - (400 + 2000) = 1200 > 1177, none does
    for ma, stuck in ((3500, 0), (3600, 1)):
        m = c610.MotorArray()
        for t in range(0, 40001, 1000):
            _at(m, t, 77, 0, 500 if t < 12000 else ma)
        assert m.stuck == stuck, ma
    # the same current step on a turning rotor is no evidence
    m = c610.MotorArray()
    for k, t in enumerate(range(0, 40001, 1000)):
        _at(m, t, 77 + k, 0, 500 if t < 12000 else 4000)
    assert m.stuck == 0
