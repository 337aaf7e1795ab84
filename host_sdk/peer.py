"""The firmware at the other end of a link: what its HELLO_ACK said (``PupperInfo``), whether
the two protocol ends can talk (``check_peer``), and what a silent link means
(``describe_silence``, the text of a ``Timeout``)."""
from dataclasses import dataclass

from protocol import compat, schema
from host_sdk.errors import ConnectionFailed, VersionMismatch


def error_code_name(code):
    """The schema's name of a NACK/HELLO_ACK result code (``ERROR_<n>`` if unknown)."""
    return schema.ERROR_NAMES[code] if 0 <= code < len(schema.ERROR_NAMES) else "ERROR_%d" % code


def describe_silence(what, stats, frame_age_s, bytes_age_s, waiting_for="telemetry",
                     waited_s=None):
    """``what`` (e.g. "no telemetry for 1 s on '/dev/pts/0'") followed by what the link
    showed (age of the last frame and of the last byte, frames, CRC errors, sequence gaps)
    and what that means, for a Timeout. ``stats`` is ``Pupper.stats``; ages in seconds or
    None (never). ``waiting_for`` "telemetry" or "answer" (a request that got no reply
    within ``waited_s`` seconds, while frames may still have come)."""
    frames = stats.get("frames", 0)
    crc = stats.get("crc_errors", 0)
    gaps = stats.get("telemetry_dropped", 0)
    nbytes = stats.get("bytes_rx", 0)
    seen = "%d frames (%d telemetry), %d CRC errors, %d sequence gaps, %d bytes received" % (
        frames, stats.get("telemetry_frames", 0), crc, gaps, nbytes)
    if frame_age_s is None:
        last = "no frame received yet"
    else:
        last = "last frame %.2f s ago" % frame_age_s
    if bytes_age_s is not None and (frame_age_s is None or bytes_age_s + 0.05 < frame_age_s):
        last += ", last byte %.2f s ago" % bytes_age_s
        meaning = ("bytes arrive but do not decode into frames: a corrupting link, another "
                   "program or baud rate on the port, or a firmware of another protocol "
                   "version (check `pupper info`)")
    elif nbytes == 0:
        meaning = ("nothing has arrived on this port: is the firmware (or `pupper sim serve`) "
                   "running, and is this its port?")
    elif (waiting_for == "answer" and frame_age_s is not None and waited_s is not None
          and frame_age_s < waited_s):
        meaning = ("the firmware is sending but did not answer this request: it was lost "
                   "(see its rx counters in TELEMETRY.link) or the firmware is busy")
    else:
        meaning = ("the firmware or emulator stopped sending: is it still running, or is "
                   "its machine overloaded? (an overloaded emulator reports the ticks it "
                   "missed)")
    return "%s (%s; link since connect: %s): %s" % (what, last, seen, meaning)


@dataclass(frozen=True)
class PupperInfo:
    """What HELLO_ACK said, plus the host's side for comparison."""

    port: str
    firmware_version: str
    board: str
    protocol_major: int
    protocol_minor: int
    schema_hash: int
    joint_count: int
    session_id: int
    host_protocol_major: int = schema.PROTOCOL_MAJOR
    host_protocol_minor: int = schema.PROTOCOL_MINOR
    host_schema_hash: int = 0
    compatible: bool = True
    warning: str = ""

    @property
    def protocol_version(self):
        return "%d.%d" % (self.protocol_major, self.protocol_minor)

    @property
    def host_protocol_version(self):
        return "%d.%d" % (self.host_protocol_major, self.host_protocol_minor)

    def __str__(self):
        return ("firmware %s on %s, protocol %s (schema 0x%08X), %d joints; host protocol %s "
                "(schema 0x%08X)%s" % (
                    self.firmware_version, self.board, self.protocol_version, self.schema_hash,
                    self.joint_count, self.host_protocol_version, self.host_schema_hash,
                    "; " + self.warning if self.warning else ""))


def check_peer(host_major, host_minor, host_hash, fw_major, fw_minor, fw_hash):
    """Compatibility of two protocol ends: returns ``(level, message)``, level one of
    ``"ok"``, ``"warn"`` (different minor: interoperable), ``"error"`` (different major,
    or same version but different schema). The rule is ``protocol.compat.check_peer``'s
    (the firmware applies the same one); the message names both versions and hashes."""
    both = ("host protocol %d.%d (schema 0x%08X), firmware protocol %d.%d (schema 0x%08X)"
            % (host_major, host_minor, host_hash, fw_major, fw_minor, fw_hash))
    code, reason = compat.check_peer(fw_major, fw_minor, fw_hash, host_major, host_minor,
                                     host_hash)
    if code != schema.ERR_OK:
        if host_major != fw_major:
            kind = "incompatible protocol major version"
        else:
            kind = "same protocol version but different schemas (built from different tables)"
        return "error", "%s: %s%s" % (kind, both, ("; " + reason) if reason else "")
    if host_minor != fw_minor:
        return "warn", ("protocol minor versions differ (compatible; fields added by the "
                        "newer side are ignored by the older one): " + both)
    return "ok", both


def judge_hello(ack, port):
    """What a HELLO_ACK means for this host: ``(info, level, message)`` with ``info`` a
    ``PupperInfo`` and ``level``/``message`` as from ``check_peer``, made "error" also by a
    refused session or a joint count other than the host's."""
    host_hash = schema.schema_hash()
    level, message = check_peer(schema.PROTOCOL_MAJOR, schema.PROTOCOL_MINOR, host_hash,
                                ack.proto_major, ack.proto_minor, ack.schema_hash)
    if ack.result != schema.ERR_OK and level == "ok":
        level = "error"
        message = "firmware refused the session (%s): %s" % (
            error_code_name(ack.result), message)
    if ack.joint_count != schema.NUM_JOINTS and level != "error":
        level, message = "error", "firmware reports %d joints, the host expects %d" % (
            ack.joint_count, schema.NUM_JOINTS)
    info = PupperInfo(port=port, firmware_version=ack.firmware_version,
                      board=ack.board, protocol_major=ack.proto_major,
                      protocol_minor=ack.proto_minor, schema_hash=ack.schema_hash,
                      joint_count=ack.joint_count, session_id=ack.session_id,
                      host_schema_hash=host_hash, compatible=(level != "error"),
                      warning="" if level == "ok" else message)
    return info, level, message


def hello_refusal(ack, info, port, message):
    """The exception for a HELLO_ACK ``judge_hello`` found incompatible: ConnectionFailed
    when the firmware refused a compatible session, VersionMismatch otherwise."""
    host_hash = info.host_schema_hash
    if ack.result not in (schema.ERR_OK, schema.ERR_VERSION_MISMATCH) and \
            ack.proto_major == schema.PROTOCOL_MAJOR and ack.schema_hash == host_hash:
        return ConnectionFailed("firmware %s refused the session on %r: %s" % (
            info.firmware_version, port, error_code_name(ack.result)))
    return VersionMismatch(
        "cannot talk to firmware %s on %r: %s" % (info.firmware_version, port, message),
        host_version=(schema.PROTOCOL_MAJOR, schema.PROTOCOL_MINOR),
        firmware_version=(ack.proto_major, ack.proto_minor), host_hash=host_hash,
        firmware_hash=ack.schema_hash, firmware_release=info.firmware_version)
