"""Feedback timing of the emulator's motors on outside buses; prints one JSON object.

    python3 benchmarks/can_feedback.py [SECONDS]

Two paths, each for SECONDS (default 5):

- ``slcan``: ``pupper sim serve --can slcan`` as a subprocess; this process opens one SLCAN
  pty per bus and reads it with ``os.read`` (a fast reader, so the numbers are the
  emulator's, not python-can's); every feedback line is stamped with ``time.monotonic``
  when its read returns.
- ``virtual``: the motors on python-can ``virtual`` buses in this process
  (``--can virtual:A,B``: ``Emulator(firmware="none")`` in real time), read with
  ``bus.recv`` on a second Bus of each channel (python-can's own timestamps).

Per path: frames per second per motor (each of the 12), and the spacing of one motor's
consecutive frames (ESC 1 on bus 0): median, p99, max in microseconds, and the fraction of
spacings above 1.5 ms (a tick the C610s missed or sent late).
"""
import json
import os
import select
import signal
import subprocess
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)


def _summary(counts, seconds, stamps):
    gaps = sorted((b - a) * 1e6 for a, b in zip(stamps, stamps[1:]))
    n = len(gaps)
    return {"seconds": round(seconds, 3),
            "frames_per_s_per_motor": {"min": round(min(counts.values()) / seconds, 1),
                                       "max": round(max(counts.values()) / seconds, 1)},
            "motors": len(counts),
            "spacing_us": {"median": round(gaps[n // 2], 1),
                           "p99": round(gaps[min(n - 1, int(0.99 * n))], 1),
                           "max": round(gaps[-1], 1)} if n else None,
            "spacing_over_1500us_fraction": round(sum(g > 1500 for g in gaps) / n, 5)
            if n else None}


def slcan_path(seconds):
    env = dict(os.environ)
    env["PYTHONPATH"] = ROOT + os.pathsep + env.get("PYTHONPATH", "")
    proc = subprocess.Popen([sys.executable, "-m", "host_sdk.cli", "sim", "serve", "--can",
                             "slcan"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            cwd=ROOT, env=env)
    try:
        lines = [proc.stdout.readline().decode().split() for _ in range(3)]
        fds = [os.open(lines[k][1], os.O_RDWR | os.O_NOCTTY) for k in (1, 2)]
        os.write(fds[0], b"C\rZ1\rO\r")      # bus 0: with the sender's ms timestamps
        os.write(fds[1], b"C\rO\r")
        counts = {}
        stamps = []
        sent_ms = []
        bufs = {fd: b"" for fd in fds}
        warmup_s = 1.0
        t_start = time.monotonic()
        t0 = t_start + warmup_s
        while time.monotonic() - t0 < seconds:
            ready, _, _ = select.select(fds, [], [], 0.5)
            now = time.monotonic()
            for fd in ready:
                data = bufs[fd] + os.read(fd, 65536)
                *done, bufs[fd] = data.split(b"\r")
                if now < t0:
                    continue
                for ln in done:
                    if ln[:1] == b"t" and len(ln) >= 4:
                        key = (fd, ln[1:4])
                        counts[key] = counts.get(key, 0) + 1
                        if fd == fds[0] and ln[1:4] == b"201":
                            stamps.append(now)
                            sent_ms.append(int(ln[-4:], 16))
        out = _summary(counts, time.monotonic() - t0, stamps)
        steps = [(b - a) % 60000 for a, b in zip(sent_ms, sent_ms[1:])]
        out["sender_spacing_ms_histogram"] = {str(k): steps.count(k) for k in sorted(set(steps))}
        out["note"] = ("spacing_us: when this (ordinary-priority) reader got each line; "
                       "sender_spacing_ms_histogram: the ms timestamps the emulator wrote (Z1)")
        for fd in fds:
            os.close(fd)
    finally:
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=30)
    out["serve_summary"] = [ln for ln in err.decode().splitlines() if "lateness" in ln]
    return out


def virtual_path(seconds):
    import can
    from sim_hil.can_bridge import make_can
    from sim_hil.runner import Emulator
    channels = ["bench-fb-%d-a" % os.getpid(), "bench-fb-%d-b" % os.getpid()]
    transport, fw = make_can("virtual:%s,%s" % tuple(channels))
    emu = Emulator(can=transport, firmware=fw, initial="standing")
    ends = [can.Bus(interface="virtual", channel=c) for c in channels]
    counts = {}
    stamps = []
    try:
        emu.start()
        time.sleep(0.5)
        for end in ends:
            while end.recv(0.0) is not None:
                pass
        t0 = time.monotonic()
        while time.monotonic() - t0 < seconds:
            for b, end in enumerate(ends):
                while True:
                    m = end.recv(0.0)
                    if m is None:
                        break
                    key = (b, m.arbitration_id)
                    counts[key] = counts.get(key, 0) + 1
                    if key == (0, 0x201):
                        stamps.append(m.timestamp)
            time.sleep(0.0005)
        out = _summary(counts, time.monotonic() - t0, stamps)
        rt = emu.stop()
        out["lateness_us"] = {k: rt[k] for k in ("median_us", "p99_us", "max_us")}
        out["missed_ticks"] = rt["missed_ticks"]
    finally:
        for end in ends:
            end.shutdown()
        emu.close()
    return out


def main():
    seconds = float(sys.argv[1]) if len(sys.argv) > 1 else 5.0
    print(json.dumps({"slcan": slcan_path(seconds), "virtual": virtual_path(seconds)},
                     indent=1))


if __name__ == "__main__":
    main()
