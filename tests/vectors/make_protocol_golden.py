"""Generate ``protocol_golden.json``: golden frames of the Pupper protocol from the spec.

The bytes are computed here from the specification arithmetic alone, independently of
``protocol.wire`` and ``protocol.host``: explicit little-endian ``int.to_bytes``, ``struct``
only for the IEEE float32 bit pattern, a bitwise CRC-32 and a byte-by-byte RFC 1662
stuffing loop written below. Only the field table (names, wire types, counts, ids) comes
from ``protocol.schema``, which is the specification.

    frame = 0x7E | stuff( msg_id u8 | seq u16 LE | payload | crc32(msg_id..payload) u32 LE ) | 0x7E

Run ``python tests/vectors/make_protocol_golden.py`` to rewrite the file (only when the
schema changes, and review the diff), ``--check`` to verify the checked-in file.
"""
import json
import math
import os
import struct
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(os.path.dirname(HERE))
OUT = os.path.join(HERE, "protocol_golden.json")

FLAG = 0x7E
ESCAPE = 0x7D
MAX_STUFFED = 2 * (3 + 4 + 512)

INT_SIZES = {"b": 1, "B": 1, "h": 2, "H": 2, "i": 4, "I": 4, "l": 4, "L": 4, "q": 8, "Q": 8}


# ---- reference arithmetic --------------------------------------------------------------

def ref_crc32(data):
    """CRC-32/IEEE, bit by bit: reflected polynomial 0xEDB88320, init and xorout 0xFFFFFFFF."""
    crc = 0xFFFFFFFF
    for byte in data:
        crc ^= byte
        for _ in range(8):
            if crc & 1:
                crc = (crc >> 1) ^ 0xEDB88320
            else:
                crc >>= 1
    return crc ^ 0xFFFFFFFF


assert ref_crc32(b"123456789") == 0xCBF43926  # the standard check value


def _make_table():
    table = []
    for n in range(256):
        c = n
        for _ in range(8):
            c = (c >> 1) ^ 0xEDB88320 if c & 1 else c >> 1
        table.append(c)
    return table


_TABLE = _make_table()


def ref_crc32_fast(data):
    """The same CRC-32 by table lookup (for tests that check many frames)."""
    crc = 0xFFFFFFFF
    for byte in data:
        crc = _TABLE[(crc ^ byte) & 0xFF] ^ (crc >> 8)
    return crc ^ 0xFFFFFFFF


assert ref_crc32_fast(b"123456789") == 0xCBF43926


def ref_stuff(body):
    out = bytearray()
    for b in body:
        if b == FLAG or b == ESCAPE:
            out.append(ESCAPE)
            out.append(b ^ 0x20)
        else:
            out.append(b)
    return bytes(out)


def ref_unstuff(seg):
    """None when a raw flag or an escape not followed by 0x5D/0x5E is present."""
    out = bytearray()
    i = 0
    while i < len(seg):
        b = seg[i]
        if b == FLAG:
            return None
        if b == ESCAPE:
            if i + 1 >= len(seg) or seg[i + 1] not in (0x5D, 0x5E):
                return None
            out.append(seg[i + 1] ^ 0x20)
            i += 2
        else:
            out.append(b)
            i += 1
    return bytes(out)


def f32(x):
    """The float32 nearest to x, as a Python float (values in vectors are float32)."""
    return struct.unpack("<f", struct.pack("<f", x))[0]


def value_bytes(wtype, count, value):
    if wtype == "s":
        raw = value.encode("utf-8")
        assert len(raw) <= count and b"\x00" not in raw
        return raw + bytes(count - len(raw))
    values = value if count > 1 else [value]
    assert len(values) == count
    out = b""
    for v in values:
        if wtype in INT_SIZES:
            out += int(v).to_bytes(INT_SIZES[wtype], "little", signed=wtype.islower())
        elif wtype == "f":
            out += struct.pack("<f", v)
        elif wtype == "d":
            out += struct.pack("<d", v)
        else:
            raise ValueError(wtype)
    return out


