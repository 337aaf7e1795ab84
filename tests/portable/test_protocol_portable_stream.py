"""Stream, resynchronisation and bit-flip tests of the portable decoder with a small
deterministic PRNG (runs under CPython and MicroPython; no hypothesis).

Expected results come from an independent predicate: split the generated stream at every
0x7E and classify each complete segment with the stuffing loop and table CRC-32 below.
"""
import struct

from protocol import schema, wire

FLAG = 0x7E
ESC = 0x7D
MAX_STUFFED = 2 * (7 + 512)
COUNTERS = ("frames", "crc_errors", "malformed", "oversize", "unknown")
SIZES = {"b": 1, "B": 1, "h": 2, "H": 2, "i": 4, "I": 4, "f": 4, "d": 8}


class Rng:
    """xorshift32: the same sequence on every port."""

    def __init__(self, seed):
        self.s = (seed * 2654435761 + 1) & 0xFFFFFFFF or 1

    def next(self):
        x = self.s
        x ^= (x << 13) & 0xFFFFFFFF
        x ^= x >> 17
        x ^= (x << 5) & 0xFFFFFFFF
        self.s = x
        return x

    def below(self, n):
        return self.next() % n

    def bytes(self, n):
        return bytes(self.next() & 0xFF for _ in range(n))


def _crc_table():
    t = []
    for n in range(256):
        c = n
        for _ in range(8):
            c = (c >> 1) ^ 0xEDB88320 if c & 1 else c >> 1
        t.append(c)
    return t


_TABLE = _crc_table()


def ref_crc32(data):
    crc = 0xFFFFFFFF
    for b in data:
        crc = _TABLE[(crc ^ b) & 0xFF] ^ (crc >> 8)
    return crc ^ 0xFFFFFFFF


def ref_unstuff(seg):
    out = bytearray()
    i = 0
    n = len(seg)
    while i < n:
        b = seg[i]
        if b == ESC:
            if i + 1 >= n or (seg[i + 1] != 0x5D and seg[i + 1] != 0x5E):
                return None
            out.append(seg[i + 1] ^ 0x20)
            i += 2
        else:
            out.append(b)
            i += 1
    return bytes(out)


def _lengths():
    out = {}
    for m in schema.MESSAGES:
        size = 0
        base = 0
        short = [0]
        for f in m.fields:
            size += f.count if f.wtype == "s" else f.count * SIZES[f.wtype]
            if f.since == 0:
                base = size
            else:
                short.append(size)
        short[0] = base
        out[m.id] = (size, short)
    return out


LENGTHS = _lengths()


def classify(seg):
    if len(seg) > MAX_STUFFED:
        return "oversize"
    body = ref_unstuff(seg)
    if body is None or len(body) < 7:
        return "malformed"
    n = len(body)
    crc = body[n - 4] | (body[n - 3] << 8) | (body[n - 2] << 16) | (body[n - 1] << 24)
    if ref_crc32(body[:n - 4]) != crc:
        return "crc_errors"
    if body[0] not in LENGTHS:
        return "unknown"
    size, short = LENGTHS[body[0]]
    plen = n - 7
    if plen >= size or plen in short:
        return "frames"
    return "malformed"


def expected_counts(stream):
    parts = stream.split(b"\x7e")
    counts = {}
    for k in COUNTERS:
        counts[k] = 0
    for part in parts[:-1]:
        if part:
            counts[classify(part)] += 1
    if len(parts[-1]) > MAX_STUFFED:
        counts["oversize"] += 1
    return counts


def random_fields(mdef, rng):
    out = {}
    for f in mdef.fields:
        if f.wtype == "s":
            s = ""
            for _ in range(rng.below(f.count + 1)):
                s += "ab~} 0"[rng.below(6)]
            out[f.name] = s
            continue
        vals = []
        for _ in range(f.count):
            if f.wtype == "f":
                while True:
                    bits = rng.next()
                    if (bits >> 23) & 0xFF != 0xFF:        # finite
                        break
                vals.append(struct.unpack("<f", struct.pack("<I", bits))[0])
            else:
                nbits = 8 * SIZES[f.wtype]
                v = rng.next() & ((1 << nbits) - 1) if nbits <= 32 else rng.next()
                if f.wtype in "bhi" and v >= 1 << (nbits - 1):
                    v -= 1 << nbits
                vals.append(v)
        out[f.name] = vals if f.count > 1 else vals[0]
    return out


