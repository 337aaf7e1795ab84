"""Recording to MCAP (opens in Foxglove), CSV export, and a reader for analysis.

    from host_sdk import Pupper
    from host_sdk.log import Recorder, read_log, export_csv

    with Pupper.connect("sim") as robot, Recorder(robot, "run.mcap"):
        ...                                   # every TELEMETRY frame and sent frame is logged
    log = read_log("run.mcap")
    log.t, log.q, log.current                 # numpy arrays: (N,), (N, 12), (N, 12)
    export_csv("run.mcap", "run.csv")

Three JSON-encoded channels, each with a JSON Schema (``jsonschema`` encoding, so Foxglove
shows and plots the fields): ``/telemetry`` (one message per TELEMETRY frame; log time = host
receive time), ``/commands`` (every frame the client sent: motion commands, ARM, SET_CONFIG,
...) and ``/events`` (NACK, FAULT, HELLO_ACK, LINK_LOST, RECONNECTED). A ``pupper`` metadata
record holds the port, firmware version and schema hashes.

The live view's channels too (``host_sdk.scene``, the same message builder as
``host_sdk.view.LiveView``), at ``scene_rate_hz`` (default 50 Hz; 0: none): ``/tf`` (a
transform per URDF link), ``/joint_states``, ``/pupper/joints``, ``/pupper/imu``,
``/pupper/body_velocity``, ``/pupper/status``, ``/pupper/foot_targets`` (from the last
JOINT_PD / CARTESIAN_IMPEDANCE command sent) and, on the in-process ``sim`` port, the
ground truth (``/ground_truth/pose``, ``world`` -> ``base``). The URDF is in the file three
ways: a ``/robot_description`` message (std_msgs/String: Foxglove's URDF layer, source
"Topic"), an attachment ``pupper.urdf`` and a ``robot_description`` metadata record. So a
recorded run replays in Foxglove's 3D panel, not only in plots.

The recorder never drops a frame: the client's reader thread only enqueues the (immutable)
frame; a writer thread encodes and writes. Frames lost on the link itself show up as
``dropped`` (sequence gaps) in every message and in ``LogData.dropped``.
"""
import csv
import json
import queue
import threading
import time

import numpy as np

from host_sdk.errors import PupperError

TELEMETRY_TOPIC = "/telemetry"
COMMANDS_TOPIC = "/commands"
EVENTS_TOPIC = "/events"
# Bytes per MCAP chunk: what a crash can lose at most (the file stays readable up to the
# last complete chunk); about 0.5 s of 1 kHz telemetry.
DEFAULT_CHUNK_SIZE = 256 * 1024
# Frames per second of the 3D-view channels (each frame is ~10 KB of JSON: /tf alone has 17
# transforms); /telemetry keeps every frame.
DEFAULT_SCENE_RATE_HZ = 50.0
URDF_ATTACHMENT = "pupper.urdf"

_NUM = {"type": "number"}
_INT = {"type": "integer"}


def _arr(n, doc):
    return {"type": "array", "items": _NUM, "minItems": n, "maxItems": n, "description": doc}


TELEMETRY_SCHEMA = {
    "title": "pupper.Telemetry",
    "description": "One TELEMETRY frame of the Pupper firmware (SI units).",
    "type": "object",
    "properties": {
        "seq": dict(_INT, description="frame sequence number (u16)"),
        "tick": dict(_INT, description="firmware control tick"),
        "timestamp_us": dict(_INT, description="firmware clock, us (wraps at 2^32)"),
        "mode": dict(_INT, description="control mode value"),
        "mode_name": {"type": "string", "description": "control mode name"},
        "status": dict(_INT, description="status and latched fault bits"),
        "faults": {"type": "array", "items": {"type": "string"},
                   "description": "names of the fault bits set"},
        "last_cmd_seq": dict(_INT, description="seq of the last accepted host frame"),
        "q": _arr(12, "joint position, rad"),
        "dq": _arr(12, "joint velocity, rad/s"),
        "current": _arr(12, "measured motor current, A"),
        "tau": _arr(12, "commanded joint torque after safety, Nm"),
        "quat": _arr(4, "attitude (w, x, y, z), body to world"),
        "gyro": _arr(3, "angular rate, body frame, rad/s"),
        "accel": _arr(3, "specific force, body frame, m/s^2"),
        "tick_us_max": dict(_INT, description="longest firmware tick since last frame, us"),
        "dropped": dict(_INT, description="frames missing by seq just before this one"),
        "rx_wall_ns": dict(_INT, description="host receive time, ns since the epoch"),
        "rx_frames": _INT, "rx_crc_errors": _INT, "rx_malformed": _INT, "rx_oversize": _INT,
        "rx_unknown": _INT, "rx_rejected": _INT, "rx_seq_gaps": _INT,
    },
    "required": ["seq", "tick", "mode", "status", "q", "dq", "current", "tau"],
}

