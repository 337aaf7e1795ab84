"""The firmware's CPython-only fast paths equal the portable paths MicroPython runs.

``TelemetryWriter.encode`` switches to a ``struct.Struct`` version when the interpreter has
it; the portable version (``_encode_args``) is what the Teensy runs. Same inputs, same state and the same bytes, on random and edge-case data.
"""
import math
import struct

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
def test_struct_telemetry_equals_the_portable_writer(seq, tick, ts, mode, status, last_seq,
                                                     arrays, quat, imu, cnt):
    w = link.TelemetryWriter()
    args = (seq, tick, ts, mode, status, last_seq, arrays[0], arrays[1], arrays[2],
            arrays[3], quat, imu, cnt)
    fast = bytes(w._encode_struct(*args))
    portable = bytes(link.TelemetryWriter._encode_args(w, *args))
    assert fast == portable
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


def test_fast_paths_are_the_ones_in_use_on_cpython():
    assert hasattr(struct, "Struct")
    assert link.TelemetryWriter.encode is link.TelemetryWriter._encode_struct
