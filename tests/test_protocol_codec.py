"""Both codecs on generated messages: round trip, byte identity, encode errors naming the
field, non-finite reporting, minor-version compatibility and unknown ids."""
import math
import struct

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from protocol import host, schema, wire
from protocol.schema import Field, MessageDef

INT_RANGES = {"b": (-128, 127), "B": (0, 255), "h": (-32768, 32767), "H": (0, 65535),
              "i": (-2 ** 31, 2 ** 31 - 1), "I": (0, 2 ** 32 - 1)}

f32s = st.floats(width=32, allow_nan=False, allow_infinity=False)


def text_of(nbytes):
    chars = st.characters(blacklist_categories=("Cs",), blacklist_characters="\x00")
    return st.text(chars, max_size=nbytes).filter(lambda s: len(s.encode()) <= nbytes)


def field_strategy(f, floats=f32s):
    if f.wtype == "s":
        return text_of(f.count)
    if f.wtype in INT_RANGES:
        elem = st.integers(*INT_RANGES[f.wtype])
    else:
        elem = floats
    if f.count == 1:
        return elem
    return st.lists(elem, min_size=f.count, max_size=f.count)


def message_strategy(mdef, floats=f32s):
    return st.fixed_dictionaries({f.name: field_strategy(f, floats) for f in mdef.fields})


any_message = st.sampled_from(schema.MESSAGES).flatmap(
    lambda m: st.tuples(st.just(m), st.integers(0, 65535), message_strategy(m)))


def same(a, b):
    """Bit-exact float equality (NaN equals NaN, -0.0 differs from 0.0), lists == tuples."""
    if isinstance(a, (list, tuple)):
        return len(a) == len(b) and all(same(x, y) for x, y in zip(a, b))
    if isinstance(a, float):
        return struct.pack("<d", a) == struct.pack("<d", b) or (math.isnan(a) and math.isnan(b))
    return a == b


# ---- round trip and byte identity ---------------------------------------------------

@pytest.mark.parametrize("mdef", schema.MESSAGES, ids=[m.name for m in schema.MESSAGES])
@settings(max_examples=25)
@given(data=st.data())
def test_round_trip_every_message(mdef, data):
    fields = data.draw(message_strategy(mdef))
    seq = data.draw(st.integers(0, 65535))
    frame = wire.encode(mdef.name, seq, **fields)
    assert frame == host.build(mdef.name, seq, **fields)
    dec = wire.Decoder()
    (m,) = dec.feed(frame)
    assert (m.name, m.seq, m.frame_id, m.nonfinite) == (mdef.name, seq, mdef.id, None)
    for k, v in fields.items():
        assert same(getattr(m, k), v), k
    assert m.as_dict().keys() == fields.keys()
    c = host.parse(frame)
    assert (c.name, c.seq, c.msg_id) == (mdef.name, seq, mdef.id)
    for k, v in fields.items():
        assert same(c.fields[k], v), k


@given(any_message)
def test_construct_and_portable_are_byte_identical(msg):
    mdef, seq, fields = msg
    a = wire.encode(mdef.name, seq, **fields)
    b = host.build(mdef.name, seq, **fields)
    assert a == b
    # and the flat-value entry point produces the same frame
    c = wire.codec(mdef.name)
    flat = []
    for f in mdef.fields:
        v = fields[f.name]
        if f.wtype == "s":
            flat.append(v.encode())
        elif f.count > 1:
            flat.extend(v)
        else:
            flat.append(v)
    assert wire.encode_values(c, seq, flat) == a


@given(st.sampled_from(schema.MESSAGES).flatmap(
    lambda m: st.tuples(st.just(m), message_strategy(m, st.floats(width=32)))))
def test_any_float32_including_nonfinite_decodes_identically(msg):
    mdef, fields = msg
    frame = wire.encode(mdef.name, 5, **fields)
    assert frame == host.build(mdef.name, 5, **fields)
    (m,) = wire.Decoder().feed(frame)
    c = host.parse(frame)
    for k, v in fields.items():
        assert same(getattr(m, k), v) and same(c.fields[k], v), k
    assert m.nonfinite == c.nonfinite == first_nonfinite(mdef, fields)


def first_nonfinite(mdef, fields):
    for f in mdef.fields:
        if f.wtype != "f":
            continue
        vals = fields[f.name] if f.count > 1 else [fields[f.name]]
        for i, x in enumerate(vals):
            if not math.isfinite(x):
                return "%s[%d]" % (f.name, i) if f.count > 1 else f.name
    return None


