"""Frames to a non-blocking byte sink that may take only part of a write, never cut (portable).

A USB CDC endpoint whose host stops reading does not deliver half a packet: it drops what
does not fit and the host sees a sequence gap, never a CRC error. ``WholeFrameWriter``
gives any non-blocking sink (a pty master, a socket, a USB CDC stream) that behaviour.
Each frame of the protocol is ``0x7E ... 0x7E`` (``protocol.framing``); a write hands over
one or more whole frames. Per frame:

- nothing waiting: write it; if the sink takes only part, the rest of *that frame* waits
  in the buffer, so the frame is completed before anything else is sent;
- something waiting: the frame joins the buffer if it fits (``capacity`` bytes), else it
  is dropped whole and counted (``frames_dropped``, ``bytes_dropped``).

``flush()`` (called by every ``write`` too) sends what waits as far as the sink takes it.
Bytes that are not inside a frame (no leading flag) are treated as one unit like a frame.
The buffer is allocated once; the capacity is at least one longest frame, so a cut
frame's rest always fits (a run of bytes longer than any frame is not a frame: what the
sink did not take of it is counted in ``bytes_dropped``).
"""
from protocol.framing import MAX_STUFFED

FLAG_BYTE = b"\x7e"
MIN_CAPACITY = MAX_STUFFED + 2


def frame_end(data, start):
    """End offset (exclusive) of the frame that starts at ``data[start]``: just past its
    closing flag; without a leading flag, up to the next flag (or the end)."""
    n = len(data)
    if data[start] == 0x7E:
        j = data.find(FLAG_BYTE, start + 1)
        return n if j < 0 else j + 1
    j = data.find(FLAG_BYTE, start)
    return n if j < 0 else j


class WholeFrameWriter:
    """Whole frames onto ``sink``: ``sink(memoryview) -> bytes taken`` (0 when it takes
    nothing now; it must not raise for a full sink). See the module docstring."""

    def __init__(self, sink, capacity=4096):
        if capacity < MIN_CAPACITY:
            capacity = MIN_CAPACITY
        self._sink = sink
        self._buf = bytearray(capacity)
        self._mv = memoryview(self._buf)
        self.capacity = capacity
        self._head = 0          # waiting bytes are _buf[_head:_tail]
        self._tail = 0
        self.frames_dropped = 0
        self.bytes_dropped = 0

    @property
    def pending(self):
        """Bytes waiting for the sink."""
        return self._tail - self._head

    def flush(self):
        """Send what waits, as far as the sink takes it now; returns the bytes still waiting."""
        head = self._head
        tail = self._tail
        if head < tail:
            k = self._sink(self._mv[head:tail])
            if k:
                head += k
            if head >= tail:
                head = tail = 0
            self._head = head
            self._tail = tail
        return tail - head

    def _keep(self, mv):
        n = len(mv)
        tail = self._tail
        if tail + n > self.capacity:        # compact: move the waiting bytes to the front
            head = self._head
            waiting = tail - head
            self._buf[0:waiting] = bytes(self._mv[head:tail])
            self._head = 0
            tail = waiting
        self._buf[tail:tail + n] = mv
        self._tail = tail + n

    def write(self, data):
        """Send or queue each whole frame of ``data`` (bytes, bytearray or memoryview);
        drop (and count) those that do not fit. Returns the number of frames dropped."""
        self.flush()
        n = len(data)
        if not n:
            return 0
        sent = 0
        if self._tail == self._head:
            sent = self._sink(data)         # the usual case: the sink takes all of it
            if sent >= n:
                return 0
        if type(data) is not bytes:         # the rare path; find() needs bytes
            data = bytes(data)
        mv = memoryview(data)
        capacity = self.capacity
        dropped = 0
        start = 0
        while start < n:
            end = frame_end(data, start)
            if end <= sent:
                pass                        # went out whole
            elif start < sent:              # the sink took its first part: keep the rest
                if end - sent <= capacity:
                    self._keep(mv[sent:end])
                else:   # longer than any frame: not one; its rest cannot be kept
                    self.bytes_dropped += end - sent
            elif self._tail - self._head + end - start <= capacity:
                self._keep(mv[start:end])
            else:
                dropped += 1
                self.bytes_dropped += end - start
            start = end
        self.frames_dropped += dropped
        return dropped
