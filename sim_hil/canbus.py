"""CAN 2.0 bus timing for the emulator, and the transports that carry frames to the firmware.

Timing (``CanBusTiming``): one object per bus at 1 Mbit/s. A standard data frame's length is
computed from its actual bits: SOF, 11-bit ID, RTR, IDE, r0, DLC, data and the CRC-15 (computed,
polynomial 0x4599) are bit-stuffed (a complementary bit after five equal bits, stuff bits
counting toward the next run, a stuff bit after the CRC's last bit included), then the fixed
CRC delimiter, ACK slot, ACK delimiter, 7-bit EOF and 3-bit intermission: 111..135 bits for 8
data bytes. When the bus goes idle, every node with a frame ready contends and the lowest ID
wins (ties: the earlier queued). Each sender can be a single mailbox (a C610 replaces its
pending feedback frame with the newer one, counted as ``overwritten``) or a FIFO (the
firmware's tx queue). A frame that does not finish within the millisecond in which it was
queued is delivered in the next one and counted as late. A fault can drop frames at random
(the frame still occupies the bus). Statistics per bus: frames, bits, load fraction (busy
time / elapsed time, overall and the peak 1 ms window), late, dropped, overwritten.

Speed: ``frame_bits`` is exact but table-driven (the stuffing state machine, state = last bit
and run length, advanced 16 bits per look-up; the CRC register 16 bits per look-up), and
checked against the bit-by-bit ``frame_bits_reference``. ``transmit_window`` queues a
millisecond's frames and runs the bus in one call; the plant streams frames whose order it
knows through the same loop (``_stream_state`` / ``_end_stream``).

Transports (both give the firmware its CAN interface ``send(can_id, data) -> bool`` and
``recv() -> (can_id, data) or None``, one object per bus in ``firmware_buses``):

- ``DirectTransport``: in-process deques, the fast path for lockstep runs;
- ``VirtualTransport``: python-can ``virtual`` buses (``can.Bus(interface="virtual",
  channel=..., receive_own_messages=False)``), the firmware side and the plant side each on
  their own Bus of the same channel.

The plant side of a transport is ``take_sent(bus) -> [(can_id, data)]`` (frames the firmware
sent since the last call) and ``deliver(bus, can_id, data)`` (a frame arriving at the
firmware); any object with ``firmware_buses``, ``take_sent``, ``deliver`` and ``close`` works.
"""
import array
import collections
import itertools
import random

from .errors import SimError

BITRATE_BPS = 1_000_000
WINDOW_US = 1000.0
CRC15_POLY = 0x4599
TX_QUEUE_FRAMES = 16          # firmware-side tx queue per bus (send() -> False when full)
RX_QUEUE_FRAMES = 64          # firmware-side rx queue per bus (oldest frame lost when full)
# Unstuffed standard data frame: 19 header bits + 8*DLC data + 15 CRC, then 13 fixed bits.
_FIXED_TAIL_BITS = 1 + 1 + 1 + 7 + 3     # CRC delimiter, ACK slot, ACK delimiter, EOF, IFS


def _check_frame(can_id, data, what="frame"):
    if not isinstance(can_id, int) or not 0 <= can_id <= 0x7FF:
        raise SimError("%s can_id must be an int 0..0x7FF, got %r" % (what, can_id))
    try:
        data = bytes(data)
    except TypeError:
        raise SimError("%s data must be bytes-like, got %r" % (what, type(data).__name__))
    if len(data) > 8:
        raise SimError("%s data must be at most 8 bytes, got %d" % (what, len(data)))
    return data


def frame_unstuffed_bits(can_id, data):
    """Bits SOF..data of a standard data frame (list of 0/1, transmission order)."""
    data = _check_frame(can_id, data)
    bits = [0]
    bits += [(can_id >> (10 - k)) & 1 for k in range(11)]
    bits += [0, 0, 0]                                    # RTR (data frame), IDE, r0
    dlc = len(data)
    bits += [(dlc >> (3 - k)) & 1 for k in range(4)]
    for byte in data:
        bits += [(byte >> (7 - k)) & 1 for k in range(8)]
    return bits


