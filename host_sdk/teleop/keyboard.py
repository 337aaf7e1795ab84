"""Keyboard input in the terminal (works over SSH): keys -> ``Intent``s.

The terminal is put in a raw-ish mode (no echo, no line buffering, no signal keys, so
Ctrl-C and Ctrl-Z arrive as bytes) and read without blocking (``select``); the previous
mode is restored on every exit (``close()``, the context manager, atexit). A closed
terminal (end of file, or SIGHUP) is reported as ``INPUT_LOST``.

Keys (``KEYMAP``; capitals work too): ``w``/``s`` forward/back and ``a``/``d`` left/right
step the velocity target by 0.1 m/s, ``q``/``e`` turn left/right by 0.25 rad/s, ``t``
stand/trot, ``r``/``f`` body 1 cm up/down, space stop, Esc or Ctrl-C quit. Arrow keys:
up/down = ``w``/``s``, left/right = ``q``/``e`` (turn). A held key repeats through the
terminal's auto-repeat; when it stops, the dead-man rule brings the robot to a stand.
"""
import os
import select
import signal

from host_sdk.teleop.control import (HEIGHT_STEP, INPUT_LOST, QUIT, STOP, TROT_TOGGLE,
                                     VELOCITY_STEP, InputSource, Intent)

ESCAPE_WAIT_S = 0.05   # a lone Esc: no byte of a sequence follows within this time

# key name -> (intent kind, unit value): velocity steps are scaled by key_step_m_s /
# key_yaw_step_rad_s, height steps by height_step_m (``key_intents``)
KEYMAP = {
    "w": (VELOCITY_STEP, (1, 0, 0)), "s": (VELOCITY_STEP, (-1, 0, 0)),
    "a": (VELOCITY_STEP, (0, 1, 0)), "d": (VELOCITY_STEP, (0, -1, 0)),
    "q": (VELOCITY_STEP, (0, 0, 1)), "e": (VELOCITY_STEP, (0, 0, -1)),
    "up": (VELOCITY_STEP, (1, 0, 0)), "down": (VELOCITY_STEP, (-1, 0, 0)),
    "left": (VELOCITY_STEP, (0, 0, 1)), "right": (VELOCITY_STEP, (0, 0, -1)),
    "t": (TROT_TOGGLE, None),
    "r": (HEIGHT_STEP, 1), "f": (HEIGHT_STEP, -1),
    "space": (STOP, None),
    "esc": (QUIT, None), "ctrl-c": (QUIT, None),
}

_ARROWS = {"A": "up", "B": "down", "C": "right", "D": "left"}
_CONTROL = {0x03: "ctrl-c", 0x04: "ctrl-d", 0x1A: "ctrl-z", 0x1C: "ctrl-backslash",
            0x20: "space", 0x0D: "enter", 0x0A: "enter", 0x7F: "backspace"}


class KeyDecoder:
    """Bytes from a terminal -> key names (``"w"``, ``"up"``, ``"esc"``, ``"ctrl-c"``...).

    Escape sequences (CSI ``ESC [ ... final`` and SS3 ``ESC O x``) may arrive split over
    reads: an incomplete one is kept until more bytes come or ``flush()`` declares the
    ``ESC`` a key of its own. Unknown sequences and bytes decode to names the key map
    ignores (``"csi:1;5A"`` for Ctrl+Up, ``"0x07"``).
    """

    def __init__(self):
        self._buf = b""

    @property
    def pending(self):
        """True when an incomplete escape sequence waits for more bytes."""
        return bool(self._buf)

    def feed(self, data):
        """Decode ``data`` (bytes); returns the complete keys."""
        buf = self._buf + bytes(data)
        keys = []
        i = 0
        n = len(buf)
        while i < n:
            b = buf[i]
            if b == 0x1B:
                if i + 1 >= n:
                    break                          # maybe the start of a sequence
                nxt = buf[i + 1]
                if nxt == 0x5B:                    # CSI: parameters, then a final byte
                    j = i + 2
                    while j < n and not 0x40 <= buf[j] <= 0x7E:
                        j += 1
                    if j >= n:
                        break
                    final = chr(buf[j])
                    params = buf[i + 2:j].decode("ascii", "replace")
                    keys.append(_ARROWS.get(final, "csi:" + params + final)
                                if params in ("", "1", "1;1") else "csi:" + params + final)
                    i = j + 1
                elif nxt == 0x4F:                  # SS3 (application cursor keys)
                    if i + 2 >= n:
                        break
                    final = chr(buf[i + 2])
                    keys.append(_ARROWS.get(final, "ss3:" + final))
                    i += 3
                elif nxt == 0x1B:                  # Esc pressed twice
                    keys.append("esc")
                    i += 1
                else:                              # Alt+key: Esc then the key
                    keys.append("esc")
                    i += 1
                continue
            if b in _CONTROL:
                keys.append(_CONTROL[b])
            elif 0x21 <= b <= 0x7E:
                keys.append(chr(b).lower())
            else:
                keys.append("0x%02x" % b)
            i += 1
        self._buf = buf[i:]
        return keys

    def flush(self):
        """The pending bytes as keys now (a lone ``ESC`` is the Esc key)."""
        buf, self._buf = self._buf, b""
        if not buf:
            return []
        keys = ["esc"]
        rest = buf[1:]
        if rest:
            keys += self.feed(rest) + self.flush()
        return keys


def key_intents(keys, now_s, settings):
    """Key names -> ``Intent``s (unknown keys are ignored), steps scaled by ``settings``
    (a ``TeleopSettings``)."""
    out = []
    for k in keys:
        m = KEYMAP.get(k)
        if m is None:
            continue
        kind, v = m
        if kind == VELOCITY_STEP:
            v = (v[0] * settings.key_step_m_s, v[1] * settings.key_step_m_s,
                 v[2] * settings.key_yaw_step_rad_s)
        elif kind == HEIGHT_STEP:
            v = v * settings.height_step_m
        out.append(Intent(now_s, kind, v))
    return out


