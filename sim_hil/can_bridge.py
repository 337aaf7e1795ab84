"""The emulator's CAN buses on the outside world: any python-can bus, SLCAN ptys, CAN logs.

``make_can(spec, ...)`` turns a ``pupper sim serve --can`` value into what ``Emulator(can=)``
takes:

- ``direct`` / ``virtual``: the in-process buses of ``sim_hil.canbus`` (the emulator's own
  firmware drives the motors);
- ``IFACE:CHANNEL[,CHANNEL]``: the 12 virtual C610s on two python-can buses
  (``can.Bus(interface=IFACE, channel=CHANNEL, bitrate=1000000)``; e.g.
  ``socketcan:can0,can1``, ``pcan:PCAN_USBBUS1,PCAN_USBBUS2``, ``slcan:/dev/ttyACM0,/dev/ttyACM1``,
  ``virtual:a,b``): hardware in the loop, the firmware is whatever node drives that bus (a
  Teensy with our firmware, ``pupper firmware run``). Two channels, bus 0 (front legs) and
  bus 1 (rear legs): each bus has ESC IDs 1-6, so one channel for both cannot work;
- ``slcan``: each bus as SLCAN ptys (``sim_hil.slcan.SlcanWire``).

``PythonCanTransport`` is the plant's transport on python-can buses: a ``can.Notifier`` per
bus feeds a ``can.BufferedReader`` (python-can's receive thread, so a slow interface never
holds up the 1 kHz loop), ``take_sent`` drains it each millisecond (the command frames the
C610s obey), ``deliver_many`` sends the feedback frames with ``bus.send``. Frames the C610s
ignore (extended, remote, error, FD) are counted, not passed on. Interface options beyond
the channel and bitrate come from python-can's own configuration (``~/.canrc``,
``CAN_*`` environment variables).

``LoggedTransport`` writes a transport's traffic with python-can's writers
(``can.Logger(path)``: the format from the extension, ``.asc``, ``.blf``, ``.csv``, ``.log``,
``.trc``, ...) in a process of its own: the command frames the motors took (``is_rx=True``, as
the C610s' node sees them) and their feedback (``is_rx=False``), channel = bus index, the
timestamp the wall clock when the plant took or sent the frame (the millisecond's start).
"""
import os
import queue
import struct
import threading
import time

from sim_hil import canbus
from sim_hil.errors import SimError

BITRATE_BPS = canbus.BITRATE_BPS
N_BUSES = 2
IN_PROCESS = ("direct", "virtual")


class CanBridgeError(SimError):
    """A ``--can`` value or a python-can bus that cannot be used (says which and why)."""


def parse_can_spec(spec):
    """``("direct"|"virtual"|"slcan", None, None)`` or ``("python-can", interface,
    [channels])`` for a ``--can`` value; ``CanBridgeError`` when malformed."""
    if not isinstance(spec, str) or not spec.strip():
        raise CanBridgeError("--can: expected direct, virtual, slcan or IFACE:CHANNEL[,CHANNEL]"
                             ", got %r" % (spec,))
    spec = spec.strip()
    if spec in IN_PROCESS or spec == "slcan":
        return spec, None, None
    interface, sep, rest = spec.partition(":")
    if not sep or not interface:
        raise CanBridgeError("--can %r: expected direct, virtual, slcan or "
                             "IFACE:CHANNEL[,CHANNEL] (e.g. socketcan:can0,can1)" % spec)
    channels = [c.strip() for c in rest.split(",")]
    if len(channels) != N_BUSES or not all(channels):
        raise CanBridgeError("--can %r: expected two channels after %r, comma separated "
                             "(bus 0: front legs, bus 1: rear legs, ESC IDs 1-6 on each), "
                             "got %r" % (spec, interface + ":", rest))
    if len(set(channels)) != len(channels):
        raise CanBridgeError("--can %r: the two buses need two different channels (their "
                             "ESC IDs 1-6 would collide on one)" % spec)
    try:
        import can
    except ImportError as e:
        raise CanBridgeError("--can %r needs python-can (pip install python-can): %s"
                             % (spec, e)) from e
    if interface not in can.VALID_INTERFACES:
        raise CanBridgeError("--can %r: unknown python-can interface %r (known: %s)" % (
            spec, interface, ", ".join(sorted(can.VALID_INTERFACES))))
    return "python-can", interface, channels


