"""A scripted fake firmware for the SDK tests: a thread speaking protocol.wire over a real pty.

It answers HELLO / ARM / DISARM / ESTOP / CLEAR_ESTOP / SET_CONFIG / GET_CONFIG / PING and
motion commands as the protocol says, and streams TELEMETRY. Knobs (plain attributes, change
them at any time): ``proto_major``, ``proto_minor``, ``schema_hash``, ``hello_result``,
``nack_all`` ((code, detail) or None), ``silent`` (answer nothing), ``drop_seqs`` /
``corrupt_seqs`` (its own tx sequence numbers to skip or to corrupt with one bit flip),
``auto_telemetry`` (stream at ``telemetry_hz``; off: only ``emit_telemetry(n)``).

The client opens ``fw.path``, a symlink to the current pty slave; ``reenumerate()`` closes
the pty and opens a new one behind the same path, like a USB device re-enumerating.
"""
import os
import select
import threading
import time
import tty

from protocol import schema, wire

NUM_JOINTS = 12


def default_config():
    from firmware_py import robot
    return {
        "watchdog_timeout_ms": 50, "damping_timeout_ms": 1000, "feedback_timeout_ms": 10,
        "telemetry_decimation": 1, "current_limit_a": 7.0,
        "q_min": list(robot.Q_MIN_RAD), "q_max": list(robot.Q_MAX_RAD),
        "kp_max": 20.0, "kd_max": 2.0, "cart_kp_max": 5000.0, "cart_kd_max": 250.0,
        "damping_kd": 0.1, "zero_offset": [0.0] * NUM_JOINTS,
    }


