"""Non-blocking block reads of the board's stdin (the USB CDC REPL port on the Teensy).

``stdin_read_into(buf, max_n)`` is the Python reference of the C kernel of the same name
in ``pupper_kernels`` (``firmware_py.kernels`` picks one; the MicroPython board backend
reads the host stream through it). MicroPython's stdin has no count and no non-blocking
block read (``stdin.buffer.readinto`` waits until it has all it was asked for), so the
reference polls once and reads one byte per byte waiting; the C form makes the same two
HAL calls per byte (``mp_hal_stdio_poll``, ``mp_hal_stdin_rx_chr``) without the
interpreter in between.
"""
import sys

try:
    import select
except ImportError:         # a port without select (the reference is then unusable there)
    select = None

try:
    import micropython
except ImportError:
    from protocol import _mpshim as micropython

# the stdin last polled, its poll object's ipoll, its buffer's readinto and a 1-byte
# buffer: made once per stdin, so a read allocates nothing
_stream = [None, None, None, None]


@micropython.native
def stdin_read_into(buf, max_n):
    """Move the bytes stdin has now into ``buf[0:n]``, at most ``max_n`` (and ``len(buf)``),
    without waiting; returns n (0: nothing waiting)."""
    stdin = sys.stdin
    if _stream[0] is not stdin:
        poller = select.poll()
        poller.register(stdin, select.POLLIN)
        _stream[0] = stdin
        _stream[1] = poller.ipoll
        _stream[2] = stdin.buffer.readinto
        _stream[3] = bytearray(1)
    ipoll = _stream[1]
    rd = _stream[2]
    one = _stream[3]
    cap = min(max_n, len(buf))
    n = 0
    while n < cap:
        for _ in ipoll(0):
            break
        else:
            break                     # nothing waiting
        if not rd(one):
            break
        buf[n] = one[0]
        n += 1
    return n
