"""The message table: the single source of truth of the Pupper wire protocol.

Every message has an id, a name, a direction and fields with a wire type (a ``struct``
format character; ``s`` is a fixed-size NUL-padded UTF-8 string whose count is its byte
length), a count and an SI unit. Integers and floats are little-endian; floats are IEEE
float32. The portable codec (``protocol.wire``), the construct codec (``protocol.host``),
the docs and the schema hash are all derived from this table. Portable: plain classes and
tuples, importable under MicroPython.

Compatibility rule: within one major version a new minor version may only append fields
(marked ``since=minor``) to the end of a message or add new messages; an older decoder
ignores appended bytes and a newer decoder reads missing appended fields as zero.
"""
import binascii

PROTOCOL_MAJOR = 1
PROTOCOL_MINOR = 1

TO_FIRMWARE = "host->firmware"
TO_HOST = "firmware->host"

NUM_JOINTS = 12

# Control modes (TELEMETRY.mode).
MODE_IDLE = 0
MODE_DAMPING = 1
MODE_TORQUE = 2
MODE_JOINT_PD = 3
MODE_CARTESIAN_IMPEDANCE = 4
MODE_NAMES = ("IDLE", "DAMPING", "TORQUE", "JOINT_PD", "CARTESIAN_IMPEDANCE")

# TELEMETRY.status bits. Bits 0..1 are state; the rest are faults (latched until re-arm,
# except where noted in docs/firmware.md).
STATUS_ARMED = 1 << 0
STATUS_ESTOP = 1 << 1
STATUS_WATCHDOG = 1 << 2
STATUS_FEEDBACK_LOST = 1 << 3
STATUS_POSITION_LIMIT = 1 << 4
STATUS_CURRENT_LIMIT = 1 << 5
STATUS_THERMAL_LIMIT = 1 << 6
STATUS_INTERNAL_ERROR = 1 << 7
STATUS_IMU_ERROR = 1 << 8
STATUS_LEG_SATURATED = 1 << 9
STATUS_CAN_TX_ERROR = 1 << 10
STATUS_CONFIG_ERROR = 1 << 11
STATUS_TURN_COUNT_LOST = 1 << 12
STATUS_ENCODER_STUCK = 1 << 13
STATUS_CAN_LOSS = 1 << 14
STATUS_BITS = (
    ("ARMED", STATUS_ARMED),
    ("ESTOP", STATUS_ESTOP),
    ("WATCHDOG", STATUS_WATCHDOG),
    ("FEEDBACK_LOST", STATUS_FEEDBACK_LOST),
    ("POSITION_LIMIT", STATUS_POSITION_LIMIT),
    ("CURRENT_LIMIT", STATUS_CURRENT_LIMIT),
    ("THERMAL_LIMIT", STATUS_THERMAL_LIMIT),
    ("INTERNAL_ERROR", STATUS_INTERNAL_ERROR),
    ("IMU_ERROR", STATUS_IMU_ERROR),
    ("LEG_SATURATED", STATUS_LEG_SATURATED),
    ("CAN_TX_ERROR", STATUS_CAN_TX_ERROR),
    ("CONFIG_ERROR", STATUS_CONFIG_ERROR),
    ("TURN_COUNT_LOST", STATUS_TURN_COUNT_LOST),
    ("ENCODER_STUCK", STATUS_ENCODER_STUCK),
    ("CAN_LOSS", STATUS_CAN_LOSS),
)

# NACK / HELLO_ACK.result error codes.
ERR_OK = 0
ERR_UNKNOWN_MESSAGE = 1
ERR_WRONG_STATE = 2
ERR_OUT_OF_RANGE = 3
ERR_NON_FINITE = 4
ERR_VERSION_MISMATCH = 5
ERR_BUSY = 6
ERR_MALFORMED = 7
ERROR_NAMES = ("OK", "UNKNOWN_MESSAGE", "WRONG_STATE", "OUT_OF_RANGE", "NON_FINITE",
               "VERSION_MISMATCH", "BUSY", "MALFORMED")

