"""Host link of the firmware core: handshake, requests, NACK rules, counters, telemetry."""
import struct

from _fw_fakes import ZEROS, Rig, stance_r
from firmware_py import FIRMWARE_VERSION
from firmware_py import config as C
from firmware_py.interfaces import MemoryStore
from protocol import framing, schema, wire


def test_hello_ack_fields():
    r = Rig()
    r.run(2)
    a = r.hello()
    assert a.result == schema.ERR_OK and a.session_id == 0x1234
    assert a.proto_major == schema.PROTOCOL_MAJOR and a.proto_minor == schema.PROTOCOL_MINOR
    assert a.schema_hash == schema.schema_hash()
    assert a.firmware_version == FIRMWARE_VERSION and a.board == "test-rig"
    assert a.joint_count == 12
    assert r.core.link.session


def test_hello_version_rules():
    r = Rig()
    r.run(2)
    a = r.hello(major=schema.PROTOCOL_MAJOR + 1)
    assert a.result == schema.ERR_VERSION_MISMATCH
    assert not r.core.link.session
    ok, bad, _ = r.arm(expect_ok=False)
    assert bad and bad[0].code == schema.ERR_WRONG_STATE and "HELLO" in bad[0].detail
    # same major, newer minor with its own schema: accepted (append-only rule)
    a = r.hello(minor=schema.PROTOCOL_MINOR + 1, hash_=0xDEADBEEF)
    assert a.result == schema.ERR_OK and r.core.link.session
    # same major.minor but another schema: two builds of one version disagree -> refused
    a = r.hello(hash_=(schema.schema_hash() + 1) & 0xFFFFFFFF)
    assert a.result == schema.ERR_VERSION_MISMATCH and not r.core.link.session


def test_ping_pong_and_get_config():
    r = Rig(telemetry_decimation=1000)
    r.run(5)
    r.out()
    seq = r.send("PING", nonce=0xCAFEF00D)
    r.run(1)
    p = r.named(r.out(), "PONG")
    assert len(p) == 1
    p = p[0]
    assert p.nonce == 0xCAFEF00D and p.ack_seq == seq
    assert p.tick == 6 and p.timestamp_us == 5000
    seq = r.send("GET_CONFIG")
    r.run(1)
    c = r.named(r.out(), "CONFIG")[0]
    assert c.ack_seq == seq and c.watchdog_timeout_ms == 50
    assert c.telemetry_decimation == 1000
    for j in range(12):
        assert abs(c.zero_offset[j] - r.plant.mount[j]) < 1e-6


def _frame(msg_id, seq, payload=b""):
    return framing.seal(bytes([msg_id, seq & 0xFF, seq >> 8]) + payload)


def test_unknown_and_wrong_direction_nacked():
    r = Rig()
    r.run(2)
    r.out()
    r.send_raw(_frame(0x42, 77, b"\x01\x02"))
    r.send_raw(wire.encode("PONG", 78, nonce=1, ack_seq=2, timestamp_us=3, tick=4))
    r.run(1)
    n = r.named(r.out(), "NACK")
    assert len(n) == 2, n
    assert n[0].ack_seq == 77 and n[0].msg_id == 0x42 and n[0].code == schema.ERR_UNKNOWN_MESSAGE
    assert "0x42" in n[0].detail
    assert n[1].ack_seq == 78 and n[1].code == schema.ERR_UNKNOWN_MESSAGE
    assert "PONG" in n[1].detail
    r.run(1)
    t = r.telemetry()
    assert t.rx_unknown == 1 and t.rx_rejected == 2


