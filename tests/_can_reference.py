"""CAN 2.0 frame lengths computed bit by bit from the specification's text: the independent
reference the emulator's table-driven ``frame_bits`` is tested against."""
# "the polynomial to be divided is defined as the polynomial, the coefficients of which are
# given by the destuffed bit stream consisting of SOF, arbitration field, control field, data
# field and, for the 15 lowest coefficients, by 0. This polynomial is divided (modulo-2) by
# the generator x^15 + x^14 + x^10 + x^8 + x^7 + x^4 + x^3 + 1. The remainder is the CRC."
GENERATOR = (1 << 15) | (1 << 14) | (1 << 10) | (1 << 8) | (1 << 7) | (1 << 4) | (1 << 3) | 1


def bitstring(can_id, data):
    return ("0" + format(can_id, "011b") + "000" + format(len(data), "04b")
            + "".join(format(b, "08b") for b in data))


def crc_by_division(bits):
    value = int(bits, 2) << 15 if bits else 0
    n = len(bits) + 15
    for k in range(n - 1, 14, -1):
        if value >> k & 1:
            value ^= GENERATOR << (k - 15)
    return value


def count_stuff(bits):
    """Walk the stream; after five equal bits a complementary bit is inserted (and counts)."""
    out = []
    for ch in bits:
        out.append(ch)
        if len(out) >= 5 and len(set(out[-5:])) == 1:
            out.append("1" if ch == "0" else "0")
    return len(out) - len(bits)


def reference_length(can_id, data):
    bits = bitstring(can_id, data)
    bits += format(crc_by_division(bits), "015b")
    return len(bits) + count_stuff(bits) + 13      # CRC delim, ACK, ACK delim, EOF 7, IFS 3