def crc15_bits(bits):
    """CAN CRC-15 of a bit sequence, with the shift register of the Bosch CAN 2.0 spec."""
    crc = 0
    for b in bits:
        nxt = b ^ ((crc >> 14) & 1)
        crc = (crc << 1) & 0x7FFF
        if nxt:
            crc ^= CRC15_POLY
    return crc


def stuff_bit_count(bits):
    """Number of stuff bits a transmitter inserts into ``bits`` (after each 5 equal bits)."""
    count = 0
    last = None
    run = 0
    for b in bits:
        if b == last:
            run += 1
        else:
            last = b
            run = 1
        if run == 5:
            count += 1
            last = 1 - b          # the stuff bit starts a new run
            run = 1
    return count


def frame_bits_reference(can_id, data):
    """Total frame length in bits, bit by bit (slow; the definition ``frame_bits`` matches)."""
    bits = frame_unstuffed_bits(can_id, data)
    crc = crc15_bits(bits)
    bits = bits + [(crc >> (14 - k)) & 1 for k in range(15)]
    return len(bits) + stuff_bit_count(bits) + _FIXED_TAIL_BITS


# ---- fast path: table-driven CRC and stuffing ------------------------------------------
# Stuffing state after some bits: (last bit, run length 1..4) -> s = 4*bit + run - 1.

def _stuff_step(state, value, nbits):
    """Feed ``nbits`` bits of ``value`` (MSB first) from ``state``: (stuff count, state)."""
    last, run = (state >> 2) & 1, (state & 3) + 1
    count = 0
    for k in range(nbits - 1, -1, -1):
        b = (value >> k) & 1
        if b == last:
            run += 1
        else:
            last, run = b, 1
        if run == 5:
            count += 1
            last, run = 1 - b, 1
    return count, 4 * last + run - 1


def _build_tables():
    t8 = [0] * (8 * 256)
    t7 = [0] * (8 * 128)
    for s in range(8):
        for v in range(256):
            c, ns = _stuff_step(s, v, 8)
            t8[(s << 8) | v] = (c << 3) | ns
        for v in range(128):
            c, ns = _stuff_step(s, v, 7)
            t7[(s << 7) | v] = (c << 3) | ns
    crc = [0] * 256
    for t in range(256):
        r = t << 7
        for _ in range(8):
            r = ((r << 1) ^ CRC15_POLY) if r & 0x4000 else (r << 1)
            r &= 0x7FFF
        crc[t] = r
    return t8, t7, crc


_T8, _T7, _CRC8 = _build_tables()
_HEADERS = {}


def _header(can_id, dlc):
    """(crc register, stuff count, stuffing state) after the 19 header bits; cached."""
    key = (can_id << 4) | dlc
    h = _HEADERS.get(key)
    if h is None:
        bits = [0] + [(can_id >> (10 - k)) & 1 for k in range(11)] + [0, 0, 0] + [
            (dlc >> (3 - k)) & 1 for k in range(4)]
        count = 0
        last = None
        run = 0
        for b in bits:
            if b == last:
                run += 1
            else:
                last, run = b, 1
            if run == 5:
                count += 1
                last, run = 1 - b, 1
        h = (crc15_bits(bits), count, 4 * last + run - 1)
        _HEADERS[key] = h
    return h


# 16-bit tables for 8-byte frames (built on first use; ~30 ms with numpy): the stuffing of a
# 16-bit word from each state (_S16[(state << 16) | word]) and of the CRC's 15 bits
# (_S15[(state << 15) | crc]), as bytes of (stuff count << 3) | new state; and the CRC
# register after 16 more bits, crc' = _CRC16[(crc << 1) ^ word] (the register is linear and
# starts at 0, so feeding w into r leaves the remainder of ((r << 1) ^ w) * x^15).
_S16 = _S15 = _CRC16 = None
_BITS8_FIXED = 19 + 64 + 15 + _FIXED_TAIL_BITS      # unstuffed 8-byte frame: 111 bits