@given(st.sampled_from([m for m in schema.MESSAGES if any(f.wtype == "f" for f in m.fields)])
       .flatmap(lambda m: st.tuples(st.just(m), message_strategy(m, st.floats(width=32)))))
def test_generic_bigint_nonfinite_path_matches(msg):
    """The MicroPython NaN/inf test (big-integer mask on raw bits) agrees with a scan."""
    mdef, fields = msg
    c = wire.codec(mdef.name)
    body = wire.framing.unstuff(wire.encode(mdef.name, 1, **fields)[1:-1])
    m = c._generic_decoder(body)
    assert m.nonfinite == first_nonfinite(mdef, fields)
    for k, v in fields.items():
        assert same(getattr(m, k), v)


def test_seq_is_taken_modulo_2_16():
    assert wire.encode("ARM", 65536) == wire.encode("ARM", 0) == host.build("ARM", 65536)
    assert wire.encode("ARM", -1) == wire.encode("ARM", 65535) == host.build("ARM", -1)


def test_feed_accepts_bytes_like():
    frame = wire.encode("PING", 3, nonce=9)
    for data in (bytearray(frame), memoryview(frame)):
        (m,) = wire.Decoder().feed(data)
        assert m.nonce == 9


def test_ack_msg_id_field_and_frame_id():
    (m,) = wire.Decoder().feed(wire.encode("ACK", 4, ack_seq=3, msg_id=0x02))
    assert m.name == "ACK" and m.msg_id == 0x02 and m.frame_id == 0x83
    assert m.as_dict() == {"ack_seq": 3, "msg_id": 2}
    assert "ACK" in repr(m)


# ---- non-finite floats ----------------------------------------------------------------

def pd(**over):
    f = dict(q_ref=[0.0] * 12, dq_ref=[0.0] * 12, kp=[5.0] * 12, kd=[0.1] * 12,
             tau_ff=[0.0] * 12)
    f.update(over)
    return f


@pytest.mark.parametrize("field,index,value", [
    ("q_ref", 0, float("nan")), ("kd", 5, float("inf")), ("tau_ff", 11, float("-inf")),
    ("kp", 3, float("nan"))])
def test_nonfinite_command_is_reported_with_the_field(field, index, value):
    vals = pd()[field]
    vals[index] = value
    dec = wire.Decoder()
    (m,) = dec.feed(wire.encode("JOINT_PD_COMMAND", 1, **pd(**{field: vals})))
    assert m.nonfinite == "%s[%d]" % (field, index)
    assert dec.stats["nonfinite"] == 1 and dec.stats["frames"] == 1
    assert host.parse(wire.encode("JOINT_PD_COMMAND", 1, **pd(**{field: vals}))).nonfinite == \
        m.nonfinite


def test_nonfinite_scalar_field():
    dec = wire.Decoder()
    (m,) = dec.feed(wire.encode("FAULT", 1, code=1, joint=2, value=float("inf"), tick=3))
    assert m.nonfinite == "value"
    (m,) = dec.feed(wire.encode("FAULT", 2, code=1, joint=2, value=1e30, tick=3))
    assert m.nonfinite is None
    assert dec.stats["nonfinite"] == 1


def test_first_nonfinite_in_schema_order():
    dec = wire.Decoder()
    (m,) = dec.feed(wire.encode("JOINT_PD_COMMAND", 1, **pd(
        kd=[0.0] * 11 + [float("nan")], q_ref=[0.0, float("inf")] + [0.0] * 10)))
    assert m.nonfinite == "q_ref[1]"


# ---- encode errors --------------------------------------------------------------------

TELEMETRY = dict(
    tick=1, timestamp_us=2, mode=3, status=4, last_cmd_seq=5, q=[0.0] * 12, dq=[0.0] * 12,
    current=[0.0] * 12, tau=[0.0] * 12, quat=[1.0, 0, 0, 0], gyro=[0.0] * 3, accel=[0.0] * 3,
    rx_frames=0, rx_crc_errors=0, rx_malformed=0, rx_oversize=0, rx_unknown=0, rx_rejected=0,
    rx_seq_gaps=0, tick_us_max=0, turn_ambiguous=0, can_fb_received=[0, 0],
    can_fb_missing=[0, 0])
HELLO_ACK = dict(proto_major=1, proto_minor=0, schema_hash=0, firmware_version="v",
                 board="b", joint_count=12, session_id=0, result=0)


def _without(d, k):
    d = dict(d)
    del d[k]
    return d