class PythonCanTransport:
    """The C610s' side of the emulated buses on python-can buses (see the module
    docstring). ``channels``: one per emulated bus (or one for both). There is no firmware
    in this process (``firmware_buses`` is empty). Extra keyword arguments go to
    ``can.Bus``."""

    kind = "python-can"

    def __init__(self, interface, channels, bitrate_bps=BITRATE_BPS, n_buses=N_BUSES,
                 **bus_kwargs):
        import can
        self.interface = interface
        self.channels = list(channels)
        self.buses = []
        self._notifiers = []
        self._readers = []
        self.firmware_buses = []
        if len(self.channels) != n_buses:
            raise CanBridgeError("python-can transport: expected %d channels, got %r"
                                 % (n_buses, self.channels))
        try:
            for ch in self.channels:
                try:
                    bus = can.Bus(interface=interface, channel=ch, bitrate=bitrate_bps,
                                  **bus_kwargs)
                except (can.CanError, ValueError, OSError, ImportError) as e:
                    raise CanBridgeError("--can %s:%s: python-can could not open it: %s"
                                         % (interface, ch, e)) from e
                self.buses.append(bus)
                reader = can.BufferedReader()
                self._readers.append(reader)
                self._notifiers.append(can.Notifier(bus, [reader], timeout=0.1))
        except BaseException:
            self.close()
            raise
        # one Message per bus, refilled for each send: every interface copies or
        # serialises it before send returns (the virtual bus deep-copies it)
        self._msgs = [can.Message(arbitration_id=0, is_extended_id=False, dlc=0)
                      for _ in self.buses]
        self._can_error = can.CanError
        self.rx_frames = [0] * n_buses
        self.rx_ignored = [0] * n_buses
        self.tx_frames = [0] * n_buses
        self.tx_errors = [0] * n_buses
        self.last_tx_error = [None] * n_buses

    def _drain(self, b):
        get = self._readers[b].get_message
        out = []
        while True:
            m = get(0.0)
            if m is None:
                return out
            if m.is_error_frame or m.is_remote_frame or m.is_extended_id or m.is_fd or \
                    len(m.data) > 8:
                self.rx_ignored[b] += 1
                continue
            out.append((m.arbitration_id, bytes(m.data)))

    def take_sent(self, bus):
        """The frames received on ``bus`` since the last call, as (can_id, data)."""
        out = self._drain(bus)
        self.rx_frames[bus] += len(out)
        return out

    def deliver(self, bus, can_id, data):
        self.deliver_many(bus, ((can_id, data),))

    def deliver_many(self, bus, frames):
        """Send the motors' frames on ``bus`` (a refused send is counted, not raised: the
        1 kHz loop goes on, as a C610 whose mailbox is full drops the frame). The send
        waits as the interface does by default: SocketCAN refuses at once when its queue
        is full (ENOBUFS); a serial adapter (slcan) that stops reading blocks the loop, which
        then reports missed ticks. No timeout: pyserial's write timeout raises after a
        complete write when the thread was merely descheduled that long."""
        b = self.buses[bus]
        m = self._msgs[bus]
        send = b.send
        for can_id, data in frames:
            m.arbitration_id = can_id
            m.data = data
            m.dlc = len(data)
            try:
                send(m)
                self.tx_frames[bus] += 1
            except self._can_error as e:
                self.tx_errors[bus] += 1
                self.last_tx_error[bus] = str(e)

    def port_stats(self, bus):
        """What went over python-can on ``bus``: frames received (and ignored), sent, send
        errors and the last error's text."""
        return {"interface": self.interface, "channel": self.channels[bus],
                "rx_frames": self.rx_frames[bus], "rx_ignored": self.rx_ignored[bus],
                "tx_frames": self.tx_frames[bus], "tx_errors": self.tx_errors[bus],
                "last_tx_error": self.last_tx_error[bus]}

    def close(self):
        for n in self._notifiers:
            try:
                n.stop()
            except Exception:
                pass
        for bus in self.buses:
            try:
                bus.shutdown()
            except Exception:
                pass
        self._notifiers = []


