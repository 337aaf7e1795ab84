"""The firmware's TELEMETRY writer (``link.TelemetryWriter``: explicit-argument packs into
reused buffers, the one encoder CPython and MicroPython run) writes the schema's TELEMETRY
frame: the same bytes as the codec's ``wire.encode_values``, on random and edge-case data.
"""
import math

from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_py import link
from protocol import wire


_f32 = st.floats(width=32, allow_nan=True, allow_infinity=True)


@settings(max_examples=200)
@given(seq=st.integers(0, 0xFFFF), tick=st.integers(0, 0xFFFFFFFF),
       ts=st.integers(0, 0xFFFFFFFF), mode=st.integers(0, 4), status=st.integers(0, 0xFFF),
       last_seq=st.integers(0, 0xFFFF),
       arrays=st.lists(st.lists(_f32, min_size=12, max_size=12), min_size=4, max_size=4),
       quat=st.lists(_f32, min_size=4, max_size=4), imu=st.lists(_f32, min_size=6, max_size=6),
       cnt=st.lists(st.integers(0, 0xFFFF), min_size=13, max_size=13))
def test_telemetry_writer_equals_the_codec(seq, tick, ts, mode, status, last_seq,
                                           arrays, quat, imu, cnt):
    w = link.TelemetryWriter()
    args = (seq, tick, ts, mode, status, last_seq, arrays[0], arrays[1], arrays[2],
            arrays[3], quat, imu, cnt)
    fast = bytes(w.encode(*args))
    values = [tick, ts, mode, status, last_seq]
    for a in (arrays[0], arrays[1], arrays[2], arrays[3], quat, imu, cnt):
        values.extend(a)
    assert fast == bytes(wire.encode_values(wire.codec("TELEMETRY"), seq, values))
    # and both are the schema's TELEMETRY frame
    msgs = wire.Decoder().feed(fast)
    assert len(msgs) == 1 and msgs[0].name == "TELEMETRY" and msgs[0].seq == seq
    m = msgs[0]
    assert (m.tick, m.timestamp_us, m.mode, m.status, m.last_cmd_seq) == (
        tick, ts, mode, status, last_seq)
    assert all((x == y) or (math.isnan(x) and math.isnan(y))
               for x, y in zip(m.q, arrays[0]))
    assert m.tick_us_max == cnt[7]
    assert (m.turn_ambiguous, list(m.can_fb_received), list(m.can_fb_missing)) == (
        cnt[8], cnt[9:11], cnt[11:13])
