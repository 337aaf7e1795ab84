"""Frame delimiting and integrity for the Pupper serial link (portable).

On the wire a frame is::

    0x7E | stuffed( msg_id u8 | seq u16 LE | payload | crc32 u32 LE ) | 0x7E

CRC-32 (IEEE, ``binascii.crc32``) covers msg_id, seq and payload. Byte stuffing follows
RFC 1662 (HDLC async framing): inside a frame 0x7E becomes 0x7D 0x5E and 0x7D becomes
0x7D 0x5D, so 0x7E only ever marks a frame boundary and a receiver resynchronises at the
next one. Both ends of a frame carry a flag so garbage before a frame never merges into it;
empty segments between consecutive flags are ignored.

Why not COBS: in pure Python COBS costs an interpreter-level step per zero byte, and
telemetry is full of zeros (0.0 floats, idle counters); stuffing is two ``bytes.replace``
calls in C on CPython and MicroPython alike. The price is a worst-case 2x expansion (typical
data: about 1 %), which the maximum-size bound below accounts for.
"""
import binascii
import struct

FLAG = 0x7E
ESCAPE = 0x7D
FLAG_BYTES = b"\x7e"
_ESC = b"\x7d"
_ESC_FLAG = b"\x7d\x5e"
_ESC_ESC = b"\x7d\x5d"

HEADER_SIZE = 3            # msg_id u8 + seq u16
CRC_SIZE = 4
OVERHEAD = HEADER_SIZE + CRC_SIZE
MAX_PAYLOAD = 512          # bytes of payload, before stuffing
MAX_BODY = OVERHEAD + MAX_PAYLOAD
MAX_STUFFED = 2 * MAX_BODY  # longest legal segment between two flags
# CRC-32 of any body followed by its own CRC (LE): one crc32 call checks a whole segment.
CRC_RESIDUE = 0x2144DF1C


def crc32(data):
    """CRC-32 (IEEE 802.3) of ``data`` as an unsigned int."""
    return binascii.crc32(data) & 0xFFFFFFFF


def stuff(body):
    """Escape FLAG and ESCAPE bytes in ``body`` (bytes)."""
    if _ESC in body:
        body = body.replace(_ESC, _ESC_ESC)
    if FLAG_BYTES in body:
        body = body.replace(FLAG_BYTES, _ESC_FLAG)
    return body


def unstuff(segment):
    """Undo ``stuff``; returns None when an ESCAPE is not followed by 0x5D or 0x5E."""
    if _ESC not in segment:
        return segment
    n = segment.count(_ESC)
    if n != segment.count(_ESC_FLAG) + segment.count(_ESC_ESC):
        return None
    return segment.replace(_ESC_FLAG, FLAG_BYTES).replace(_ESC_ESC, _ESC)


def unstuff_frame_into(src, n, dst):
    """If ``src[0:n]`` is exactly one frame (a flag, a body with valid stuffing and no flag,
    a flag) whose unstuffed body fits ``dst``, holds msg_id, seq and CRC and has a good
    CRC: the body into ``dst[0:m]``, returns ``m``; otherwise -1 (``dst`` then holds
    anything). The reference of ``pupper_kernels.unstuff_frame_into``, which does the same
    in one pass without allocating; a decoder drops or counts nothing on -1 (its stream
    path then classifies the bytes)."""
    if n < 0 or n > len(src):
        raise ValueError("n %d: src holds %d bytes" % (n, len(src)))
    if n < OVERHEAD + 2 or src[0] != FLAG or src[n - 1] != FLAG:
        return -1
    segment = bytes(src[1:n - 1])
    if FLAG_BYTES in segment:
        return -1
    body = unstuff(segment)
    if (body is None or len(body) > len(dst) or len(body) < OVERHEAD
            or binascii.crc32(body) & 0xFFFFFFFF != CRC_RESIDUE):
        return -1
    m = len(body)
    dst[0:m] = body
    return m


def seal(body):
    """Append the CRC to ``body`` (header + payload), stuff, and add both flags."""
    crc = binascii.crc32(body) & 0xFFFFFFFF
    return FLAG_BYTES + stuff(body + struct.pack("<I", crc)) + FLAG_BYTES


def check(body_with_crc):
    """True if the trailing CRC-32 of an unstuffed segment matches its contents."""
    if len(body_with_crc) < OVERHEAD:
        return False
    return (binascii.crc32(body_with_crc) & 0xFFFFFFFF) == CRC_RESIDUE
