"""MCAP recording round trip (no frame lost), CSV export, reader, Foxglove-facing schemas."""
import csv
import json

import numpy as np
import pytest

from _sdk_fake_fw import FakeFirmware
from host_sdk import JointPDCommand, Pupper, TorqueCommand, scene
from host_sdk.log import (COMMANDS_TOPIC, EVENTS_TOPIC, TELEMETRY_TOPIC, Recorder, csv_header,
                          export_csv, iter_log, read_log)

F32 = np.float32


@pytest.fixture
def fw(tmp_path):
    f = FakeFirmware(str(tmp_path), auto_telemetry=False)
    yield f
    f.close()


def _wait(cond, n=1000):
    import time
    for _ in range(n):
        if cond():
            return True
        time.sleep(0.005)
    return False


def test_record_read_roundtrip_no_frame_lost(fw, tmp_path):
    path = tmp_path / "run.mcap"
    with Pupper.connect(fw.path, handle_signals=False) as r:
        received = []
        r.on_telemetry(received.append)
        with Recorder(r, path) as rec:
            r.arm()
            base = fw.tx_seq
            fw.drop_seqs = {base + 100, base + 101}      # lost on the link, not by the logger
            fw.emit_telemetry(300)
            for k in range(20):
                r.send(TorqueCommand(0.01 * k))
            r.send(JointPDCommand(np.zeros(12), kp=2.0))
            r.send(TorqueCommand(0.0))
            assert _wait(lambda: fw.names().count("TORQUE_COMMAND") == 21)
            fw.emit_telemetry(200)
            assert _wait(lambda: r.stats["telemetry_frames"] == 498)
            fw.nack_all = (3, "tau[0]=99")
            r.send(TorqueCommand(0.0))
            assert _wait(lambda: r.last_rejection is not None)
        assert rec.frames == 498 and rec.dropped == 2
    log = read_log(path)
    assert len(log) == 498 == len(received)
    assert log.seq.tolist() == [f.seq for f in received]     # every frame, in order
    assert log.missing == 2 and int(log.dropped.max()) == 2
    assert np.allclose(log.q, np.array([f.q for f in received]))
    assert log.q.shape == (498, 12) and log.quat.shape == (498, 4) and log.gyro.shape == (498, 3)
    assert np.allclose(log.q[0], np.array([0.1 * i for i in range(12)], dtype=F32))
    assert (log.current == 0.5).all()
    assert log.tick.tolist() == [f.tick for f in received]
    assert np.all(np.diff(log.t) >= 0) and log.t[0] == 0.0
    assert np.allclose(np.diff(log.t_fw), np.diff(log.tick) * 1e-3)
    msgs = [c["message"] for c in log.commands]
    assert msgs[0] == "ARM" and msgs.count("TORQUE_COMMAND") == 22
    assert "JOINT_PD_COMMAND" in msgs
    pd = [c for c in log.commands if c["message"] == "JOINT_PD_COMMAND"][0]
    assert pd["kp"] == [2.0] * 12 and isinstance(pd["seq"], int)
    nacks = [e for e in log.events if e["type"] == "NACK"]
    assert len(nacks) == 1 and nacks[0]["detail"] == "tau[0]=99"
    assert nacks[0]["code_name"] == "OUT_OF_RANGE"
    assert log.metadata["firmware_version"] == "fake-0.9.1"
    assert log.metadata["schema_hash"] == log.metadata["host_schema_hash"]


def test_channels_carry_json_schemas(fw, tmp_path):
    from mcap.reader import make_reader

    path = tmp_path / "s.mcap"
    with Pupper.connect(fw.path, handle_signals=False) as r:
        with Recorder(r, path):
            fw.emit_telemetry(3)
            assert _wait(lambda: r.stats["telemetry_frames"] == 3)
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    topics = {c.topic: c for c in summary.channels.values()}
    assert set(topics) == {TELEMETRY_TOPIC, COMMANDS_TOPIC, EVENTS_TOPIC} | set(scene.TOPICS)
    for ch in topics.values():
        assert ch.message_encoding == "json"
        sch = summary.schemas[ch.schema_id]
        assert sch.encoding == "jsonschema"
        js = json.loads(sch.data)
        assert js["type"] == "object" and "properties" in js
    assert summary.statistics.channel_message_counts[topics[TELEMETRY_TOPIC].id] == 3
    got = [m for t, _, m in iter_log(path, topics=TELEMETRY_TOPIC)]
    assert len(got) == 3 and got[0]["mode_name"] == "IDLE"


def test_csv_export(fw, tmp_path):
    path = tmp_path / "c.mcap"
    csv_path = tmp_path / "c.csv"
    fw.extra_status = 1 << 2
    with Pupper.connect(fw.path, handle_signals=False) as r:
        with Recorder(r, path, csv_path=csv_path):
            fw.emit_telemetry(25)
            assert _wait(lambda: r.stats["telemetry_frames"] == 25)
    with open(csv_path, newline="") as f:
        rows = list(csv.reader(f))
    header = rows[0]
    assert header == csv_header() and len(rows) == 26
    col = {name: i for i, name in enumerate(header)}
    log = read_log(path)
    for k, row in enumerate(rows[1:]):
        assert int(row[col["seq"]]) == log.seq[k]
        assert float(row[col["q5"]]) == log.q[k, 5]
        assert float(row[col["accel_z"]]) == pytest.approx(9.81, rel=1e-6)
        assert row[col["faults"]] == "WATCHDOG" and row[col["mode_name"]] == "IDLE"
    assert export_csv(log, tmp_path / "again.csv") == 25
    assert (tmp_path / "again.csv").read_text() == csv_path.read_text()


def test_unfinished_log_is_readable(fw, tmp_path):
    """A recorder killed mid-run leaves a file without summary; the reader streams it."""
    path = tmp_path / "u.mcap"
    with Pupper.connect(fw.path, handle_signals=False) as r:
        rec = Recorder(r, path, chunk_size=4000)
        fw.emit_telemetry(60)
        assert _wait(lambda: r.stats["telemetry_frames"] == 60)
        rec.close()
    data = path.read_bytes()
    full = read_log(path).seq.tolist()
    assert len(full) == 60
    lengths = []
    for frac in (0.8, 0.6, 0.45, 0.3):                 # no summary, last chunk torn
        cut = tmp_path / ("cut%d.mcap" % (frac * 100))
        cut.write_bytes(data[: int(len(data) * frac)])
        log = read_log(cut)
        assert log.seq.tolist() == full[: len(log)]    # an intact prefix, in order
        lengths.append(len(log))
    assert lengths == sorted(lengths, reverse=True)
    assert any(0 < n < 60 for n in lengths), lengths
