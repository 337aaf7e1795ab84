"""``pupper bench perf``: the performance suite, one results table.

Runs the project's benchmarks one after the other, each as a subprocess
(``python -m benchmarks.X --json FILE``, so one benchmark's imports and threads cannot
disturb the next), and measures the SDK over a pty itself:

- protocol codec (``benchmarks.protocol``): construct and portable, CPython and MicroPython;
- firmware tick (``benchmarks.firmware``): CPython and MicroPython, median, p99, heap/tick;
- emulator real-time factor (``benchmarks.sim``): lockstep over python-can virtual buses,
  direct in-process CAN, and the MicroPython firmware subprocess;
- trot planner step (``benchmarks.planner``) and the Gymnasium env (``benchmarks.gym``);
- SDK over the pty (here): an emulator in a separate process (``pupper sim serve``, real
  time, TELEMETRY every 1 ms tick) and the client in this one: telemetry frames received
  per second (and per firmware tick run), and end-to-end command latency: a JOINT_PD
  command is sent, and the time until a TELEMETRY frame's ``last_cmd_seq`` echoes it is
  taken (the frame's receive time), median and p99.

A missing or failing benchmark is reported (its error in the JSON, "n/a" in the table) and
the rest still run. The table is markdown, headed by the machine (CPU model, cores,
Python and MicroPython versions). These are noisy VMs: compare numbers from one run.
"""
import json
import os
import select
import shutil
import statistics
import subprocess
import sys
import tempfile
import time

from host_sdk.paper_benchmarks.common import machine_info as _common_machine_info
from host_sdk.errors import PupperError

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# name -> (arguments of a full run, arguments of a --quick run, timeout s)
BENCHMARKS = {
    "protocol": ([], ["--quick", "--repeats", "3", "--mp-heap", "2M"], 600),
    "firmware": ([], ["--ticks", "500", "--repeats", "1"], 900),
    "sim": ([], ["--seconds", "1", "--rt-seconds", "1", "--repeats", "1"], 900),
    "planner": ([], ["--steps", "2000"], 600),
    "gym": ([], ["--steps", "100", "--repeats", "1"], 600),
}


class PerfError(PupperError):
    """The performance suite could not run (bad argument, emulator did not start)."""


# ---- machine -------------------------------------------------------------------------------

def _micropython_version():
    exe = shutil.which("micropython")
    if exe is None:
        return None
    try:
        p = subprocess.run([exe, "-c", "import sys; print(sys.version)"],
                           capture_output=True, text=True, timeout=20)
    except (OSError, subprocess.SubprocessError):
        return None
    out = p.stdout.strip()
    try:
        p2 = subprocess.run([exe, "-c", "import sys; print('%d.%d.%d' % "
                             "sys.implementation.version[:3])"],
                            capture_output=True, text=True, timeout=20)
        if p2.stdout.strip():
            out = "%s (%s)" % (p2.stdout.strip(), out)
    except (OSError, subprocess.SubprocessError):
        pass
    return out or None


def machine_info():
    """CPU model (/proc/cpuinfo), cores, Python, MicroPython, platform, load average."""
    info = _common_machine_info(micropython=_micropython_version())
    try:
        info["load_average"] = [round(x, 2) for x in os.getloadavg()]
    except OSError:
        pass
    return info


# ---- running the benchmarks -----------------------------------------------------------------