class CanLog:
    """python-can's writer for ``path`` (``can.Logger``: format by extension) in a child
    process (``python -m sim_hil.can_bridge --log-child PATH``): formatting thousands of
    frames a second in this process would take the GIL from the 1 kHz loop. A plain child
    process, not multiprocessing's spawn, which would re-run a user's script that has no
    ``__main__`` guard. ``add(timestamp_s, bus, frames, is_rx)`` queues (can_id, data)
    frames; a feeder thread hands them to the child every ``BATCH_S`` (length-prefixed
    marshal batches on its stdin); ``close()`` waits until everything is written and the
    file closed (``frames_queued``; after ``close``, ``frames``: frames written, ``error``:
    what went wrong, if anything)."""

    BATCH_S = 0.02

    def __init__(self, path):
        import subprocess
        import sys
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join(p or os.getcwd() for p in sys.path)
        self.path = path
        self._proc = subprocess.Popen(
            [sys.executable, "-m", "sim_hil.can_bridge", "--log-child", path],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, env=env)
        ready = self._proc.stdout.readline().decode().strip()
        if ready != "ok":
            self._proc.wait(10.0)
            raise CanBridgeError("--can-log %r: %s" % (
                path, ready or "the log process ended at once"))
        self._queue = queue.SimpleQueue()
        self.frames_queued = 0
        self.frames = 0
        self.error = None
        self._thread = threading.Thread(target=self._feed, name="pupper-can-log-feed",
                                        daemon=True)
        self._thread.start()

    def add(self, timestamp_s, bus, frames, is_rx):
        if frames:
            self._queue.put((timestamp_s, bus, frames, is_rx))
            self.frames_queued += len(frames)

    def _feed(self):
        import marshal
        q = self._queue
        out = self._proc.stdin
        while True:
            batch = [q.get()]
            while True:
                try:
                    batch.append(q.get_nowait())
                except queue.Empty:
                    break
            end = batch[-1] is None
            if end:
                batch.pop()
            try:
                if batch:
                    data = marshal.dumps(batch)
                    out.write(struct.pack("<I", len(data)) + data)
                if end:
                    out.write(struct.pack("<I", 0))
                out.flush()
            except OSError as e:        # the child died: reported by close()
                self.error = "the log process ended early: %s" % e
                return
            if end:
                return
            time.sleep(self.BATCH_S)

    def close(self):
        if self._thread is None:
            return
        self._queue.put(None)
        self._thread.join(30.0)
        self._thread = None
        try:
            self._proc.stdin.close()
        except OSError:
            pass
        done = self._proc.stdout.readline().decode().split(None, 2)
        self._proc.wait(30.0)
        if len(done) >= 2 and done[0] == "done":
            self.frames = int(done[1])
            if len(done) > 2:
                self.error = done[2].strip()
        elif self.error is None:
            self.error = "the log process ended without its count"


def _log_child(path, inp, out):
    """The log process: open ``can.Logger(path)``, say "ok" (or why not), then write the
    batches that come until an empty one; answer "done N [error]"."""
    import marshal

    import can
    try:
        writer = can.Logger(path)
    except Exception as e:          # (any reason the file cannot be written, said once)
        out.write(("%s: %s\n" % (type(e).__name__, e)).encode())
        out.flush()
        return 1
    out.write(b"ok\n")
    out.flush()
    message = can.Message
    n = 0
    error = ""
    try:
        while True:
            head = inp.read(4)
            if len(head) < 4:
                break
            size = struct.unpack("<I", head)[0]
            if not size:
                break
            for ts, bus, frames, is_rx in marshal.loads(inp.read(size)):
                for can_id, payload in frames:
                    writer.on_message_received(message(
                        timestamp=ts, arbitration_id=can_id, is_extended_id=False,
                        data=payload, dlc=len(payload), channel=bus, is_rx=is_rx))
                    n += 1
    except Exception as e:           # a full disk: reported by close(), the emulator goes on
        error = " %s: %s" % (type(e).__name__, e)
    finally:
        writer.stop()
    out.write(("done %d%s\n" % (n, error.replace("\n", " "))).encode())
    out.flush()
    return 0


