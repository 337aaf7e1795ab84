"""The emulator's motors on a python-can bus (``--can IFACE:CH0,CH1``, here python-can's
in-process ``virtual`` interface), the ``--can`` values refused, and ``--can-log`` files
read back with python-can's readers."""
import struct
import time

import pytest

can = pytest.importorskip("can")

from host_sdk.cli import main as cli_main  # noqa: E402
from sim_hil import can_bridge  # noqa: E402
from sim_hil.can_bridge import CanBridgeError, make_can, parse_can_spec  # noqa: E402
from sim_hil.runner import Emulator  # noqa: E402
from sim_hil.scripts import StandController  # noqa: E402
from sim_hil.sdk_port import lockstep_client  # noqa: E402

_channel = [0]


def _channels():
    _channel[0] += 1
    return ["bridge-test-%d-a" % _channel[0], "bridge-test-%d-b" % _channel[0]]


def test_parse_can_spec():
    assert parse_can_spec("direct") == ("direct", None, None)
    assert parse_can_spec("slcan") == ("slcan", None, None)
    assert parse_can_spec("socketcan:can0,can1") == ("python-can", "socketcan", ["can0", "can1"])
    assert parse_can_spec("slcan:/dev/ttyACM0,/dev/ttyACM1") == (
        "python-can", "slcan", ["/dev/ttyACM0", "/dev/ttyACM1"])
    for bad, words in [("", "expected"), ("can0", "expected direct"),
                       ("nosuchiface:a,b", "unknown python-can interface 'nosuchiface'"),
                       ("socketcan:can0", "two channels"), ("socketcan:a,b,c", "two channels"),
                       ("socketcan:can0,", "two channels"),
                       ("socketcan:can0,can0", "two different channels")]:
        with pytest.raises(CanBridgeError, match=words):
            parse_can_spec(bad)


def test_make_can_firmware_defaults_and_refusals():
    assert make_can("direct") == ("direct", "cpython")
    assert make_can("virtual", "micropython") == ("virtual", "micropython")
    with pytest.raises(CanBridgeError, match="nothing would drive the motors"):
        make_can("direct", "none")
    with pytest.raises(CanBridgeError, match="runs none of its own"):
        make_can("virtual:x,y", "cpython")
    with pytest.raises(CanBridgeError, match="--slcan-ports needs --can slcan"):
        make_can("direct", slcan_ports=3)
    t, fw = make_can("virtual:%s,%s" % tuple(_channels()))
    assert fw == "none" and t.kind == "python-can"
    t.close()


def _recv_all(bus):
    out = []
    while True:
        m = bus.recv(0.0)
        if m is None:
            return out
        out.append(m)


def test_virtual_c610s_on_python_can_buses_in_real_time():
    ch = _channels()
    transport, fw = make_can("virtual:%s,%s" % tuple(ch))
    emu = Emulator(can=transport, firmware=fw, initial="standing")
    ends = [can.Bus(interface="virtual", channel=c) for c in ch]
    try:
        assert emu.serial_path is None and emu.firmware is None
        emu.start()
        time.sleep(0.3)
        for b, end in enumerate(ends):
            ids = {m.arbitration_id for m in _recv_all(end)}
            assert ids == set(range(0x201, 0x207)), (b, ids)
        # a 0x200 on bus 0 and a 0x1FF on bus 1, as a firmware sends them every ms
        cmd0 = struct.pack(">hhhh", 800, -300, 0, 200)
        cmd1 = struct.pack(">hhhh", -600, 400, 0, 0)
        for _ in range(100):
            ends[0].send(can.Message(arbitration_id=0x200, is_extended_id=False, data=cmd0))
            ends[1].send(can.Message(arbitration_id=0x1FF, is_extended_id=False, data=cmd1))
            ends[0].send(can.Message(arbitration_id=0x123, is_extended_id=True, data=b"x"))
            time.sleep(0.002)
        time.sleep(0.05)
        last = {}
        for b, end in enumerate(ends):
            for m in _recv_all(end):
                last[(b, m.arbitration_id)] = struct.unpack(">Hhhh", bytes(m.data))
        want = {(0, 0x201): 800, (0, 0x202): -300, (0, 0x203): 0, (0, 0x204): 200,
                (1, 0x205): -600, (1, 0x206): 400}
        for key, ma in want.items():
            assert abs(last[key][2] - ma) <= 60, (key, last[key], ma)
        rt = emu.stop()
        stats = emu.plant.can_stats()
    finally:
        for end in ends:
            end.shutdown()
        emu.close()
    assert stats[0]["interface"] == "virtual" and stats[0]["channel"] == ch[0]
    assert stats[0]["rx_frames"] == 100 and stats[1]["rx_frames"] == 100
    assert stats[0]["rx_ignored"] == 100                  # the extended frames
    assert stats[0]["tx_errors"] == 0
    # one feedback frame per motor per tick that ran (but those the bus model still held
    # when it stopped: a frame that did not fit its millisecond goes out in the next)
    for st in stats:
        assert 0 <= 6 * emu.ticks - st["tx_frames"] <= st["pending_frames"], st
    assert rt["ticks"] == emu.ticks


WRITERS = [".asc", ".blf", ".csv", ".log", ".trc"]