COMMAND_SCHEMA = {
    "title": "pupper.Command",
    "description": "A frame sent by the host; the message's fields (SI units) alongside.",
    "type": "object",
    "properties": {
        "message": {"type": "string", "description": "message name, e.g. JOINT_PD_COMMAND"},
        "seq": dict(_INT, description="host frame sequence number"),
        "tau": _arr(12, "Nm"), "q_ref": _arr(12, "rad"), "dq_ref": _arr(12, "rad/s"),
        "kp": _arr(12, "Nm/rad or N/m"), "kd": _arr(12, "Nm s/rad or N s/m"),
        "tau_ff": _arr(12, "Nm"), "r_ref": _arr(12, "m"), "v_ref": _arr(12, "m/s"),
        "f_ff": _arr(12, "N"),
    },
    "required": ["message", "seq"],
    "additionalProperties": True,
}

EVENT_SCHEMA = {
    "title": "pupper.Event",
    "description": "Link and safety events: NACK, FAULT, HELLO_ACK, LINK_LOST, RECONNECTED.",
    "type": "object",
    "properties": {
        "type": {"type": "string"},
        "request": {"type": "string"}, "seq": _INT, "code": _INT, "code_name": {"type": "string"},
        "detail": {"type": "string"}, "fault": {"type": "string"}, "joint": _INT,
        "value": _NUM, "tick": _INT,
    },
    "required": ["type"],
    "additionalProperties": True,
}


class LogError(PupperError):
    """A log file cannot be written or read."""


def _jsonable(v):
    if isinstance(v, (bytes, bytearray)):
        return v.decode(errors="replace")
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, tuple):
        return list(v)
    if isinstance(v, (np.integer,)):
        return int(v)
    if isinstance(v, (np.floating,)):
        return float(v)
    return v


class McapLogWriter:
    """Low-level MCAP writer with the three Pupper channels (thread-safe); with
    ``urdf_xml``, also the live view's channels (``host_sdk.scene.TOPICS``) and the URDF as
    a ``/robot_description`` message, an attachment and a metadata record."""

    def __init__(self, path, metadata=None, chunk_size=DEFAULT_CHUNK_SIZE, urdf_xml=None):
        from mcap.writer import Writer

        self.path = str(path)
        try:
            self._file = open(self.path, "wb")
        except OSError as e:
            raise LogError("cannot write log %r: %s" % (self.path, e)) from e
        self._lock = threading.Lock()
        self._writer = Writer(self._file, chunk_size=chunk_size)
        self._writer.start(profile="", library="pupper host_sdk")
        self._channels = {}
        self._seq = {}
        for topic, sch in ((TELEMETRY_TOPIC, TELEMETRY_SCHEMA), (COMMANDS_TOPIC, COMMAND_SCHEMA),
                           (EVENTS_TOPIC, EVENT_SCHEMA)):
            sid = self._writer.register_schema(name=sch["title"], encoding="jsonschema",
                                               data=json.dumps(sch).encode())
            self._channels[topic] = self._writer.register_channel(
                topic=topic, message_encoding="json", schema_id=sid)
            self._seq[topic] = 0
        if metadata:
            self._writer.add_metadata("pupper", {k: str(v) for k, v in metadata.items()})
        self._finished = False
        if urdf_xml is not None:
            from host_sdk import scene

            ids = {}
            for topic, name in scene.TOPICS.items():
                if name not in ids:
                    ids[name] = self._writer.register_schema(
                        name=name, encoding="jsonschema",
                        data=json.dumps(scene.SCHEMAS[name]).encode())
                self._channels[topic] = self._writer.register_channel(
                    topic=topic, message_encoding="json", schema_id=ids[name])
                self._seq[topic] = 0
            now = time.time_ns()
            self._writer.add_attachment(create_time=now, log_time=now, name=URDF_ATTACHMENT,
                                        media_type="application/xml",
                                        data=urdf_xml.encode())
            self._writer.add_metadata("robot_description", {"format": "urdf",
                                                            "data": urdf_xml})
            self.write(scene.ROBOT_DESCRIPTION_TOPIC, now, {"data": urdf_xml})

    def write(self, topic, log_time_ns, message):
        data = json.dumps(message, separators=(",", ":"), default=_jsonable).encode()
        with self._lock:
            if self._finished:
                raise LogError("log %r is closed" % self.path)
            seq = self._seq[topic]
            self._seq[topic] = seq + 1
            self._writer.add_message(self._channels[topic], log_time=int(log_time_ns),
                                     data=data, publish_time=int(log_time_ns),
                                     sequence=seq & 0xFFFFFFFF)

    def close(self):
        with self._lock:
            if self._finished:
                return
            self._finished = True
            self._writer.finish()
            self._file.close()