def _build_tables16():
    global _S16, _S15, _CRC16
    import numpy as np
    t8 = np.array(_T8, dtype=np.int64).reshape(8, 256)
    t7 = np.array(_T7, dtype=np.int64).reshape(8, 128)
    c8, s8 = t8 >> 3, t8 & 7
    lo = np.arange(256)[None, None, :]
    out = []
    for first in (t8, t7):                      # high part (8 or 7 bits), then 8 low bits
        s1 = (first & 7)[:, :, None]
        tab = (((first >> 3)[:, :, None] + c8[s1, lo]) << 3) | s8[s1, lo]
        out.append(tab.astype(np.uint8).reshape(-1).tobytes())
    ct = np.array(_CRC8, dtype=np.int64)
    u = np.arange(65536)
    r = ct[u >> 8]
    r = ((r << 8) & 0x7FFF) ^ ct[((r >> 7) ^ u) & 0xFF]
    # The CRC table as a packed uint16 array (128 KiB, not 2+ MiB of int objects and
    # pointers): it stays in cache when every frame is new (set-points changing each ms).
    crc16 = array.array("H")
    crc16.frombytes(r.astype(np.uint16).tobytes())
    _S16, _S15, _CRC16 = out[0], out[1], crc16


def frame_bits_words(can_id, w0, w1, w2, w3, header=None):
    """``frame_bits`` of an 8-byte frame given as four big-endian 16-bit words (the C610's
    int16 fields & 0xFFFF): 9 table look-ups, no bytes needed. ``header`` may pass
    ``frame_header(can_id, 8)`` (a caller's cached copy)."""
    if _S16 is None:
        _build_tables16()
    crc, count, s = _header(can_id, 8) if header is None else header
    S = _S16
    C = _CRC16
    crc = C[(crc << 1) ^ w0]
    x = S[(s << 16) | w0]
    crc = C[(crc << 1) ^ w1]
    y = S[((x & 7) << 16) | w1]
    crc = C[(crc << 1) ^ w2]
    z = S[((y & 7) << 16) | w2]
    crc = C[(crc << 1) ^ w3]
    v = S[((z & 7) << 16) | w3]
    return (_BITS8_FIXED + count + (x >> 3) + (y >> 3) + (z >> 3) + (v >> 3)
            + (_S15[((v & 7) << 15) | crc] >> 3))


def frame_bits_tables():
    """(S16, S15, CRC16, fixed bits) of ``frame_bits_words``, built if needed: for callers
    that inline its nine look-ups (the plant's feedback loop; same arithmetic)."""
    if _S16 is None:
        _build_tables16()
    return _S16, _S15, _CRC16, _BITS8_FIXED


def frame_header(can_id, dlc):
    """(CRC register, stuff bits, stuffing state) after a frame's 19 header bits."""
    return _header(can_id, dlc)


def frame_bits(can_id, data):
    """Total bits on the wire of a standard data frame with ``data`` (0..8 bytes), stuffing
    computed from the actual bits. Fast (tables); equals ``frame_bits_reference``."""
    if len(data) == 8:
        return frame_bits_words(can_id, (data[0] << 8) | data[1], (data[2] << 8) | data[3],
                                (data[4] << 8) | data[5], (data[6] << 8) | data[7])
    crc, count, s = _header(can_id, len(data))
    t8 = _T8
    ctab = _CRC8
    for b in data:
        crc = ((crc << 8) & 0x7FFF) ^ ctab[((crc >> 7) ^ b) & 0xFF]
        v = t8[(s << 8) | b]
        count += v >> 3
        s = v & 7
    v = _T7[(s << 7) | (crc >> 8)]
    count += v >> 3
    v = t8[((v & 7) << 8) | (crc & 0xFF)]
    count += v >> 3
    return 19 + 8 * len(data) + 15 + count + _FIXED_TAIL_BITS


_bits_cache = {}
_BITS_CACHE_MAX = 8192