@pytest.mark.parametrize("ext", WRITERS)
def test_can_log_is_read_back_by_python_can(tmp_path, ext):
    path = str(tmp_path / ("bus" + ext))
    transport, fw = make_can("direct", can_log=path)
    assert isinstance(transport, can_bridge.LoggedTransport)
    emu = Emulator(can=transport, firmware=fw, link="queue", seed=3)
    robot = lockstep_client(emu)
    try:
        StandController(stand_s=0.1).run(robot, 0.25 - emu.sim_time_s)
        ticks = emu.ticks
        queued = emu.plant.can_stats()[0]["can_log_frames"]
        last_fb = {(b, fid): data for b in (0, 1) for fid, data in
                   emu.plant.firmware_buses[b].rx}
    finally:
        robot.close(disarm=False)   # (a DISARM would run more ticks after the counts)
    assert transport.log.error is None
    msgs = list(can.LogReader(path))
    assert len(msgs) == transport.log.frames == queued
    by_id = {}
    for m in msgs:
        assert not m.is_extended_id and m.dlc == 8 and len(m.data) == 8
        by_id[m.arbitration_id] = by_id.get(m.arbitration_id, 0) + 1
    # feedback: 6 per bus per tick; commands: the firmware's 0x200 and 0x1FF on both buses
    for fid in range(0x201, 0x207):
        assert by_id[fid] == 2 * ticks, (fid, by_id[fid])
    assert by_id[0x200] == by_id[0x1FF] and by_id[0x200] > 0
    assert sum(by_id.values()) == len(msgs)
    ts = [m.timestamp for m in msgs]
    assert ts == sorted(ts) or ext == ".blf"                # (blf: per-object order too)
    if ext != ".csv":      # csv carries neither channel nor direction
        chans = {m.channel for m in msgs}
        assert len(chans) == 2, chans
        assert {m.is_rx for m in msgs if m.arbitration_id == 0x201} == {False}
        assert {m.is_rx for m in msgs if m.arbitration_id == 0x200} == {True}
    # the last feedback frames logged equal those the firmware was handed
    tail = {}
    for m in msgs:
        tail[(m.channel, m.arbitration_id)] = bytes(m.data)
    if ext != ".csv":
        order = sorted({m.channel for m in msgs}, key=str)
        for (b, fid), data in last_fb.items():
            assert tail[(order[b], fid)] == data


def test_cli_refuses_bad_can_values(capsys):
    assert cli_main(["sim", "serve", "--can", "socketcan:can0"]) == 2
    assert "two channels" in capsys.readouterr().err
    assert cli_main(["sim", "serve", "--can", "virtual:a,b", "--firmware", "cpython"]) == 2
    assert "runs none of its own" in capsys.readouterr().err
    assert cli_main(["sim", "serve", "--can", "slcan", "--slcan-ports", "0"]) == 2
    assert "--slcan-ports must be >= 1" in capsys.readouterr().err
    assert cli_main(["sim", "serve", "--can-log", "/nonexistent-dir/x.asc"]) == 2
    assert "--can-log" in capsys.readouterr().err
    assert cli_main(["sim", "serve", "--can", "slcan", "--serial-corruption", "0.1"]) == 2
    assert "corrupt_serial: this emulator has no host link" in capsys.readouterr().err


def test_motors_over_python_cans_slcan_interface():
    """``--can slcan:PORT0,PORT1``: the motors reach the bus through python-can's ``slcan``
    interface (a CANable-style adapter per bus; here the emulator's own SLCAN ptys, with no
    plant behind them, stand in for the adapters and the wire)."""
    import serial

    from sim_hil.slcan import SlcanWire, parse_frame
    wire = SlcanWire(ports_per_bus=2)
    taps = []
    try:
        spec = "slcan:%s,%s" % (wire.paths(0)[0], wire.paths(1)[0])
        transport, fw = make_can(spec)
        emu = Emulator(can=transport, firmware=fw, initial="standing")
        try:
            for b in (0, 1):
                tap = serial.Serial(wire.paths(b)[1], timeout=0.2)
                tap.write(b"O\r")
                taps.append(tap)
            emu.start()
            cmd = b"t200803E8FC1800000000\r"            # ESC 1: 1000 mA, ESC 2: -1000 mA
            for _ in range(150):
                taps[0].write(cmd)
                time.sleep(0.004)
            end = time.monotonic() + 5.0       # python-can's reader thread may lag
            while emu.plant.can_stats()[0]["rx_frames"] < 150 and time.monotonic() < end:
                time.sleep(0.05)
            time.sleep(0.1)
            emu.stop()
            stats = emu.plant.can_stats()
        finally:
            emu.close()
        data = {0: b"", 1: b""}
        for b, tap in enumerate(taps):
            while tap.in_waiting:
                data[b] += tap.read(tap.in_waiting)
                time.sleep(0.02)
        lines = {b: data[b].split(b"\r")[:-1] for b in data}
    finally:
        for tap in taps:
            tap.close()
        wire.close()
    last = {}
    for b in (0, 1):
        for ln in lines[b]:
            if ln[:1] == b"t":
                f = parse_frame(ln)
                last[(b, f.can_id)] = struct.unpack(">Hhhh", f.data)
    assert {k for k in last} == {(b, i) for b in (0, 1) for i in range(0x201, 0x207)}
    assert abs(last[(0, 0x201)][2] - 1000) <= 60 and abs(last[(0, 0x202)][2] + 1000) <= 60
    assert abs(last[(1, 0x201)][2]) <= 60                  # bus 1 got no command
    assert stats[0]["interface"] == "slcan" and stats[0]["rx_frames"] == 150
    assert stats[0]["tx_errors"] == 0 and stats[0]["tx_frames"] > 0