def test_non_finite_command_nacked_previous_stays():
    r = Rig()
    r.start()
    q = [0.0] * 12
    r.jpd(q, kp=2.0)
    r.run(5)
    r.out()
    before = list(r.core.current_cmd)
    kp = [2.0] * 12
    kp[3] = float("nan")
    seq = r.send("JOINT_PD_COMMAND", q_ref=[0.3] * 12, dq_ref=ZEROS, kp=kp, kd=[0.05] * 12,
                 tau_ff=ZEROS)
    r.run(1)
    n = r.named(r.out(), "NACK")
    assert len(n) == 1 and n[0].ack_seq == seq and n[0].code == schema.ERR_NON_FINITE
    assert n[0].detail == "kp[3]=nan", n[0].detail
    assert r.core.mode == schema.MODE_JOINT_PD
    assert tuple(r.core._p_q) == tuple([0.0] * 12)   # the q_ref of the refused one is unused
    tau_inf = [0.0] * 12
    tau_inf[11] = float("-inf")
    seq = r.torque(tau_inf)
    r.run(1)
    n = r.named(r.out(), "NACK")
    assert n[0].code == schema.ERR_NON_FINITE and n[0].detail == "tau[11]=-inf"
    assert r.core.mode == schema.MODE_JOINT_PD
    for j in range(12):
        assert abs(r.core.current_cmd[j] - before[j]) < 0.5


def test_short_payload_nacked_malformed_previous_stays():
    # a motion command with a good CRC but a cut payload is answered (NACK MALFORMED with
    # the sizes; the NACK's msg_id names the message) and still counted in rx_malformed;
    # the command in force stays
    r = Rig()
    r.start()
    r.torque([0.125] * 12)
    r.run(3)
    r.out()
    sizes = {}
    for name in ("TORQUE_COMMAND", "JOINT_PD_COMMAND", "CARTESIAN_IMPEDANCE_COMMAND",
                 "SET_CONFIG", "PING"):
        sizes[name] = wire.codec(name).size
    assert sizes["TORQUE_COMMAND"] == 48 and sizes["JOINT_PD_COMMAND"] == 240
    k = 0
    for name in sizes:
        k += 1
        m = schema.BY_NAME[name]
        short = sizes[name] - 8 if sizes[name] > 8 else 1
        seq = 100 + k
        r.send_raw(_frame(m.id, seq, b"\x00" * short))
        r.run(1)
        msgs = r.out()
        n = r.named(msgs, "NACK")
        assert len(n) == 1, (name, msgs)
        assert n[0].ack_seq == seq and n[0].msg_id == m.id, n[0]
        assert n[0].code == schema.ERR_MALFORMED, n[0]
        assert n[0].detail == "payload %d B, expected %d" % (short, sizes[name]), n[0].detail
        t = r.telemetry(msgs)
        assert t.rx_malformed == k and t.rx_rejected == k
        assert r.core.mode == schema.MODE_TORQUE and tuple(r.core._t_tau) == tuple([0.125] * 12)
        assert t.last_cmd_seq != seq
    # too short to carry id + seq + CRC, bad stuffing, bad CRC: counted, never answered
    r.send_raw(b"\x7e\x10\x01\x7e")
    r.send_raw(b"\x7e\x10\x01\x00\x7d\x01\x02\x03\x04\x7e")
    bad_crc = bytearray(_frame(0x10, 200, b"\x00" * 40))
    bad_crc[5] ^= 0x01
    r.send_raw(bytes(bad_crc))
    r.run(1)
    msgs = r.out()
    assert not r.named(msgs, "NACK"), msgs
    t = r.telemetry(msgs)
    assert t.rx_malformed == k + 2 and t.rx_crc_errors == 1 and t.rx_rejected == k


def test_sequence_gaps_and_counters():
    r = Rig()
    r.run(2)
    r.hello()                           # seq 1
    for s in (2, 3, 7, 8, 12):
        r.send("PING", seq=s, nonce=s)
    r.send_raw(b"\x7e\x01\x02garbage-without-valid-crc\x7e")
    r.run(1)
    t = r.telemetry()
    # 4..6 and 9..11 missing
    assert t.rx_seq_gaps == 6, t.rx_seq_gaps
    assert t.rx_crc_errors + t.rx_malformed == 1
    assert t.rx_frames == 6
    assert t.last_cmd_seq == 12
    # a new session may restart its numbering: HELLO resynchronises the count
    r.send("HELLO", seq=0, proto_major=schema.PROTOCOL_MAJOR,
           proto_minor=schema.PROTOCOL_MINOR, session_id=9, schema_hash=schema.schema_hash())
    r.send("PING", seq=1, nonce=0)
    r.send("PING", seq=2, nonce=0)
    r.run(1)
    assert r.telemetry().rx_seq_gaps == 6


