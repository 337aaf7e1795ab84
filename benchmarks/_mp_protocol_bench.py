"""Portable protocol codec benchmark (MicroPython and CPython); prints one JSON line.

    micropython [-X heapsize=256K] benchmarks/_mp_protocol_bench.py REPO_ROOT [N] [REPEATS]

Times ``protocol.wire.encode`` and ``Decoder.feed`` (one whole frame per call) of a full
TELEMETRY and a JOINT_PD_COMMAND: REPEATS batches of N calls each, microseconds per call
per batch (time.ticks_us under MicroPython, perf_counter_ns under CPython). The collector
runs as it would in the firmware (each batch starts after gc.collect()), so its cost is
included in the per-call means. ``benchmarks/protocol.py`` runs this under ``micropython``
and also imports ``sample_fields`` from it, so both sides time the same values.
"""
import gc
import sys
import time

try:
    _ticks = time.ticks_us
    _diff = time.ticks_diff
    _MP = True
except AttributeError:
    _MP = False


def _now_ns():
    if _MP:
        return _ticks() * 1000
    return time.perf_counter_ns()


def _elapsed_ns(a, b):
    if _MP:
        return _diff(b // 1000, a // 1000) * 1000
    return b - a


def sample_fields(name):
    """Realistic, non-trivial values (no zeros the codec could shortcut)."""
    if name == "TELEMETRY":
        q = [0.1 * i - 0.55 for i in range(12)]
        return {
            "tick": 123456, "timestamp_us": 123456789, "mode": 3, "status": 0x0001,
            "last_cmd_seq": 4321, "q": q, "dq": [0.5 - 0.07 * i for i in range(12)],
            "current": [1.25 * ((i % 3) - 1) + 0.01 * i for i in range(12)],
            "tau": [0.3 * ((i % 4) - 1.5) for i in range(12)],
            "quat": [0.9998, 0.01, -0.015, 0.002], "gyro": [0.01, -0.02, 0.005],
            "accel": [0.12, -0.05, 9.79], "rx_frames": 98765, "rx_crc_errors": 2,
            "rx_malformed": 1, "rx_oversize": 0, "rx_unknown": 0, "rx_rejected": 3,
            "rx_seq_gaps": 4, "tick_us_max": 612, "turn_ambiguous": 0,
            "can_fb_received": [120000, 119990], "can_fb_missing": [0, 10]}
    if name == "JOINT_PD_COMMAND":
        return {"q_ref": [0.05 * i - 0.3 for i in range(12)],
                "dq_ref": [0.01 * i for i in range(12)], "kp": [6.0 + 0.1 * i for i in range(12)],
                "kd": [0.2 + 0.01 * i for i in range(12)],
                "tau_ff": [0.02 * i - 0.1 for i in range(12)]}
    raise ValueError(name)


MESSAGES = ("TELEMETRY", "JOINT_PD_COMMAND")


def batches(fn, n, repeats):
    """Microseconds per call of each of ``repeats`` batches of ``n`` calls."""
    out = []
    for _ in range(repeats):
        gc.collect()
        t0 = _now_ns()
        for _ in range(n):
            fn()
        t1 = _now_ns()
        out.append(_elapsed_ns(t0, t1) / 1000.0 / n)
    return out


def run(n, repeats):
    from protocol import wire

    results = {}
    for name in MESSAGES:
        fields = sample_fields(name)
        frame = wire.encode(name, 1234, **fields)
        dec = wire.Decoder()
        out = dec.feed(frame)
        assert len(out) == 1 and out[0].name == name
        results[name] = {
            "frame_bytes": len(frame),
            "encode_us": batches(lambda: wire.encode(name, 1234, **fields), n, repeats),
            "decode_us": batches(lambda: dec.feed(frame), n, repeats),
        }
        assert dec.stats["frames"] == 1 + n * repeats and dec.dropped() == 0
    return results


def main(argv):
    root = argv[1] if len(argv) > 1 else "."
    n = int(argv[2]) if len(argv) > 2 else 2000
    repeats = int(argv[3]) if len(argv) > 3 else 7
    if root not in sys.path:
        sys.path.insert(0, root)
    import json
    info = {"implementation": sys.implementation.name, "n": n, "repeats": repeats}
    if _MP:
        info["version"] = ".".join(str(x) for x in sys.implementation.version[:3])
        try:
            info["heap_bytes"] = gc.mem_free() + gc.mem_alloc()
        except AttributeError:
            pass
    info["results"] = run(n, repeats)
    print(json.dumps(info))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