ENCODE_ERRORS = [
    ("TELEMETRY", _without(TELEMETRY, "gyro"), ["TELEMETRY", "gyro", "missing"]),
    ("TELEMETRY", dict(TELEMETRY, gyros=[0.0] * 3), ["TELEMETRY", "gyros", "unknown"]),
    ("TELEMETRY", dict(TELEMETRY, q=[0.0] * 11), ["TELEMETRY", "'q'", "12", "11"]),
    ("TELEMETRY", dict(TELEMETRY, q=[0.0] * 13), ["TELEMETRY", "'q'", "12", "13"]),
    ("TELEMETRY", dict(TELEMETRY, q=0.5), ["TELEMETRY", "'q'", "12"]),
    ("TELEMETRY", dict(TELEMETRY, mode=256), ["TELEMETRY", "'mode'", "256"]),
    ("TELEMETRY", dict(TELEMETRY, mode=-1), ["TELEMETRY", "'mode'", "-1"]),
    ("TELEMETRY", dict(TELEMETRY, last_cmd_seq=65536), ["'last_cmd_seq'", "65536"]),
    ("TELEMETRY", dict(TELEMETRY, tick=2 ** 32), ["'tick'", str(2 ** 32)]),
    ("TELEMETRY", dict(TELEMETRY, tick=1.5), ["'tick'", "1.5"]),
    ("TELEMETRY", dict(TELEMETRY, q=[0.0] * 11 + ["x"]), ["'q'", "x"]),
    ("FAULT", dict(code=1, joint=-129, value=0.0, tick=0), ["FAULT", "'joint'", "-129"]),
    ("FAULT", dict(code=1, joint=128, value=0.0, tick=0), ["'joint'", "128"]),
    ("HELLO_ACK", dict(HELLO_ACK, board="x" * 17), ["HELLO_ACK", "'board'", "17", "16"]),
    ("HELLO_ACK", dict(HELLO_ACK, board="\u00e9" * 9), ["'board'", "18"]),
    ("HELLO_ACK", dict(HELLO_ACK, board="a\x00b"), ["'board'", "NUL"]),
    ("HELLO_ACK", dict(HELLO_ACK, board=5), ["'board'"]),
    ("PING", dict(nonce=1, extra=2), ["PING", "extra", "unknown"]),
]


@pytest.mark.parametrize("name,fields,words", ENCODE_ERRORS,
                         ids=[" ".join(w) for _, _, w in ENCODE_ERRORS])
def test_encode_errors_name_the_field(name, fields, words):
    for codec_encode in (wire.encode, host.build):
        with pytest.raises(ValueError) as e:
            codec_encode(name, 1, **fields)
        for w in words:
            assert w in str(e.value), (codec_encode, str(e.value))


def test_encode_unknown_message():
    with pytest.raises(ValueError, match="NOPE"):
        wire.encode("NOPE", 1)
    with pytest.raises(ValueError, match="NOPE"):
        host.build("NOPE", 1)
    with pytest.raises(ValueError, match="NOPE"):
        wire.codec("NOPE")


def test_encode_values_errors_name_the_field():
    c = wire.codec("FAULT")
    with pytest.raises(ValueError, match="'joint'"):
        wire.encode_values(c, 1, [1, 300, 0.0, 0])
    with pytest.raises(ValueError, match="needs 4 values"):
        wire.encode_values(c, 1, [1, 2, 0.0])
    c = wire.codec("TORQUE_COMMAND")
    with pytest.raises(ValueError, match=r"'tau'\[4\]"):
        wire.encode_values(c, 1, [0.0] * 4 + ["bad"] + [0.0] * 7)


def test_micropython_style_int_check_catches_what_struct_would_wrap():
    """On MicroPython struct wraps silently, so encode checks int ranges itself; the
    generated check is exercised here on CPython too."""
    c = wire.codec("TELEMETRY")
    chk = c._generate_int_check()
    flat = wire._flatten(c, TELEMETRY)
    assert chk(flat) and c._generic_int_check(flat)
    for i, lo, hi, _ in c.int_slots:
        for bad in (lo - 1, hi + 1):
            v = list(flat)
            v[i] = bad
            assert not chk(v) and not c._generic_int_check(v)
            assert "does not fit" in str(wire._locate_pack_error(c, v))


# ---- minor-version compatibility ------------------------------------------------------

def variant_messages():
    """Protocol 1.2 seen from 1.0: PING gained ``extra`` (since=1) and ``more`` (since=2);
    TELEMETRY gained ``temp`` (since=1, 12 floats)."""
    out = []
    for m in schema.MESSAGES:
        fields = m.fields
        if m.name == "PING":
            fields = fields + (Field("extra", "f", 1, "", "", since=1),
                               Field("more", "H", 1, "", "", since=2))
        if m.name == "TELEMETRY":
            fields = fields + (Field("temp", "f", 12, "degC", "", since=1),)
        out.append(MessageDef(m.id, m.name, m.direction, fields, m.doc))
    return tuple(out)