def test_outgoing_sequence_is_one_counter():
    r = Rig()
    r.run(3)
    r.send("PING", nonce=1)
    r.send("GET_CONFIG")
    r.run(3)
    msgs = r.out()
    seqs = [m.seq for m in msgs]
    assert len(seqs) >= 8
    for k in range(1, len(seqs)):
        assert seqs[k] == (seqs[k - 1] + 1) & 0xFFFF, seqs


def test_telemetry_decimation_and_fields():
    r = Rig(telemetry_decimation=5)
    r.run(20)
    t = r.named(r.out(), "TELEMETRY")
    assert [m.tick for m in t] == [1, 6, 11, 16], [m.tick for m in t]
    last = t[-1]
    assert last.timestamp_us == 15000 and last.mode == schema.MODE_IDLE
    assert last.status == 0
    for j in range(12):
        assert abs(last.q[j] - r.plant.q[j]) < 1e-3
    assert abs(last.quat[0] - 1.0) < 1e-6 and abs(last.accel[2] - 9.80665) < 1e-5
    assert last.tau == tuple([0.0] * 12)


def test_set_config_ack_config_nack_and_persist():
    store = MemoryStore()
    r = Rig(store=store)
    r.run(2)
    r.out()
    c = C.Config()
    fields = {}
    for name in C.FIELD_NAMES:
        v = getattr(c, name)
        fields[name] = list(v) if isinstance(v, list) else v
    fields["telemetry_decimation"] = 3
    fields["persist"] = 1
    seq = r.send("SET_CONFIG", **fields)
    r.run(1)
    msgs = r.out()
    acks = [m for m in msgs if m.name in ("ACK", "CONFIG", "NACK")]
    assert [m.name for m in acks] == ["ACK", "CONFIG"], acks
    assert acks[0].ack_seq == seq and acks[1].ack_seq == seq
    assert acks[1].telemetry_decimation == 3 and r.core.config.telemetry_decimation == 3
    assert store.saves == 1 and C.unpack(store.data).telemetry_decimation == 3
    # out of range: NACK naming field and value, config unchanged
    fields["persist"] = 0
    fields["current_limit_a"] = 11.0
    seq = r.send("SET_CONFIG", **fields)
    r.run(1)
    n = r.named(r.out(), "NACK")
    assert n and n[0].ack_seq == seq and n[0].code == schema.ERR_OUT_OF_RANGE
    assert n[0].detail.startswith("current_limit_a=11"), n[0].detail
    assert r.core.config.current_limit_a == 7.0
    # non-finite
    fields["current_limit_a"] = float("nan")
    r.send("SET_CONFIG", **fields)
    r.run(1)
    n = r.named(r.out(), "NACK")
    assert n[0].code == schema.ERR_NON_FINITE and n[0].detail == "current_limit_a=nan"
    # persist failure: NACK BUSY, CONFIG_ERROR latched, config unchanged
    fields["current_limit_a"] = 6.0
    fields["persist"] = 1
    store.fail = True
    r.send("SET_CONFIG", **fields)
    r.run(1)
    msgs = r.out()
    n = r.named(msgs, "NACK")
    assert n[0].code == schema.ERR_BUSY and "persist" in n[0].detail
    assert r.core.config.current_limit_a == 7.0
    assert r.core.status & schema.STATUS_CONFIG_ERROR
    assert r.named(msgs, "FAULT")[0].code == 11


def test_set_config_without_store_and_zero_offset_while_armed():
    r = Rig()
    r.core.store = None
    r.start()
    fields = {}
    for name in C.FIELD_NAMES:
        v = getattr(r.core.config, name)
        fields[name] = list(v) if isinstance(v, list) else v
    fields["persist"] = 1
    r.send("SET_CONFIG", **fields)
    r.run(1)
    n = r.named(r.out(), "NACK")
    assert n[0].code == schema.ERR_WRONG_STATE and "store" in n[0].detail
    fields["persist"] = 0
    fields["zero_offset"] = [0.0] * 12
    r.send("SET_CONFIG", **fields)
    r.run(1)
    n = r.named(r.out(), "NACK")
    assert n[0].code == schema.ERR_WRONG_STATE and "zero_offset" in n[0].detail
    # other fields may change while armed
    fields["zero_offset"] = list(r.core.config.zero_offset)
    fields["damping_kd"] = 0.2
    r.send("SET_CONFIG", **fields)
    r.run(1)
    assert r.named(r.out(), "ACK") and abs(r.core.config.damping_kd - 0.2) < 1e-6