def run_benchmark(name, quick=False, timeout_s=None):
    """Run ``python -m benchmarks.<name> --json FILE`` (quick or full arguments); returns
    {"ok", "seconds", "result" (the JSON) or "error", "command"}."""
    if name not in BENCHMARKS:
        raise PerfError("unknown benchmark %r (known: %s)" % (name, ", ".join(BENCHMARKS)))
    full, fast, default_timeout = BENCHMARKS[name]
    if not os.path.exists(os.path.join(ROOT, "benchmarks", name + ".py")):
        return {"ok": False, "error": "benchmarks/%s.py is not in this tree" % name}
    fd, path = tempfile.mkstemp(prefix="perf_%s_" % name, suffix=".json")
    os.close(fd)
    cmd = [sys.executable, "-m", "benchmarks." + name, "--json", path] + (fast if quick else full)
    env = dict(os.environ)
    env["PYTHONPATH"] = ROOT + os.pathsep + env.get("PYTHONPATH", "")
    t0 = time.perf_counter()
    try:
        p = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, env=env,
                           timeout=timeout_s or default_timeout)
        took = time.perf_counter() - t0
        out = {"command": " ".join(["python", "-m", "benchmarks." + name] +
                                   (fast if quick else full)), "seconds": took}
        if p.returncode != 0:
            out.update(ok=False, error="exit %d: %s" % (p.returncode,
                                                       (p.stderr or p.stdout)[-1500:]))
            return out
        try:
            with open(path) as f:
                out.update(ok=True, result=json.load(f))
        except (OSError, ValueError) as e:
            out.update(ok=False, error="no JSON written (%s); output: %s"
                       % (e, p.stdout[-800:]))
        return out
    except subprocess.TimeoutExpired:
        return {"ok": False, "error": "timed out after %.0f s" % (timeout_s or default_timeout)}
    finally:
        try:
            os.unlink(path)
        except OSError:
            pass


# ---- SDK over the pty -------------------------------------------------------------------------

def _percentile(values, p):
    if not values:
        return None
    s = sorted(values)
    k = min(len(s) - 1, max(0, int(round(p / 100.0 * (len(s) - 1)))))
    return s[k]


def match_echoes(sent, seen, max_wait_s=0.5):
    """Latencies (s) of commands ``sent`` [(t_send, seq)] against TELEMETRY frames ``seen``
    [(rx_time, last_cmd_seq)] in arrival order: the first frame received after the send
    whose last_cmd_seq is at or past seq (16-bit wrap). Returns (latencies, unmatched)."""
    lat = []
    lost = 0
    j = 0
    n = len(seen)
    for t_send, seq in sent:
        while j < n and seen[j][0] < t_send:
            j += 1
        k = j
        while k < n and ((seen[k][1] - seq) & 0xFFFF) >= 0x8000:
            k += 1
        if k < n and seen[k][0] - t_send <= max_wait_s:
            lat.append(seen[k][0] - t_send)
        else:
            lost += 1
    return lat, lost


class _EmulatorProcess:
    """``pupper sim serve`` in a subprocess; ``path`` is its pty."""

    def __init__(self, firmware="cpython", start_timeout_s=30.0):
        cmd = [sys.executable, "-m", "host_sdk.cli", "sim", "serve", "--initial", "standing",
               "--firmware", firmware]
        env = dict(os.environ)
        env["PYTHONPATH"] = ROOT + os.pathsep + env.get("PYTHONPATH", "")
        self.proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE,
                                     stderr=subprocess.PIPE, text=True, env=env)
        self.stderr = ""
        end = time.monotonic() + start_timeout_s
        line = ""
        while time.monotonic() < end:
            r, _, _ = select.select([self.proc.stdout], [], [], 0.2)
            if r:
                line = self.proc.stdout.readline()
                break
            if self.proc.poll() is not None:
                break
        if not line.startswith("serial: "):
            self.close()
            raise PerfError("pupper sim serve did not print its pty (got %r; stderr: %s)"
                            % (line, self.stderr[-500:]))
        self.path = line.split(":", 1)[1].strip()

    def close(self):
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        try:
            self.stderr = self.proc.stderr.read() or ""
        except (OSError, ValueError):
            pass
        for f in (self.proc.stdout, self.proc.stderr):
            try:
                f.close()
            except (OSError, ValueError):
                pass


