"""Every fault the emulator can inject, in one place (``emu.faults``).

The plant owns motor and CAN faults (``plant.faults``: a C610 that stops its feedback, a
stuck encoder, dropped CAN frames); the host link owns serial faults
(``sim_hil.link.SerialFaults``: seeded byte corruption per direction, a blocked direction).
``EmulatorFaults`` puts both behind one object that is safe to use from any thread while
the real-time runner is going (each call takes the emulator's lock, so a fault starts
between two ticks).
"""
from sim_hil.errors import SimError
from sim_hil.link import SerialFaults  # noqa: F401  (re-exported)


class FaultError(SimError):
    """A fault injection call got a bad argument (says which and why)."""


class EmulatorFaults:
    """Every fault the emulator can inject, in one place.

    Link side (owned here): ``corrupt_serial`` and ``stop_host_stream`` /
    ``resume_host_stream``. Plant side (``plant.faults``): ``stop_feedback(joint)``,
    ``stick_encoder(joint)``, ``set_can_drop_rate(p)``. ``clear()`` removes all of them.
    Safe to call from any thread while the real-time runner is going.
    """

    def __init__(self, emulator):
        self._emu = emulator

    def _link_faults_possible(self, what):
        if getattr(self._emu, "link", None) is None:
            raise FaultError("%s: this emulator has no host link (it runs no firmware: "
                             "firmware 'none')" % what)
        if getattr(self._emu, "host_link_direct", False):
            raise FaultError("%s: not available when the MicroPython firmware owns the pty "
                             "(direct_pty); the bytes do not pass through the emulator" % what)

    def corrupt_serial(self, rate, direction="both", mode="frame", seed=None):
        """Corrupt serial bytes at ``rate`` (0..1) ``"to_firmware"``, ``"to_host"`` or
        ``"both"``; see ``sim_hil.link.SerialFaults`` for the modes."""
        self._link_faults_possible("corrupt_serial")
        link = self._emu.link
        targets = {"to_firmware": (link.to_firmware,), "to_host": (link.to_host,),
                   "both": (link.to_firmware, link.to_host)}.get(direction)
        if targets is None:
            raise FaultError("corrupt_serial: direction must be to_firmware, to_host or "
                             "both, got %r" % (direction,))
        with self._emu.lock:
            for k, t in enumerate(targets):
                t.set(rate, mode, None if seed is None else seed + k)

    def stop_host_stream(self):
        """Drop every byte the host sends from now on (the host stopped commanding)."""
        self._link_faults_possible("stop_host_stream")
        with self._emu.lock:
            self._emu.link.to_firmware.blocked = True

    def resume_host_stream(self):
        if self._emu.link is None:
            return              # no host link, nothing blocked
        with self._emu.lock:
            self._emu.link.to_firmware.blocked = False

    def stop_feedback(self, joint):
        """The C610 of ``joint`` (0..11) stops sending feedback."""
        with self._emu.lock:
            self._emu.plant.faults.stop_feedback(joint)

    def stick_encoder(self, joint):
        """The encoder of ``joint`` keeps reporting its current angle."""
        with self._emu.lock:
            self._emu.plant.faults.stick_encoder(joint)

    def set_can_drop_rate(self, p):
        """Drop CAN frames (both directions) with probability ``p``."""
        with self._emu.lock:
            self._emu.plant.faults.set_can_drop_rate(p)

    def clear(self):
        """Remove every injected fault (counters stay)."""
        with self._emu.lock:
            self._emu.plant.faults.clear()
            link = self._emu.link
            for t in (link.to_firmware, link.to_host) if link is not None else ():
                t.set(0.0)
                t.blocked = False

    def serial_stats(self):
        link = self._emu.link
        return {"to_firmware": link.to_firmware.stats(), "to_host": link.to_host.stats()}
