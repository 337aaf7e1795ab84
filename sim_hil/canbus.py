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

The bus state lives in ``CanBusTiming.clock`` (``CLOCK_FIELDS``), a float64 buffer, so
that the kernel ``sim_hil.kernels.bus_millisecond`` can run an idle bus's millisecond on it;
``run_until`` is the arbitration loop every other case goes through.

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
import collections
import itertools
import random

from . import kernels
from .errors import SimError

BITRATE_BPS = 1_000_000
WINDOW_US = 1000.0
TX_QUEUE_FRAMES = 16          # firmware-side tx queue per bus (send() -> False when full)
RX_QUEUE_FRAMES = 64          # firmware-side rx queue per bus (oldest frame lost when full)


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


def frame_bits(can_id, data):
    """Total bits on the wire of a standard data frame with ``data`` (0..8 bytes), stuffing
    and CRC-15 computed from the actual bits (the kernel ``sim_hil.kernels.frame_bits``)."""
    return kernels.active().frame_bits(can_id, data)


def _arbitration_key(entry):
    return (entry[2], entry[1])


# The bus state in CanBusTiming.clock (a float64 buffer: the bus_millisecond kernel's view).
CLOCK_FIELDS = ("us_per_bit", "window_us", "drop_rate", "free_us", "window_start_us", "t_us",
                "busy_us", "peak_window_load", "last_window_load", "frames", "bits",
                "late_frames", "dropped_frames", "overwritten_frames")
_CLOCK = {name: i for i, name in enumerate(CLOCK_FIELDS)}


def _clock_field(name, kind=float):
    i = _CLOCK[name]

    def get(self):
        return kind(self.clock[i])

    def set_(self, value):
        self.clock[i] = value
    return property(get, set_, doc="``clock[%d]``" % i)