VARIANT = variant_messages()
NEW_CODECS = wire.build_codecs(VARIANT)[0]
NEW_HOST = host.HostCodec(VARIANT)


def test_old_decoder_ignores_appended_fields():
    new_frame = wire.encode_values(NEW_CODECS["PING"], 9, [77, 2.5, 1000])
    assert new_frame == NEW_HOST.build("PING", 9, nonce=77, extra=2.5, more=1000)
    dec = wire.Decoder()
    (m,) = dec.feed(new_frame)
    assert m.nonce == 77 and not hasattr(m, "extra") and dec.stats["malformed"] == 0
    assert host.parse(new_frame).fields == {"nonce": 77}
    tel = dict(TELEMETRY, temp=[40.0] * 12)
    new_tel = NEW_HOST.build("TELEMETRY", 3, **tel)
    (m,) = dec.feed(new_tel)
    assert m.tick == 1 and m.quat == (1.0, 0.0, 0.0, 0.0) and not hasattr(m, "temp")


def test_new_decoder_reads_zero_from_an_old_sender():
    old = wire.encode("PING", 9, nonce=77)
    dec = wire.Decoder(messages=VARIANT)
    (m,) = dec.feed(old)
    assert (m.nonce, m.extra, m.more) == (77, 0.0, 0)
    assert m.as_dict() == {"nonce": 77, "extra": 0.0, "more": 0}
    c = NEW_HOST.parse(old)
    assert dict(c.fields) == {"nonce": 77, "extra": 0.0, "more": 0}
    # a 1.1 sender (extra but not more): more reads zero
    ping_1_1 = [m for m in VARIANT if m.name == "PING"][0]
    ping_1_1 = MessageDef(ping_1_1.id, "PING", ping_1_1.direction, ping_1_1.fields[:2])
    mid = wire.encode_values(wire.Codec(ping_1_1), 10, [5, -1.5])
    (m,) = dec.feed(mid)
    assert (m.nonce, m.extra, m.more) == (5, -1.5, 0)
    (m,) = dec.feed(wire.encode("TELEMETRY", 4, **TELEMETRY))
    assert m.temp == (0.0,) * 12 and m.tick == 1
    assert dec.stats["frames"] == 3 and dec.dropped() == 0


def test_new_decoder_refuses_a_length_no_version_produces():
    # PING payload of 5 bytes: between base (4) and the 1.1 boundary (8)
    body = bytes([0x08]) + (1).to_bytes(2, "little") + bytes(5)
    frame = wire.framing.seal(body)
    dec = wire.Decoder(messages=VARIANT)
    assert dec.feed(frame) == [] and dec.stats["malformed"] == 1
    with pytest.raises(host.FrameError, match="payload of 5 bytes"):
        NEW_HOST.parse(frame)


def test_schema_hash_changes_with_any_definition():
    base = schema.canonical_text()
    assert "PING" in base and "nonce:I:1::0;" in base
    assert schema.schema_hash() == (__import__("binascii").crc32(base.encode()) & 0xFFFFFFFF)


# ---- unknown ids ----------------------------------------------------------------------

def test_unknown_id_is_counted_and_optionally_returned():
    frame = wire.framing.seal(bytes([0x7F, 0x34, 0x12, 1, 2, 3]))
    dec = wire.Decoder()
    assert dec.feed(frame) == [] and dec.stats["unknown"] == 1
    dec = wire.Decoder(report_unknown=True)
    (m,) = dec.feed(frame + wire.encode("ARM", 5))[:1]
    assert (m.name, m.seq, m.msg_id) == ("UNKNOWN", 0x1234, 0x7F)
    assert dec.stats["unknown"] == 1 and dec.stats["frames"] == 1
    # an old decoder sees a message added by a newer minor as unknown, not as an error
    assert wire.Decoder(messages=schema.MESSAGES[:3]).feed(wire.encode("TELEMETRY", 1,
                                                                          **TELEMETRY)) == []


def test_codec_rejects_bad_tables():
    with pytest.raises(ValueError, match="reserved"):
        wire.build_codecs([MessageDef(0x40, "X", "", (Field("seq", "H"),))])
    with pytest.raises(ValueError, match="MAX_PAYLOAD"):
        wire.build_codecs([MessageDef(0x40, "X", "", (Field("big", "f", 200),))])
    with pytest.raises(ValueError, match="duplicate"):
        wire.build_codecs([MessageDef(0x40, "X", "", ()), MessageDef(0x40, "Y", "", ())])