class Recorder:
    """Records a ``Pupper`` client's telemetry, sent frames and events to an MCAP file.

    ``Recorder(client, "run.mcap", csv_path=None)`` starts at once; ``close()`` (or leaving
    the ``with`` block) flushes and finishes the file, then writes the CSV if asked.
    ``frames`` counts telemetry frames written, ``commands`` sent frames, ``events`` events,
    ``dropped`` frames the link lost (sequence gaps), ``scene_frames`` the frames written to
    the 3D-view channels (at most ``scene_rate_hz`` a second, by receive time; 0 or None:
    no 3D-view channels). ``set_commanded(vx=, vy=, yaw_rate=)`` records the body velocity a
    driver commands (``/pupper/body_velocity``); the wire carries only joint or foot targets.
    """

    def __init__(self, client, path, csv_path=None, commands=True, events=True,
                 chunk_size=DEFAULT_CHUNK_SIZE, scene_rate_hz=DEFAULT_SCENE_RATE_HZ):
        self.client = client
        self.path = str(path)
        self.csv_path = csv_path
        self._scene = None
        self._scene_period_s = 0.0
        self._last_scene = -float("inf")
        self._foot_targets = None
        self._commanded = None
        self.scene_frames = 0
        urdf_xml = None
        if scene_rate_hz:
            if not scene_rate_hz > 0:
                raise LogError("scene_rate_hz must be > 0 (or 0/None for none), got %r"
                               % (scene_rate_hz,))
            from host_sdk.scene import RobotScene
            from host_sdk.urdf import urdf_xml as make_urdf

            self._scene = RobotScene()
            self._scene_period_s = 1.0 / float(scene_rate_hz)
            urdf_xml = make_urdf()
        # On the in-process "sim" port, the emulator's ground truth goes into the log too.
        self._emulator = getattr(getattr(client, "_transport", None), "emulator", None)
        info = client.info
        meta = {"port": client.port, "started_ns": time.time_ns()}
        if info is not None:
            meta.update(firmware_version=info.firmware_version, board=info.board,
                        protocol=info.protocol_version, schema_hash="0x%08X" % info.schema_hash,
                        host_schema_hash="0x%08X" % info.host_schema_hash,
                        session_id=info.session_id)
        self._log = McapLogWriter(self.path, meta, chunk_size=chunk_size, urdf_xml=urdf_xml)
        self._q = queue.SimpleQueue()
        self.frames = 0
        self.commands = 0
        self.events = 0
        self.dropped = 0
        self._error = None
        self._closed = False
        self._thread = threading.Thread(target=self._run, name="pupper-recorder", daemon=True)
        self._thread.start()
        self._removers = [client.on_telemetry(self._on_telemetry)]
        if commands:
            self._removers.append(client.on_command(self._on_command))
        if events:
            self._removers.append(client.on_event(self._on_event))

    def set_commanded(self, vx=None, vy=None, yaw_rate=None):
        """The body velocity command (m/s, rad/s) in force from now on (None: unknown)."""
        d = {k: float(v) for k, v in (("vx", vx), ("vy", vy), ("yaw_rate", yaw_rate))
             if v is not None}
        self._commanded = d or None

    def _on_telemetry(self, frame):
        self._q.put((0, frame))
        if self._scene is not None and frame.rx_time - self._last_scene >= self._scene_period_s:
            self._last_scene = frame.rx_time
            gt = None
            if self._emulator is not None:
                from host_sdk.scene import emulator_ground_truth
                gt = emulator_ground_truth(self._emulator)
            commanded = dict(self._commanded or {})
            if self._foot_targets is not None:
                commanded["foot_targets"] = self._foot_targets
            self._q.put((3, (frame, commanded or None, gt)))

    def _on_command(self, name, seq, fields, wall_ns):
        self._q.put((1, (name, seq, fields, wall_ns)))
        if self._scene is not None:
            from host_sdk.scene import foot_targets_from_command
            targets = foot_targets_from_command(name, fields)
            if targets is not None:
                self._foot_targets = targets

    def _on_event(self, event):
        self._q.put((2, dict(event)))

    def _run(self):
        log = self._log
        while True:
            kind, item = self._q.get()
            if kind is None:
                return
            try:
                if kind == 0:
                    log.write(TELEMETRY_TOPIC, item.rx_wall_ns, item.as_dict())
                    self.frames += 1
                    self.dropped += item.dropped
                elif kind == 1:
                    name, seq, fields, wall_ns = item
                    msg = {"message": name, "seq": seq}
                    msg.update(fields)
                    log.write(COMMANDS_TOPIC, wall_ns, msg)
                    self.commands += 1
                elif kind == 3:
                    frame, commanded, gt = item
                    t_ns = frame.rx_wall_ns
                    for topic, msg in self._scene.messages(frame, t_ns, commanded, gt):
                        log.write(topic, t_ns, msg)
                    self.scene_frames += 1
                else:
                    log.write(EVENTS_TOPIC, item.get("rx_wall_ns", time.time_ns()), item)
                    self.events += 1
            except Exception as e:  # keep the first error for close()
                if self._error is None:
                    self._error = e

    @property
    def backlog(self):
        """Items received but not yet written."""
        return self._q.qsize()

    def close(self):
        """Stop recording, finish the MCAP file, export CSV if asked. Idempotent."""
        if self._closed:
            return
        self._closed = True
        for remove in self._removers:
            remove()
        self._q.put((None, None))
        self._thread.join()
        self._log.close()
        if self._error is not None:
            raise LogError("recording to %r failed: %s" % (self.path, self._error))
        if self.csv_path:
            export_csv(self.path, self.csv_path)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


