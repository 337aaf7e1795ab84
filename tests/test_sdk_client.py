"""The Pupper client against the scripted fake firmware over a real pty."""
import re
import threading
import time
import warnings

import numpy as np
import pytest

from _sdk_fake_fw import FakeFirmware
from host_sdk import (CommandRejected, Config, ConnectionFailed, ConnectTimeout, InvalidCommand,
                      JointPDCommand, LinkLost, Mode, Pupper, PupperError, Telemetry, Timeout,
                      TorqueCommand, VersionMismatch, VersionWarning)
from protocol import schema

F32 = np.float32


@pytest.fixture
def fw(tmp_path):
    f = FakeFirmware(str(tmp_path))
    yield f
    f.close()


def connect(fw, **kw):
    kw.setdefault("timeout", 2.0)
    kw.setdefault("handle_signals", False)   # never touch pytest's own handlers
    return Pupper.connect(fw.path, **kw)


def poll(cond, timeout=5.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(0.005)
    return False


# ---- handshake and versions -------------------------------------------------------------

def test_handshake_and_info(fw):
    with connect(fw, session_id=0x12345678) as r:
        hello = fw.wait_for("HELLO")[2]
        assert hello["proto_major"] == schema.PROTOCOL_MAJOR
        assert hello["proto_minor"] == schema.PROTOCOL_MINOR
        assert hello["schema_hash"] == schema.schema_hash()
        assert hello["session_id"] == 0x12345678
        info = r.info
        assert info.firmware_version == "fake-0.9.1"
        assert info.board == "fake-teensy41"
        assert info.joint_count == 12
        assert info.protocol_version == "%d.%d" % (schema.PROTOCOL_MAJOR, schema.PROTOCOL_MINOR)
        assert info.schema_hash == schema.schema_hash() == info.host_schema_hash
        assert info.session_id == 0x12345678 and info.compatible and info.warning == ""
        assert "fake-0.9.1" in str(info)
        assert r.connected and not r.closed


def test_major_mismatch_names_both_versions(fw):
    fw.proto_major = schema.PROTOCOL_MAJOR + 1
    with pytest.raises(VersionMismatch) as ei:
        connect(fw)
    e = ei.value
    assert e.host_version == (schema.PROTOCOL_MAJOR, schema.PROTOCOL_MINOR)
    assert e.firmware_version == (schema.PROTOCOL_MAJOR + 1, schema.PROTOCOL_MINOR)
    text = str(e)
    assert "%d.%d" % e.host_version in text and "%d.%d" % e.firmware_version in text
    assert "fake-0.9.1" in text and e.firmware_release == "fake-0.9.1"


def test_hash_mismatch_same_version_is_refused(fw):
    fw.schema_hash = 0xDEADBEEF
    with pytest.raises(VersionMismatch) as ei:
        connect(fw)
    e = ei.value
    assert e.firmware_hash == 0xDEADBEEF and e.host_hash == schema.schema_hash()
    assert "0xDEADBEEF" in str(e) and "0x%08X" % schema.schema_hash() in str(e)


def test_minor_difference_warns_and_connects(fw):
    fw.proto_minor = schema.PROTOCOL_MINOR + 3
    fw.schema_hash = 0x01020304   # a different minor has a different schema, naturally
    with pytest.warns(VersionWarning, match=r"minor"):
        r = connect(fw)
    with r:
        assert r.info.compatible and "minor" in r.info.warning
        r.arm()


def test_check_version_false_reports_instead_of_raising(fw):
    fw.proto_major = schema.PROTOCOL_MAJOR + 1
    with connect(fw, check_version=False) as r:
        assert not r.info.compatible
        assert "major" in r.info.warning


def test_handshake_timeout(fw):
    fw.silent = True
    t0 = time.monotonic()
    with pytest.raises(ConnectTimeout) as ei:
        connect(fw, timeout=0.3)
    assert isinstance(ei.value, Timeout) and isinstance(ei.value, ConnectionFailed)
    assert ei.value.request == "HELLO"
    assert fw.path in str(ei.value)
    assert fw.names().count("HELLO") >= 2        # HELLO is retried within the timeout
    assert time.monotonic() - t0 < 30             # and the call returns (not a speed check)


def test_open_failure_is_connection_failed(tmp_path):
    with pytest.raises(ConnectionFailed) as ei:
        Pupper.connect(str(tmp_path / "no-such-tty"), handle_signals=False)
    assert "no-such-tty" in str(ei.value)


def test_bad_arguments(fw):
    with pytest.raises(InvalidCommand):
        connect(fw, timeout=0)
    with pytest.raises(InvalidCommand):
        connect(fw, session_id=-1)


# ---- acknowledged requests ----------------------------------------------------------------

def test_arm_disarm_estop_clear_paths(fw):
    with connect(fw) as r:
        r.arm()
        assert fw.armed
        assert r.wait_for(lambda t: t.armed).armed
        r.estop()
        assert fw.estop and not fw.armed
        t = r.wait_for(lambda t: t.estop)
        assert "ESTOP" in t.status_names and "ESTOP" not in t.faults
        with pytest.raises(CommandRejected) as ei:
            r.arm()                                  # e-stop latched
        e = ei.value
        assert e.code == schema.ERR_WRONG_STATE and e.code_name == "WRONG_STATE"
        assert e.detail == "estop latched" and e.request == "ARM"
        assert "WRONG_STATE" in str(e) and "estop latched" in str(e)
        r.clear_estop()
        r.arm()
        r.disarm()
        assert not fw.armed and fw.mode == schema.MODE_DAMPING
        names = fw.names()
        assert names.index("ESTOP") < names.index("CLEAR_ESTOP") < names.index("DISARM")
        assert r.stats["acks"] == 5 and r.stats["nacks"] == 1


def test_arm_after_a_session_end_redoes_the_hello(fw):
    # the firmware ends the session on DISARM (and watchdog, silence, disconnect) and then
    # NACKs ARM "no session": arm() handshakes again and re-sends ARM, once
    with connect(fw, session_id=0xABCD) as r:
        r.arm()
        assert fw.hello_count == 1 and r.stats["session_renewals"] == 0
        r.disarm()
        assert not fw.session
        r.arm()
        assert fw.armed and fw.session and fw.hello_count == 2
        assert r.stats["session_renewals"] == 1 and r.stats["nacks"] == 1
        flow = [n for n in fw.names() if n in ("HELLO", "ARM", "DISARM")]
        assert flow == ["HELLO", "ARM", "DISARM", "ARM", "HELLO", "ARM"], flow
        hellos = [f for n, _, f in fw.received if n == "HELLO"]
        assert hellos[-1]["session_id"] == 0xABCD
        # any other refusal is raised as before (no HELLO)
        fw.session = False
        fw.estop = True
        with pytest.raises(CommandRejected, match="estop latched"):
            r.arm()
        assert fw.hello_count == 2
        # a firmware that keeps refusing after the new HELLO: the second NACK is raised
        fw.estop = False
        fw.hello_result = schema.ERR_BUSY
        with pytest.raises(PupperError):
            r.arm()


def test_nack_everything_raises_command_rejected_with_reason(fw):
    fw.nack_all = (schema.ERR_BUSY, "flash write in progress")
    with connect(fw) as r:
        for call in (r.arm, r.clear_estop, lambda: r.set_config(Config())):
            with pytest.raises(CommandRejected) as ei:
                call()
            assert ei.value.code_name == "BUSY"
            assert ei.value.detail == "flash write in progress"
        assert isinstance(r.last_rejection, CommandRejected)
        assert r.stats["nacks"] == 3


def test_request_timeout_when_firmware_stops_answering(fw):
    with connect(fw) as r:
        fw.silent = True
        with pytest.raises(Timeout) as ei:
            r.arm(timeout=0.2)
        assert ei.value.request == "ARM" and ei.value.timeout_s == 0.2
        with pytest.raises(Timeout):
            r.ping(timeout=0.2)
        with pytest.raises(Timeout):
            r.get_config(timeout=0.2)
        assert r.stats["timeouts"] == 3
        fw.silent = False
        r.arm()                                      # recovers once answers resume


def test_config_get_set(fw):
    with connect(fw) as r:
        c = r.get_config()
        assert isinstance(c, Config) and c.isclose(Config())
        sent = r.set_config(watchdog_timeout_ms=30, current_limit_a=5.0)
        assert sent.watchdog_timeout_ms == 30 and sent.current_limit_a == 5.0
        assert fw.config["watchdog_timeout_ms"] == 30
        assert fw.config["current_limit_a"] == pytest.approx(5.0)
        assert r.get_config().isclose(sent)
        whole = Config(kp_max=12.0)
        r.set_config(whole, persist=True)
        assert fw.wait_for("SET_CONFIG", count=2)[2]["persist"] == 1
        assert r.get_config().kp_max == pytest.approx(12.0)
        n = fw.names().count("SET_CONFIG")
        with pytest.raises(InvalidCommand):
            r.set_config(current_limit_a=11.0)       # refused before sending
        with pytest.raises(InvalidCommand):
            r.set_config()
        with pytest.raises(InvalidCommand, match="persist = 7"):
            r.set_config(whole, persist=7)           # a flag, not "non-zero"
        assert fw.names().count("SET_CONFIG") == n


def test_ping_round_trip(fw):
    with connect(fw) as r:
        rtt = r.ping()
        assert 0.0 < rtt < r.timeout
        assert fw.wait_for("PING")[0] == "PING"


# ---- motion commands ----------------------------------------------------------------------

def test_send_wait_confirms_and_mode_follows(fw):
    with connect(fw) as r:
        r.arm()
        cmd = JointPDCommand(np.zeros(12), kp=3.0, kd=0.1)
        seq = r.send(cmd, wait=True)
        assert fw.last_cmd_seq == seq
        got = fw.last_command
        assert got["kp"] == (3.0,) * 12
        t = r.wait_for(lambda t: t.last_cmd_seq == seq)
        assert t.mode is Mode.JOINT_PD and t.mode.name == "JOINT_PD"
        seq2 = r.send(TorqueCommand([0.1 * (i % 3) for i in range(12)]), wait=True)
        assert seq2 != seq
        t = r.wait_for(lambda t: t.mode == Mode.TORQUE)
        assert np.allclose(t.tau, np.array([0.1 * (i % 3) for i in range(12)], dtype=F32))


def test_send_wait_raises_nack(fw):
    with connect(fw) as r:                           # not armed -> NACK WRONG_STATE
        with pytest.raises(CommandRejected) as ei:
            r.send(TorqueCommand(0.0), wait=True)
        assert ei.value.detail == "not armed" and ei.value.request == "TORQUE_COMMAND"


def test_arm_drops_not_armed_refusals_of_earlier_commands_only(fw):
    # commands streamed while disarmed (or in flight when the watchdog tripped) are refused
    # "not armed"; the ARM answers those, so arm() must not raise them ...
    with connect(fw) as r:
        seq = r.send(TorqueCommand(0.0))
        assert poll(lambda: r.last_rejection is not None and r.last_rejection.seq == seq)
        r.arm()
        assert fw.armed and r.stats["stale_rejections"] == 1
        r.send(TorqueCommand(0.0), wait=True)       # nothing stale is raised later either
        # ... but any other refusal is still raised by the next call, arm() included
        r.disarm()
        fw.nack_all = (schema.ERR_OUT_OF_RANGE, "tau_ff[0]=99")
        seq = r.send(TorqueCommand(0.0))
        assert poll(lambda: r.last_rejection is not None and r.last_rejection.seq == seq)
        fw.nack_all = None
        with pytest.raises(CommandRejected) as ei:
            r.arm()
        assert ei.value.seq == seq and ei.value.code_name == "OUT_OF_RANGE"
        assert r.stats["stale_rejections"] == 1


def test_fire_and_forget_nack_raised_at_next_call(fw):
    with connect(fw) as r:
        seq = r.send(TorqueCommand(0.0))
        assert poll(lambda: r.last_rejection is not None)
        assert r.last_rejection.seq == seq and r.last_rejection.code_name == "WRONG_STATE"
        n = fw.names().count("TORQUE_COMMAND")
        with pytest.raises(CommandRejected) as ei:
            r.send(TorqueCommand(0.0))               # raises the old NACK, sends nothing
        assert ei.value.seq == seq
        assert fw.names().count("TORQUE_COMMAND") == n
        seq2 = r.send(TorqueCommand(0.0))            # the rejection was consumed
        assert poll(lambda: r.last_rejection.seq == seq2)
        r.estop()                                    # safety calls are never blocked by it
        with pytest.raises(CommandRejected) as ei:   # ...which is still pending afterwards
            r.clear_estop()
        assert ei.value.seq == seq2
        r.clear_estop()
        r.arm()
        assert r.send(TorqueCommand(0.0), wait=True) > seq2


def test_send_refuses_untyped(fw):
    with connect(fw) as r:
        with pytest.raises(InvalidCommand):
            r.send({"tau": [0.0] * 12})


def test_concurrent_senders_are_serialised(fw):
    with connect(fw) as r:
        r.arm()
        errors = []
        seqs = []
        lock = threading.Lock()

        def worker(k):
            try:
                for i in range(40):
                    s = r.send(TorqueCommand(0.001 * k))
                    with lock:
                        seqs.append(s)
                    if i % 10 == 0:
                        r.ping()
            except Exception as e:  # pragma: no cover - reported below
                errors.append(e)

        threads = [threading.Thread(target=worker, args=(k,)) for k in range(4)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        assert not errors
        assert len(set(seqs)) == 160
        assert poll(lambda: fw.names().count("TORQUE_COMMAND") == 160)
        assert fw._decoder.stats["crc_errors"] == 0 and fw._decoder.stats["malformed"] == 0


# ---- telemetry ----------------------------------------------------------------------------

def test_telemetry_typed_fields_and_age(fw):
    fw.extra_status = schema.STATUS_WATCHDOG | schema.STATUS_FEEDBACK_LOST
    fw.telemetry_overrides = {"quat": [0.5, 0.5, -0.5, 0.5], "accel": [0.1, -0.2, 9.7]}
    with connect(fw) as r:
        t = r.telemetry(wait=True)
        assert isinstance(t, Telemetry)
        assert t.mode is Mode.IDLE
        assert t.faults == ["WATCHDOG", "FEEDBACK_LOST"]
        assert not t.armed and not t.estop
        assert t.q.shape == (12,) and t.q.dtype == float
        assert np.allclose(t.q, np.array([0.1 * i for i in range(12)], dtype=F32))
        assert np.allclose(t.dq, np.array([-0.01 * i for i in range(12)], dtype=F32))
        assert (t.current == 0.5).all()
        assert t.quat.tolist() == [0.5, 0.5, -0.5, 0.5]
        assert np.allclose(t.accel, np.array([0.1, -0.2, 9.7], dtype=F32))
        assert np.allclose(t.gyro, np.array([0.01, 0.02, 0.03], dtype=F32))
        assert t.tick >= 1 and t.timestamp_us == (t.tick * 1000) & 0xFFFFFFFF
        assert t.tick_us_max == 17
        assert t.feedback == {"turn_ambiguous": 3, "can_fb_received": (6000, 5994),
                              "can_fb_missing": (0, 6)}
        assert set(t.link) == {"rx_frames", "rx_crc_errors", "rx_malformed", "rx_oversize",
                               "rx_unknown", "rx_rejected", "rx_seq_gaps"}
        with pytest.raises(ValueError):
            t.q[0] = 1.0
        a1 = t.age_s
        assert a1 >= 0.0
        time.sleep(0.02)
        assert t.age_s > a1                          # age grows: stale data looks stale
        t2 = r.telemetry(wait=True)
        assert t2.tick > t.tick and t2.age_s < t.age_s
        assert "WATCHDOG" in repr(t2)


def test_telemetry_timeout_when_nothing_streams(tmp_path):
    fw = FakeFirmware(str(tmp_path), auto_telemetry=False)
    try:
        with connect(fw) as r:
            with pytest.raises(Timeout):
                r.telemetry(timeout=0.1)
            with pytest.raises(Timeout):
                next(iter(r.stream(timeout=0.1)))
    finally:
        fw.close()


@pytest.fixture
def quiet_fw(tmp_path):
    f = FakeFirmware(str(tmp_path), auto_telemetry=False)
    yield f
    f.close()


def test_telemetry_timeout_says_what_was_seen_and_what_it_means(quiet_fw):
    fw = quiet_fw
    with connect(fw) as r:
        base = fw.tx_seq
        fw.corrupt_seqs = {base + 3, base + 9}
        fw.drop_seqs = {base + 20, base + 21, base + 22}
        fw.emit_telemetry(30)                        # then the firmware falls silent
        assert poll(lambda: r.stats["telemetry_frames"] == 25)
        st = r.stats
        with pytest.raises(Timeout) as ei:
            next(iter(r.stream(timeout=0.2)))
        msg = str(ei.value)
        assert msg.startswith("no telemetry for 0.2 s on %r (last frame " % fw.path), msg
        age = float(re.search(r"last frame (\d+\.\d\d) s ago", msg).group(1))
        assert age >= 0.2
        assert ("link since connect: %d frames (25 telemetry), 2 CRC errors, 5 sequence gaps, "
                "%d bytes received)" % (st["frames"], st["bytes_rx"])) in msg
        assert msg.endswith("the firmware or emulator stopped sending: is it still running, "
                            "or is its machine overloaded? (an overloaded emulator reports "
                            "the ticks it missed)")
        assert ei.value.request == "TELEMETRY" and ei.value.timeout_s == 0.2
        with pytest.raises(Timeout, match=r"^no telemetry from .* within 0.1 s \(last frame "
                                          r".*2 CRC errors, 5 sequence gaps.*stopped sending"):
            r.telemetry(wait=True, timeout=0.1)
        fw.silent = True
        with pytest.raises(Timeout, match=r"^no answer to PING \(seq \d+\) from .* within "
                                          r"0.2 s \(last frame .*stopped sending"):
            r.ping(timeout=0.2)


def test_describe_silence_tells_the_cases_apart():
    from host_sdk.client import describe_silence
    st = {"frames": 10, "telemetry_frames": 8, "crc_errors": 1, "telemetry_dropped": 2,
          "bytes_rx": 1500}
    assert describe_silence("W", st, 1.25, 1.25) == (
        "W (last frame 1.25 s ago; link since connect: 10 frames (8 telemetry), 1 CRC errors, "
        "2 sequence gaps, 1500 bytes received): the firmware or emulator stopped sending: is "
        "it still running, or is its machine overloaded? (an overloaded emulator reports the "
        "ticks it missed)")
    # bytes still arrive, frames do not
    msg = describe_silence("W", st, 3.0, 0.01)
    assert "(last frame 3.00 s ago, last byte 0.01 s ago;" in msg
    assert "bytes arrive but do not decode into frames" in msg
    # nothing at all since connecting
    none = dict(st, frames=0, telemetry_frames=0, crc_errors=0, telemetry_dropped=0, bytes_rx=0)
    msg = describe_silence("W", none, None, None)
    assert msg.startswith("W (no frame received yet; link since connect: 0 frames")
    assert msg.endswith("is the firmware (or `pupper sim serve`) running, and is this its port?")
    # a request unanswered while frames keep coming
    msg = describe_silence("W", st, 0.01, 0.01, "answer", 0.5)
    assert msg.endswith("the firmware is sending but did not answer this request: it was "
                        "lost (see its rx counters in TELEMETRY.link) or the firmware is busy")
    # ... but not when the last frame is older than the wait
    assert "stopped sending" in describe_silence("W", st, 0.6, 0.6, "answer", 0.5)


def test_stream_callback_and_dropped_under_skipped_seqs(quiet_fw):
    fw = quiet_fw
    with connect(fw) as r:
        base = fw.tx_seq                              # next seq the fake will use
        fw.drop_seqs = {base + 10, base + 11, base + 12, base + 40}
        seen = []
        remove = r.on_telemetry(seen.append)
        with r.stream(max_frames=96, timeout=5.0) as s:
            fw.emit_telemetry(100)
            frames = list(s)
        assert len(frames) == 96
        assert s.dropped == 4 and s.frames == 96
        seqs = [f.seq for f in frames]
        assert seqs == [base + i for i in range(100) if base + i not in fw.drop_seqs]
        by_seq = {f.seq: f.dropped for f in frames}
        assert by_seq[base + 13] == 3 and by_seq[base + 41] == 1
        assert sum(by_seq.values()) == 4
        assert poll(lambda: len(seen) == 96)
        assert [f.seq for f in seen] == seqs          # callback saw the same frames, in order
        remove()
        fw.drop_seqs = set()
        fw.emit_telemetry(3)
        assert poll(lambda: r.stats["telemetry_frames"] == 99)
        assert len(seen) == 96
        st = r.stats
        assert st["telemetry_dropped"] == 4 and st["crc_errors"] == 0


def test_dropped_count_under_injected_corruption_matches_decoder(quiet_fw):
    fw = quiet_fw
    with connect(fw) as r:
        base = fw.tx_seq
        corrupt = {base + 5, base + 6, base + 33, base + 70}
        dropped = {base + 50}
        fw.corrupt_seqs = corrupt
        fw.drop_seqs = dropped
        with r.stream(max_frames=75, timeout=5.0) as s:
            fw.emit_telemetry(80)
            frames = list(s)
        st = r.stats
        assert len(frames) == 75
        assert st["crc_errors"] == 4                  # every corrupted frame counted once
        assert st["malformed"] == 0 and st["oversize"] == 0 and st["unknown"] == 0
        assert st["decoder_dropped"] == 4
        assert s.dropped == 5 == st["telemetry_dropped"]   # corrupted + skipped, by seq gaps
        assert {f.seq for f in frames}.isdisjoint(corrupt | dropped)


def test_stream_seconds_and_overflow(fw):
    with connect(fw) as r:
        s = r.stream(seconds=0.2)
        n = sum(1 for _ in s)
        assert n > 0 and s.frames == n
        slow = r.stream(maxsize=3)
        assert poll(lambda: slow.overflow > 0)
        assert len(list(zip(range(3), slow))) == 3
        slow.close()
        assert r.stats["stream_overflow"] >= slow.overflow


def test_callback_errors_do_not_kill_the_reader(fw, capsys):
    with connect(fw) as r:
        def bad(frame):
            raise RuntimeError("user bug")
        r.on_telemetry(bad)
        assert poll(lambda: r.stats["callback_errors"] >= 3)
        r.ping()
        assert "user bug" in capsys.readouterr().err


def test_link_statistics(fw):
    with connect(fw) as r:
        r.arm()
        r.ping()
        r.telemetry(wait=True)
        st = r.stats
        assert st["frames_tx"] == 3 and st["bytes_tx"] > 0   # HELLO, ARM, PING
        assert st["frames"] >= 3 and st["bytes_rx"] > 0
        assert st["acks"] == 1 and st["nacks"] == 0
        assert st["firmware"]["rx_frames"] >= 1


# ---- closing and reconnecting ------------------------------------------------------------

def test_close_disarms(fw):
    r = connect(fw)
    r.arm()
    r.close()
    assert fw.names()[-1] == "DISARM"
    assert r.closed and not r.connected
    r.close()                                        # idempotent
    assert fw.names().count("DISARM") == 1
    with pytest.raises(ConnectionFailed):
        r.arm()


def test_context_exit_disarms_even_on_exception(fw):
    with pytest.raises(RuntimeError):
        with connect(fw) as r:
            r.arm()
            raise RuntimeError("script bug")
    assert fw.names()[-1] == "DISARM"


def test_close_without_disarm_option(fw):
    with connect(fw, disarm_on_close=False) as r:
        r.arm()
    assert "DISARM" not in fw.names()


def test_close_with_silent_firmware_does_not_hang(fw):
    r = connect(fw)
    fw.silent = True
    r.close()
    assert r.closed and fw.names()[-1] == "DISARM"


def test_reconnect_after_reenumeration(fw):
    r = connect(fw)
    try:
        r.arm()
        first = r.telemetry(wait=True)
        fw.reenumerate()
        assert poll(lambda: not r.connected)          # the reader noticed the device vanish
        with pytest.raises(LinkLost):
            r.arm()
        with pytest.raises(LinkLost):
            r.telemetry(wait=True)
        info = r.reconnect()
        assert fw.hello_count == 2 and info.firmware_version == "fake-0.9.1"
        assert r.connected and r.stats["reconnects"] == 1
        t = r.telemetry(wait=True)
        assert t is not first and not t.armed          # firmware came back disarmed
        r.arm()
        seq = r.send(TorqueCommand(0.0), wait=True)
        assert fw.last_cmd_seq == seq
    finally:
        r.close()
    assert fw.names()[-1] == "DISARM"


def test_reconnect_while_link_up_and_stream_survives(fw):
    with connect(fw) as r:
        s = r.stream(timeout=3.0)
        next(s)
        r.reconnect()
        assert next(s).seq is not None               # same stream, frames from the new link
        s.close()


def test_errors_share_one_root():
    for cls in (CommandRejected, ConnectionFailed, ConnectTimeout, InvalidCommand, LinkLost,
                Timeout, VersionMismatch):
        assert issubclass(cls, PupperError)
    assert issubclass(Timeout, TimeoutError) and issubclass(InvalidCommand, ValueError)
    assert issubclass(VersionWarning, UserWarning)


def test_no_warning_on_exact_match(fw):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        connect(fw).close()
