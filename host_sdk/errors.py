"""Exceptions of the host SDK: everything raised on purpose derives from ``PupperError``.

Several also derive from the matching builtin so generic handlers keep working:
``Timeout`` is a ``TimeoutError``, ``InvalidCommand`` a ``ValueError``, ``ConnectionFailed``
a ``ConnectionError``.
"""


class PupperError(Exception):
    """Root of every error the Pupper SDK raises on purpose."""


class InvalidCommand(PupperError, ValueError):
    """A command or configuration value is refused before it is sent.

    ``field`` names the offending field, ``value`` is the value given and ``index`` the
    position inside an array field (None for scalars or whole-field problems).
    """

    def __init__(self, message, field=None, value=None, index=None):
        super().__init__(message)
        self.field = field
        self.value = value
        self.index = index


class ConnectionFailed(PupperError, ConnectionError):
    """The port could not be opened, the handshake failed, or the link was lost."""


class LinkLost(ConnectionFailed):
    """The open link stopped working (cable pulled, USB re-enumeration); call reconnect()."""


class Timeout(PupperError, TimeoutError):
    """No answer within the allowed time. ``request`` names what was waited for."""

    def __init__(self, message, request=None, timeout_s=None):
        super().__init__(message)
        self.request = request
        self.timeout_s = timeout_s


class VersionMismatch(PupperError):
    """Host and firmware speak incompatible protocol versions or schemas.

    Carries both sides: ``host_version`` / ``firmware_version`` as ``(major, minor)``,
    ``host_hash`` / ``firmware_hash`` (schema CRC-32s) and the firmware's version string
    ``firmware_release`` when the firmware answered.
    """

    def __init__(self, message, host_version=None, firmware_version=None, host_hash=None,
                 firmware_hash=None, firmware_release=None):
        super().__init__(message)
        self.host_version = host_version
        self.firmware_version = firmware_version
        self.host_hash = host_hash
        self.firmware_hash = firmware_hash
        self.firmware_release = firmware_release


class CommandRejected(PupperError):
    """The firmware refused a frame with a NACK; the previous command stays in force.

    ``code`` is the numeric error code, ``code_name`` its name (e.g. ``"OUT_OF_RANGE"``),
    ``detail`` the firmware's reason (field and value at fault), ``seq`` the sequence number
    of the refused frame and ``request`` the name of the refused message.
    """

    def __init__(self, message, code=None, code_name=None, detail="", seq=None, request=None):
        super().__init__(message)
        self.code = code
        self.code_name = code_name
        self.detail = detail
        self.seq = seq
        self.request = request


class FlashError(PupperError):
    """Flashing failed or was refused; the board still boots the firmware it booted before.

    Defined here (re-exported by ``host_sdk.flash``) so that ``host_sdk.firmware_image`` can
    raise flash refusals without importing the flashing code.
    """


class TransportError(ConnectionFailed):
    """A transport backend is unknown or could not be created."""


class VersionWarning(UserWarning):
    """Host and firmware differ in protocol minor version: they interoperate, but fields
    added by the newer side are not seen by the older one."""


class ConnectTimeout(Timeout, ConnectionFailed):
    """The firmware did not answer HELLO in time (wrong port, board not running, baud)."""
