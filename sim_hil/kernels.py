"""The emulator's per-millisecond kernels: a small optional C extension (``sim_hil._kernels``,
built by setup.py) and, here, the Python reference of each.

The C kernels exist for one user need: lockstep trials per hour (gait searches, the gym
environment, the test suite's emulator runs); ``python -m benchmarks.sim`` measures them
against MuJoCo stepped alone. Their interface is plain data: numbers, ``(can_id, data)``
frames and flat float64 / int64 buffers (``array.array`` or numpy), never a Python
object's attributes. Each kernel equals its reference bit for bit (the same floating-point
operations in the same order; ``tests/test_sim_kernels.py`` pins them).

    from sim_hil import kernels
    kernels.BACKEND            # "c" or "python": what new plants and banks use
    kernels.NATIVE_ERROR       # why the C kernels are not available (None if they are)
    kernels.active()           # the namespace in use: frame_bits, bank_advance,
                               # bus_millisecond
    kernels.set_backend("python" | "c")   # for tests and benchmarks; returns the previous

``PUPPER_SIM_KERNELS=0`` in the environment selects the references at import.

- ``frame_bits(can_id, data)``: bits on the wire of a standard CAN data frame (CRC-15 and
  bit stuffing from the actual bits).
- ``bank_advance(params, state, outputs, enabled, signs, speeds)``: one step of the M2006
  current loops (layout: ``sim_hil.m2006.M2006Bank``).
- ``bus_millisecond(t0_us, t1_us, sent, clock, layout, motors, q, dq, registers, bank)``:
  one bus's millisecond when it is idle at ``t0_us`` and everything fits in it (layout:
  ``sim_hil.plant``). Its reference declines (returns None) always: the plant's general
  path (``CanBusTiming.run_until``, ``VirtualC610.feedback``) is what it must equal.
"""
import array
import math
import os
import types


from .errors import SimError

CRC15_POLY = 0x4599
FIXED_TAIL_BITS = 1 + 1 + 1 + 7 + 3     # CRC delimiter, ACK slot, ACK delimiter, EOF, IFS


# ---- frame_bits: table-driven CRC-15 and stuffing, a byte at a time ----------------------
# Stuffing state after some bits: (last bit, run length 1..4) -> s = 4 * bit + run - 1.

def _stuff_step(state, value, nbits):
    """Feed ``nbits`` bits of ``value`` (MSB first) from ``state``: (stuff count, state)."""
    last, run = (state >> 2) & 1, (state & 3) + 1
    count = 0
    for k in range(nbits - 1, -1, -1):
        b = (value >> k) & 1
        if b == last:
            run += 1
        else:
            last, run = b, 1
        if run == 5:
            count += 1
            last, run = 1 - b, 1
    return count, 4 * last + run - 1


def _crc15_step(crc, value, nbits):
    """The CRC-15 register after ``nbits`` more bits of ``value`` (MSB first)."""
    for k in range(nbits - 1, -1, -1):
        nxt = ((value >> k) & 1) ^ ((crc >> 14) & 1)
        crc = (crc << 1) & 0x7FFF
        if nxt:
            crc ^= CRC15_POLY
    return crc


def _build_tables():
    stuff8 = [0] * (8 * 256)
    stuff7 = [0] * (8 * 128)
    for s in range(8):
        for v in range(256):
            c, ns = _stuff_step(s, v, 8)
            stuff8[(s << 8) | v] = (c << 3) | ns
        for v in range(128):
            c, ns = _stuff_step(s, v, 7)
            stuff7[(s << 7) | v] = (c << 3) | ns
    crc8 = [_crc15_step(t << 7, 0, 8) for t in range(256)]
    return stuff8, stuff7, crc8


_STUFF8, _STUFF7, _CRC8 = _build_tables()
_HEADERS = {}


def _header(can_id, dlc):
    """(CRC register, stuff count, stuffing state) after the 19 header bits (SOF, ID, RTR,
    IDE, r0, DLC); cached per (ID, DLC)."""
    key = (can_id << 4) | dlc
    h = _HEADERS.get(key)
    if h is None:
        bits = (can_id << 7) | dlc          # SOF 0 first, then ID, three 0 bits, DLC
        count, state = _stuff_step(4, bits, 19)     # "after a 1": the SOF 0 starts a run
        h = _HEADERS[key] = (_crc15_step(0, bits, 19), count, state)
    return h


def frame_bits(can_id, data):
    """Total bits on the wire of a standard data frame with ``data`` (0..8 bytes): SOF..CRC
    bit-stuffed, then the 13 fixed bits."""
    if type(can_id) is not int or not 0 <= can_id <= 0x7FF:
        raise ValueError("frame_bits: can_id must be 0..0x7FF, got %r" % (can_id,))
    if len(data) > 8:
        raise ValueError("frame_bits: data must be at most 8 bytes, got %d" % len(data))
    crc, count, s = _header(can_id, len(data))
    for b in data:
        crc = ((crc << 8) & 0x7FFF) ^ _CRC8[((crc >> 7) ^ b) & 0xFF]
        v = _STUFF8[(s << 8) | b]
        count += v >> 3
        s = v & 7
    v = _STUFF7[(s << 7) | (crc >> 8)]
    count += v >> 3
    v = _STUFF8[((v & 7) << 8) | (crc & 0xFF)]
    count += v >> 3
    return 19 + 8 * len(data) + 15 + count + FIXED_TAIL_BITS


# ---- bank_advance: the M2006 current loops ----------------------------------------------