def _arb_key(entry):
    return (entry[2], entry[1])


def _queue_position(frame):
    return frame[0] & 0xFFFFFFFF


class CanBusTiming:
    """Arbitration and timing of one CAN bus (see the module docstring).

    ``queue(ready_us, can_id, data, sink, mailbox=None)`` makes a frame ready to send at
    ``ready_us``; ``run_until(t_end_us)`` transmits what the bus can until ``t_end_us`` and
    returns the frames that finished by then as ``(done_us, can_id, data, sink)``. A frame
    still on the wire at ``t_end_us`` finishes in the next call.
    """

    def __init__(self, index=0, bitrate_bps=BITRATE_BPS, window_us=WINDOW_US, seed=0):
        if not bitrate_bps > 0:
            raise SimError("bitrate_bps must be > 0, got %r" % (bitrate_bps,))
        self.index = index
        self.us_per_bit = 1e6 / float(bitrate_bps)
        self.window_us = float(window_us)
        self.drop_rate = 0.0
        self._rng = random.Random(seed)
        self._seq = itertools.count()
        self._pending = []        # [ready_us, seq, can_id, data, sink, mailbox]
        self._mailboxes = {}      # mailbox -> pending entry
        self._in_flight = None    # (start_us, done_us, entry)
        self._free_us = 0.0
        self._t_us = 0.0          # time up to which the bus has been simulated
        self._window_start = 0.0
        self.frames = 0
        self.bits = 0
        self.busy_us = 0.0
        self.late_frames = 0
        self.dropped_frames = 0
        self.overwritten_frames = 0
        self.peak_window_load = 0.0
        self.last_window_load = 0.0

    def set_drop_rate(self, p):
        p = float(p)
        if not 0.0 <= p <= 1.0:
            raise SimError("CAN drop rate must be within 0..1, got %r" % (p,))
        self.drop_rate = p

    def pending_count(self):
        return len(self._pending) + (1 if self._in_flight else 0)

    def queue(self, ready_us, can_id, data, sink, mailbox=None):
        """Make a frame ready at ``ready_us``; with ``mailbox``, replace its unsent frame."""
        if mailbox is not None:
            old = self._mailboxes.get(mailbox)
            if old is not None:
                old[0] = ready_us
                old[2] = can_id
                old[3] = data
                old[4] = sink
                self.overwritten_frames += 1
                return
        entry = [ready_us, next(self._seq), can_id, data, sink, mailbox]
        self._pending.append(entry)
        if mailbox is not None:
            self._mailboxes[mailbox] = entry

    def run_until(self, t_end_us):
        """Simulate the bus up to ``t_end_us``; frames finished by then, in order."""
        out = []
        busy = 0.0                      # bus time inside this window
        ws = self._window_start
        flight = self._in_flight
        if flight is not None:
            start, done, entry = flight
            a = start if start > ws else ws
            if done > t_end_us:
                if t_end_us > a:
                    busy += t_end_us - a
                self._close_window(t_end_us, busy)
                return out
            if done > a:
                busy += done - a
            self._in_flight = None
            self._finish(done, entry, out)
        pending = self._pending
        if pending:
            # Arbitration: among the frames ready when the bus goes idle, the lowest ID wins
            # (then the earlier queued). Sorting once makes the usual case (all ready) linear.
            pending.sort(key=_arb_key)
            mailboxes = self._mailboxes
            upb = self.us_per_bit
            cache = _bits_cache
            window = self.window_us
            drop = self.drop_rate
            rng = self._rng.random
            t = self._free_us
            n_frames = 0
            n_bits = 0
            n_late = 0
            n_drop = 0
            while pending:
                first = pending[0]
                if first[0] <= t:
                    best_i = 0
                else:
                    best_i = -1
                    for i, e in enumerate(pending):
                        if e[0] <= t:
                            best_i = i
                            break
                    if best_i < 0:
                        t_idle = min(e[0] for e in pending)     # bus idle until then
                        if t_idle >= t_end_us:
                            break
                        t = t_idle
                        for i, e in enumerate(pending):
                            if e[0] <= t:
                                best_i = i
                                break
                if t >= t_end_us:
                    break
                best = pending.pop(best_i)
                if best[5] is not None:
                    mailboxes.pop(best[5], None)
                can_id = best[2]
                data = best[3]
                key = (can_id, data)
                nbits = cache.get(key)
                if nbits is None:
                    nbits = frame_bits(can_id, data)
                    if len(cache) > _BITS_CACHE_MAX:
                        cache.clear()
                    cache[key] = nbits
                done = t + nbits * upb
                n_frames += 1
                n_bits += nbits
                a = t if t > ws else ws
                if done > t_end_us:
                    busy += t_end_us - a
                    self._in_flight = (t, done, best)
                    t = done
                    break
                busy += done - a
                t = done
                if done > best[0] // window * window + window:
                    n_late += 1
                if drop > 0.0 and rng() < drop:
                    n_drop += 1
                else:
                    out.append((done, can_id, data, best[4]))
            self._free_us = t
            self.frames += n_frames
            self.bits += n_bits
            self.busy_us += n_bits * upb
            self.late_frames += n_late
            self.dropped_frames += n_drop
        self._close_window(t_end_us, busy)
        return out

    def transmit_window(self, t0_us, t1_us, frames):
        """``queue(t0_us, ...)`` each frame, then ``run_until(t1_us)``: the same result and
        state, in one call (the plant's per-millisecond path). ``frames`` is a list of
        ``(key, can_id, data, sink, mailbox, nbits)`` in queue order, with ``key = can_id
        << 32 | position`` (the arbitration order) and ``nbits = frame_bits(can_id, data)``;
        the list is sorted in place. Fast when the bus is idle at ``t0_us`` with nothing
        pending (the usual case); otherwise it takes the general path."""
        if self._pending or self._in_flight is not None or self._free_us > t0_us:
            for f in frames:
                self.queue(t0_us, f[1], f[2], f[3], f[4])
            return self.run_until(t1_us)
        out = []
        if not frames:
            self._close_window(t1_us, 0.0)
            return out
        frames.sort()
        ws, upb, late_after, drop, rng = self._stream_state(t0_us)
        busy = 0.0
        n_bits = 0
        n_late = 0
        n_drop = 0
        t = t0_us                       # the bus is idle: arbitration starts at t0
        i = 0                           # frames started
        flight = None
        append = out.append
        for f in frames:
            if t >= t1_us:
                break
            nb = f[5]
            done = t + nb * upb
            n_bits += nb
            i += 1
            if done > t1_us:
                busy += t1_us - (t if t > ws else ws)
                flight = (t, done, [t0_us, -1, f[1], f[2], f[3], f[4]])
                t = done
                break
            busy += done - (t if t > ws else ws)
            t = done
            if done > late_after:
                n_late += 1
            if drop > 0.0 and rng() < drop:
                n_drop += 1
            else:
                append((done, f[1], f[2], f[3]))
        # the frames not started wait (pending, in their queue order)
        self._end_stream(t0_us, t1_us, len(frames), t, i, n_bits, n_late, n_drop, busy,
                         flight, frames[i:])
        return out

    # ``transmit_window``'s loop, and the plant's streamed windows (``accel.bus_stream``, when
    # the arbitration order is known), run between these two calls, so the state and
    # statistics are the same whichever ran.
    def _stream_state(self, t0_us):
        """(window start, us per bit, late threshold, drop rate, rng.random) for a window
        from ``t0_us``."""
        window = self.window_us
        return (self._window_start, self.us_per_bit, t0_us // window * window + window,
                self.drop_rate, self._rng.random)

    def _end_stream(self, t0_us, t1_us, n_frames, t, started, n_bits, n_late, n_drop, busy,
                    in_flight, rest):
        """Close a streamed window: ``n_frames`` frames were queued at ``t0_us``, ``started``
        of them went on the wire up to time ``t``, ``in_flight`` is still on it (or None),
        ``rest`` (``transmit_window`` frame tuples) wait."""
        if in_flight is not None:
            self._in_flight = in_flight
        if rest:
            rest.sort(key=_queue_position)
            seq = self._seq
            pending = self._pending
            for f in rest:
                e = [t0_us, next(seq), f[1], f[2], f[3], f[4]]
                pending.append(e)
                if f[4] is not None:
                    self._mailboxes[f[4]] = e
        if n_frames:
            self._free_us = t
            self.frames += started
            self.bits += n_bits
            self.busy_us += n_bits * self.us_per_bit
            self.late_frames += n_late
            self.dropped_frames += n_drop
        self._close_window(t1_us, busy)

    def _finish(self, done, entry, out):
        if done > entry[0] // self.window_us * self.window_us + self.window_us:
            self.late_frames += 1
        if self.drop_rate > 0.0 and self._rng.random() < self.drop_rate:
            self.dropped_frames += 1
            return
        out.append((done, entry[2], entry[3], entry[4]))

    def _close_window(self, t_end_us, busy):
        span = t_end_us - self._window_start
        if span > 0.0:
            load = busy / span
            self.last_window_load = load
            if load > self.peak_window_load:
                self.peak_window_load = load
        self._window_start = t_end_us
        self._t_us = t_end_us

    def stats(self):
        """Counters and load of this bus (load = busy time / simulated time)."""
        elapsed = self._t_us
        return {
            "bus": self.index,
            "frames": self.frames,
            "bits": self.bits,
            "elapsed_us": elapsed,
            "load": (self.busy_us / elapsed) if elapsed > 0 else 0.0,
            "peak_window_load": self.peak_window_load,
            "last_window_load": self.last_window_load,
            "late_frames": self.late_frames,
            "dropped_frames": self.dropped_frames,
            "overwritten_frames": self.overwritten_frames,
            "pending_frames": self.pending_count(),
        }