# FAULT.code values: the status bit index of the fault that latched.
FAULT_CODES = tuple((name, bit) for name, bit in STATUS_BITS if bit > STATUS_ESTOP) + (
    ("ESTOP", STATUS_ESTOP),)


class Field:
    """One field: ``name``, struct ``wtype``, ``count`` values, SI ``unit``, and ``since``
    (the minor version that appended it; 0 for base fields)."""

    def __init__(self, name, wtype, count=1, unit="", doc="", since=0):
        self.name = name
        self.wtype = wtype
        self.count = count
        self.unit = unit
        self.doc = doc
        self.since = since

    def __repr__(self):
        return "Field(%r, %r, %d, %r)" % (self.name, self.wtype, self.count, self.unit)


class MessageDef:
    """One message definition: numeric ``id`` (0..255), ``name``, ``direction``, ``fields``."""

    def __init__(self, msg_id, name, direction, fields, doc=""):
        self.id = msg_id
        self.name = name
        self.direction = direction
        self.fields = tuple(fields)
        self.doc = doc

    def __repr__(self):
        return "MessageDef(0x%02X, %r)" % (self.id, self.name)


_J = NUM_JOINTS


def _j(name, unit, doc):
    return Field(name, "f", _J, unit, doc)


_CONFIG_FIELDS = (
    Field("watchdog_timeout_ms", "H", 1, "ms", "no valid command for this long -> DAMPING"),
    Field("damping_timeout_ms", "H", 1, "ms", "time in DAMPING after a watchdog trip before IDLE"),
    Field("feedback_timeout_ms", "H", 1, "ms", "a motor silent this long -> FEEDBACK_LOST fault"),
    Field("telemetry_decimation", "H", 1, "ticks", "TELEMETRY every N control ticks (>= 1)"),
    Field("current_limit_a", "f", 1, "A", "per-motor current limit (<= 10 A)"),
    Field("q_min", "f", _J, "rad", "per-joint lower position limit"),
    Field("q_max", "f", _J, "rad", "per-joint upper position limit"),
    Field("kp_max", "f", 1, "Nm/rad", "cap on JOINT_PD kp"),
    Field("kd_max", "f", 1, "Nm s/rad", "cap on JOINT_PD kd"),
    Field("cart_kp_max", "f", 1, "N/m", "cap on CARTESIAN_IMPEDANCE kp"),
    Field("cart_kd_max", "f", 1, "N s/m", "cap on CARTESIAN_IMPEDANCE kd"),
    Field("damping_kd", "f", 1, "Nm s/rad", "joint damping gain in DAMPING mode"),
    Field("zero_offset", "f", _J, "rad", "joint angle at the motor's zero (calibration)"),
)