def test_boot_with_bad_store_uses_defaults_and_reports():
    store = MemoryStore(b"PUPC" + bytes(20))
    r = Rig(store=store)
    assert r.core.config == C.Config()
    assert r.core.status & schema.STATUS_CONFIG_ERROR
    assert "bytes" in str(r.core.config_error)
    r.run(1)
    f = r.named(r.out(), "FAULT")
    assert len(f) == 1 and f[0].code == 11 and f[0].joint == -1


def test_garbage_never_raises():
    r = Rig()
    junk = bytes((k * 37 + 11) & 0xFF for k in range(3000))
    r.send_raw(junk)
    r.send_raw(b"\x7e\x7d\x7e" + bytes(600) + b"\x7e")
    r.run(3)
    assert r.core.errors == 0 and not (r.core.status & schema.STATUS_INTERNAL_ERROR)
    t = r.telemetry()
    assert t.rx_crc_errors + t.rx_malformed + t.rx_oversize + t.rx_unknown >= 1


def _golden_telemetry(seq, ints, floats, counters):
    """A TELEMETRY frame from the wire layout written out (docs/protocol.md), not from the
    schema: id 0x82, seq u16, tick u32, timestamp u32, mode u8, status u32, last_cmd_seq
    u16, 58 float32 (q, dq, current, tau, quat, gyro, accel), 7 u32 rx counters,
    tick_us_max u16, 5 u32 feedback counters; CRC-32 LE; RFC 1662 stuffing between flags."""
    import binascii
    import struct
    body = (struct.pack("<BHIIBIH", 0x82, seq, ints[0], ints[1], ints[2], ints[3], ints[4])
            + struct.pack("<58f", *floats) + struct.pack("<7I", *counters[:7])
            + struct.pack("<H", counters[7]) + struct.pack("<5I", *counters[8:13]))
    body += struct.pack("<I", binascii.crc32(body) & 0xFFFFFFFF)
    out = bytearray(b"\x7e")
    for c in body:
        if c == 0x7E or c == 0x7D:
            out.append(0x7D)
            out.append(c ^ 0x20)
        else:
            out.append(c)
    out.append(0x7E)
    return bytes(out)


class _Sink:
    def __init__(self):
        self.out = []

    def write(self, data):
        self.out.append(bytes(data))


class _NoHandler:
    pass


def test_telemetry_frame_is_the_documented_layout():
    """Link.send_telemetry writes the golden bytes: header, every field, counters
    from the link and the core, u32 values wrapped, escapes, and the shared sequence."""
    from firmware_py.link import Link
    seed = 777
    for k in range(40):
        floats = []
        for i in range(58):
            seed = (seed * 1103515245 + 12345) & 0x7FFFFFFF
            floats.append(((seed % 40001) - 20000) * 0.00731)
        if k % 4 == 0:               # floats whose bytes are all flag / escape bytes
            floats[k % 58] = struct_f32(b"\x7e\x7d\x7e\x7d")
        sink = _Sink()
        lk = Link(sink, _NoHandler())
        seq = (0x7E7D + 97 * k) & 0xFFFF
        lk.tx_seq = seq
        lk.last_accepted_seq = (0x7D7E + k) & 0xFFFF
        rx = [(seed >> i) & 0xFFFF for i in range(5)]
        for name, v in zip(("frames", "crc_errors", "malformed", "oversize", "unknown"), rx):
            lk.stats[name] = v
        lk.rejected = k * 3
        lk.seq_gaps = (1 << 32) + k if k % 5 == 0 else k     # a u32 counter wraps
        feedback = [(seed >> i) & 0xFFFFF for i in range(5)]
        tick = (1 << 32) + 0x7E7D0000 + k if k % 3 == 0 else 0x7E7D0000 + k
        ts = 0xFFFFFFFF - k
        mode = k % 5
        status = 0x7E7D >> (k % 8)
        q, dq, cur, tau = floats[0:12], floats[12:24], floats[24:36], floats[36:48]
        quat, imu = floats[48:52], floats[52:58]
        lk.bind_telemetry(q, dq, cur, tau, quat, imu, feedback[1:3], feedback[3:5])
        lk.send_telemetry(tick, ts, mode, status, k * 100, feedback[0])
        counters = rx + [k * 3, lk.seq_gaps & 0xFFFFFFFF, k * 100] + feedback
        want = _golden_telemetry(seq, [tick & 0xFFFFFFFF, ts, mode, status,
                                       lk.last_accepted_seq], floats, counters)
        assert sink.out == [want], k
        assert lk.tx_seq == (seq + 1) & 0xFFFF