def body_bytes(msg_id, seq, payload):
    return bytes([msg_id]) + seq.to_bytes(2, "little") + payload


def seal(body):
    return bytes([FLAG]) + ref_stuff(body + ref_crc32(body).to_bytes(4, "little")) + bytes([FLAG])


def payload_of(mdef, fields):
    return b"".join(value_bytes(f.wtype, f.count, fields[f.name]) for f in mdef.fields)


def to_json_value(f, v):
    """Floats as JSON numbers; non-finite ones as the strings "nan", "inf", "-inf"."""
    if f.wtype == "s":
        return v
    if f.wtype in "fd":
        vals = v if f.count > 1 else [v]
        out = []
        for x in vals:
            if math.isnan(x):
                out.append("nan")
            elif math.isinf(x):
                out.append("inf" if x > 0 else "-inf")
            else:
                out.append(x)
        return out if f.count > 1 else out[0]
    return list(v) if f.count > 1 else v


# ---- the vectors ----------------------------------------------------------------------

def ramp(start, step, n=12):
    return [f32(start + step * i) for i in range(n)]


# float32 values whose bit patterns contain 0x7E / 0x7D bytes
F_7E7D = struct.unpack("<f", bytes([0x7E, 0x7D, 0x7E, 0x3F]))[0]      # ~0.9941
F_7D7E = struct.unpack("<f", bytes([0x7D, 0x7E, 0x7D, 0xBE]))[0]      # ~-0.2475
F_BIG = f32(3.0e38)
F_TINY = struct.unpack("<f", bytes([1, 0, 0, 0]))[0]                   # smallest subnormal


def config_fields():
    return dict(
        watchdog_timeout_ms=100, damping_timeout_ms=2000, feedback_timeout_ms=25,
        telemetry_decimation=2, current_limit_a=f32(7.0),
        q_min=[f32(-x) for x in (0.6, 1.5, 2.8) * 4], q_max=[f32(x) for x in (0.6, 1.5, 0.1) * 4],
        kp_max=f32(40.0), kd_max=f32(2.0), cart_kp_max=f32(2000.0), cart_kd_max=f32(50.0),
        damping_kd=f32(0.5), zero_offset=ramp(-0.25, 0.046875))


def telemetry_fields():
    return dict(
        tick=123456789, timestamp_us=0xFFFFFFFF, mode=3, status=0x0801, last_cmd_seq=65535,
        q=ramp(-1.0, 0.125), dq=ramp(3.5, -0.5), current=ramp(-6.0, 1.0),
        tau=[F_7E7D, F_7D7E] * 6, quat=[f32(0.5), f32(-0.5), f32(0.5), f32(-0.5)],
        gyro=[f32(0.01), f32(-0.02), f32(0.03)], accel=[f32(0.0), f32(0.0), f32(9.81)],
        rx_frames=1000, rx_crc_errors=3, rx_malformed=2, rx_oversize=1, rx_unknown=0x7E7E7E7E,
        rx_rejected=0x7D7D7D7D, rx_seq_gaps=4, tick_us_max=987,
        turn_ambiguous=0x7E, can_fb_received=[52016, 0x7D7E7D7E], can_fb_missing=[1, 0])