# ---- reading --------------------------------------------------------------------------

def iter_log(path, topics=None):
    """Yield ``(topic, log_time_ns, message_dict)`` from an MCAP log in log-time order.

    Reads a finished file through its index, and an unfinished one (a crashed recorder) in
    streaming mode up to its last complete chunk."""
    from mcap.reader import NonSeekingReader, make_reader

    if topics is not None:
        topics = [topics] if isinstance(topics, str) else list(topics)
    try:
        f = open(str(path), "rb")
    except OSError as e:
        raise LogError("cannot read log %r: %s" % (path, e)) from e
    with f:
        try:
            reader = make_reader(f)
            it = reader.iter_messages(topics=topics)
            first = next(it, None)
        except Exception:
            f.seek(0)
            reader = NonSeekingReader(f, validate_crcs=False)
            it = reader.iter_messages(topics=topics, log_time_order=False)
            try:
                first = next(it, None)
            except Exception as e:
                if not _is_truncation(e):
                    raise
                first = None
        if first is None:
            return
        try:
            for _schema, channel, message in _chain(first, it):
                yield channel.topic, message.log_time, json.loads(message.data)
        except Exception as e:
            if not _is_truncation(e):
                raise


def _chain(first, it):
    yield first
    yield from it


def _is_truncation(e):
    import struct

    from mcap.exceptions import McapError

    return isinstance(e, (McapError, EOFError, ValueError, OSError, struct.error))


def read_metadata(path):
    """The ``pupper`` metadata record of a log as a dict ({} if absent)."""
    from mcap.reader import make_reader

    try:
        with open(str(path), "rb") as f:
            for rec in make_reader(f).iter_metadata():
                if rec.name == "pupper":
                    return dict(rec.metadata)
    except Exception:
        return {}
    return {}


