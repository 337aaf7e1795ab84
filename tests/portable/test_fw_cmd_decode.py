"""The decoders of the messages the firmware receives: every field value and the NaN/inf
verdict (``nonfinite``, the first offending ``field[i]``) equal a reference computed from
the raw float bits, whichever test the codec uses (``sum`` on CPython, the viper float32
scan or the big-integer mask on MicroPython) and whichever unpacking (one per field on
MicroPython for array-only messages, one per message otherwise). Both interpreters."""
import struct
import sys

from protocol import framing, schema, wire

MP = sys.implementation.name == "micropython"
# raw float32 bit patterns: non-finite (inf, -inf, quiet/signalling/negative NaN) and the
# finite values nearest to them (max float, -max float, smallest normal, a subnormal)
NONFINITE = (0x7F800000, 0xFF800000, 0x7FC00000, 0x7F800001, 0xFFFFFFFF, 0xFFC00000)
FINITE_EDGE = (0x7F7FFFFF, 0xFF7FFFFF, 0x00800000, 0x807FFFFF, 0x3F800000, 0x00000000,
               0x80000000, 0x7F000000)
NAMES = ("JOINT_PD_COMMAND", "CARTESIAN_IMPEDANCE_COMMAND", "TORQUE_COMMAND", "SET_CONFIG")


class Lcg:
    def __init__(self, seed):
        self.x = seed

    def n(self, k):
        self.x = (self.x * 1103515245 + 12345) & 0x7FFFFFFF
        return (self.x >> 8) % k


def _words(mdef):
    """[(field name, index or -1, wire type, count)] per value in wire order."""
    out = []
    for f in mdef.fields:
        if f.wtype == "s":
            out.append((f.name, -1, "s", f.count))
        else:
            for i in range(f.count):
                out.append((f.name, i if f.count > 1 else -1, f.wtype, 1))
    return out


def _payload(mdef, rng, bad):
    """Random payload bytes (f32 words: finite, edge or non-finite raw bits) and the
    reference: the expected value per field and the first non-finite name (or None)."""
    parts = []
    values = {}
    first = None
    for name, i, wt, cnt in _words(mdef):
        if wt == "f":
            r = rng.n(10)
            if bad and r == 0:
                bits = NONFINITE[rng.n(len(NONFINITE))]
            elif r == 1:
                bits = FINITE_EDGE[rng.n(len(FINITE_EDGE))]
            else:   # an ordinary float: random sign and mantissa, exponent 100..154
                bits = (rng.n(2) << 31) | ((100 + rng.n(55)) << 23) | rng.n(1 << 23)
            raw = struct.pack("<I", bits)
            if (bits >> 23) & 0xFF == 0xFF:
                if first is None:
                    first = name if i < 0 else "%s[%d]" % (name, i)
                v = None                    # compared by bits below
            else:
                v = struct.unpack("<f", raw)[0]
        elif wt == "s":
            raw = b"ab" + bytes(cnt - 2)
            v = "ab"
        else:
            size = struct.calcsize("<" + wt)
            lo, hi = wire.INT_RANGES[wt]
            v = lo + rng.n(min(hi - lo + 1, 1 << 20))
            raw = struct.pack("<" + wt, v)
            assert len(raw) == size
        parts.append(raw)
        if i < 0:
            values[name] = (v, raw)
        else:
            values.setdefault(name, []).append((v, raw))
    return b"".join(parts), values, first


def _same(got, want):
    v, raw = want
    if v is None:                       # non-finite: same float32 bits after a repack
        return struct.pack("<f", got) == raw or (got != got and raw[3] & 0x7F == 0x7F)
    return got == v


def _check_message(m, values, first, seq):
    assert m.seq == seq, (m.seq, seq)
    assert m.nonfinite == first, (m.name, m.nonfinite, first)
    for name in values:
        want = values[name]
        got = getattr(m, name)
        if isinstance(want, list):
            assert type(got) is tuple and len(got) == len(want), (name, got)
            for k in range(len(want)):
                assert _same(got[k], want[k]), (name, k, got[k], want[k])
        else:
            assert _same(got, want), (name, got, want)


def test_decoded_values_and_nonfinite_verdicts_match_the_raw_bits():
    rng = Lcg(99)
    n_bad = 0
    for name in NAMES:
        mdef = schema.BY_NAME[name]
        c = wire.codec(name)
        dec = wire.Decoder(report_unknown=True)
        for k in range(60):
            payload, values, first = _payload(mdef, rng, bad=k % 2 == 1)
            seq = (k * 7919 + 3) & 0xFFFF
            body = struct.pack("<BH", mdef.id, seq) + payload
            frame = framing.seal(body)
            got = dec.feed(frame)                        # the one-whole-frame path
            assert len(got) == 1, (name, k, got)
            _check_message(got[0], values, first, seq)
            got = dec.feed(frame[:7]) + dec.feed(frame[7:] + frame)   # the stream path
            assert len(got) == 2, (name, k, got)
            for m in got:
                _check_message(m, values, first, seq)
            crc = struct.pack("<I", 0)
            _check_message(c.decode_body(body + crc, 0), values, first, seq)
            _check_message(c.decode_body(b"\x7e" + body + crc, 1), values, first, seq)
            if first is not None:
                n_bad += 1
        assert dec.stats["frames"] == 180 and dec.stats["nonfinite"] >= 10, dec.stats
    assert n_bad > 60, n_bad


def test_the_intended_nonfinite_test_and_unpacking_are_in_use():
    c = wire.codec("JOINT_PD_COMMAND")
    assert c.f32_runs == ((3, 3 + 240),)
    assert wire.codec("TORQUE_COMMAND").f32_runs == ((3, 51),)
    if MP:
        want = "viper" if wire._nf32 is not None else "mask"
    else:
        want = "sum"
    for name in ("JOINT_PD_COMMAND", "CARTESIAN_IMPEDANCE_COMMAND", "TORQUE_COMMAND"):
        assert wire.codec(name).nonfinite_test == want, (name, wire.codec(name).nonfinite_test)
    assert wire.codec("HELLO").nonfinite_test is None


def test_the_viper_scan_agrees_with_the_mask_test_word_by_word():
    if wire._nf32 is None:
        return                                   # CPython, or a port without viper
    c = wire.codec("JOINT_PD_COMMAND")
    for bits in NONFINITE + FINITE_EDGE:
        for pos in (0, 1, 30, 59):
            words = [0x3F800000] * 60
            words[pos] = bits
            body = bytes([c.id, 1, 0]) + struct.pack("<60I", *words)
            mask = ((int.from_bytes(body, "little") & c._nf_mask[0]) + c._nf_one[0]) \
                & c._nf_sign[0]
            assert bool(wire._nf32(body, 3, 243)) == bool(mask), (hex(bits), pos)
            assert bool(mask) == ((bits >> 23) & 0xFF == 0xFF)
