"""Shared parts of the benchmarks: the error root, the machine description, JSON output."""
import json
import math
import os
import platform

from host_sdk.errors import PupperError


class BenchmarkError(PupperError):
    """A benchmark could not run (bad argument, unreadable gait file, no robot)."""


def cpu_model():
    """The CPU model name from /proc/cpuinfo ("model name"), or None where there is none."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return None


def machine_info(**extra):
    """What the numbers were measured on (CPU model, cores, Python, platform), plus the
    ``extra`` keys a benchmark adds (versions of what it measures)."""
    cpu = cpu_model()
    if cpu is None:
        cpu = platform.processor()
    info = {"cpu": cpu or "unknown", "cores": os.cpu_count(),
            "python": platform.python_version(), "platform": platform.platform()}
    info.update(extra)
    return info


def jsonable(x):
    """``x`` with numpy values and non-finite floats made JSON-safe (NaN/inf -> None)."""
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, bool) or x is None or isinstance(x, str):
        return x
    if isinstance(x, int):
        return x
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    try:
        import numpy as np
        if isinstance(x, np.generic):
            return jsonable(x.item())
        if isinstance(x, np.ndarray):
            return jsonable(x.tolist())
    except ImportError:
        pass
    return repr(x)


def write_json(path, obj):
    with open(path, "w") as f:
        json.dump(jsonable(obj), f, indent=2)
        f.write("\n")
