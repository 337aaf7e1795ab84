"""Golden vectors (tests/vectors/protocol_golden.json, computed from the spec arithmetic by
tests/vectors/make_protocol_golden.py): the construct codec decodes them to the stated values,
encodes the stated values to the stated bytes and refuses the rejects. The portable codec's
golden tests are tests/portable/test_protocol_portable_golden.py (CPython and MicroPython)."""
import json
import math
import os
import sys

import pytest

from protocol import host, schema, wire

HERE = os.path.dirname(os.path.abspath(__file__))
VECTORS = os.path.join(HERE, "vectors", "protocol_golden.json")
sys.path.insert(0, os.path.join(HERE, "vectors"))
import make_protocol_golden as ref  # noqa: E402

with open(VECTORS) as _fh:
    GOLDEN = json.load(_fh)


def _value(x):
    if isinstance(x, list):
        return [_value(v) for v in x]
    if x in ("nan", "inf", "-inf"):
        return float(x)
    return x


def _fields(v):
    return {k: _value(x) for k, x in v["fields"].items()}


def _same(a, b):
    """Equality with NaN == NaN and -0.0 distinct from 0.0 (bit-level float equality)."""
    if isinstance(a, (list, tuple)):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    if isinstance(a, float) or isinstance(b, float):
        if math.isnan(a) or math.isnan(b):
            return math.isnan(a) and math.isnan(b)
        return a == b and math.copysign(1.0, a) == math.copysign(1.0, b)
    return a == b


def _ids(entries):
    return ["%s-%d-%s" % (v["name"], v["seq"], v["note"][:20]) for v in entries]


def test_vector_file_is_what_the_generator_writes():
    with open(VECTORS) as fh:
        assert fh.read() == ref.render(), "run python tests/vectors/make_protocol_golden.py"


def test_vectors_match_this_schema():
    assert GOLDEN["schema_hash"] == schema.schema_hash()
    assert GOLDEN["protocol"] == [schema.PROTOCOL_MAJOR, schema.PROTOCOL_MINOR]
    covered = set(v["name"] for v in GOLDEN["vectors"])
    assert covered == set(m.name for m in schema.MESSAGES)


def test_vectors_cover_the_hard_cases():
    frames = [bytes.fromhex(v["frame"]) for v in GOLDEN["vectors"]]
    assert any(b"\x7d\x5e" in f for f in frames) and any(b"\x7d\x5d" in f for f in frames)
    assert any(v["seq"] == 65535 for v in GOLDEN["vectors"])
    assert any(v["fields"].get("joint") == -128 for v in GOLDEN["vectors"])
    # a 0x7E/0x7D inside the CRC bytes
    crc_stuffed = False
    for f in frames:
        body = ref.ref_unstuff(f[1:-1])
        crc = body[-4:]
        if 0x7E in crc or 0x7D in crc:
            crc_stuffed = True
    assert crc_stuffed


@pytest.mark.parametrize("v", GOLDEN["vectors"], ids=_ids(GOLDEN["vectors"]))
def test_construct_builds_golden(v):
    assert host.build(v["name"], v["seq"], **_fields(v)).hex() == v["frame"]


@pytest.mark.parametrize("v", GOLDEN["vectors"] + GOLDEN["decode_only"],
                         ids=_ids(GOLDEN["vectors"] + GOLDEN["decode_only"]))
def test_construct_parses_golden(v):
    frame = bytes.fromhex(v["frame"])
    for data in (frame, frame[1:-1]):      # with and without flags
        c = host.parse(data)
        assert (c.name, c.seq, c.msg_id) == (v["name"], v["seq"], v["msg_id"])
        assert list(c.fields.keys()) == [f.name for f in schema.BY_NAME[v["name"]].fields]
        for k, x in _fields(v).items():
            assert _same(c.fields[k], x), k
        assert c.nonfinite == v["nonfinite"]


@pytest.mark.parametrize("r", GOLDEN["rejects"], ids=[r["note"] for r in GOLDEN["rejects"]])
def test_construct_refuses_rejects(r):
    with pytest.raises(host.FrameError):
        host.parse(bytes.fromhex(r["frame"]))


def test_unknown_reject_is_reported_when_asked():
    r = [r for r in GOLDEN["rejects"] if r["counter"] == "unknown"][0]
    dec = wire.Decoder(report_unknown=True)
    out = dec.feed(bytes.fromhex(r["frame"]))
    assert len(out) == 1 and out[0].name == "UNKNOWN"
    assert (out[0].msg_id, out[0].frame_id, out[0].seq) == (0x7F, 0x7F, 6)
    assert dec.stats["unknown"] == 1 and dec.stats["frames"] == 0


def test_micropython_whole_frame_path_matches_segment_path():
    """Decoder._whole_frame (the MicroPython fast path: no body copy, CRC over a
    memoryview, decode at offset 1) classifies and decodes like _segment."""
    frames = [bytes.fromhex(v["frame"]) for v in GOLDEN["vectors"] + GOLDEN["decode_only"]]
    frames += [bytes.fromhex(r["frame"]) for r in GOLDEN["rejects"]]
    a = wire.Decoder(report_unknown=True)
    b = wire.Decoder(report_unknown=True)
    for f in frames:
        ma = a._whole_frame(f, len(f))
        mb = b._segment(f[1:-1])
        assert (ma is None) == (mb is None)
        if ma is not None:
            assert (ma.name, ma.seq, ma.nonfinite) == (mb.name, mb.seq, mb.nonfinite)
            assert repr(ma) == repr(mb)
    assert a.stats == b.stats
