"""The command line's progress display for ``run_trot``."""
import math
import sys
import time


class ProgressLine:
    """A one-line progress display on ``stream`` (default stderr) for ``run_trot``'s
    ``progress`` callback: redrawn in place on a terminal (at most 10 times a second), a
    line every 10 % otherwise. ``done()`` ends the line."""

    def __init__(self, label="", enabled=True, stream=None):
        self.stream = sys.stderr if stream is None else stream
        self.label = label
        self.enabled = enabled
        self.tty = enabled and hasattr(self.stream, "isatty") and self.stream.isatty()
        self._t0 = time.perf_counter()
        self._next_wall = 0.0
        self._next_decile = 0.1
        self._shown = False

    def __call__(self, t_s, total_s, phase, row=None):
        if not self.enabled:
            return
        wall = time.perf_counter() - self._t0
        frac = min(1.0, t_s / total_s) if total_s > 0 else 1.0
        x = ""
        if row is not None:
            bx = row["base_pos"][0]
            if math.isfinite(bx):
                x = " x %+.2f m" % (bx - row.get("x0", 0.0)) if phase == "trot" else ""
            elif phase == "trot":
                x = " odom %+.2f m" % row["odom"][0]
        if self.tty:
            if wall < self._next_wall and frac < 1.0:
                return
            self._next_wall = wall + 0.1
            bar = "#" * int(frac * 30)
            self.stream.write("\r%s[%-30s] %5.1f/%.1f s  %-5s%s  (%.1f s wall)   " % (
                self.label, bar, t_s, total_s, phase, x, wall))
        else:
            if frac + 1e-9 < self._next_decile and frac < 1.0:
                return
            self._next_decile = math.floor(frac * 10 + 1e-9) / 10.0 + 0.1
            self.stream.write("%s%3.0f%%  %.1f/%.1f s  %s%s  (%.1f s wall)\n" % (
                self.label, frac * 100, t_s, total_s, phase, x, wall))
        self._shown = True
        self.stream.flush()

    def done(self):
        if self.enabled and self.tty and self._shown:
            self.stream.write("\n")
            self.stream.flush()

