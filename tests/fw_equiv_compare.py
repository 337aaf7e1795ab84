"""Firmware equivalence harness: the same inputs through two firmware trees, every output compared.

    python tests/fw_equiv_compare.py --base /tmp/b_base [--seeds 12] [--ticks 3000]
                                     [--gym-steps 400] [--gym-seeds 2]

``--base`` is a checkout of the reference tree (``git worktree add /tmp/b_base HEAD`` before
changing the firmware). Two kinds of input:

- scripted scenarios (``tests/portable/_fw_equiv.py``): random feedback, IMU, refused
  sends, host frames (all three motion commands, many saturating; config changes, e-stop,
  faults, bad frames);
- Gym replays: ``Pupper-v0`` with uniform random JOINT_PD actions (legs saturating), run
  closed loop once with the base tree (its firmware and emulator), recording every input
  the firmware core saw (CAN frames per tick and bus, host bytes, IMU samples, send
  results, the stored config); the recording is then replayed open loop through each tree.
  Equal outputs tick by tick mean the closed loop would be equal too.

Each tree runs in its own subprocess (``sys.path`` = that tree first, then this tree's
``tests/portable`` for the scenario script) and writes its output stream: every CAN frame
sent, every host byte, and per tick the float64 bits of ``current_cmd``, ``tau``, the
per-leg scales, mode and status. The streams must be byte-identical; the first difference
is printed. The replay also reports the median ``Core.tick`` time of each tree.
"""
import argparse
import os
import pickle
import subprocess
import sys
import tempfile

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)


# ---- Gym recording (runs in a subprocess on the base tree) ------------------------------
def _record_gym(steps, seeds, out_path):
    import numpy as np

    import firmware_py.core as core_mod
    cores = []
    orig_init = core_mod.Core.__init__

    class RecBus:
        def __init__(self, bus, rec, b):
            self._bus = bus
            self._rec = rec
            self._b = b

        def recv(self):
            fr = self._bus.recv()
            if fr is not None:
                fr = (fr[0], bytes(fr[1]) if isinstance(fr[1], memoryview) else fr[1])
                self._rec["ticks"][-1][1 + self._b].append(fr)
            return fr

        def send(self, can_id, data):
            ok = self._bus.send(can_id, data)
            self._rec["ticks"][-1][5].append(ok)
            return ok

    class RecHost:
        def __init__(self, host, rec):
            self._host = host
            self._rec = rec

        def read(self):
            d = self._host.read()
            self._rec["ticks"][-1][3].append(None if d is None else bytes(d))
            return d

        def write(self, data):
            return self._host.write(data)

    class RecImu:
        def __init__(self, imu, rec):
            self._imu = imu
            self._rec = rec

        def read(self, out):
            ok = self._imu.read(out)
            self._rec["ticks"][-1][4].append((bool(ok), tuple(float(out[i]) for i in range(6))))
            return ok

    def init(self, buses, host, imu=None, store=None, board="unknown"):
        data = store.load() if store is not None else None
        rec = {"board": board, "store": None if data is None else bytes(data),
               "has_store": store is not None, "imu": imu is not None, "ticks": []}
        cores.append(rec)
        buses = [RecBus(b, rec, k) for k, b in enumerate(buses)]
        orig_init(self, buses, RecHost(host, rec), imu=None if imu is None else RecImu(imu, rec),
                  store=store, board=board)
        tick = self.tick

        def rec_tick(now_us):
            rec["ticks"].append((now_us, [], [], [], [], []))
            tick(now_us)
        self.tick = rec_tick

    core_mod.Core.__init__ = init
    from sim_hil.gym_env import PupperEnv
    for seed in range(seeds):
        env = PupperEnv()
        rng = np.random.default_rng(seed)
        env.reset(seed=seed)
        for _ in range(steps):
            obs, r, term, trunc, info = env.step(rng.uniform(-1.0, 1.0, 12).astype(np.float32))
            if term or trunc:
                env.reset(seed=int(rng.integers(0, 1 << 30)))
        env.close()
    with open(out_path, "wb") as f:
        pickle.dump(cores, f)
    print("recorded %d cores, %d ticks" % (len(cores), sum(len(c["ticks"]) for c in cores)))