def measure_sdk(telemetry_s=3.0, latency_samples=200, command_period_s=0.01,
                firmware="cpython"):
    """Telemetry throughput and command latency of the SDK client over a pty to an
    emulator process. Returns {"telemetry": {...}, "latency": {...}, "emulator": {...}}."""
    from host_sdk.client import Pupper
    from host_sdk.commands import JointPDCommand

    if telemetry_s <= 0 or latency_samples < 1 or command_period_s <= 0:
        raise PerfError("measure_sdk: telemetry_s and command_period_s must be > 0 and "
                        "latency_samples >= 1 (got %r, %r, %r)"
                        % (telemetry_s, latency_samples, command_period_s))
    emu = _EmulatorProcess(firmware=firmware)
    try:
        with Pupper.connect(emu.path, timeout=5.0, handle_signals=False) as robot:
            # Throughput: every TELEMETRY frame for telemetry_s seconds.
            frames = []

            def count(frame):
                frames.append((frame.rx_time, frame.tick, frame.dropped))
            robot.telemetry(timeout=5.0)
            stop = robot.on_telemetry(count)
            time.sleep(telemetry_s)
            stop()
            if len(frames) < 2:
                raise PerfError("SDK received %d TELEMETRY frames in %.1f s"
                                % (len(frames), telemetry_s))
            span_s = frames[-1][0] - frames[0][0]
            ticks = frames[-1][1] - frames[0][1]
            received = len(frames) - 1
            dropped = sum(f[2] for f in frames[1:])
            telemetry = {"seconds": span_s, "frames": received,
                         "frames_per_s": received / span_s if span_s > 0 else None,
                         "firmware_ticks": ticks,
                         "firmware_ticks_per_s": ticks / span_s if span_s > 0 else None,
                         "frames_per_firmware_tick": received / ticks if ticks else None,
                         "dropped_by_seq": dropped}
            # Latency: a JOINT_PD hold, one command per period; the echo in last_cmd_seq.
            robot.arm()
            q = robot.telemetry().q
            cmd = JointPDCommand(q_ref=q, kp=6.0, kd=0.3)
            # Every frame's (receive time, last_cmd_seq) is kept and matched afterwards:
            # a command's latency is the receive time of the first frame echoing its seq.
            seen = []
            stop = robot.on_telemetry(lambda f: seen.append((f.rx_time, f.last_cmd_seq)))
            sent = []
            next_t = time.monotonic()
            try:
                for _ in range(latency_samples):
                    t_send = time.monotonic()
                    sent.append((t_send, robot.send(cmd)))
                    next_t += command_period_s
                    pause = next_t - time.monotonic()
                    if pause > 0:
                        time.sleep(pause)
                    else:
                        next_t = time.monotonic()
                time.sleep(0.1)
            finally:
                stop()
            lat, lost = match_echoes(sent, seen)
            robot.disarm()
        latency = {"samples": len(lat), "no_echo": lost,
                   "median_ms": 1e3 * statistics.median(lat) if lat else None,
                   "p99_ms": 1e3 * _percentile(lat, 99) if lat else None,
                   "min_ms": 1e3 * min(lat) if lat else None,
                   "max_ms": 1e3 * max(lat) if lat else None,
                   "command_period_s": command_period_s}
    finally:
        emu.close()
    return {"telemetry": telemetry, "latency": latency,
            "emulator": {"firmware": firmware, "serve_report": emu.stderr.strip()[-400:]}}


# ---- the table ---------------------------------------------------------------------------------

def _get(d, *path):
    for k in path:
        if isinstance(d, dict):
            d = d.get(k)
        elif isinstance(d, list) and isinstance(k, int) and -len(d) <= k < len(d):
            d = d[k]
        else:
            return None
    return d


def _num(x):
    return x if isinstance(x, (int, float)) and not isinstance(x, bool) else None