def struct_f32(b):
    import struct
    return struct.unpack("<f", b)[0]


def test_telemetry_of_the_core_decodes_to_its_state():
    """The core's TELEMETRY through the protocol's decoder: the fields are the core's
    state (float32-rounded), array('d') state arrays included."""
    import struct
    r = Rig()
    r.run(3)
    t = r.telemetry()
    core = r.core
    for name, src in (("q", core.motors.q), ("dq", core.motors.dq),
                      ("current", core.motors.current), ("tau", core.tau),
                      ("quat", core.estimator.q)):
        got = getattr(t, name)
        for j in range(len(got)):
            assert got[j] == struct.unpack("<f", struct.pack("<f", src[j]))[0], (name, j)
    assert t.tick == core.tick_count and t.timestamp_us == core.now_us
    assert list(t.can_fb_received) == list(core.motors.fb_received)
    assert t.rx_frames == core.link.stats["frames"]


def test_set_config_persist_flag_validated():
    # persist is a flag: only 0 and 1; anything else is NACKed OUT_OF_RANGE naming the value,
    # nothing is saved and the configuration stays
    store = MemoryStore()
    r = Rig(store=store)
    r.run(2)
    r.out()
    c = C.Config()
    fields = {}
    for name in C.FIELD_NAMES:
        v = getattr(c, name)
        fields[name] = list(v) if isinstance(v, list) else v
    fields["telemetry_decimation"] = 4
    for bad in (7, 2, 255):
        fields["persist"] = bad
        seq = r.send("SET_CONFIG", **fields)
        r.run(1)
        msgs = r.out()
        n = r.named(msgs, "NACK")
        assert len(n) == 1 and n[0].ack_seq == seq, msgs
        assert n[0].code == schema.ERR_OUT_OF_RANGE
        assert n[0].detail == "persist=%d: must be 0 or 1" % bad, n[0].detail
        assert not r.named(msgs, "ACK") and not r.named(msgs, "CONFIG")
        assert store.saves == 0 and r.core.config.telemetry_decimation == 1
    fields["persist"] = 1
    seq = r.send("SET_CONFIG", **fields)
    r.run(1)
    assert [m.name for m in r.out() if m.name in ("ACK", "CONFIG", "NACK")] == ["ACK", "CONFIG"]
    assert store.saves == 1 and r.core.config.telemetry_decimation == 4


def _jpd_fields(q, kd=0.05):
    return {"q_ref": q, "dq_ref": ZEROS, "kp": [2.0] * 12, "kd": [kd] * 12, "tau_ff": ZEROS}


def _f32(values):
    return [struct.unpack("<f", struct.pack("<f", v))[0] for v in values]