def corrupt_frame(frame):
    """Flip one bit of one payload byte so the frame fails its CRC and nothing else: the
    chosen byte and its flipped value are neither a flag (0x7E) nor an escape (0x7D)."""
    b = bytearray(frame)
    for i in range(len(b) // 2, len(b) - 1):
        if b[i] not in (0x7D, 0x7E) and b[i - 1] != 0x7D and (b[i] ^ 0x01) not in (0x7D, 0x7E):
            b[i] ^= 0x01
            return bytes(b)
    raise AssertionError("no corruptible byte")


class FakeFirmware:
    def __init__(self, directory, telemetry_hz=200.0, auto_telemetry=True,
                 firmware_version="fake-0.9.1", board="fake-teensy41"):
        self.directory = directory
        self.path = os.path.join(directory, "ttyPUPPER")
        self.telemetry_hz = telemetry_hz
        self.auto_telemetry = auto_telemetry
        self.firmware_version = firmware_version
        self.board = board
        self.joint_count = NUM_JOINTS
        self.proto_major = schema.PROTOCOL_MAJOR
        self.proto_minor = schema.PROTOCOL_MINOR
        self.schema_hash = schema.schema_hash()
        self.hello_result = schema.ERR_OK
        self.nack_all = None
        self.silent = False
        self.drop_seqs = set()
        self.corrupt_seqs = set()
        self.extra_status = 0
        self.telemetry_overrides = {}
        self.armed = False
        self.session = False        # the firmware's rule: an accepted HELLO, ended by DISARM
        self.estop = False
        self.mode = schema.MODE_IDLE
        self.config = default_config()
        self.tick = 0
        self.tx_seq = 0
        self.last_cmd_seq = 0
        self.last_command = None
        self.received = []          # (name, seq, fields dict), in arrival order
        self.sent = []              # (name, seq, written: bool)
        self.tx_overflow = 0
        self.hello_count = 0
        self._lock = threading.RLock()
        self._pending_telemetry = 0
        self._decoder = wire.Decoder(report_unknown=True)
        self._stop = threading.Event()
        self._master = None
        self._slave = None
        self._open_pty()
        self._thread = threading.Thread(target=self._run, name="fake-firmware", daemon=True)
        self._thread.start()

    # ---- pty management ---------------------------------------------------------------

    def _open_pty(self):
        master, slave = os.openpty()
        tty.setraw(slave)
        os.set_blocking(master, False)
        tmp = self.path + ".new"
        if os.path.lexists(tmp):
            os.unlink(tmp)
        os.symlink(os.ttyname(slave), tmp)
        os.replace(tmp, self.path)
        with self._lock:
            self._master, self._slave = master, slave
            self._decoder.reset()

    def _close_pty(self):
        with self._lock:
            for fd in (self._master, self._slave):
                if fd is not None:
                    try:
                        os.close(fd)
                    except OSError:
                        pass
            self._master = self._slave = None

    def reenumerate(self, gap_s=0.1):
        """Vanish (the client's reads fail), then come back behind the same path."""
        self._close_pty()
        time.sleep(gap_s)
        self.armed = False
        self.mode = schema.MODE_IDLE
        self._open_pty()

    def close(self):
        self._stop.set()
        self._thread.join(2.0)
        self._close_pty()
        if os.path.lexists(self.path):
            os.unlink(self.path)

    # ---- helpers for tests --------------------------------------------------------------

    def names(self):
        with self._lock:
            return [r[0] for r in self.received]

    def wait_for(self, name, timeout=5.0, count=1):
        """Wait until ``count`` frames named ``name`` were received; returns the last."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            with self._lock:
                got = [r for r in self.received if r[0] == name]
            if len(got) >= count:
                return got[count - 1]
            time.sleep(0.005)
        raise AssertionError("fake firmware did not receive %d x %s; got %s" % (
            count, name, self.names()))

    def emit_telemetry(self, n=1):
        with self._lock:
            self._pending_telemetry += n

    def wait_idle(self, timeout=5.0):
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            with self._lock:
                if self._pending_telemetry == 0:
                    return
            time.sleep(0.002)
        raise AssertionError("telemetry backlog not sent")

    # ---- transmit -----------------------------------------------------------------------

    def send(self, name, **fields):
        with self._lock:
            seq = self.tx_seq
            self.tx_seq = (seq + 1) & 0xFFFF
            if seq in self.drop_seqs:
                self.sent.append((name, seq, False))
                return seq
            frame = wire.encode(name, seq, **fields)
            if seq in self.corrupt_seqs:
                frame = corrupt_frame(frame)
            ok = self._write(frame)
            self.sent.append((name, seq, ok))
            return seq

    def _write(self, data):
        master = self._master
        if master is None:
            return False
        view = memoryview(data)
        end = time.monotonic() + 0.5
        while view:
            try:
                n = os.write(master, view)
                view = view[n:]
            except BlockingIOError:
                if time.monotonic() > end:
                    self.tx_overflow += 1
                    return False
                select.select([], [master], [], 0.01)
            except OSError:
                return False
        return True

    def _telemetry(self):
        self.tick += 1
        status = self.extra_status
        if self.armed:
            status |= schema.STATUS_ARMED
        if self.estop:
            status |= schema.STATUS_ESTOP
        st = self._decoder.stats
        fields = {
            "tick": self.tick, "timestamp_us": (self.tick * 1000) & 0xFFFFFFFF,
            "mode": self.mode, "status": status, "last_cmd_seq": self.last_cmd_seq,
            "q": [0.1 * i for i in range(NUM_JOINTS)],
            "dq": [-0.01 * i for i in range(NUM_JOINTS)],
            "current": [0.5] * NUM_JOINTS,
            "tau": list(self.last_command.get("tau", [0.0] * NUM_JOINTS))
            if self.last_command else [0.0] * NUM_JOINTS,
            "quat": [1.0, 0.0, 0.0, 0.0], "gyro": [0.01, 0.02, 0.03], "accel": [0.0, 0.0, 9.81],
            "rx_frames": st["frames"], "rx_crc_errors": st["crc_errors"],
            "rx_malformed": st["malformed"], "rx_oversize": st["oversize"],
            "rx_unknown": st["unknown"], "rx_rejected": 0, "rx_seq_gaps": 0,
            "tick_us_max": 17, "turn_ambiguous": 3, "can_fb_received": [6000, 5994],
            "can_fb_missing": [0, 6],
        }
        fields.update(self.telemetry_overrides)
        self.send("TELEMETRY", **fields)

    # ---- receive ------------------------------------------------------------------------

    def _nack(self, msg, code, detail):
        self.send("NACK", ack_seq=msg.seq, msg_id=msg.msg_id, code=code, detail=detail)

    def _ack(self, msg):
        self.last_cmd_seq = msg.seq
        self.send("ACK", ack_seq=msg.seq, msg_id=msg.msg_id)

    def _handle(self, msg):
        fields = msg.as_dict()
        with self._lock:
            self.received.append((msg.name, msg.seq, fields))
        if self.silent:
            return
        name = msg.name
        if name == "HELLO":
            self.hello_count += 1
            result = self.hello_result
            if msg.proto_major != self.proto_major:
                result = schema.ERR_VERSION_MISMATCH
            self.send("HELLO_ACK", proto_major=self.proto_major, proto_minor=self.proto_minor,
                      schema_hash=self.schema_hash, firmware_version=self.firmware_version,
                      board=self.board, joint_count=self.joint_count,
                      session_id=msg.session_id, result=result)
            self.session = result == schema.ERR_OK
            return
        if self.nack_all is not None:
            self._nack(msg, self.nack_all[0], self.nack_all[1])
            return
        if name == "UNKNOWN":
            self._nack(msg, schema.ERR_UNKNOWN_MESSAGE, "id 0x%02X" % msg.msg_id)
        elif name == "ARM":
            if self.estop:
                self._nack(msg, schema.ERR_WRONG_STATE, "estop latched")
            elif not self.session:
                self._nack(msg, schema.ERR_WRONG_STATE, "no session (DISARM): send HELLO")
            else:
                self.armed = True
                self._ack(msg)
        elif name == "DISARM":
            self.armed = False
            self.session = False
            self.mode = schema.MODE_DAMPING
            self._ack(msg)
        elif name == "ESTOP":
            self.estop = True
            self.armed = False
            self.mode = schema.MODE_IDLE
            self._ack(msg)
        elif name == "CLEAR_ESTOP":
            self.estop = False
            self._ack(msg)
        elif name == "SET_CONFIG":
            if not 0 < msg.current_limit_a <= 10.0:
                self._nack(msg, schema.ERR_OUT_OF_RANGE,
                           "current_limit_a=%g" % msg.current_limit_a)
            else:
                config = dict(fields)
                config.pop("persist")
                self.config = config
                self._ack(msg)
        elif name == "GET_CONFIG":
            self.send("CONFIG", ack_seq=msg.seq, **self.config)
        elif name == "PING":
            self.send("PONG", nonce=msg.nonce, ack_seq=msg.seq,
                      timestamp_us=(self.tick * 1000) & 0xFFFFFFFF, tick=self.tick)
        elif name in schema.COMMANDS:
            if msg.nonfinite is not None:
                self._nack(msg, schema.ERR_NON_FINITE, msg.nonfinite)
            elif not self.armed:
                self._nack(msg, schema.ERR_WRONG_STATE, "not armed")
            else:
                self.mode = {"TORQUE_COMMAND": schema.MODE_TORQUE,
                             "JOINT_PD_COMMAND": schema.MODE_JOINT_PD,
                             "CARTESIAN_IMPEDANCE_COMMAND":
                                 schema.MODE_CARTESIAN_IMPEDANCE}[name]
                self.last_command = fields
                self.last_cmd_seq = msg.seq

    def _run(self):
        next_t = time.monotonic()
        period = 1.0 / self.telemetry_hz
        while not self._stop.is_set():
            master = self._master
            if master is None:
                time.sleep(0.005)
                continue
            try:
                r, _, _ = select.select([master], [], [], 0.002)
            except (OSError, ValueError):
                time.sleep(0.005)
                continue
            if r:
                try:
                    data = os.read(master, 65536)
                except BlockingIOError:
                    data = b""
                except OSError:
                    time.sleep(0.005)
                    continue
                with self._lock:
                    msgs = self._decoder.feed(data) if data else []
                for m in msgs:
                    self._handle(m)
            with self._lock:
                n = self._pending_telemetry
                self._pending_telemetry = 0
                for _ in range(n):
                    self._telemetry()
            now = time.monotonic()
            if self.auto_telemetry and not self.silent and now >= next_t:
                with self._lock:
                    self._telemetry()
                next_t = max(next_t + period, now - period)