def vector_specs(schema):
    """(name, seq, fields, note) of every golden vector."""
    inf = float("inf")
    specs = [
        ("HELLO", 0, dict(proto_major=1, proto_minor=0, session_id=0x12345678,
                          schema_hash=0xDEADBEEF), "seq 0"),
        ("HELLO", 1, dict(proto_major=255, proto_minor=255, session_id=0xFFFFFFFF,
                          schema_hash=0), "u8/u32 maxima"),
        ("ARM", 1, {}, "empty payload"),
        ("DISARM", 65535, {}, "seq 65535 (wrap point)"),
        ("ESTOP", 0x7E7E, {}, "seq bytes are flags: stuffed"),
        ("CLEAR_ESTOP", 0x7D7D, {}, "seq bytes are escapes: stuffed"),
        ("SET_CONFIG", 42, dict(config_fields(), persist=1), "realistic configuration"),
        ("GET_CONFIG", 43, {}, ""),
        ("PING", 0x7E7D, dict(nonce=0x7E7D7E7D), "flags and escapes in seq and payload"),
        ("PING", 2, dict(nonce=0), ""),
        ("TORQUE_COMMAND", 100, dict(tau=[f32(x) for x in (
            0.0, -0.0, 1.0, -1.0, 0.5, -2.5, F_7E7D, F_7D7E, F_BIG, -F_BIG, F_TINY, 1e-3)]),
         "signed zeros, float32 extremes, 0x7E/0x7D inside floats"),
        ("JOINT_PD_COMMAND", 101, dict(q_ref=ramp(-0.3, 0.05), dq_ref=[f32(0.0)] * 12,
                                       kp=[f32(6.0)] * 12, kd=[f32(0.25)] * 12,
                                       tau_ff=ramp(0.1, -0.02)), "typical PD command"),
        ("JOINT_PD_COMMAND", 102, dict(q_ref=[f32(0.0)] * 12, dq_ref=[f32(0.0)] * 12,
                                       kp=[f32(6.0)] * 3 + [inf] + [f32(6.0)] * 8,
                                       kd=[f32(0.25)] * 12, tau_ff=[-inf] + [f32(0.0)] * 11),
         "non-finite: decoders report kp[3]"),
        ("CARTESIAN_IMPEDANCE_COMMAND", 103, dict(
            r_ref=[f32(x) for x in (0.1, -0.08, -0.15, 0.1, 0.08, -0.15,
                                    -0.1, -0.08, -0.15, -0.1, 0.08, -0.15)],
            v_ref=ramp(-0.6, 0.1), f_ff=[f32(0.0), f32(0.0), f32(-5.2)] * 4,
            kp=[f32(400.0)] * 12, kd=[f32(8.0)] * 12), "four feet, body frame"),
        ("HELLO_ACK", 0, dict(proto_major=1, proto_minor=0, schema_hash=0xCAFEF00D,
                              firmware_version="0.1.0", board="teensy41", joint_count=12,
                              session_id=0x12345678, result=0), "strings"),
        ("HELLO_ACK", 1, dict(proto_major=2, proto_minor=7, schema_hash=0x7E7E7D7D,
                              firmware_version="0123456789abcdef", board="b\u00f6ard-\u00b5C~}",
                              joint_count=12, session_id=1, result=5),
         "max-length string, UTF-8, '~' and '}' (0x7E, 0x7D) in a string"),
        ("HELLO_ACK", 2, dict(proto_major=1, proto_minor=0, schema_hash=1, firmware_version="",
                              board="", joint_count=0, session_id=0, result=0), "empty strings"),
        ("TELEMETRY", 65535, telemetry_fields(), "full telemetry, seq 65535"),
        ("ACK", 7, dict(ack_seq=65535, msg_id=0x02), ""),
        ("NACK", 8, dict(ack_seq=0x7E7E, msg_id=0x11, code=3,
                         detail="kp[3]=1e+09 > kp_max 40 Nm/rad!!"),
         "max-length detail (32 bytes)"),
        ("NACK", 9, dict(ack_seq=1, msg_id=0x7F, code=1, detail=""), "empty detail"),
        ("FAULT", 10, dict(code=3, joint=-1, value=f32(0.0), tick=0), "joint -1"),
        ("FAULT", 11, dict(code=5, joint=-128, value=f32(-10.5), tick=0xFFFFFFFF), "int8 min"),
        ("FAULT", 12, dict(code=6, joint=127, value=f32(85.25), tick=5), "int8 max"),
        ("PONG", 13, dict(nonce=0x7E7D7E7D, ack_seq=0x7E7D, timestamp_us=4000000000, tick=0x7D),
         ""),
        ("CONFIG", 14, dict(config_fields(), ack_seq=43), ""),
    ]
    # A PING whose CRC bytes contain a flag/escape (the first such nonce).
    m = schema.BY_NAME["PING"]
    nonce = 0
    while True:
        body = body_bytes(m.id, 3, value_bytes("I", 1, nonce))
        crc = ref_crc32(body).to_bytes(4, "little")
        if FLAG in crc or ESCAPE in crc:
            break
        nonce += 1
    specs.append(("PING", 3, dict(nonce=nonce), "0x7E/0x7D inside the CRC: stuffed"))
    return specs


