"""The receive half of ``Pupper``: the reader thread, dispatch of each decoded frame
(TELEMETRY to the latest frame, streams and callbacks; ACK/NACK/PONG/CONFIG to the request
waiting for them; FAULT and HELLO_ACK to events), and the API that reads what arrived
(``telemetry``, ``wait_for``, ``stream``, ``on_*`` callbacks, ``faults``, ``stats``)."""
import sys
import time
import traceback

from protocol import schema
from host_sdk.errors import CommandRejected, LinkLost, Timeout
from host_sdk.peer import describe_silence, error_code_name
from host_sdk.telemetry import DEFAULT_STREAM_MAXSIZE, Telemetry, TelemetryStream, seq_distance

_NAME_BY_ID = {m.id: m.name for m in schema.MESSAGES}


class ClientReceivePath:
    """Mixed into ``Pupper``, whose ``__init__`` creates the state these methods share
    (locks, pending requests, subscribers, counters)."""

    def _read_loop(self, t, gen):
        while gen == self._gen and self._receive_once(t, gen):
            pass

    def _receive_once(self, t=None, gen=None):
        """Read the transport once and dispatch what it brought; False once the link is
        lost. The reader thread's loop, and on a lockstep transport the waiting caller's
        step (each read there advances the emulator when nothing is waiting)."""
        if t is None:
            t, gen = self._transport, self._gen
        try:
            data = t.read(65536)
        except Exception as e:  # LinkLost, or anything a backend throws
            if gen == self._gen:
                self._on_link_lost(e)
            return False
        if not data or gen != self._gen:
            return True
        now = time.monotonic()
        self._rx_bytes_at = now
        msgs = self._decoder.feed(data)
        if not msgs:
            return True
        self._rx_frame_at = now
        wall = time.time_ns()
        for m in msgs:
            try:
                self._dispatch(m, now, wall)
            except Exception:  # never let one frame kill the reader
                self._count("callback_errors")
                traceback.print_exc()
        return True

    def _await(self, event, timeout):
        """``event.wait(timeout)``; on a lockstep transport, read (advancing the emulator)
        until the event is set or ``timeout`` seconds of its clock have passed."""
        if not self._lockstep:
            return event.wait(timeout)
        end = self._clock.now_s() + timeout
        while not event.is_set():
            if self._clock.now_s() >= end or not (self._reading and self._receive_once()):
                return event.is_set()
        return True

    def _wait_for_frames(self, seconds):
        """Let frames arrive for up to ``seconds`` (caller holds ``_lock``): a wait on the
        condition the reader thread notifies, or on a lockstep transport one read."""
        if self._lockstep:
            if self._reading:
                self._receive_once()
        else:
            self._cond.wait(seconds)

    def _take_waiting(self):
        """On a lockstep transport: dispatch the bytes already waiting (what the emulator
        sent while its clock slept), without advancing it."""
        if self._lockstep:
            while self._reading and self._transport.in_waiting and self._receive_once():
                pass

    @property
    def transport(self):
        """The open ``Transport`` (e.g. the ``sim`` transport's ``emulator``)."""
        return self._transport

    def _on_link_lost(self, error):
        with self._lock:
            self._link_error = error
            self._cond.notify_all()
        self._fail_all(LinkLost("link lost on %r: %s; call reconnect()" % (self.port, error)))
        for s in list(self._streams):
            s._wake()
        self._emit_event({"type": "LINK_LOST", "port": self.port, "error": str(error)})

    def _fail_all(self, error):
        with self._lock:
            pend = list(self._pending.values()) + list(self._cmd_waiters.values())
            self._pending.clear()
            self._cmd_waiters.clear()
            if self._hello is not None:
                pend.append(self._hello)
        for p in pend:
            p.fail(error)

    # ---- receive path -----------------------------------------------------------------

    def _dispatch(self, m, now, wall):
        gap = 0
        last = self._rx_last_seq
        if last is not None:
            d = seq_distance(m.seq, last)
            if d > 1:
                gap = d - 1
            elif d <= 0:
                self._counts["seq_resets"] += 1
        self._rx_last_seq = m.seq
        name = m.name
        if name == "TELEMETRY":
            self._on_telemetry(m, now, wall, gap)
            return
        if gap:
            self._counts["telemetry_dropped"] += gap
        if name == "ACK":
            self._counts["acks"] += 1
            self._resolve(m.ack_seq, "ACK", m)
        elif name == "NACK":
            self._on_nack(m, wall)
        elif name in ("PONG", "CONFIG"):
            if name == "CONFIG":
                self._config = m
            self._resolve(m.ack_seq, name, m)
        elif name == "HELLO_ACK":
            with self._lock:
                hello = self._hello
            if hello is not None and m.session_id == self.session_id:
                hello.resolve(m)
        elif name == "FAULT":
            self._counts["faults"] += 1
            fname = (schema.STATUS_BITS[m.code][0] if 0 <= m.code < len(schema.STATUS_BITS)
                     else "CODE_%d" % m.code)
            ev = {"type": "FAULT", "fault": fname, "code": m.code, "joint": m.joint,
                  "value": m.value, "tick": m.tick, "rx_wall_ns": wall}
            self._faults.append(ev)
            self._emit_event(ev)

    def _resolve(self, ack_seq, kind, m):
        with self._lock:
            p = self._pending.get(ack_seq)
            if p is None or kind not in p.expect:
                self._counts["unsolicited"] += 1
                return
            del self._pending[ack_seq]
        p.resolve(m)

    def _on_nack(self, m, wall):
        self._counts["nacks"] += 1
        req = _NAME_BY_ID.get(m.msg_id, "message 0x%02X" % m.msg_id)
        code_name = error_code_name(m.code)
        err = CommandRejected("%s (seq %d) rejected by the firmware: %s%s" % (
            req, m.ack_seq, code_name, (": " + m.detail) if m.detail else ""),
            code=m.code, code_name=code_name, detail=m.detail, seq=m.ack_seq, request=req)
        self._emit_event({"type": "NACK", "request": req, "seq": m.ack_seq, "code": m.code,
                          "code_name": code_name, "detail": m.detail, "rx_wall_ns": wall})
        with self._lock:
            p = self._pending.pop(m.ack_seq, None)
            if p is None:
                p = self._cmd_waiters.pop(m.ack_seq, None)
            if p is None:
                self.last_rejection = err
                self._rejections.append(err)
        if p is not None:
            with self._lock:
                self.last_rejection = err
            p.fail(err)

    def _on_telemetry(self, m, now, wall, gap):
        frame = Telemetry(m, now, wall, gap)
        counts = self._counts
        counts["telemetry_frames"] += 1
        if gap:
            counts["telemetry_dropped"] += gap
        with self._lock:
            self._latest = frame
            self._frames_seen += 1
            if self._cmd_waiters:
                done = []
                for seq, p in self._cmd_waiters.items():
                    d = seq_distance(m.last_cmd_seq, seq)
                    if d == 0 or (d > 0 and p.behind):
                        done.append(seq)
                    elif d < 0:
                        p.behind = True
                for seq in done:
                    self._cmd_waiters.pop(seq).resolve(frame)
            self._cond.notify_all()
            streams = list(self._streams)
            callbacks = list(self._callbacks)
        for s in streams:
            s._push(frame)
        for cb in callbacks:
            try:
                cb(frame)
            except Exception:
                self._callback_failed()

    def _callback_failed(self):
        self._count("callback_errors")
        if not self._callback_error_reported:
            self._callback_error_reported = True
            sys.stderr.write("pupper: exception in a callback (reported once):\n")
            traceback.print_exc()

    def _emit_event(self, event):
        event.setdefault("rx_wall_ns", time.time_ns())
        for cb in list(self._event_callbacks):
            try:
                cb(event)
            except Exception:
                self._callback_failed()

    def _count(self, key, n=1):
        with self._lock:
            self._counts[key] += n

    # ---- telemetry --------------------------------------------------------------------

    def telemetry(self, wait=False, timeout=None):
        """The latest TELEMETRY frame as a ``Telemetry`` (check ``age_s``). Waits up to
        ``timeout`` seconds for the first frame, or for a newer one with ``wait=True``."""
        if timeout is None:
            timeout = self.timeout
        with self._lock:
            seen = self._frames_seen
            self._take_waiting()
            if self._latest is not None and not wait:
                return self._latest
            clock = self._clock
            end = clock.now_s() + timeout
            while self._latest is None or (wait and self._frames_seen == seen):
                self._ensure_usable()
                left = end - clock.now_s()
                if left <= 0:
                    raise Timeout(self._silence("no telemetry from %r within %.3g s" % (
                        self.port, timeout)), request="TELEMETRY", timeout_s=timeout)
                self._wait_for_frames(left)
            return self._latest

    def wait_for(self, predicate, timeout=None):
        """Wait for a TELEMETRY frame for which ``predicate(frame)`` is true; returns it."""
        if timeout is None:
            timeout = self.timeout
        end = self._clock.now_s() + timeout
        with self.stream(timeout=timeout) as s:
            latest = self._latest
            if latest is not None and predicate(latest):
                return latest
            for frame in s:
                if predicate(frame):
                    return frame
                if self._clock.now_s() >= end:
                    break
        raise Timeout(self._silence("no telemetry frame satisfying the condition within "
                                    "%.3g s" % timeout), request="TELEMETRY",
                      timeout_s=timeout)

    def _silence(self, what, answer_timeout_s=None):
        """The text of a Timeout: ``what`` plus what the link showed and what it means
        (``describe_silence``); ``answer_timeout_s``: a request waited that long for its
        reply (None: telemetry was waited for)."""
        now = time.monotonic()
        frame_at, bytes_at = self._rx_frame_at, self._rx_bytes_at
        return describe_silence(what, self.stats,
                                None if frame_at is None else now - frame_at,
                                None if bytes_at is None else now - bytes_at,
                                "telemetry" if answer_timeout_s is None else "answer",
                                answer_timeout_s)

    def stream(self, max_frames=None, seconds=None, timeout=None,
               maxsize=DEFAULT_STREAM_MAXSIZE):
        """A ``TelemetryStream`` of every frame from now on (see its docstring)."""
        s = TelemetryStream(self, max_frames=max_frames, seconds=seconds, timeout=timeout,
                            maxsize=maxsize)
        with self._lock:
            self._streams.append(s)
        return s

    def _unsubscribe(self, s):
        with self._lock:
            if s in self._streams:
                self._streams.remove(s)

    def on_telemetry(self, callback):
        """Call ``callback(frame)`` for every TELEMETRY frame, from the reader thread (keep
        it short). Returns a function that removes the callback."""
        with self._lock:
            self._callbacks.append(callback)
        return lambda: self._remove(self._callbacks, callback)

    def on_event(self, callback):
        """Call ``callback(event_dict)`` for NACK, FAULT, HELLO_ACK, LINK_LOST and
        RECONNECTED events. Returns a remover."""
        with self._lock:
            self._event_callbacks.append(callback)
        return lambda: self._remove(self._event_callbacks, callback)

    def on_command(self, callback):
        """Call ``callback(name, seq, fields, wall_ns)`` for every frame this client sends
        (used by ``host_sdk.log.Recorder``). Returns a remover."""
        with self._lock:
            self._command_callbacks.append(callback)
        return lambda: self._remove(self._command_callbacks, callback)

    def _remove(self, lst, callback):
        with self._lock:
            if callback in lst:
                lst.remove(callback)

    @property
    def faults(self):
        """FAULT messages received (latest last), as event dicts."""
        return list(self._faults)

    @property
    def stats(self):
        """Link statistics: decoder counters (``frames``, ``crc_errors``, ``malformed``,
        ``oversize``, ``unknown``, ``nonfinite``, ``bytes_rx``), ``telemetry_frames``,
        ``telemetry_dropped`` (missing by sequence number), ``frames_tx``, ``bytes_tx``,
        ``acks``, ``nacks``, ``faults``, ``timeouts``, ``reconnects``, ``seq_resets``,
        ``stream_overflow``, ``callback_errors``, ``session_renewals`` (HELLOs redone by
        ``arm``), ``stale_rejections`` ("not armed" refusals dropped by ``arm``), and ``firmware`` (the firmware's own rx
        counters from the latest telemetry)."""
        d = dict(self._decoder.stats)
        d["bytes_rx"] = d.pop("bytes")
        d["decoder_dropped"] = self._decoder.dropped()
        with self._lock:
            d.update(self._counts)
            latest = self._latest
        d["firmware"] = dict(latest.link) if latest is not None else {}
        return d