# ---- transports -------------------------------------------------------------------------

class DirectPort:
    """Firmware side of one bus, in process: ``send`` appends to the list ``tx`` (the plant
    takes it whole each millisecond), ``recv`` pops from the deque ``rx``.

    ``send`` returns False when ``tx_capacity`` frames wait for the plant (the firmware's tx
    queue is full); the rx queue keeps the newest ``rx_capacity`` frames.
    """

    def __init__(self, tx_capacity=TX_QUEUE_FRAMES, rx_capacity=RX_QUEUE_FRAMES):
        self.tx = []                    # (can_id, data), oldest first; the plant takes all
        self.rx = collections.deque()
        self.tx_capacity = int(tx_capacity)
        self.rx_capacity = int(rx_capacity)
        self.tx_rejected = 0
        self.rx_overflow = 0

    def send(self, can_id, data):
        if type(data) is not bytes or len(data) > 8 or type(can_id) is not int or \
                not 0 <= can_id <= 0x7FF:
            data = _check_frame(can_id, data, "send")     # copies a bytearray, or refuses
        tx = self.tx
        if len(tx) >= self.tx_capacity:
            self.tx_rejected += 1
            return False
        tx.append((can_id, data))
        return True

    def recv(self):
        rx = self.rx
        return rx.popleft() if rx else None

    def recv_into(self, frames, limit):
        """Up to ``limit`` frames, oldest first, removed from the queue, into
        ``frames[0:n]`` (what ``limit`` ``recv()`` calls would return); returns n: the
        firmware's batch read."""
        rx = self.rx
        n = 0
        pop = rx.popleft
        while rx and n < limit:
            frames[n] = pop()
            n += 1
        return n


