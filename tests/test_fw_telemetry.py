"""TELEMETRY as the firmware sends it (``Link.send_telemetry`` of the state bound by
``bind_telemetry``, the 1 kHz path), decoded by the protocol: every field is the value given (float32-rounded; u32 values
wrapped modulo 2^32), the sequence counter advances, and flag/escape bytes are stuffed."""
import math
import struct

from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_py import link
from protocol import wire


class _Sink:
    def __init__(self):
        self.out = []

    def write(self, data):
        self.out.append(bytes(data))


class _Handler:
    pass


def _f32(x):
    return struct.unpack("<f", struct.pack("<f", x))[0]


def _same(a, b):
    return a == b or (math.isnan(a) and math.isnan(b))


_floats = st.floats(width=32, allow_nan=True, allow_infinity=True)
_arr = st.lists(_floats, min_size=12, max_size=12)
_u64 = st.integers(0, (1 << 40))


@settings(max_examples=200)
@given(tick=_u64, ts=_u64, mode=st.integers(0, 4), status=st.integers(0, 0x7FFF),
       arrays=st.lists(_arr, min_size=4, max_size=4),
       quat=st.lists(_floats, min_size=4, max_size=4),
       imu=st.lists(st.floats(-1e6, 1e6), min_size=6, max_size=6),
       counters=st.lists(_u64, min_size=7, max_size=7), tick_us=st.integers(0, 65535),
       feedback=st.lists(_u64, min_size=5, max_size=5),
       seq=st.integers(0, 0xFFFF), last=st.integers(0, 0xFFFF))
def test_telemetry_decodes_to_the_values_sent(tick, ts, mode, status, arrays, quat, imu,
                                              counters, tick_us, feedback, seq, last):
    sink = _Sink()
    lk = link.Link(sink, _Handler())
    lk.tx_seq = seq
    lk.last_accepted_seq = last
    for k, name in enumerate(("frames", "crc_errors", "malformed", "oversize", "unknown")):
        lk.stats[name] = counters[k]
    lk.rejected = counters[5]
    lk.seq_gaps = counters[6]
    lk.bind_telemetry(arrays[0], arrays[1], arrays[2], arrays[3], quat, imu, feedback[1:3],
                      feedback[3:5])
    lk.send_telemetry(tick, ts, mode, status, tick_us, feedback[0])
    assert len(sink.out) == 1 and lk.tx_seq == (seq + 1) & 0xFFFF
    frame = sink.out[0]
    assert frame[0] == 0x7E and frame[-1] == 0x7E and 0x7E not in frame[1:-1]
    msgs = wire.Decoder().feed(frame)
    assert len(msgs) == 1
    m = msgs[0]
    assert m.name == "TELEMETRY" and m.seq == seq
    m32 = 0xFFFFFFFF
    assert (m.tick, m.timestamp_us, m.mode, m.status, m.last_cmd_seq, m.tick_us_max) == (
        tick & m32, ts & m32, mode, status, last, tick_us)
    for name, want in (("q", arrays[0]), ("dq", arrays[1]), ("current", arrays[2]),
                       ("tau", arrays[3]), ("quat", quat), ("gyro", imu[0:3]),
                       ("accel", imu[3:6])):
        got = getattr(m, name)
        assert len(got) == len(want)
        assert all(_same(g, _f32(w)) for g, w in zip(got, want)), name
    assert [m.rx_frames, m.rx_crc_errors, m.rx_malformed, m.rx_oversize, m.rx_unknown,
            m.rx_rejected, m.rx_seq_gaps] == [c & m32 for c in counters]
    assert [m.turn_ambiguous] + list(m.can_fb_received) + list(m.can_fb_missing) == [
        c & m32 for c in feedback]


def test_telemetry_buffer_is_reused_and_copied_by_the_stream():
    """The frame is a view of the writer's buffer (no new bytes per frame): a stream that
    keeps it must copy; two frames of equal length come in the same view."""
    kept = []

    class Keeper:
        def write(self, data):
            kept.append(data)

    lk = link.Link(Keeper(), _Handler())
    z = [0.0] * 12
    lk.bind_telemetry(z, z, z, z, [1.0, 0, 0, 0], [0.0] * 6, [0, 0], [0, 0])
    lk.send_telemetry(1, 2, 0, 0, 0, 0)
    first = bytes(kept[0])
    lk.send_telemetry(2, 3, 0, 0, 0, 0)
    assert kept[0] is kept[1] and bytes(kept[1]) != first
    assert wire.Decoder().feed(first)[0].tick == 1
