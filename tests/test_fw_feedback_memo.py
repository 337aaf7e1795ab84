"""The CPython feedback paths skip a frame whose data equals the bytes last decoded for its
joint (a robot holding still repeats most frames): the state must be exactly what decoding
it again gives - the portable index paths (no memo) are the reference. Frames come from a
small pool so that repeats, changes back and forth, half-turn steps and joints reporting
twice in one batch are common; some ports hand out bytearrays (also one reused buffer)."""
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_py import c610


class _Frames:
    def __init__(self, frames):
        self._frames = list(frames)

    def recv(self):
        return self._frames.pop(0) if self._frames else None


def _state(m):
    return (m.q, m.dq, m.current, m.total, m.last, m.seen, m.frames, m.fresh,
            m.unknown_frames)


_POOL = [c610.pack_feedback(a, r, i) for a in (0, 1, 4095, 4096, 4097, 8191)
         for r, i in ((0, 0), (-17, 2500))] + [b"\x00\x01\x02", b""]
_pick = st.tuples(st.integers(0x200, 0x207), st.integers(0, len(_POOL) - 1),
                  st.sampled_from(["same", "copy", "bytearray"]))


def _materialise(picks):
    out = []
    for can_id, k, kind in picks:
        d = _POOL[k]
        if kind == "copy":
            d = bytes(bytearray(d))          # equal bytes, another object
        elif kind == "bytearray":
            d = bytearray(d)
        out.append((can_id, d))
    return out


@settings(max_examples=400)
@given(bus=st.integers(0, 1),
       batches=st.lists(st.lists(_pick, max_size=8), min_size=1, max_size=12),
       offsets=st.lists(st.floats(-1.0, 1.0), min_size=12, max_size=12),
       requalify_at=st.integers(0, 12))
def test_repeated_frames_give_the_state_of_decoding_them_again(bus, batches, offsets,
                                                               requalify_at):
    cls = c610.MotorArray
    ms = [cls(zero_offset=list(offsets)) for _ in range(4)]
    for t, picks in enumerate(batches):
        if t == requalify_at:                # a zero-offset change between batches
            new = [x + 0.25 for x in offsets]
            for m in ms:
                m.zero_offset = list(new)
                m.requalify()
        frames = _materialise(picks)
        n = [cls._apply_frames_struct(ms[0], bus, frames),
             cls._drain_struct(ms[1], bus, _Frames(frames), 64),
             cls._apply_frames_index(ms[2], bus, frames),
             cls._drain_index(ms[3], bus, _Frames(frames), 64)]
        assert n == [len(frames)] * 4
        s = [_state(m) for m in ms]
        assert s[0] == s[2] and s[1] == s[3] and s[0] == s[3]


def test_a_reused_receive_buffer_is_decoded_every_time():
    """A port that hands out one bytearray, rewritten per frame, must not be memoised by
    reference (its old content is gone)."""
    buf = bytearray(8)
    m = c610.MotorArray()
    qs = []
    for angle in (100, 200, 200, 300):
        buf[:] = c610.pack_feedback(angle, 0, 0)
        m.apply_frames(0, [(0x201, buf)])
        qs.append(m.total[0])
    assert qs == [100, 200, 200, 300]


def test_a_repeated_frame_still_counts_as_fresh_feedback():
    m = c610.MotorArray()
    d = c610.pack_feedback(1234, 55, -700)
    m.apply_frames(1, [(0x203, d)])
    assert m.take_fresh() == 1 << 8
    q, dq, cur = m.q[8], m.dq[8], m.current[8]
    m.apply_frames(1, [(0x203, d)])
    assert m.take_fresh() == 1 << 8
    assert (m.q[8], m.dq[8], m.current[8], m.frames) == (q, dq, cur, 2)
    assert m.dq[8] != 0.0 and m.current[8] != 0.0