class DirectTransport:
    """Two (or ``n_buses``) in-process buses; the fast path."""

    kind = "direct"

    def __init__(self, n_buses=2, tx_capacity=TX_QUEUE_FRAMES, rx_capacity=RX_QUEUE_FRAMES):
        self.firmware_buses = [DirectPort(tx_capacity, rx_capacity) for _ in range(n_buses)]

    def take_sent(self, bus):
        port = self.firmware_buses[bus]
        tx = port.tx
        if not tx:
            return ()
        port.tx = []
        return tx

    def deliver(self, bus, can_id, data):
        port = self.firmware_buses[bus]
        rx = port.rx
        if len(rx) >= port.rx_capacity:
            rx.popleft()
            port.rx_overflow += 1
        rx.append((can_id, data))

    def deliver_many(self, bus, frames):
        """``deliver`` for a list of (can_id, data)."""
        port = self.firmware_buses[bus]
        rx = port.rx
        rx.extend(frames)
        extra = len(rx) - port.rx_capacity
        if extra > 0:
            for _ in range(extra):
                rx.popleft()
            port.rx_overflow += extra

    def port_stats(self, bus):
        p = self.firmware_buses[bus]
        return {"tx_rejected": p.tx_rejected, "rx_overflow": p.rx_overflow}

    def close(self):
        pass