def _median_of(x):
    """A benchmark's number: either a plain number or a {"median": ...} summary."""
    if isinstance(x, dict):
        for k in ("median", "median_us"):
            if _num(x.get(k)) is not None:
                return x[k]
        return None
    return _num(x)


def _mp_by_heap(protocol, heap):
    for r in protocol.get("micropython") or []:
        if isinstance(r, dict) and r.get("heap") == heap and "error" not in r:
            return r
    for r in protocol.get("micropython") or []:
        if isinstance(r, dict) and "error" not in r:
            return r
    return None


def _firmware_rows(fw):
    """Rows from benchmarks.firmware's JSON: every result that has a median tick time.
    Looks for dicts carrying ``median_us`` (and p99_us, heap_bytes_per_tick) anywhere,
    labelled by their path, so it follows that benchmark's layout."""
    rows = []

    def walk(node, path):
        if isinstance(node, dict):
            if _num(node.get("median_us")) is not None and (
                    "p99_us" in node or "heap_bytes_per_tick" in node):
                impl = node.get("implementation") or ""
                label = " / ".join(str(p) for p in path if p not in ("results",))
                if impl and impl.lower() not in label.lower():
                    label = ("%s %s" % (impl, label)).strip()
                if node.get("heapsize"):
                    label += " (heap %s)" % node["heapsize"]
                heap = node.get("heap_bytes_per_tick")
                rows.append(("firmware", "tick %s" % (label or "core.tick"),
                             node.get("median_us"), node.get("p99_us"), "us",
                             "heap %.0f B/tick" % heap if _num(heap) is not None else ""))
                return
            for k, v in node.items():
                if k in ("machine", "targets", "checks"):
                    continue
                walk(v, path + [k])
        elif isinstance(node, list):
            for i, v in enumerate(node):
                walk(v, path + [i])
    walk(fw, [])
    return rows


def _failed_row(section, b, name):
    return (section, "benchmarks.%s" % name, None, None, "",
            ("failed: " + str(_get(b, name, "error") or "no result"))[:160].replace("|", "/")
            .replace("\n", " "))


def table_rows(report):
    """(section, metric, median, p99, unit, note) rows for the table; a benchmark that was
    not run has no rows, one that failed a single row with its error."""
    rows = []
    b = report.get("benchmarks", {})
    rows.extend(_protocol_rows(b))
    rows.extend(_other_rows(report, b))
    return rows


def _protocol_rows(b):
    rows = []
    if "protocol" not in b:
        return rows
    if not _get(b, "protocol", "ok"):
        return [_failed_row("protocol", b, "protocol")]
    proto = _get(b, "protocol", "result") or {}
    cp = proto.get("cpython") or {}
    for msg in ("TELEMETRY", "JOINT_PD_COMMAND"):
        r = cp.get(msg)
        if not r:
            continue
        nbytes = r.get("frame_bytes")
        for codec in ("construct", "portable"):
            c = r.get(codec) or {}
            rows.append(("protocol", "%s %s encode (CPython)" % (msg, codec),
                         _median_of(c.get("encode_us")), None, "us", "%s B frame" % nbytes))
            rows.append(("protocol", "%s %s decode (CPython)" % (msg, codec),
                         _median_of(c.get("decode_us")),
                         c.get("decode_p99_us") if codec == "portable" else None, "us", ""))
        mp = _mp_by_heap(proto, "2M")
        if mp and mp.get(msg):
            rows.append(("protocol", "%s portable encode (MicroPython, heap %s)"
                         % (msg, mp.get("heap")), _median_of(mp[msg].get("encode_us")), None,
                         "us", ""))
            rows.append(("protocol", "%s portable decode (MicroPython, heap %s)"
                         % (msg, mp.get("heap")), _median_of(mp[msg].get("decode_us")), None,
                         "us", ""))
    return rows