class CanBusTiming:
    """Arbitration and timing of one CAN bus (see the module docstring).

    ``queue(ready_us, can_id, data, sink, mailbox=None)`` makes a frame ready to send at
    ``ready_us``; ``run_until(t_end_us)`` transmits what the bus can until ``t_end_us`` and
    returns the frames that finished by then as ``(done_us, can_id, data, sink)``. A frame
    still on the wire at ``t_end_us`` finishes in the next call.
    """

    us_per_bit = _clock_field("us_per_bit")
    window_us = _clock_field("window_us")
    drop_rate = _clock_field("drop_rate")
    busy_us = _clock_field("busy_us")
    peak_window_load = _clock_field("peak_window_load")
    last_window_load = _clock_field("last_window_load")
    frames = _clock_field("frames", int)
    bits = _clock_field("bits", int)
    late_frames = _clock_field("late_frames", int)
    dropped_frames = _clock_field("dropped_frames", int)
    overwritten_frames = _clock_field("overwritten_frames", int)

    def __init__(self, index=0, bitrate_bps=BITRATE_BPS, window_us=WINDOW_US, seed=0):
        if not bitrate_bps > 0:
            raise SimError("bitrate_bps must be > 0, got %r" % (bitrate_bps,))
        self.index = index
        self.clock = kernels.doubles(len(CLOCK_FIELDS))
        self.us_per_bit = 1e6 / float(bitrate_bps)
        self.window_us = float(window_us)
        self._rng = random.Random(seed)
        self._seq = itertools.count()
        self._pending = []        # [ready_us, seq, can_id, data, sink, mailbox]
        self._mailboxes = {}      # mailbox -> pending entry
        self._in_flight = None    # (start_us, done_us, entry)

    def set_drop_rate(self, p):
        p = float(p)
        if not 0.0 <= p <= 1.0:
            raise SimError("CAN drop rate must be within 0..1, got %r" % (p,))
        self.drop_rate = p

    def pending_count(self):
        return len(self._pending) + (1 if self._in_flight else 0)

    def idle(self):
        """No frame waiting or on the wire (the kernel's condition, with ``clock``'s
        ``free_us`` at or before the window's start)."""
        return not self._pending and self._in_flight is None

    def queue(self, ready_us, can_id, data, sink, mailbox=None):
        """Make a frame ready at ``ready_us``; with ``mailbox``, replace its unsent frame."""
        if mailbox is not None:
            old = self._mailboxes.get(mailbox)
            if old is not None:
                old[0] = ready_us
                old[2] = can_id
                old[3] = data
                old[4] = sink
                self.clock[_CLOCK["overwritten_frames"]] += 1
                return
        entry = [ready_us, next(self._seq), can_id, data, sink, mailbox]
        self._pending.append(entry)
        if mailbox is not None:
            self._mailboxes[mailbox] = entry

    def run_until(self, t_end_us):
        """Simulate the bus up to ``t_end_us``; frames finished by then, in order."""
        out = []
        clock = self.clock
        window_start = clock[_CLOCK["window_start_us"]]
        busy = 0.0                      # bus time inside this window
        flight = self._in_flight
        if flight is not None:
            start, done, entry = flight
            a = max(start, window_start)
            if done > t_end_us:
                if t_end_us > a:
                    busy += t_end_us - a
                self._close_window(t_end_us, busy)
                return out
            if done > a:
                busy += done - a
            self._in_flight = None
            self._finish(done, entry, out)
        if self._pending:
            busy += self._arbitrate(t_end_us, window_start, out)
        self._close_window(t_end_us, busy)
        return out

    def _next_frame(self, t, t_end_us):
        """(index in the pending list, start time) of the frame that wins the bus at ``t``
        or, idle until a frame is ready, at that time; None if none starts before
        ``t_end_us``. Lowest ID first, then the earlier queued (the list is sorted so)."""
        pending = self._pending
        for i, e in enumerate(pending):
            if e[0] <= t:
                return i, t
        t_idle = min(e[0] for e in pending)     # the bus is idle until then
        if t_idle >= t_end_us:
            return None
        for i, e in enumerate(pending):
            if e[0] <= t_idle:
                return i, t_idle

    def _arbitrate(self, t_end_us, window_start, out):
        """The pending frames on the wire up to ``t_end_us``; returns the bus time used in
        the window."""
        pending = self._pending
        pending.sort(key=_arbitration_key)
        clock = self.clock
        upb = clock[_CLOCK["us_per_bit"]]
        t = clock[_CLOCK["free_us"]]
        busy = 0.0
        n_frames = n_bits = 0
        while pending:
            nxt = self._next_frame(t, t_end_us)
            if nxt is None or nxt[1] >= t_end_us:
                break
            i, t = nxt
            best = pending.pop(i)
            if best[5] is not None:
                self._mailboxes.pop(best[5], None)
            nbits = frame_bits(best[2], best[3])
            done = t + nbits * upb
            n_frames += 1
            n_bits += nbits
            a = t if t > window_start else window_start
            if done > t_end_us:
                busy += t_end_us - a
                self._in_flight = (t, done, best)
                t = done
                break
            busy += done - a
            t = done
            self._finish(done, best, out)
        clock[_CLOCK["free_us"]] = t
        clock[_CLOCK["frames"]] += n_frames
        clock[_CLOCK["bits"]] += n_bits
        clock[_CLOCK["busy_us"]] += n_bits * upb
        return busy

    def _finish(self, done, entry, out):
        window = self.window_us
        clock = self.clock
        if done > entry[0] // window * window + window:
            clock[_CLOCK["late_frames"]] += 1
        drop = clock[_CLOCK["drop_rate"]]
        if drop > 0.0 and self._rng.random() < drop:
            clock[_CLOCK["dropped_frames"]] += 1
            return
        out.append((done, entry[2], entry[3], entry[4]))

    def _close_window(self, t_end_us, busy):
        clock = self.clock
        span = t_end_us - clock[_CLOCK["window_start_us"]]
        if span > 0.0:
            load = busy / span
            clock[_CLOCK["last_window_load"]] = load
            if load > clock[_CLOCK["peak_window_load"]]:
                clock[_CLOCK["peak_window_load"]] = load
        clock[_CLOCK["window_start_us"]] = t_end_us
        clock[_CLOCK["t_us"]] = t_end_us

    def stats(self):
        """Counters and load of this bus (load = busy time / simulated time)."""
        elapsed = self.clock[_CLOCK["t_us"]]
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
    without the keyword constructor (the bulk of the virtual bus's cost). The receiver's
    copy is an ordinary ``can.Message``."""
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