# ---- replay and scenarios (run in a subprocess on each tree) ----------------------------
def _replay(rec_path, out_path, recv_into=False):
    import struct
    import time

    from firmware_py.core import Core
    from firmware_py.interfaces import MemoryStore
    with open(rec_path, "rb") as f:
        cores = pickle.load(f)
    out = open(out_path, "wb")
    sink = out.write
    times = []

    class Bus:
        def __init__(self, index):
            self.index = index
            self.rx = []
            self.k = 0
            self.ok = None

        def recv(self):
            k = self.k
            if k < len(self.rx):
                self.k = k + 1
                return self.rx[k]
            return None

        def send(self, can_id, data):
            sink(struct.pack("<BBH", 1, self.index, can_id) + bytes(data))
            return self.ok.pop(0) if self.ok else True

    class BusMany(Bus):
        def recv_into(self, frames, limit):
            k = self.k
            n = min(limit, len(self.rx) - k)
            for i in range(n):
                frames[i] = self.rx[k + i]
            self.k = k + n
            return n

    class Host:
        def __init__(self):
            self.reads = []

        def read(self):
            return self.reads.pop(0) if self.reads else None

        def write(self, data):
            sink(b"\x02" + bytes(data))

    class Imu:
        def __init__(self):
            self.samples = []

        def read(self, o):
            if not self.samples:
                return False
            ok, v = self.samples.pop(0)
            for i in range(6):
                o[i] = v[i]
            return ok

    perf = time.perf_counter_ns
    for rec in cores:
        buses = [BusMany(0), BusMany(1)] if recv_into else [Bus(0), Bus(1)]
        host = Host()
        imu = Imu() if rec["imu"] else None
        store = MemoryStore(rec["store"]) if rec["has_store"] else None
        core = Core(buses, host, imu=imu, store=store, board=rec["board"])
        for now_us, rx0, rx1, reads, imus, sends in rec["ticks"]:
            oks = list(sends)
            for b, rx in ((buses[0], rx0), (buses[1], rx1)):
                b.rx = rx
                b.k = 0
                b.ok = oks                  # shared: sends happen in bus order
            host.reads = list(reads)
            if imu is not None:
                imu.samples = list(imus)
            t0 = perf()
            core.tick(now_us)
            times.append(perf() - t0)
            sink(struct.pack("<BIHH", 3, core.tick_count, core.mode, core.status))
            sink(struct.pack("<12d", *core.current_cmd))
            sink(struct.pack("<12d", *core.tau))
            sink(struct.pack("<4d", *core._scale))
            sink(struct.pack("<BBB", 4, len(rx0) - buses[0].k, len(rx1) - buses[1].k))
        sink(struct.pack("<BI", 5, core.errors))
    out.close()
    times.sort()
    n = len(times)
    print("ticks %d  median %.2f us  p90 %.2f us  p99 %.2f us" % (
        n, times[n // 2] / 1000.0, times[(9 * n) // 10] / 1000.0, times[(99 * n) // 100] / 1000.0))


def _scenarios(seeds, ticks, out_path, recv_into=False):
    sys.path.insert(1, os.path.join(HERE, "portable"))
    import _fw_equiv
    with open(out_path, "wb") as f:
        for seed in range(seeds):
            _fw_equiv.run(seed, ticks, f.write, recv_into)


# ---- driver -------------------------------------------------------------------------------
def _sub(tree, *args):
    env = dict(os.environ)
    env["PYTHONPATH"] = tree
    p = subprocess.run([sys.executable, os.path.abspath(__file__), "--tree", tree] + list(args),
                       cwd=tree, env=env, capture_output=True, text=True)
    if p.returncode != 0:
        raise SystemExit("%s %s failed:\n%s" % (tree, args, p.stderr[-3000:]))
    return p.stdout.strip()


def _compare(what, a_path, b_path):
    with open(a_path, "rb") as f:
        a = f.read()
    with open(b_path, "rb") as f:
        b = f.read()
    if a == b:
        print("%-28s identical (%d bytes)" % (what, len(a)))
        return True
    k = 0
    while k < min(len(a), len(b)) and a[k] == b[k]:
        k += 1
    print("%-28s DIFFERENT: first difference at byte %d of %d / %d" % (what, k, len(a), len(b)))
    print("  base: %r" % (a[max(0, k - 40):k + 80],))
    print("  new:  %r" % (b[max(0, k - 40):k + 80],))
    return False


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--base", help="reference tree (a worktree of the commit before the change)")
    ap.add_argument("--new", default=ROOT, help="tree under test (default: this one)")
    ap.add_argument("--seeds", type=int, default=12)
    ap.add_argument("--ticks", type=int, default=3000)
    ap.add_argument("--gym-steps", type=int, default=400)
    ap.add_argument("--gym-seeds", type=int, default=2)
    ap.add_argument("--recording", help="reuse (or write) this Gym recording")
    ap.add_argument("--recv-many", action="store_true",
                    help="the new tree's buses offer the batch read recv_into(frames, limit)")
    ap.add_argument("--tree", help=argparse.SUPPRESS)
    ap.add_argument("--do", help=argparse.SUPPRESS)
    ap.add_argument("--args", nargs="*", default=[], help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.do:                           # inside a subprocess on one tree
        sys.path.insert(0, a.tree)
        if a.do == "record":
            _record_gym(int(a.args[0]), int(a.args[1]), a.args[2])
        elif a.do == "replay":
            print(_replay_wrapper(a.args[0], a.args[1], a.args[2:] == ["many"]))
        elif a.do == "scenarios":
            _scenarios(int(a.args[0]), int(a.args[1]), a.args[2], a.args[3:] == ["many"])
        return 0
    if not a.base:
        ap.error("--base is required")
    base = os.path.abspath(a.base)
    new = os.path.abspath(a.new)
    tmp = tempfile.mkdtemp(prefix="fw_equiv_")
    ok = True
    if a.seeds > 0:
        pa = os.path.join(tmp, "scen_base.bin")
        pb = os.path.join(tmp, "scen_new.bin")
        _sub(base, "--do", "scenarios", "--args", str(a.seeds), str(a.ticks), pa)
        _sub(new, "--do", "scenarios", "--args", str(a.seeds), str(a.ticks), pb,
             *(["many"] if a.recv_into else []))
        ok &= _compare("scenarios %dx%d ticks" % (a.seeds, a.ticks), pa, pb)
    if a.gym_steps > 0:
        rec = a.recording or os.path.join(tmp, "gym.pkl")
        if not os.path.exists(rec):
            print(_sub(base, "--do", "record", "--args", str(a.gym_steps), str(a.gym_seeds), rec))
        pa = os.path.join(tmp, "gym_base.bin")
        pb = os.path.join(tmp, "gym_new.bin")
        print("  base replay: " + _sub(base, "--do", "replay", "--args", rec, pa))
        print("  new replay:  " + _sub(new, "--do", "replay", "--args", rec, pb,
                                       *(["many"] if a.recv_into else [])))
        ok &= _compare("gym replay", pa, pb)
    print("EQUIVALENT" if ok else "NOT EQUIVALENT")
    return 0 if ok else 1


def _replay_wrapper(rec, out, recv_into=False):
    import io
    import contextlib
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        _replay(rec, out, recv_into)
    return buf.getvalue().strip()


if __name__ == "__main__":
    sys.exit(main())