def _other_rows(report, b):
    rows = []
    if "firmware" in b:
        fw = _get(b, "firmware", "result")
        frows = _firmware_rows(fw) if fw else []
        rows.extend(frows or [_failed_row("firmware", b, "firmware")])
    sim = _get(b, "sim", "result") or {}
    if "sim" in b and not sim:
        rows.append(_failed_row("emulator", b, "sim"))
    for key, label in (("lockstep_virtual", "lockstep RTF, python-can virtual CAN"),
                       ("lockstep_direct", "lockstep RTF, direct CAN"),
                       ("lockstep_direct_trot", "lockstep RTF, direct CAN, trotting"),
                       ("lockstep_micropython", "lockstep RTF, MicroPython firmware")):
        r = sim.get(key)
        if not r:
            continue
        m = r.get("median_run") or {}
        parts = []
        if _num(r.get("rtf_sync_median")) is not None:
            parts.append("synchronous step %.1fx" % r["rtf_sync_median"])
        if _num(m.get("firmware_median_us")) is not None:
            parts.append("per tick (synchronous): firmware %.0f us, plant %.0f us" % (
                m["firmware_median_us"], m.get("plant_median_us") or float("nan")))
        rows.append(("emulator", label, _num(r.get("rtf_median")), None, "x real time",
                     "; ".join(parts)))
    rt = sim.get("realtime_client") or {}
    if _num(rt.get("median_us")) is not None:
        rows.append(("emulator", "real-time tick lateness, SDK client attached",
                     rt.get("median_us"), rt.get("p99_us"), "us",
                     "missed %s of %s ticks" % (rt.get("missed_ticks"), rt.get("ticks"))))
    pl = _get(b, "planner", "result") or {}
    if "planner" in b and not pl:
        rows.append(_failed_row("planner", b, "planner"))
    for dt, label in (("0.01", "trot planner step (100 Hz)"),
                      ("0.001", "trot planner step (1 kHz)")):
        s = _get(pl, "periods", dt, "step")
        if s:
            rows.append(("planner", label, _num(s.get("median_us")), _num(s.get("p99_us")),
                         "us", ""))
    gy = _get(b, "gym", "result") or {}
    if "gym" in b and not gy:
        rows.append(_failed_row("gym", b, "gym"))
    for key, label in (("cpython_zero", "Pupper-v0 env step, standing (20 ticks)"),
                       ("cpython_random", "Pupper-v0 env step, random actions"),
                       ("micropython_zero", "Pupper-v0 env step, MicroPython firmware")):
        r = gy.get(key)
        if r:
            rows.append(("gym", label, _num(r.get("rtf_median")), None, "x real time",
                         "%.0f steps/s" % r["steps_per_s_median"]
                         if _num(r.get("steps_per_s_median")) is not None else ""))
    v = gy.get("vector") or {}
    if _num(v.get("aggregate_rtf")) is not None:
        rows.append(("gym", "Pupper-v0 x%d envs in subprocesses (aggregate)" % v["n_envs"],
                     v["aggregate_rtf"], None, "x real time",
                     "%.0f steps/s" % v["aggregate_steps_per_s"]))
    if "sdk" not in report:
        return rows
    sdk = report.get("sdk") or {}
    if "error" in sdk:
        return rows + [("sdk", "SDK over the pty", None, None, "",
                        ("failed: " + sdk["error"])[:160].replace("|", "/"))]
    tel = sdk.get("telemetry") or {}
    rows.append(("sdk", "telemetry received over the pty (1 kHz)",
                 _num(tel.get("frames_per_s")), None, "frames/s",
                 "%.3f per firmware tick, %s dropped" % (tel["frames_per_firmware_tick"],
                                                         tel.get("dropped_by_seq"))
                 if _num(tel.get("frames_per_firmware_tick")) is not None
                 else sdk.get("error", "")))
    lat = sdk.get("latency") or {}
    rows.append(("sdk", "command -> TELEMETRY.last_cmd_seq echo", _num(lat.get("median_ms")),
                 _num(lat.get("p99_ms")), "ms",
                 "%s samples, %s without echo" % (lat.get("samples"), lat.get("no_echo"))
                 if lat else sdk.get("error", "")))
    return rows