MESSAGES = (
    # ---- host -> firmware ----------------------------------------------------------
    MessageDef(0x01, "HELLO", TO_FIRMWARE, (
        Field("proto_major", "B", 1, "", "host protocol major version"),
        Field("proto_minor", "B", 1, "", "host protocol minor version"),
        Field("session_id", "I", 1, "", "random id chosen by the host, echoed in HELLO_ACK"),
        Field("schema_hash", "I", 1, "", "host's schema hash"),
    ), "Open a session; answered by HELLO_ACK."),
    MessageDef(0x02, "ARM", TO_FIRMWARE, (), "Allow modes other than IDLE/DAMPING. ACK/NACK."),
    MessageDef(0x03, "DISARM", TO_FIRMWARE, (), "Leave control: DAMPING, then IDLE. ACK."),
    MessageDef(0x04, "ESTOP", TO_FIRMWARE, (), "Zero current from this tick; latched. ACK."),
    MessageDef(0x05, "CLEAR_ESTOP", TO_FIRMWARE, (), "Release the e-stop latch (ARM again). ACK."),
    MessageDef(0x06, "SET_CONFIG", TO_FIRMWARE, _CONFIG_FIELDS + (
        Field("persist", "B", 1, "", "1: also write to the board's config store"),
    ), "Replace the configuration (validated as a whole; NACK leaves it unchanged)."),
    MessageDef(0x07, "GET_CONFIG", TO_FIRMWARE, (), "Request the configuration; answered by CONFIG."),
    MessageDef(0x08, "PING", TO_FIRMWARE, (
        Field("nonce", "I", 1, "", "echoed in PONG"),
    ), "Round-trip probe; answered by PONG."),
    MessageDef(0x10, "TORQUE_COMMAND", TO_FIRMWARE, (
        _j("tau", "Nm", "joint torque"),
    ), "TORQUE mode: joint torques passed through the actuator model."),
    MessageDef(0x11, "JOINT_PD_COMMAND", TO_FIRMWARE, (
        _j("q_ref", "rad", "joint position target"),
        _j("dq_ref", "rad/s", "joint velocity target"),
        _j("kp", "Nm/rad", "position gain"),
        _j("kd", "Nm s/rad", "velocity gain"),
        _j("tau_ff", "Nm", "feed-forward torque"),
    ), "JOINT_PD mode: tau = kp (q_ref - q) + kd (dq_ref - dq) + tau_ff."),
    MessageDef(0x12, "CARTESIAN_IMPEDANCE_COMMAND", TO_FIRMWARE, (
        _j("r_ref", "m", "foot position target, 4 legs x (x, y, z), body frame"),
        _j("v_ref", "m/s", "foot velocity target, body frame"),
        _j("f_ff", "N", "feed-forward foot force, body frame"),
        _j("kp", "N/m", "stiffness per axis"),
        _j("kd", "N s/m", "damping per axis"),
    ), "CARTESIAN_IMPEDANCE mode: F = kp (r_ref - r) + kd (v_ref - v) + f_ff, tau = J^T F."),
    # ---- firmware -> host ----------------------------------------------------------
    MessageDef(0x81, "HELLO_ACK", TO_HOST, (
        Field("proto_major", "B", 1, "", "firmware protocol major version"),
        Field("proto_minor", "B", 1, "", "firmware protocol minor version"),
        Field("schema_hash", "I", 1, "", "firmware's schema hash"),
        Field("firmware_version", "s", 16, "", "firmware version string"),
        Field("board", "s", 16, "", "board name"),
        Field("joint_count", "B", 1, "", "number of joints"),
        Field("session_id", "I", 1, "", "echo of HELLO.session_id"),
        Field("result", "B", 1, "", "0 accepted, else an error code (VERSION_MISMATCH)"),
    ), "Answer to HELLO."),
    MessageDef(0x82, "TELEMETRY", TO_HOST, (
        Field("tick", "I", 1, "ticks", "firmware control tick counter"),
        Field("timestamp_us", "I", 1, "us", "firmware clock (wraps at 2^32)"),
        Field("mode", "B", 1, "", "active control mode"),
        Field("status", "I", 1, "", "status and latched fault bits"),
        Field("last_cmd_seq", "H", 1, "", "seq of the last accepted host frame"),
        _j("q", "rad", "joint position"),
        _j("dq", "rad/s", "joint velocity"),
        _j("current", "A", "measured motor current, joint side (direction sign applied)"),
        _j("tau", "Nm", "commanded joint torque after safety"),
        Field("quat", "f", 4, "", "attitude estimate (w, x, y, z), body to world"),
        Field("gyro", "f", 3, "rad/s", "angular rate, body frame"),
        Field("accel", "f", 3, "m/s^2", "specific force, body frame"),
        Field("rx_frames", "I", 1, "", "host frames decoded"),
        Field("rx_crc_errors", "I", 1, "", "host frames dropped for CRC"),
        Field("rx_malformed", "I", 1, "", "host frames dropped as malformed"),
        Field("rx_oversize", "I", 1, "", "host frames dropped as oversize"),
        Field("rx_unknown", "I", 1, "", "host frames of unknown id"),
        Field("rx_rejected", "I", 1, "", "host frames NACKed"),
        Field("rx_seq_gaps", "I", 1, "", "host frames missing by sequence number"),
        Field("tick_us_max", "H", 1, "us", "longest tick since the last TELEMETRY"),
        Field("turn_ambiguous", "I", 1, "", "rotor turn choices across feedback gaps that "
              "the data contradicted (all joints)", since=1),
        Field("can_fb_received", "I", 2, "", "C610 feedback frames decoded, per CAN bus",
              since=1),
        Field("can_fb_missing", "I", 2, "", "C610 feedback frames missed (gaps), per CAN bus",
              since=1),
    ), "State of the robot, every telemetry_decimation ticks."),
    MessageDef(0x83, "ACK", TO_HOST, (
        Field("ack_seq", "H", 1, "", "seq of the acknowledged host frame"),
        Field("msg_id", "B", 1, "", "id of the acknowledged host frame"),
    ), "Request accepted."),
    MessageDef(0x84, "NACK", TO_HOST, (
        Field("ack_seq", "H", 1, "", "seq of the refused host frame"),
        Field("msg_id", "B", 1, "", "id of the refused host frame"),
        Field("code", "B", 1, "", "error code"),
        Field("detail", "s", 32, "", "field and value at fault, or the reason"),
    ), "Request refused; the previous command stays in force."),
    MessageDef(0x85, "FAULT", TO_HOST, (
        Field("code", "B", 1, "", "fault code (status bit index)"),
        Field("joint", "b", 1, "", "joint index, -1 when not joint-specific"),
        Field("value", "f", 1, "", "measured value that tripped it (SI units of the fault)"),
        Field("tick", "I", 1, "ticks", "tick at which it latched"),
    ), "A fault latched."),
    MessageDef(0x86, "PONG", TO_HOST, (
        Field("nonce", "I", 1, "", "echo of PING.nonce"),
        Field("ack_seq", "H", 1, "", "seq of the PING"),
        Field("timestamp_us", "I", 1, "us", "firmware clock"),
        Field("tick", "I", 1, "ticks", "firmware tick"),
    ), "Answer to PING."),
    MessageDef(0x87, "CONFIG", TO_HOST, (
        Field("ack_seq", "H", 1, "", "seq of the GET_CONFIG / SET_CONFIG"),
    ) + _CONFIG_FIELDS, "The configuration in force."),
)

BY_NAME = {}
BY_ID = {}
for _m in MESSAGES:
    BY_NAME[_m.name] = _m
    BY_ID[_m.id] = _m
del _m

# Requests answered by ACK or NACK.
ACKED = ("ARM", "DISARM", "ESTOP", "CLEAR_ESTOP", "SET_CONFIG")
# Motion commands: refused by NACK, accepted silently (TELEMETRY.last_cmd_seq echoes them).
COMMANDS = ("TORQUE_COMMAND", "JOINT_PD_COMMAND", "CARTESIAN_IMPEDANCE_COMMAND")


def canonical_text():
    """The text the schema hash is computed over: every definition, in table order."""
    parts = []
    for m in MESSAGES:
        parts.append("%d:%s:%s{" % (m.id, m.name, m.direction))
        for f in m.fields:
            parts.append("%s:%s:%d:%s:%d;" % (f.name, f.wtype, f.count, f.unit, f.since))
        parts.append("}")
    return "".join(parts)


_hash = None


def schema_hash():
    """CRC-32 of ``canonical_text()``: equal on both ends iff they share the definitions."""
    global _hash
    if _hash is None:
        _hash = binascii.crc32(canonical_text().encode()) & 0xFFFFFFFF
    return _hash
