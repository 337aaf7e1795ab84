"""A third process on the emulated CAN buses for tests/test_can_e2e.py: python-can's
``slcan`` interface (listen-only) on one SLCAN port per bus, every frame decoded with
cantools and the project's DBC (``host_sdk.candb``). The bus is python-can's ``slcanBus``
with the bulk serial read of ``firmware_py.boards.linux_python_can.BulkReadSlcanBus``:
stock, it reads one byte per system call, falls behind the wire's 16,000 lines/s, and the
port then drops whole lines for it (in practice every command frame, since the
feedback lines take the room first).

    python tests/_can_sniffer.py PORT_BUS0 PORT_BUS1

Reads commands on stdin, one per line: ``mark NAME`` starts a window named NAME (frames
seen from now on are counted in it, and each feedback frame's rotor angle kept per bus and
ESC id), ``end`` ends it, ``report`` (or EOF) prints one JSON object and exits:
``{"ready": ...}`` first, when both buses are open; then, per window and in total:
decoded frames by message name and bus, frames that did not decode, and per window the
rotor angles seen (``"bus,esc_id" -> [counts...]``, at most ``MAX_ANGLES`` each) and the
last commanded set-points.
"""
import json
import os
import select
import sys

from firmware_py.boards import linux_python_can
from host_sdk import candb

MAX_ANGLES = 5000


def main(paths):
    os.nice(10)                      # a bystander: the firmware and the motors come first
    db = candb.load()
    by_id = {m.frame_id: m for m in db.messages}
    buses = [linux_python_can.open_can_bus("slcan", p, 1000000,
                                           {"sleep_after_open": 0, "listen_only": True})
             for p in paths]
    total = {"decoded": {}, "undecoded": 0, "frames": 0}
    windows = {}
    current = None
    print(json.dumps({"ready": paths}), flush=True)
    stdin = sys.stdin.fileno()
    line = b""
    try:
        while True:
            got = 0
            for b, bus in enumerate(buses):
                for _ in range(64):
                    msg = bus.recv(timeout=0)
                    if msg is None:
                        break
                    got += 1
                    total["frames"] += 1
                    m = by_id.get(msg.arbitration_id)
                    if m is None or msg.is_extended_id:
                        total["undecoded"] += 1
                        continue
                    values = m.decode(bytes(msg.data))
                    key = "%s@%d" % (m.name, b)
                    total["decoded"][key] = total["decoded"].get(key, 0) + 1
                    if current is None:
                        continue
                    w = windows[current]
                    w["decoded"][key] = w["decoded"].get(key, 0) + 1
                    if "rotor_angle" in values:
                        k = "%d,%d" % (b, msg.arbitration_id - 0x200)
                        seen = w["rotor_angle"].setdefault(k, [])
                        if len(seen) < MAX_ANGLES:
                            seen.append(int(values["rotor_angle"]))
                    else:
                        w["setpoints"]["%s@%d" % (m.name, b)] = {
                            s: float(v) for s, v in values.items()}
            ready = select.select([stdin], [], [], 0 if got else 0.0005)[0]
            if not ready:
                continue
            chunk = os.read(stdin, 4096)
            if not chunk:
                break
            line += chunk
            while b"\n" in line:
                cmd, line = line.split(b"\n", 1)
                words = cmd.decode().split()
                if not words:
                    continue
                if words[0] == "mark":
                    current = words[1]
                    windows[current] = {"decoded": {}, "rotor_angle": {}, "setpoints": {}}
                elif words[0] == "end":
                    current = None
                elif words[0] == "report":
                    raise StopIteration
    except StopIteration:
        pass
    finally:
        for bus in buses:
            bus.shutdown()
    print(json.dumps({"total": total, "windows": windows}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