def nonfinite_of(mdef, fields):
    for f in mdef.fields:
        if f.wtype not in "fd":
            continue
        vals = fields[f.name] if f.count > 1 else [fields[f.name]]
        for i, x in enumerate(vals):
            if not math.isfinite(x):
                return ("%s[%d]" % (f.name, i)) if f.count > 1 else f.name
    return None


def entry(mdef, seq, fields, frame, note):
    return {
        "name": mdef.name, "msg_id": mdef.id, "seq": seq,
        "fields": {f.name: to_json_value(f, fields[f.name]) for f in mdef.fields},
        "nonfinite": nonfinite_of(mdef, fields),
        "frame": frame.hex(), "note": note,
    }


def generate():
    sys.path.insert(0, ROOT)
    from protocol import schema
    vectors = []
    for name, seq, fields, note in vector_specs(schema):
        m = schema.BY_NAME[name]
        frame = seal(body_bytes(m.id, seq, payload_of(m, fields)))
        vectors.append(entry(m, seq, fields, frame, note))
    names = set(v["name"] for v in vectors)
    missing = [m.name for m in schema.MESSAGES if m.name not in names]
    assert not missing, "no vector for %s" % missing

    decode_only = []
    ping = schema.BY_NAME["PING"]
    # A newer minor version appended 6 bytes to PING: an old decoder ignores them.
    payload = value_bytes("I", 1, 77) + bytes([1, 2, 3, 0x7E, 0x7D, 6])
    decode_only.append(entry(ping, 20, dict(nonce=77), seal(body_bytes(ping.id, 20, payload)),
                             "6 appended bytes from a newer minor version are ignored"))
    # A TELEMETRY of an older minor version (1.0: without the fields appended in 1.1): a
    # newer decoder reads the appended fields as zero.
    tele = schema.BY_NAME["TELEMETRY"]
    fields = telemetry_fields()
    base = [f for f in tele.fields if f.since == 0]
    payload = b"".join(value_bytes(f.wtype, f.count, fields[f.name]) for f in base)
    for f in tele.fields:
        if f.since:
            fields[f.name] = [0] * f.count if f.count > 1 else 0
    decode_only.append(entry(tele, 22, fields, seal(body_bytes(tele.id, 22, payload)),
                             "TELEMETRY of protocol 1.0: the fields of 1.1 read as zero"))
    jpd = schema.BY_NAME["JOINT_PD_COMMAND"]
    fields = dict(q_ref=[f32(0.0)] * 12, dq_ref=[f32(0.0)] * 12,
                  kp=[f32(1.0)] * 12, kd=[f32(0.1)] * 12, tau_ff=[f32(0.0)] * 12)
    nan_bits = (0x7FC00001).to_bytes(4, "little")
    payload = payload_of(jpd, fields)
    off = 4 * (24 + 12 + 7)                          # kd[7]
    payload = payload[:off] + nan_bits + payload[off + 4:]
    fields["kd"][7] = float("nan")
    decode_only.append(entry(jpd, 21, fields, seal(body_bytes(jpd.id, 21, payload)),
                             "a NaN (payload bits 0x7FC00001) in kd[7]"))

    rejects = []
    good = bytes.fromhex(vectors[8]["frame"])        # PING, stuffed
    body = body_bytes(ping.id, 5, value_bytes("I", 1, 1234))
    sealed = body + ref_crc32(body).to_bytes(4, "little")
    bad_crc = sealed[:-1] + bytes([sealed[-1] ^ 0x01])
    rejects.append({"frame": (bytes([FLAG]) + ref_stuff(bad_crc) + bytes([FLAG])).hex(),
                    "counter": "crc_errors", "note": "last CRC bit flipped"})
    flipped = bytearray(sealed)
    flipped[4] ^= 0x80
    rejects.append({"frame": (bytes([FLAG]) + ref_stuff(bytes(flipped)) + bytes([FLAG])).hex(),
                    "counter": "crc_errors", "note": "payload bit flipped"})
    assert b"\x7d\x5e" in good
    rejects.append({"frame": good.replace(b"\x7d\x5e", b"\x7d\x00", 1).hex(),
                    "counter": "malformed", "note": "escape followed by 0x00"})
    rejects.append({"frame": (bytes([FLAG]) + ref_stuff(sealed) + b"\x7d\x7e").hex(),
                    "counter": "malformed", "note": "escape at the end"})
    rejects.append({"frame": "7e" + "080100000000" + "7e", "counter": "malformed",
                    "note": "6 bytes: shorter than header + CRC"})
    unk = body_bytes(0x7F, 6, b"\x01\x02")
    rejects.append({"frame": seal(unk).hex(), "counter": "unknown",
                    "note": "intact frame, id 0x7F is not in the schema"})
    short = body_bytes(ping.id, 7, b"\x01\x02\x03")
    rejects.append({"frame": seal(short).hex(), "counter": "malformed",
                    "note": "intact CRC, PING payload of 3 bytes (needs 4)"})
    tq = schema.BY_NAME["TORQUE_COMMAND"]
    rejects.append({"frame": seal(body_bytes(tq.id, 8, b"")).hex(), "counter": "malformed",
                    "note": "intact CRC, empty TORQUE_COMMAND payload"})
    rejects.append({"frame": "7e" + "00" * (MAX_STUFFED + 1) + "7e", "counter": "oversize",
                    "note": "segment longer than the bound"})

    for spec in vectors:
        if spec["name"] == "NACK" and spec["note"].startswith("max"):
            assert len(spec["fields"]["detail"].encode()) == 32
        if spec["note"].startswith("max-length string"):
            assert len(spec["fields"]["firmware_version"].encode()) == 16
    from protocol.schema import PROTOCOL_MAJOR, PROTOCOL_MINOR, schema_hash
    return {
        "about": "Golden frames of the Pupper protocol, computed from the spec arithmetic by "
                 "tests/vectors/make_protocol_golden.py (not by the codecs). Frames are hex "
                 "with both 0x7E flags. Non-finite floats are the strings nan/inf/-inf. "
                 "'vectors' must decode to 'fields' and encode to 'frame'; 'decode_only' "
                 "must decode to 'fields'; 'rejects' must be dropped and counted in "
                 "'counter'.",
        "protocol": [PROTOCOL_MAJOR, PROTOCOL_MINOR],
        "schema_hash": schema_hash(),
        "vectors": vectors,
        "decode_only": decode_only,
        "rejects": rejects,
    }


def render():
    return json.dumps(generate(), indent=1, sort_keys=False) + "\n"


def main(argv):
    text = render()
    if "--check" in argv:
        with open(OUT) as fh:
            ok = fh.read() == text
        print("up to date" if ok else
              "OUT OF DATE: run python tests/vectors/make_protocol_golden.py")
        return 0 if ok else 1
    with open(OUT, "w") as fh:
        fh.write(text)
    print("wrote %s" % OUT)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