_channel_ids = itertools.count()


class VirtualPort:
    """Firmware side of one bus over a python-can ``virtual`` Bus.

    ``send`` returns False when ``tx_capacity`` frames have been sent since the plant last
    collected them (the firmware's tx queue is full); ``recv`` is non-blocking.
    """

    def __init__(self, channel, tx_capacity=TX_QUEUE_FRAMES):
        import can
        self.channel = channel
        self.bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
        self._msg = _tx_message(can)
        # The deque inside the Bus's receive queue: read only, to skip python-can's
        # timeout path when nothing is there.
        self._rx = self.bus.queue.queue
        self.tx_capacity = int(tx_capacity)
        self.unsent_by_plant = 0
        self.tx_rejected = 0
        self.rx_overflow = 0

    def send(self, can_id, data):
        if type(data) is not bytes or len(data) > 8 or type(can_id) is not int or \
                not 0 <= can_id <= 0x7FF:
            data = _check_frame(can_id, data, "send")
        if self.unsent_by_plant >= self.tx_capacity:
            self.tx_rejected += 1
            return False
        m = self._msg
        m.arbitration_id = can_id
        m.data = data
        m.dlc = len(data)
        self.bus.send(m)
        self.unsent_by_plant += 1
        return True

    def recv(self):
        if not self._rx:
            return None
        msg = self.bus.recv(timeout=0.0)
        if msg is None:
            return None
        return (msg.arbitration_id, bytes(msg.data))

    def recv_into(self, frames, limit):
        """Up to ``limit`` frames, oldest first, into ``frames[0:n]`` (what ``limit``
        ``recv()`` calls would return); returns n: the firmware's batch read."""
        rx = self._rx
        n = 0
        recv = self.bus.recv
        while rx and n < limit:
            msg = recv(timeout=0.0)
            if msg is None:
                break
            frames[n] = (msg.arbitration_id, bytes(msg.data))
            n += 1
        return n

    def close(self):
        self.bus.shutdown()


def _tx_message(can):
    """One reusable python-can Message per sender, refilled for each frame: the virtual bus
    deep-copies a message into each receiver's queue before ``send`` returns, so the
    sender's object is free again at once. Its ``data`` is immutable bytes. It is a
    ``Message`` whose ``__deepcopy__`` (the copy python-can's virtual bus makes) builds the
    same plain ``Message`` as python-can's own (every field, ``data`` as a new bytearray),
    without the keyword constructor: ~4 us less per frame, the bulk of the virtual bus's
    cost. The receiver's copy is an ordinary ``can.Message``."""
    return _message_class(can)(arbitration_id=0, is_extended_id=False, dlc=0)


_TX_MESSAGE_CLASS = []