class KeyboardInput(InputSource):
    """The terminal on ``fd`` (default stdin) as an ``InputSource``.

    On a terminal: no echo, no canonical mode, no signal keys (``ISIG``), no flow control
    (``IXON``), CR kept as CR; restored by ``close()``. A pipe or file works too (bytes read
    as keys, end of file = input lost). ``watch_sighup``: SIGHUP (the terminal closed)
    becomes ``INPUT_LOST`` instead of killing the process. ``quit_only``: only the quit
    keys count, and losing the terminal is no ``INPUT_LOST`` (the terminal next to a
    gamepad: the gamepad keeps driving; ``lost`` still says it is gone).
    """

    name = "keyboard"

    def __init__(self, settings, fd=None, watch_sighup=True, quit_only=False):
        import atexit
        self.settings = settings
        self.fd = 0 if fd is None else fd
        self.decoder = KeyDecoder()
        self.lost = None
        self.quit_only = quit_only
        self._saved = None
        self._hup = False
        self._prev_hup = None
        self._closed = False
        if quit_only:
            self.name = "terminal"
        if os.isatty(self.fd):
            import termios
            self._saved = termios.tcgetattr(self.fd)
            mode = termios.tcgetattr(self.fd)
            mode[0] &= ~(termios.IXON | termios.ICRNL | termios.INLCR)      # iflag
            mode[3] &= ~(termios.ECHO | termios.ICANON | termios.ISIG | termios.IEXTEN)
            mode[6] = list(mode[6])
            mode[6][termios.VMIN] = 0
            mode[6][termios.VTIME] = 0
            termios.tcsetattr(self.fd, termios.TCSANOW, mode)
            atexit.register(self.close)
        if watch_sighup:
            try:
                self._prev_hup = signal.signal(signal.SIGHUP, self._on_hup)
            except (ValueError, OSError):      # not the main thread
                self._prev_hup = None

    def _on_hup(self, signum, frame):
        self._hup = True

    def _read(self, timeout_s):
        try:
            r, _, _ = select.select([self.fd], [], [], timeout_s)
        except (OSError, ValueError) as e:
            self.lost = "terminal: %s" % e
            return None
        if not r:
            return b""
        try:
            data = os.read(self.fd, 1024)
        except OSError as e:               # EIO on a hung-up terminal
            self.lost = "terminal: %s" % e
            return None
        if not data:
            self.lost = "terminal closed (end of file)"
            return None
        return data

    def poll(self, now_s):
        if self.lost is not None or self._closed:
            return []
        if self._hup:
            self.lost = "terminal closed (SIGHUP)"
            return [] if self.quit_only else [Intent(now_s, INPUT_LOST, self.lost)]
        keys = []
        while True:
            data = self._read(0.0)
            if not data:
                break
            keys += self.decoder.feed(data)
        if self.lost is None and self.decoder.pending:
            data = self._read(ESCAPE_WAIT_S)
            if data:
                keys += self.decoder.feed(data)
        if self.decoder.pending:        # no more bytes (or none ever): a lone Esc
            keys += self.decoder.flush()
        if self.quit_only:
            keys = [k for k in keys if KEYMAP.get(k, (None,))[0] == QUIT]
        out = key_intents(keys, now_s, self.settings)
        if self.lost is not None and not self.quit_only:
            out.append(Intent(now_s, INPUT_LOST, self.lost))
        return out

    def close(self):
        """Restore the terminal mode and the SIGHUP handler (idempotent, never raises)."""
        if self._closed:
            return
        self._closed = True
        if self._saved is not None:
            import termios
            try:
                termios.tcsetattr(self.fd, termios.TCSADRAIN, self._saved)
            except (OSError, termios.error):
                pass
        if self._prev_hup is not None:
            try:
                signal.signal(signal.SIGHUP, self._prev_hup)
            except (ValueError, OSError, TypeError):
                pass


class ScriptedKeys(InputSource):
    """Bytes typed at given times, ``[(t_s, b"w"), ...]`` (times relative to the first
    poll), through the same ``KeyDecoder`` and key map as the terminal; a lone Esc at the
    end of a chunk is the Esc key. After the last chunk: QUIT if ``quit_at_end``, else
    nothing (the dead-man rule takes over); ``eof_at_s`` reports end of file then."""

    name = "keys (scripted)"

    def __init__(self, settings, chunks, quit_at_end=True, eof_at_s=None):
        self.settings = settings
        self.decoder = KeyDecoder()
        self._chunks = sorted(((float(t), bytes(b)) for t, b in chunks), key=lambda c: c[0])
        self._quit_at_end = quit_at_end
        self._eof_at_s = eof_at_s
        self._t0 = None
        self._next = 0
        self.lost = None

    def poll(self, now_s):
        if self._t0 is None:
            self._t0 = now_s
        if self.lost is not None:
            return []
        t = now_s - self._t0 + 1e-9
        keys = []
        while self._next < len(self._chunks) and self._chunks[self._next][0] <= t:
            keys += self.decoder.feed(self._chunks[self._next][1])
            keys += self.decoder.flush()
            self._next += 1
        out = key_intents(keys, now_s, self.settings)
        if self._eof_at_s is not None and t >= self._eof_at_s:
            self.lost = "terminal closed (end of file)"
            out.append(Intent(now_s, INPUT_LOST, self.lost))
        elif self._next >= len(self._chunks) and self._quit_at_end:
            out.append(Intent(now_s, QUIT, None))
        return out