class LogData:
    """A log loaded for analysis: numpy arrays of every telemetry field plus the lists
    ``commands`` and ``events``.

    Arrays (N frames): ``t`` (s, host receive time from the first frame), ``rx_wall_ns``,
    ``t_fw`` (s, firmware clock unwrapped, from the first frame), ``seq``, ``tick``,
    ``timestamp_us``, ``mode``, ``status``, ``last_cmd_seq``, ``dropped``, ``tick_us_max``;
    (N, 12) ``q``, ``dq``, ``current``, ``tau``; (N, 4) ``quat``; (N, 3) ``gyro``,
    ``accel``. ``link`` maps each firmware rx_* counter to an array. ``metadata`` is the
    recording's metadata dict. ``len(log)`` is the number of frames.
    """

    SCALARS = ("seq", "tick", "timestamp_us", "mode", "status", "last_cmd_seq", "dropped",
               "tick_us_max", "rx_wall_ns")
    VECTORS = (("q", 12), ("dq", 12), ("current", 12), ("tau", 12), ("quat", 4), ("gyro", 3),
               ("accel", 3))
    LINK = ("rx_frames", "rx_crc_errors", "rx_malformed", "rx_oversize", "rx_unknown",
            "rx_rejected", "rx_seq_gaps")

    def __init__(self, telemetry, commands, events, metadata):
        n = len(telemetry)
        self.faults = [m.get("faults", []) for m in telemetry]
        self.mode_names = [m.get("mode_name", "") for m in telemetry]
        for name in self.SCALARS:
            setattr(self, name, np.array([m.get(name, 0) for m in telemetry], dtype=np.int64))
        for name, width in self.VECTORS:
            a = np.array([m[name] for m in telemetry], dtype=float) if n else np.zeros((0,
                                                                                     width))
            setattr(self, name, a.reshape(n, width))
        self.link = {k: np.array([m.get(k, 0) for m in telemetry], dtype=np.int64)
                     for k in self.LINK}
        self.t = (self.rx_wall_ns - self.rx_wall_ns[0]) * 1e-9 if n else np.zeros(0)
        if n:
            steps = np.diff(self.timestamp_us) % (1 << 32)
            self.t_fw = np.concatenate([[0], np.cumsum(steps)]) * 1e-6
        else:
            self.t_fw = np.zeros(0)
        self.commands = commands
        self.events = events
        self.metadata = metadata

    def __len__(self):
        return len(self.seq)

    @property
    def missing(self):
        """Total frames the link lost (sum of sequence gaps)."""
        return int(self.dropped.sum())

    def __repr__(self):
        span = float(self.t[-1]) if len(self) else 0.0
        return "<LogData %d frames over %.3f s, %d missing, %d commands, %d events>" % (
            len(self), span, self.missing, len(self.commands), len(self.events))


def read_log(path):
    """Load an MCAP log written by ``Recorder`` into a ``LogData``."""
    telemetry, commands, events = [], [], []
    for topic, log_time, msg in iter_log(path, topics=(TELEMETRY_TOPIC, COMMANDS_TOPIC,
                                                       EVENTS_TOPIC)):
        if topic == TELEMETRY_TOPIC:
            telemetry.append(msg)
        elif topic == COMMANDS_TOPIC:
            msg["log_time_ns"] = log_time
            commands.append(msg)
        elif topic == EVENTS_TOPIC:
            msg["log_time_ns"] = log_time
            events.append(msg)
    return LogData(telemetry, commands, events, read_metadata(path))


def csv_header():
    """Column names of the telemetry CSV export."""
    cols = ["t_s", "t_fw_s", "rx_wall_ns", "seq", "tick", "timestamp_us", "mode", "mode_name",
            "status", "faults", "last_cmd_seq", "dropped", "tick_us_max"]
    for name, width in LogData.VECTORS:
        if name == "quat":
            cols += ["quat_w", "quat_x", "quat_y", "quat_z"]
        elif width == 3:
            cols += ["%s_%s" % (name, a) for a in "xyz"]
        else:
            cols += ["%s%d" % (name, i) for i in range(width)]
    return cols + list(LogData.LINK)


def export_csv(log, csv_path):
    """Write the telemetry of ``log`` (a path or a ``LogData``) as CSV, one row per frame;
    returns the number of rows. Columns: ``csv_header()``; units as in TELEMETRY."""
    if not isinstance(log, LogData):
        log = read_log(log)
    with open(str(csv_path), "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(csv_header())
        for i in range(len(log)):
            row = ["%.9f" % log.t[i], "%.6f" % log.t_fw[i], int(log.rx_wall_ns[i]),
                   int(log.seq[i]), int(log.tick[i]), int(log.timestamp_us[i]),
                   int(log.mode[i]), log.mode_names[i], int(log.status[i]),
                   "|".join(log.faults[i]), int(log.last_cmd_seq[i]), int(log.dropped[i]),
                   int(log.tick_us_max[i])]
            for name, _width in LogData.VECTORS:
                row.extend(repr(float(x)) for x in getattr(log, name)[i])
            row.extend(int(log.link[k][i]) for k in LogData.LINK)
            w.writerow(row)
    return len(log)
