"""LockstepHost's lazily decoded TELEMETRY: the same messages and counters as decoding
every byte with a plain ``protocol.wire.Decoder``."""
import math
import random

from protocol import framing, wire
from sim_hil.runner import Emulator, LockstepHost, StandController


class _ScriptPort:
    """A port that hands out one scripted chunk per read_available()."""

    def __init__(self, chunks):
        self.chunks = list(chunks)

    def read_available(self):
        return self.chunks.pop(0) if self.chunks else b""

    def write(self, data):
        return len(data)


def _telemetry(seq, rnd, nan=False):
    c = wire.codec("TELEMETRY")
    vals = [rnd.randrange(0, 200) for _ in range(c.nvalues)]
    for i in range(5, 63):          # the float fields (q, dq, current, tau, quat, imu)
        vals[i] = rnd.uniform(-3.0, 3.0)
    # a float that packs to bytes 0x7E / 0x7D, so the frame is stuffed
    vals[5] = float.fromhex("0x1.fcfa7e0000000p+0") if seq % 2 else 1.0
    if nan:
        vals[7] = float("nan")
    return wire.encode_values(c, seq, vals)


def _reference(chunks):
    dec = wire.Decoder()
    latest = []
    for ch in chunks:
        tele = [m for m in dec.feed(ch) if m.name == "TELEMETRY"]
        latest.append(tele[-1] if tele else None)
    return dec, latest


def test_lazy_telemetry_equals_decoding_every_frame():
    rnd = random.Random(3)
    chunks = []
    for k in range(400):
        f = _telemetry(k, rnd, nan=(k % 37 == 5))
        r = k % 10
        if r == 3:                           # CRC error in a whole frame
            b = bytearray(f)
            b[20] ^= 0x40
            f = bytes(b)
        elif r == 5:                         # two frames in one chunk (the decoder's path)
            f = f + wire.encode("PONG", k, nonce=k, ack_seq=k, timestamp_us=k, tick=k)
        elif r == 7:                         # a frame split over two chunks
            chunks.append(f[:50])
            f = f[50:]
        elif r == 9:                         # truncated: wrong length, intact flags
            f = f[:100] + f[-1:]
        chunks.append(f)
    dec, latest = _reference(chunks)
    host = LockstepHost(_ScriptPort(chunks))
    seen = None
    for ref in latest:
        host.poll()
        if ref is not None:
            seen = ref
        got = host.telemetry
        if seen is None:
            assert got is None
        else:
            assert got.seq == seen.seq and got.as_dict() == seen.as_dict() or (
                math.isnan(seen.q[2]) and got.nonfinite == seen.nonfinite == "q[2]")
    st = host.stats()
    messages = st.pop("messages")
    assert st == dec.stats
    assert dec.stats["nonfinite"] >= 8 and dec.stats["crc_errors"] >= 40
    assert messages["TELEMETRY"] == host.telemetry_count == dec.stats["frames"] - messages["PONG"]


def test_lockstep_run_with_serial_corruption_matches_the_plain_decoder():
    emu = Emulator(scene="flat", seed=2, can="direct", firmware="cpython", link="queue",
                   initial="lying")
    try:
        emu.link.to_host.set(0.002, mode="raw", seed=5)
        host = emu.host
        chunks = []
        take = host._take
        assert take is not None

        def recording():
            data = take()
            if data:
                chunks.append(data)
            return data
        host._take = recording
        teles = []
        ctl = StandController(stand_s=0.2)
        for _ in range(600):
            host.poll()
            ctl(emu)
            t = host.telemetry
            teles.append(None if t is None else (t.seq, t.tick))
            emu.step()
        dec, latest = _reference(chunks)
        st = host.stats()
        messages = st.pop("messages")
        assert st == dec.stats and dec.stats["crc_errors"] > 0
        assert messages["TELEMETRY"] == host.telemetry_count > 200
        last = [m for m in latest if m is not None][-1]
        assert teles[-1] == (last.seq, last.tick)
        assert host.telemetry.as_dict() == last.as_dict()
        assert ctl.phase == "hold"
    finally:
        emu.close()