def _message_class(can):
    if _TX_MESSAGE_CLASS:
        return _TX_MESSAGE_CLASS[0]
    message = can.Message
    new = message.__new__

    class TxMessage(message):
        __slots__ = ()

        def __deepcopy__(self, memo):
            # can.Message.__deepcopy__'s fields (channel: a str, int or None here)
            m = new(message)
            m.timestamp = self.timestamp
            m.arbitration_id = self.arbitration_id
            m.is_extended_id = self.is_extended_id
            m.is_remote_frame = self.is_remote_frame
            m.is_error_frame = self.is_error_frame
            m.channel = self.channel
            m.is_fd = self.is_fd
            m.is_rx = self.is_rx
            m.bitrate_switch = self.bitrate_switch
            m.error_state_indicator = self.error_state_indicator
            m.data = bytearray() if self.is_remote_frame else bytearray(self.data)
            m.dlc = self.dlc
            return m

    _TX_MESSAGE_CLASS.append(TxMessage)
    return TxMessage


class VirtualTransport:
    """Buses over python-can ``virtual`` channels (unique per transport, in this process).

    The firmware side of bus ``k`` is a ``VirtualPort`` on channel ``<prefix>-<k>``; the plant
    side is a second ``can.Bus`` on the same channel. Frames therefore really pass through
    python-can (Message objects, its queues), as they would from another python-can backend.
    """

    kind = "virtual"

    def __init__(self, n_buses=2, tx_capacity=TX_QUEUE_FRAMES, rx_capacity=RX_QUEUE_FRAMES,
                 channel_prefix=None):
        import can
        if channel_prefix is None:
            channel_prefix = "pupper-sim-%d" % next(_channel_ids)
        self.channels = ["%s-%d" % (channel_prefix, k) for k in range(n_buses)]
        self.firmware_buses = [VirtualPort(ch, tx_capacity) for ch in self.channels]
        self._plant = [can.Bus(interface="virtual", channel=ch, receive_own_messages=False,
                               rx_queue_size=0) for ch in self.channels]
        self._msgs = [_tx_message(can) for _ in self.channels]
        self.rx_capacity = int(rx_capacity)

    def take_sent(self, bus):
        port = self.firmware_buses[bus]
        if not port.unsent_by_plant:
            return ()
        pb = self._plant[bus]
        waiting = pb.queue.queue            # (read only: is anything there)
        out = []
        while waiting:
            msg = pb.recv(timeout=0.0)
            if msg is None:
                break
            out.append((msg.arbitration_id, bytes(msg.data)))
        port.unsent_by_plant = 0
        return out

    def deliver(self, bus, can_id, data):
        self.deliver_many(bus, ((can_id, data),))

    def deliver_many(self, bus, frames):
        """``deliver`` for a list of (can_id, data): each frame is one python-can send; when
        the firmware's queue holds ``rx_capacity`` frames, its oldest is lost first."""
        port = self.firmware_buses[bus]
        q = port.bus.queue
        send = self._plant[bus].send
        m = self._msgs[bus]
        cap = self.rx_capacity
        n = q.qsize()
        for can_id, data in frames:
            if n >= cap:
                n = q.qsize()               # (a reader may have taken some meanwhile)
                if n >= cap:
                    try:
                        q.get_nowait()
                        port.rx_overflow += 1
                        n -= 1
                    except Exception:       # queue.Empty: raced with a reader
                        pass
            if type(data) is not bytes:
                data = bytes(data)
            m.arbitration_id = can_id
            m.data = data
            m.dlc = len(data)
            send(m)
            n += 1

    def port_stats(self, bus):
        p = self.firmware_buses[bus]
        return {"tx_rejected": p.tx_rejected, "rx_overflow": p.rx_overflow}

    def close(self):
        for port in self.firmware_buses:
            port.close()
        for b in self._plant:
            b.shutdown()


def make_transport(can="direct", n_buses=2):
    """Transport for ``can``: "direct", "virtual", or an object with the transport methods."""
    if can == "direct":
        return DirectTransport(n_buses)
    if can == "virtual":
        return VirtualTransport(n_buses)
    if isinstance(can, str):
        raise SimError("can: expected 'direct' or 'virtual', got %r" % (can,))
    for attr in ("firmware_buses", "take_sent", "deliver"):
        if not hasattr(can, attr):
            raise SimError("can transport object %r lacks %r" % (can, attr))
    return can