def test_refused_commands_in_one_read_leave_the_accepted_one_in_force():
    """Commands decoded into the link's two slots per message: valid and refused ones
    (out of range, NaN) interleaved in one read, in every order; each is answered on its
    own values, and the command in force is always the last accepted, value for value."""
    r = Rig()
    r.start()
    r.run(1)
    r.out()
    qa = [0.1 * (j % 3) for j in range(12)]
    qb = [-0.05 * (j % 3) for j in range(12)]
    qc = [0.02 * j - 0.1 for j in range(12)]
    nan_kd = _jpd_fields(qb)
    nan_kd["kd"] = [0.05] * 11 + [float("nan")]
    steps = (
        # (frames sent in one read as (fields, accepted?), the q_ref then in force)
        ([(_jpd_fields(qa), True), (_jpd_fields(qb, kd=50.0), False)], qa),
        ([(_jpd_fields(qb, kd=50.0), False), (_jpd_fields(qc), True)], qc),
        ([(nan_kd, False)], qc),
        ([(_jpd_fields(qa), True), (nan_kd, False), (_jpd_fields(qb, kd=50.0), False)], qa),
        ([(_jpd_fields(qb), True), (_jpd_fields(qc), True), (_jpd_fields(qa, kd=9.0), False)],
         qc),
    )
    for frames, in_force in steps:
        seqs = [r.send("JOINT_PD_COMMAND", **f) for f, ok in frames]
        r.run(1)
        msgs = r.out()
        nacks = r.named(msgs, "NACK")
        refused = [seqs[k] for k in range(len(frames)) if not frames[k][1]]
        assert [n.ack_seq for n in nacks] == refused, (nacks, refused)
        for n in nacks:
            assert n.code in (schema.ERR_OUT_OF_RANGE, schema.ERR_NON_FINITE), n
            assert n.detail.startswith("kd["), n.detail
        assert r.core.mode == schema.MODE_JOINT_PD
        assert list(r.core._p_q) == _f32(in_force), (list(r.core._p_q), in_force)
        assert list(r.core._p_kd) == _f32([0.05] * 12)
        accepted = [seqs[k] for k in range(len(frames)) if frames[k][1]]
        if accepted:
            assert r.telemetry(msgs).last_cmd_seq == accepted[-1]


def test_a_refused_command_changes_no_array_the_control_law_reads():
    r = Rig()
    r.start()
    r.cart(stance_r())
    r.run(2)
    r.out()
    kept = [list(r.core._c_c0), list(r.core._c_kp), list(r.core._c_kd)]
    bad_kd = [10.0] * 12
    bad_kd[7] = 1e6
    seq = r.send("CARTESIAN_IMPEDANCE_COMMAND", r_ref=stance_r(), v_ref=ZEROS,
                 f_ff=[1.0] * 12, kp=[300.0] * 12, kd=bad_kd)
    r.run(1)
    n = r.named(r.out(), "NACK")
    assert len(n) == 1 and n[0].ack_seq == seq and n[0].detail == "kd[7]=1e+06 > 250", n
    assert [list(r.core._c_c0), list(r.core._c_kp), list(r.core._c_kd)] == kept
    assert r.core.mode == schema.MODE_CARTESIAN_IMPEDANCE


def test_telemetry_allocates_nothing_in_steady_state_with_the_kernels():
    """With the C kernels (the images), a stream of TELEMETRY frames of varying stuffed
    length allocates nothing once each length has occurred (one view per length)."""
    import gc
    from firmware_py import kernels
    from firmware_py.link import Link
    if not kernels.NATIVE or not hasattr(gc, "mem_alloc"):
        return
    lk = Link(_Sink(), _NoHandler())
    q = [0.0] * 12
    quat = [1.0, 0.0, 0.0, 0.0]
    imu = [0.0] * 6
    fb = [0, 0]
    lk.bind_telemetry(q, q, q, q, quat, imu, fb, fb)
    lk.host = type("Null", (), {"write": lambda self, d: None})()
    # status words with 0..3 bytes 0x7E (stuffed lengths differ), made before measuring
    # (a value past 2^30 is a big int object on a 32-bit port)
    statuses = [0, 0x7E, 0x7E7E, 0x7E7E7E, 0x7E7E7E7E]
    for rnd in range(2):
        gc.collect()
        a = gc.mem_alloc()
        for k in range(40):
            lk.send_telemetry(k, k, 0, statuses[k % 5], 0, 0)
        used = gc.mem_alloc() - a
        if rnd == 1:
            assert used == 0, used
