"""The TELEMETRY send (``Link.send_telemetry_state`` through ``TelemetryWriter``, the 1 kHz
path) writes exactly the bytes of the generic ``FrameWriter`` path (the fallback for a
schema the writer does not know), counters and stuffing included, and keeps the sequence
counter."""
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


_f32 = st.floats(width=32, allow_nan=True, allow_infinity=True)
_arr = st.lists(_f32, min_size=12, max_size=12)
_big = st.integers(0, (1 << 40))


@settings(max_examples=200)
@given(tick=st.integers(0, 1 << 40), ts=st.integers(0, 1 << 40), mode=st.integers(0, 4),
       status=st.integers(0, 0xFFF), arrays=st.lists(_arr, min_size=4, max_size=4),
       quat=st.lists(_f32, min_size=4, max_size=4), imu=st.lists(_f32, min_size=6, max_size=6),
       counters=st.lists(_big, min_size=7, max_size=7), tick_us=st.integers(0, 65535),
       seq=st.integers(0, 0xFFFF), last=st.integers(0, 0xFFFF))
def test_writer_send_equals_the_generic_send(tick, ts, mode, status, arrays, quat, imu,
                                             counters, tick_us, seq, last):
    sinks = []
    links = []
    for _ in range(2):
        s = _Sink()
        lk = link.Link(s, _Handler())
        lk.tx_seq = seq
        lk.last_accepted_seq = last
        for k, name in enumerate(("frames", "crc_errors", "malformed", "oversize", "unknown")):
            lk.stats[name] = counters[k]
        lk.rejected = counters[5]
        lk.seq_gaps = counters[6]
        sinks.append(s)
        links.append(lk)
    feedback = [c & 0xFFFFFFFF for c in counters[:5]]
    args = (tick, ts, mode, status, arrays[0], arrays[1], arrays[2], arrays[3], quat, imu,
            tick_us, feedback)
    links[0].send_telemetry_state(*args)
    links[1]._tw = None                      # the FrameWriter fallback
    links[1].send_telemetry_state(*args)
    assert sinks[0].out == sinks[1].out and len(sinks[0].out) == 1
    assert links[0].tx_seq == links[1].tx_seq == (seq + 1) & 0xFFFF
    m = wire.Decoder().feed(sinks[0].out[0])
    assert len(m) == 1 and m[0].name == "TELEMETRY" and m[0].seq == seq
    assert m[0].tick == tick & 0xFFFFFFFF and m[0].tick_us_max == tick_us
    assert [m[0].turn_ambiguous] + list(m[0].can_fb_received) + list(m[0].can_fb_missing) \
        == feedback


def test_send_escapes_flag_and_escape_bytes():
    """Payload bytes 0x7D and 0x7E (here every float is one of them) are stuffed as the
    portable send stuffs them; the frame decodes to the same floats."""
    import struct
    vals = [struct.unpack("<f", b)[0] for b in (b"\x7e\x7d\x7e\x7d", b"\x7d\x7d\x7e\x3f",
                                                 b"\x7e\x7e\x7e\x3e")]
    arr = [vals[k % 3] for k in range(12)]
    outs = []
    for writer in (True, False):
        s = _Sink()
        lk = link.Link(s, _Handler())
        if not writer:
            lk._tw = None
        lk.tx_seq = 0x7E7D
        lk.last_accepted_seq = 0x7D7E
        lk.send_telemetry_state(0x7E7E7D7D, 0x7D7D7E7E, 0, 0x7E, arr, arr, arr, arr, vals + [0.0], arr[:6],
           0x7E7D, [0x7E7D7E7D, 0x7D, 0x7E, 0x7E7E, 0x7D7D])
        outs.append(s.out)
    assert outs[0] == outs[1] and len(outs[0]) == 1
    frame = outs[0][0]
    assert frame[0] == 0x7E and frame[-1] == 0x7E and 0x7E not in frame[1:-1]
    m = wire.Decoder().feed(frame)
    assert len(m) == 1 and m[0].seq == 0x7E7D and m[0].q == tuple(arr)