def _fmt(v):
    if v is None:
        return "n/a"
    if abs(v) >= 100:
        return "%.0f" % v
    if abs(v) >= 10:
        return "%.1f" % v
    return "%.2f" % v


def markdown(report):
    """The results table (markdown), headed by the machine."""
    m = report.get("machine", {})
    lines = ["Machine: %s, %s cores; Python %s; MicroPython %s; %s" % (
        m.get("cpu"), m.get("cores"), m.get("python"), m.get("micropython") or "n/a",
        m.get("platform")), ""]
    if m.get("load_average"):
        lines[0] += "; load average at start %s" % " ".join(str(x) for x in m["load_average"])
    lines.append("| area | measurement | median | p99 | unit | note |")
    lines.append("| --- | --- | ---: | ---: | --- | --- |")
    for sec, what, med, p99, unit, note in table_rows(report):
        lines.append("| %s | %s | %s | %s | %s | %s |" % (sec, what, _fmt(med),
                                                          "" if p99 is None else _fmt(p99),
                                                          unit, note or ""))
    return "\n".join(lines)


# ---- entry points ------------------------------------------------------------------------------

def add_perf_arguments(parser):
    """Arguments of ``pupper bench perf`` / ``python -m benchmarks.perf``."""
    parser.add_argument("--json", metavar="FILE", help="write every result as JSON")
    parser.add_argument("--quick", action="store_true",
                        help="short runs of every benchmark (a smoke test, not numbers to "
                             "quote)")
    parser.add_argument("--only", metavar="NAME,...",
                        help="run only these benchmarks (of %s; 'sdk' for the pty "
                             "measurement)" % ", ".join(list(BENCHMARKS) + ["sdk"]))
    parser.add_argument("--markdown", metavar="FILE", help="also write the table to FILE")


def run_perf(args):
    """Run the suite per ``args`` (see ``add_perf_arguments``); prints the table."""
    names = list(BENCHMARKS) + ["sdk"]
    only = names
    if getattr(args, "only", None):
        only = [x.strip() for x in args.only.split(",") if x.strip()]
        bad = [x for x in only if x not in names]
        if bad:
            sys.stderr.write("pupper bench perf: error: --only: unknown %s (known: %s)\n"
                             % (", ".join(bad), ", ".join(names)))
            return 2
    quick = bool(getattr(args, "quick", False))
    report = {"machine": machine_info(), "quick": quick, "benchmarks": {}}
    t0 = time.perf_counter()
    for name in BENCHMARKS:
        if name not in only:
            continue
        sys.stderr.write("perf: benchmarks.%s ...\n" % name)
        r = run_benchmark(name, quick=quick)
        report["benchmarks"][name] = r
        if not r.get("ok"):
            sys.stderr.write("perf: benchmarks.%s failed: %s\n"
                             % (name, str(r.get("error"))[:300]))
    if "sdk" in only:
        sys.stderr.write("perf: SDK over the pty ...\n")
        try:
            if quick:
                report["sdk"] = measure_sdk(telemetry_s=1.0, latency_samples=40)
            else:
                report["sdk"] = measure_sdk()
        except Exception as e:  # report it; the table still prints
            report["sdk"] = {"error": "%s: %s" % (type(e).__name__, e)}
            sys.stderr.write("perf: SDK measurement failed: %s\n" % e)
    report["seconds"] = time.perf_counter() - t0
    text = markdown(report)
    report["table_markdown"] = text
    print(text)
    if getattr(args, "markdown", None):
        with open(args.markdown, "w") as f:
            f.write(text + "\n")
    if getattr(args, "json", None):
        with open(args.json, "w") as f:
            json.dump(report, f, indent=1, default=repr)
            f.write("\n")
    return 0