def bank_advance(params, state, outputs, enabled, signs, speeds):
    """One step of n M2006 current loops; motor k turns at ``signs[k] * speeds[k]``.

    ``state`` (6n floats, updated): set-point u0 | current i | new set-point's time td |
    new set-point u1 (NaN: none) | segment end current | segment mean (NaN: none; motors
    with several set-points this step, integrated by ``M2006Bank``). ``outputs`` (5n, written):
    mean current | drive torque | friction level | electrical power | joint torque (sign *
    drive). ``enabled``: n bytes. ``params``: ``M2006Bank.params``."""
    (h, tau, E, G, kt, gear, f_c, f_l, stick, stiction, r_ohm, k_emf, w_free, v_lim, inv_r,
     i_lim) = params
    n = len(enabled)
    nan = math.nan
    for k in range(n):
        sgn = signs[k]
        w = sgn * speeds[k]
        u0 = state[k]
        d0 = state[n + k] - u0
        u1 = state[3 * n + k]
        seg_end = state[4 * n + k]
        if seg_end == seg_end:
            i_end = seg_end
            mean = state[5 * n + k]
            state[4 * n + k] = state[5 * n + k] = nan
        elif u1 != u1:
            i_end = u0 + d0 * E
            mean = u0 + d0 * G
        else:
            # New set-point u1 from td into the step. Exact solution of the lag, with
            # r = exp(-(h - td)/tau) and D = u0 - u1:
            #   i(h) = u1 + D r + (i0 - u0) E,  mean = u1 + (i0 - u0) G + D (td + tau (1 - r))/h
            td = state[2 * n + k]
            r = math.exp((td - h) * (1.0 / tau))
            dd = u0 - u1
            i_end = u1 + dd * r + d0 * E
            mean = u1 + d0 * G + dd * (td + tau - tau * r) * (1.0 / h)
            state[k] = u1
            state[3 * n + k] = nan
            state[2 * n + k] = 0.0
        emf = w * k_emf
        # Set-points are within the current limit, so the lag stays there; only the
        # back-EMF (voltage) limit can bind, above w_free.
        if w > w_free or w < -w_free:
            hi = min((v_lim - emf) * inv_r, i_lim)
            lo = max((-v_lim - emf) * inv_r, -i_lim)
            i_end = hi if i_end > hi else (lo if i_end < lo else i_end)
            mean = hi if mean > hi else (lo if mean < lo else mean)
        if not enabled[k]:
            i_end = 0.0
            mean = 0.0
        state[n + k] = i_end
        tau_m = kt * mean
        t_out = gear * tau_m
        level = f_c + f_l * (tau_m if tau_m >= 0.0 else -tau_m)
        if -stick < w < stick:
            level *= stiction
        outputs[k] = mean
        outputs[n + k] = t_out
        outputs[2 * n + k] = level
        outputs[3 * n + k] = mean * (r_ohm * mean + emf)
        outputs[4 * n + k] = sgn * t_out


def bus_millisecond(t0_us, t1_us, sent, clock, layout, motors, q, dq, registers, bank):
    """The reference declines: the plant's general path runs (see the module docstring)."""
    return None


# ---- loader -------------------------------------------------------------------------------

reference = types.SimpleNamespace(name="python", frame_bits=frame_bits,
                                  bank_advance=bank_advance, bus_millisecond=bus_millisecond)


def _load_native():
    try:
        from . import _kernels
    except ImportError as e:
        return None, "sim_hil._kernels is not built (%s)" % e
    path = os.path.join(os.path.dirname(os.path.abspath(__file__)), "_kernels.c")
    try:
        import hashlib
        with open(path, "rb") as f:
            source = hashlib.sha256(f.read()).hexdigest()
    except OSError:          # an installed wheel has no source beside it
        source = None
    if source is not None and _kernels.SOURCE_SHA256 != source:
        return None, ("sim_hil._kernels is stale (built from another _kernels.c): rebuild with "
                      "'python3 -m pip install -e .' or 'python3 setup.py build_ext --inplace'")
    from . import c610_virtual
    if (_kernels.COUNTS_PER_OUTPUT_RAD != c610_virtual.COUNTS_PER_OUTPUT_RAD
            or _kernels.RPM_PER_OUTPUT_RAD_S != c610_virtual.RPM_PER_OUTPUT_RAD_S
            or _kernels.WINDUP_COUNTS_PER_A != c610_virtual.WINDUP_COUNTS_PER_A):
        return None, "sim_hil._kernels was built for other C610 constants"
    return types.SimpleNamespace(name="c", frame_bits=_kernels.frame_bits,
                                 bank_advance=_kernels.bank_advance,
                                 bus_millisecond=_kernels.bus_millisecond), None


native, NATIVE_ERROR = _load_native()
if native is not None and os.environ.get("PUPPER_SIM_KERNELS", "").strip() != "0":
    _active = native
else:
    _active = reference
BACKEND = _active.name


def active(backend=None):
    """The kernel namespace of ``backend`` ("c", "python"; default: the one in use)."""
    if backend is None:
        return _active
    if backend == "python":
        return reference
    if backend == "c":
        if native is None:
            raise SimError("kernels: the C kernels are not available: %s" % NATIVE_ERROR)
        return native
    raise SimError("kernels: backend must be 'c' or 'python', got %r" % (backend,))


def set_backend(backend):
    """Make ``backend`` the one new plants and banks use; returns the previous."""
    global BACKEND, _active
    ns = active(backend)
    prev = BACKEND
    BACKEND = ns.name
    _active = ns
    return prev


def doubles(n, value=0.0):
    """A float64 buffer of ``n`` values (the kernels' state arrays)."""
    return array.array("d", [value]) * n


def int64s(n, value=0):
    """An int64 buffer of ``n`` values."""
    return array.array("q", [value]) * n