def nasty(rng, n):
    pool = b"\x00\x7e\x7d\x5e\x5d\xff"
    out = bytearray()
    for _ in range(n):
        out.append(pool[rng.below(6)] if rng.below(2) else rng.next() & 0xFF)
    return bytes(out)


def corrupt(rng, frame):
    """Returns a corrupted copy (bit flips, truncation or inserted garbage)."""
    kind = rng.below(3)
    if kind == 0:
        b = bytearray(frame)
        flipped = []
        for _ in range(1 + rng.below(4)):
            bit = rng.below(8 * len(b))
            if bit not in flipped:
                flipped.append(bit)
                b[bit // 8] ^= 1 << (bit % 8)
        return bytes(b)
    if kind == 1:
        return frame[:1 + rng.below(len(frame) - 2)]
    pos = 2 + rng.below(len(frame) - 3)            # strictly inside the body
    junk = nasty(rng, 1 + rng.below(8))
    return frame[:pos] + junk + frame[pos:]


def build(rng, n_items):
    parts = []
    intact = []
    for _ in range(n_items):
        k = rng.below(6)
        if k <= 2:
            m = schema.MESSAGES[rng.below(len(schema.MESSAGES))]
            seq = rng.below(65536)
            fields = random_fields(m, rng)
            frame = wire.encode(m.name, seq, **fields)
            if k == 2:
                bad = corrupt(rng, frame)
                if frame[1:-1] in bad.split(b"\x7e")[1:-1]:
                    intact.append((m.name, seq, fields))
                frame = bad
            else:
                intact.append((m.name, seq, fields))
            parts.append(frame)
        elif k == 3:
            parts.append(nasty(rng, rng.below(30)))
        elif k == 4:
            parts.append(rng.bytes(rng.below(30)))
        else:
            parts.append(b"\x7e" * (1 + rng.below(3)))
    parts.append(b"\x7e")        # terminate a trailing corrupted frame
    return b"".join(parts), intact


def _eq(got, want):
    if isinstance(want, list):
        return tuple(got) == tuple(want)
    return got == want


def check_stream(stream, intact, chunks):
    dec = wire.Decoder()
    out = []
    i = 0
    for c in chunks:
        out += dec.feed(stream[i:i + c])
        i += c
    out += dec.feed(stream[i:])
    assert [(m.name, m.seq) for m in out] == [(n, s) for n, s, _ in intact]
    for m, (_, _, fields) in zip(out, intact):
        for k in fields:
            assert _eq(getattr(m, k), fields[k]), k
    want = expected_counts(stream)
    for k in COUNTERS:
        assert dec.stats[k] == want[k], (k, dec.stats, want)
    assert dec.stats["bytes"] == len(stream)
    return dec


def test_random_streams_garbage_corruption_chunking():
    for seed in range(40):
        rng = Rng(seed)
        stream, intact = build(rng, 4 + rng.below(10))
        chunks = []
        total = 0
        while total < len(stream):
            c = 1 + rng.below(80)
            chunks.append(c)
            total += c
        check_stream(stream, intact, chunks)


def test_byte_at_a_time_equals_one_feed():
    rng = Rng(1234)
    stream, intact = build(rng, 12)
    a = check_stream(stream, intact, [1] * len(stream))
    b = check_stream(stream, intact, [])
    for k in COUNTERS:
        assert a.stats[k] == b.stats[k]


def test_every_single_bit_flip_is_dropped_and_the_next_frame_survives():
    frame = wire.encode("JOINT_PD_COMMAND", 0x7E7D, q_ref=[0.25] * 12, dq_ref=[-1.0] * 12,
                        kp=[6.0] * 12, kd=[0.2] * 12, tau_ff=[0.0] * 12)
    nxt = wire.encode("PING", 9, nonce=0x7D7E7D7E)
    dec = wire.Decoder()
    stream = bytearray()
    for bit in range(8 * len(frame)):
        bad = bytearray(frame)
        bad[bit // 8] ^= 1 << (bit % 8)
        out = dec.feed(bytes(bad) + nxt)
        assert len(out) == 1 and out[0].name == "PING" and out[0].nonce == 0x7D7E7D7E, bit
        stream += bad + nxt
    want = expected_counts(bytes(stream))
    for k in COUNTERS:
        assert dec.stats[k] == want[k], (k, dec.stats, want)
    assert dec.stats["frames"] == 8 * len(frame)


def test_multiple_bit_flips_never_accepted():
    rng = Rng(99)
    good = wire.encode("ARM", 1)
    for trial in range(150):
        m = schema.MESSAGES[rng.below(len(schema.MESSAGES))]
        frame = wire.encode(m.name, trial, **random_fields(m, rng))
        b = bytearray(frame)
        flipped = []
        for _ in range(2 + rng.below(6)):
            bit = rng.below(8 * len(b))
            if bit not in flipped:
                flipped.append(bit)
                b[bit // 8] ^= 1 << (bit % 8)
        dec = wire.Decoder()
        out = dec.feed(bytes(b) + good)
        assert [x.name for x in out] == ["ARM"], (m.name, flipped)
        assert dec.dropped() >= 1


def test_resync_after_oversize_and_truncation():
    f = wire.encode("PING", 5, nonce=5)
    rng = Rng(7)
    junk = bytes(b if b != FLAG else 1 for b in rng.bytes(2500))
    dec = wire.Decoder()
    out = []
    stream = f + junk + f + f[:10] + f + b"\x7e\x7e" + f
    for i in range(0, len(stream), 64):
        out += dec.feed(stream[i:i + 64])
    assert [m.seq for m in out] == [5, 5, 5, 5]
    assert dec.stats["oversize"] == 1
    assert dec.dropped() == 2              # the oversize junk and the truncated frame
    assert dec.stats["oversize"] == expected_counts(stream)["oversize"]


def test_duplicated_delimiters_and_zeros():
    f = wire.encode("ESTOP", 0x7E7E)
    dec = wire.Decoder()
    out = dec.feed(b"\x7e" * 5 + f + b"\x7e" * 3 + f + b"\x00" * 4 + f)
    assert [m.name for m in out] == ["ESTOP"] * 3
    assert dec.stats["malformed"] == 1 and dec.dropped() == 1


def reported(stream):
    """(name, id, seq, payload length) of every segment a firmware decoder reports but
    does not deliver: intact frames of unknown id, and intact frames of a known id with a
    payload length no version produces (reference classification above)."""
    out = []
    for part in stream.split(b"\x7e")[:-1]:
        if not part:
            continue
        kind = classify(part)
        body = ref_unstuff(part)
        if kind == "unknown":
            out.append(("UNKNOWN", body[0], body[1] | (body[2] << 8), len(body) - 7))
        elif kind == "malformed" and body is not None and len(body) >= 7 and ref_crc32(
                body[:-4]) == struct.unpack("<I", body[-4:])[0]:
            out.append(("MALFORMED", body[0], body[1] | (body[2] << 8), len(body) - 7))
    return out


def test_report_malformed_returns_intact_frames_of_wrong_length_and_still_counts():
    from protocol import framing
    for seed in range(25):
        rng = Rng(500 + seed)
        stream, intact = build(rng, 4 + rng.below(8))
        # intact frames (good CRC) whose payload was cut to a length no version produces
        extra = b""
        for _ in range(1 + rng.below(4)):
            m = schema.MESSAGES[rng.below(len(schema.MESSAGES))]
            size, short = LENGTHS[m.id]
            cuts = [k for k in range(size) if k not in short]
            if not cuts:
                continue
            plen = cuts[rng.below(len(cuts))]
            seq = rng.below(65536)
            extra += framing.seal(bytes([m.id, seq & 0xFF, seq >> 8]) + rng.bytes(plen))
        stream = extra + stream
        dec = wire.Decoder(report_unknown=True, report_malformed=True)
        out = []
        i = 0
        while i < len(stream):
            c = 1 + rng.below(60)
            out += dec.feed(stream[i:i + c])
            i += c
        got = [(m.name, m.msg_id, m.seq, getattr(m, "payload_len", None)) for m in out
               if m.name in ("UNKNOWN", "MALFORMED")]
        want = [r if r[0] == "MALFORMED" else r[:3] + (None,) for r in reported(stream)]
        assert got == want, (seed, got, want)
        for m in out:
            if m.name == "MALFORMED":
                assert m.expected_len == LENGTHS[m.msg_id][0] and m.nonfinite is None
        delivered = [(m.name, m.seq) for m in out if m.name not in ("UNKNOWN", "MALFORMED")]
        assert delivered == [(n, s) for n, s, _ in intact]
        counts = expected_counts(stream)
        for k in COUNTERS:
            assert dec.stats[k] == counts[k], (k, dec.stats, counts)
        assert len([g for g in got if g[0] == "MALFORMED"]) >= (1 if extra else 0)