class LoggedTransport:
    """``inner`` (any plant transport) with its traffic written to a ``CanLog``."""

    def __init__(self, inner, log):
        self.inner = inner
        self.log = log
        self.kind = getattr(inner, "kind", "custom")
        self.firmware_buses = inner.firmware_buses
        self._time = time.time

    def take_sent(self, bus):
        frames = self.inner.take_sent(bus)
        if frames:
            self.log.add(self._time(), bus, list(frames), True)
        return frames

    def deliver(self, bus, can_id, data):
        self.deliver_many(bus, ((can_id, data),))

    def deliver_many(self, bus, frames):
        frames = list(frames)
        self.log.add(self._time(), bus, frames, False)
        many = getattr(self.inner, "deliver_many", None)
        if many is not None:
            many(bus, frames)
        else:
            for can_id, data in frames:
                self.inner.deliver(bus, can_id, data)

    def port_stats(self, bus):
        ps = getattr(self.inner, "port_stats", None)
        d = dict(ps(bus)) if ps is not None else {}
        d["can_log_frames"] = self.log.frames_queued
        return d

    def __getattr__(self, name):       # paths() of the SLCAN wire, etc.
        return getattr(self.inner, name)

    def close(self):
        try:
            self.inner.close()
        finally:
            self.log.close()


def make_can(spec="direct", firmware=None, slcan_ports=2, can_log=None, n_buses=N_BUSES):
    """``(can, firmware)`` for ``Emulator(can=can, firmware=firmware)`` from a ``--can``
    value. ``firmware`` None picks the default: the emulator's own (``cpython``) for the
    in-process buses, ``none`` for an external bus or SLCAN (the firmware is outside).
    With ``slcan`` the emulator's firmware may also be on the wire (``cpython`` or
    ``micropython``); on an ``IFACE:CHANNEL`` bus it may not (it would fight the external
    firmware for the motors). ``can_log``: a file path for ``CanLog``."""
    kind, interface, channels = parse_can_spec(spec)
    if firmware is None:
        firmware = "cpython" if kind in IN_PROCESS else "none"
    if kind in IN_PROCESS and firmware == "none":
        raise CanBridgeError("--can %s with --firmware none: nothing would drive the motors "
                             "(use --can slcan or IFACE:CHANNEL for an external firmware)"
                             % kind)
    if kind == "python-can" and firmware != "none":
        raise CanBridgeError("--can %s: the motors are on an external bus, driven by the "
                             "firmware there; the emulator runs none of its own (--firmware "
                             "none, not %r)" % (spec, firmware))
    if kind != "slcan" and slcan_ports != 2:
        raise CanBridgeError("--slcan-ports needs --can slcan (got --can %s)" % spec)
    if kind in IN_PROCESS:
        transport = spec if can_log is None else canbus.make_transport(spec, n_buses)
    elif kind == "slcan":
        from sim_hil.slcan import SlcanWire
        transport = SlcanWire(n_buses, slcan_ports, with_firmware=firmware != "none")
    else:
        transport = PythonCanTransport(interface, channels, n_buses=n_buses)
    if can_log is not None:
        try:
            log = CanLog(can_log)
        except BaseException:
            if not isinstance(transport, str):
                transport.close()
            raise
        transport = LoggedTransport(transport, log)
    return transport, firmware


if __name__ == "__main__":
    import sys
    if len(sys.argv) != 3 or sys.argv[1] != "--log-child":
        sys.exit("usage: python -m sim_hil.can_bridge --log-child PATH (started by CanLog)")
    sys.exit(_log_child(sys.argv[2], sys.stdin.buffer, sys.stdout.buffer))
