"""Kernels of the plant's per-millisecond work: the compiled ones (``sim_hil._accel``, a small
optional C extension built by setup.py) or their pure-Python references here.

Each kernel is a function of its arguments (state it updates is passed in: memo lists, the
bank's lists), and the C one equals the reference here bit for bit (same operations in the
same order; tests/test_sim_accel*.py check them on random and edge inputs and whole
scenarios). Policy stays in the callers: fault paths, the general arbitration path of
``CanBusTiming`` and when a kernel applies are Python.

    from sim_hil import accel
    accel.BACKEND            # "c" or "python": what new plants/banks/physics use
    accel.NATIVE_ERROR       # why the C kernels are not available (None if they are)
    accel.kernels()          # the namespace in use: frame_bits, feedback_values,
                             # bus_stream, apply_commands, bank_advance, put_f64
    accel.set_backend("python" | "c")   # for tests and benchmarks; returns the previous
    accel.async_step_address()          # libmujoco's mj_step for the physics worker, or None
                                        # (accel.ASYNC_ERROR says why)

``PUPPER_SIM_ACCEL=0`` in the environment selects the references at import.

Kernels:

- ``frame_bits(can_id, data)``: bits on the wire of a standard CAN data frame (CRC-15 and
  stuffing from the actual bits); equals ``canbus.frame_bits``.
- ``feedback_values(sign, mount_rad, q, dq, current_a)``: a C610's (count, rpm, mA).
- ``bus_stream(...)``: one bus's millisecond when its arbitration order is known (see its
  docstring); None when it does not apply.
- ``apply_commands(...)``: the command frames a bus delivered, into the C610s and the bank.
- ``bank_advance(...)``: one step of the M2006 current loops (``M2006Bank._advance``).
- ``put_f64(buffer, values)``: ``buffer[:] = values`` for a float64 buffer (MuJoCo's ctrl and
  dof_frictionloss).
- ``port_sender(port, slow)``: the firmware's ``send`` on a direct CAN port.
- ``frame_body(data, body_len, max_stuffed, crc_residue, f32_start, f32_end)``: the lockstep
  host's check of one whole frame (flags, unstuffing, length, CRC-32, NaN/inf floats).
- ``direct_step(...)`` (C only; None in the references): the whole millisecond of a robot
  plant on direct CAN in one call when both buses are idle at t and no controller is
  faulted (``Plant._make_direct_step`` builds it; its reference is ``Plant.step``'s own
  Python path, which also runs whenever ``run(t0)`` returns False).
"""
import binascii
import functools
import hashlib
import math
import os
import struct
import types

from protocol import framing

from . import canbus, c610_virtual
from .errors import SimError

_FB_MAX_BODY = 4096          # frame_body: the longest body it checks
_FB_STRUCT = struct.Struct(">HhhH")
_CMD_STRUCT = struct.Struct(">hhhh")
_WORDS_STRUCT = struct.Struct(">HHHH")
_COUNTS = c610_virtual.COUNTS_PER_TURN
_COUNTS_PER_OUTPUT_RAD = c610_virtual._COUNTS_PER_OUTPUT_RAD
_RPM_PER_OUTPUT_RAD_S = c610_virtual._RPM_PER_OUTPUT_RAD_S
_WINDUP = c610_virtual.WINDUP_COUNTS_PER_A


# ---- references ---------------------------------------------------------------------------

def frame_bits(can_id, data):
    """Bits on the wire of a standard data frame with ``data`` (0..8 bytes)."""
    return canbus.frame_bits(can_id, data)


def feedback_values(sign, mount_rad, q, dq, current_a):
    """(count, rpm, mA) a C610 reports for joint angle ``q``/speed ``dq`` (physical
    convention) and motor current ``current_a`` (VirtualC610.feedback's quantisation)."""
    count = math.floor(sign * (q + mount_rad) * _COUNTS_PER_OUTPUT_RAD
                       + current_a * _WINDUP) % _COUNTS
    rpm = round(sign * dq * _RPM_PER_OUTPUT_RAD_S)
    if rpm > 32767 or rpm < -32768:
        rpm = 32767 if rpm > 0 else -32768
    ma = round(current_a * 1000.0)
    if ma > 32767 or ma < -32768:
        ma = 32767 if ma > 0 else -32768
    return count, rpm, ma


def bus_stream(tb, t0, t1, sent, fb_min, plan, q, dq, cur, memo, cmd_sink, routes, u1s, tds,
               extra, dt_s, max_ma):
    """One bus's millisecond [t0, t1) streamed in arbitration order, for a bus idle at t0
    with nothing pending and no faulted controller (the caller checks that): the loop of
    ``CanBusTiming.transmit_window`` over the firmware's command frames and then each
    controller's feedback frame, without sorting.

    ``tb``: the bus's ``CanBusTiming`` (its state advances as ``transmit_window``'s would);
    ``sent``: the firmware's command frames [(can_id, data)] in queue order; ``fb_min``: the
    lowest feedback ID (plan IDs ascending); ``plan``: per controller (motor k, VirtualC610,
    feedback ID, sign, mount, ID << 32, canbus.frame_header(ID, 8)); ``q``/``dq``/``cur``: lists by motor; ``memo``: per motor
    the last feedback frame (key, (ID, data), bits), updated; ``cmd_sink``: the sink of
    command frames; the delivered command frames then go through ``apply_commands`` with
    (routes, u1s, tds, extra, dt_s, max_ma).

    Returns None (nothing changed) when the order is not known without sorting (a command ID
    at or above ``fb_min``), a frame is not (int, bytes) of at most 8 bytes, or there are more
    than 64 commands; else ``(to_fw, unknown)``: the feedback frames delivered [(ID, data)]
    in order and ``apply_commands``' count. Each controller's ``_last_count`` is set.
    """
    if len(sent) > 64:
        return None
    for f in sent:
        if type(f) is not tuple or len(f) != 2 or type(f[0]) is not int or \
                type(f[1]) is not bytes or not 0 <= f[0] <= 0x7FF or len(f[1]) > 8 or \
                f[0] >= fb_min:
            return None
    S16, S15, C16, bits_fixed = canbus.frame_bits_tables()
    unpack_words = _WORDS_STRUCT.unpack
    cmds = []
    pos = 0
    for can_id, data in sent:
        if len(data) == 8:
            # canbus.frame_bits_words(can_id, *words), inlined (the Python backend's speed)
            crc, nb, s = canbus.frame_header(can_id, 8)
            w0, w1, w2, w3 = unpack_words(data)
            crc = C16[(crc << 1) ^ w0]
            x = S16[(s << 16) | w0]
            crc = C16[(crc << 1) ^ w1]
            y = S16[((x & 7) << 16) | w1]
            crc = C16[(crc << 1) ^ w2]
            z = S16[((y & 7) << 16) | w2]
            crc = C16[(crc << 1) ^ w3]
            s = S16[((z & 7) << 16) | w3]
            nb += (bits_fixed + (x >> 3) + (y >> 3) + (z >> 3) + (s >> 3)
                   + (S15[((s & 7) << 15) | crc] >> 3))
        else:
            nb = canbus.frame_bits(can_id, data)
        cmds.append(((can_id << 32) | pos, can_id, data, cmd_sink, None, nb))
        pos += 1
    if len(cmds) > 1:
        cmds.sort()
    ws, upb, late_after, drop, rng = tb._stream_state(t0)
    commands = []
    to_fw = []
    rest = []
    t = t0
    busy = 0.0
    n_bits = 0
    started = 0
    n_late = 0
    n_drop = 0
    flight = None
    for f in cmds:
        if t >= t1:
            rest.append(f)
            continue
        nb = f[5]
        done = t + nb * upb
        n_bits += nb
        started += 1
        if done > t1:
            busy += t1 - (t if t > ws else ws)
            flight = (t, done, [t0, -1, f[1], f[2], cmd_sink, None])
            t = done
            continue
        busy += done - (t if t > ws else ws)
        t = done
        if done > late_after:
            n_late += 1
        if drop > 0.0 and rng() < drop:
            n_drop += 1
        else:
            commands.append((f[1], f[2], (done - t0) * 1e-6))
    floor = math.floor
    pack = _FB_STRUCT.pack
    for k, c, fid, sign, mount, _, hdr in plan:
        # feedback_values, inlined
        count = floor(sign * (q[k] + mount) * _COUNTS_PER_OUTPUT_RAD
                      + cur[k] * _WINDUP) % _COUNTS
        rpm = round(sign * dq[k] * _RPM_PER_OUTPUT_RAD_S)
        if rpm > 32767 or rpm < -32768:
            rpm = 32767 if rpm > 0 else -32768
        ma = round(cur[k] * 1000.0)
        if ma > 32767 or ma < -32768:
            ma = 32767 if ma > 0 else -32768
        c._last_count = count
        key = (count << 32) | ((rpm & 0xFFFF) << 16) | (ma & 0xFFFF)
        m = memo[k]          # the frame is often the same as a millisecond ago
        if m[0] != key:
            # canbus.frame_bits_words(fid, count, w1, w2, 0, header), inlined
            w1 = rpm & 0xFFFF
            w2 = ma & 0xFFFF
            crc, nb, s = hdr
            crc = C16[(crc << 1) ^ count]
            x = S16[(s << 16) | count]
            crc = C16[(crc << 1) ^ w1]
            y = S16[((x & 7) << 16) | w1]
            crc = C16[(crc << 1) ^ w2]
            z = S16[((y & 7) << 16) | w2]
            crc = C16[crc << 1]
            s = S16[(z & 7) << 16]
            nb += (bits_fixed + (x >> 3) + (y >> 3) + (z >> 3) + (s >> 3)
                   + (S15[((s & 7) << 15) | crc] >> 3))
            m = memo[k] = (key, (fid, pack(count, rpm, ma, 0)), nb)
        _, fr, nb = m
        if t >= t1:
            rest.append(((fid << 32) | pos, fid, fr[1], fr, k, nb))
        else:
            done = t + nb * upb
            n_bits += nb
            started += 1
            if done > t1:
                busy += t1 - (t if t > ws else ws)
                flight = (t, done, [t0, -1, fid, fr[1], fr, k])
                t = done
            else:
                busy += done - (t if t > ws else ws)
                t = done
                if done > late_after:
                    n_late += 1
                if drop > 0.0 and rng() < drop:
                    n_drop += 1
                else:
                    to_fw.append(fr)
        pos += 1
    tb._end_stream(t0, t1, pos, t, started, n_bits, n_late, n_drop, busy, flight, rest)
    unknown = 0
    if commands:
        unknown = apply_commands(commands, routes, u1s, tds, extra, dt_s, max_ma)
    return to_fw, unknown


def apply_commands(commands, routes, u1s, tds, extra, dt_s, max_ma):
    """Command frames [(can_id, data, at_s)] reaching their C610s ``at_s`` into the step, in
    order (VirtualC610.apply_setpoint_ma and M2006Bank.set_command for values the C610 has
    bounded): ``routes`` maps a command ID to [(motor k, VirtualC610, slot)]; each target
    clamps its int16 set-point to +/-``max_ma``, counts the command, and the bank's first
    change this step goes to ``tds[k]``/``u1s[k]``, further ones to ``extra``
    [(k, at_s, A)]; ``at_s`` is clamped to 0..``dt_s``. Returns the number of frames nobody
    here takes (unknown ID or not 8 bytes)."""
    unknown = 0
    unpack = _CMD_STRUCT.unpack
    for can_id, data, at in commands:
        targets = routes.get(can_id)
        if targets is None or len(data) != 8:
            unknown += 1
            continue
        vals = unpack(data)
        if at < 0.0:
            at = 0.0
        elif at > dt_s:
            at = dt_s
        for k, c, slot in targets:
            ma = vals[slot]
            if ma > max_ma:
                ma = max_ma
            elif ma < -max_ma:
                ma = -max_ma
            c.setpoint_ma = ma
            c.commands += 1
            if u1s[k] is None:
                tds[k] = at
                u1s[k] = ma * 1e-3
            else:
                extra.append((k, at, ma * 1e-3))
    return unknown


def bank_advance(u0s, i0s, tds, u1s, enabled, signs, speeds, multi, params):
    """One step of n M2006 current loops (``M2006Bank._advance``): motor k turns at
    ``signs[k] * speeds[k]`` (output side); ``u0s``/``i0s`` set-points and currents at the
    step's start, ``tds``/``u1s`` a new set-point u1 (or None) from td into the step (taken
    over: u0s[k] = u1, u1s[k] = None, tds[k] = 0.0); ``multi`` {k: (current at the end, mean)}
    for motors integrated segment by segment, or None; ``params`` = ``M2006Bank.params``.
    Returns (current, mean current, drive torque, friction level, power, joint torque)."""
    (h, tau, E, G, kt, gear, f_c, f_l, stick, stiction, r_ohm, k_emf, w_free, v_lim, inv_r,
     i_lim) = params
    inv_tau = 1.0 / tau
    inv_h = 1.0 / h
    exp = math.exp
    cur = []
    mean_l = []
    drive = []
    level_l = []
    power = []
    joint = []
    td_last = None
    r = 0.0
    k = 0
    for sgn, speed in zip(signs, speeds):
        w = sgn * speed
        u0 = u0s[k]
        d0 = i0s[k] - u0
        u1 = u1s[k]
        if multi is not None and k in multi:
            i_end, mean = multi[k]
        elif u1 is None:
            i_end = u0 + d0 * E
            mean = u0 + d0 * G
        else:
            # New set-point u1 from td into the step. Exact solution of the lag, with
            # r = exp(-(h - td)/tau) and D = u0 - u1:
            #   i(h) = u1 + D r + (i0 - u0) E,  mean = u1 + (i0 - u0) G + D (td + tau (1 - r))/h
            td = tds[k]
            if td != td_last:         # the motors of one frame share its arrival time
                r = exp((td - h) * inv_tau)
                td_last = td
            dd = u0 - u1
            i_end = u1 + dd * r + d0 * E
            mean = u1 + d0 * G + dd * (td + tau - tau * r) * inv_h
            u0s[k] = u1
            u1s[k] = None
            tds[k] = 0.0
        emf = w * k_emf
        # Set-points are within +/-10 A, so the lag stays there; only the back-EMF
        # (voltage) limit can bind, above ~43 rad/s.
        if w > w_free or w < -w_free:
            hi = (v_lim - emf) * inv_r
            if hi > i_lim:
                hi = i_lim
            lo = (-v_lim - emf) * inv_r
            if lo < -i_lim:
                lo = -i_lim
            i_end = hi if i_end > hi else (lo if i_end < lo else i_end)
            mean = hi if mean > hi else (lo if mean < lo else mean)
        if not enabled[k]:
            i_end = 0.0
            mean = 0.0
        k += 1
        cur.append(i_end)
        mean_l.append(mean)
        tau_m = kt * mean
        t_out = gear * tau_m
        drive.append(t_out)
        joint.append(sgn * t_out)
        level = f_c + f_l * (tau_m if tau_m >= 0.0 else -tau_m)
        if -stick < w < stick:
            level *= stiction
        level_l.append(level)
        power.append(mean * (r_ohm * mean + emf))
    return cur, mean_l, drive, level_l, power, joint


def frame_body(data, body_len, max_stuffed, crc_residue, f32_start, f32_end):
    """The lockstep host's per-tick frame check: if ``data`` (bytes) is exactly one whole
    frame (a flag, a segment without flags of at most ``max_stuffed`` bytes, a flag) whose
    unstuffed body is ``body_len`` bytes with an intact CRC-32 (``crc_residue``), returns
    ``(body, finite)``, ``finite`` False when a float32 (little-endian) in body[f32_start:
    f32_end] is NaN or infinite; else None. The same tests, in the same sense, as
    ``protocol.wire.Decoder`` applies to a frame."""
    if (body_len < 0 or body_len > _FB_MAX_BODY or f32_start < 0 or f32_end < f32_start
            or f32_end > body_len or (f32_end - f32_start) % 4):
        raise ValueError("frame_body: need 0 <= f32_start <= f32_end <= body_len <= %d and "
                         "whole float32 fields, got body_len=%r f32=[%r, %r)" % (
                             _FB_MAX_BODY, body_len, f32_start, f32_end))
    n = len(data)
    if n < 3 or data[0] != 0x7E or data.find(b"\x7e", 1) != n - 1 or n - 2 > max_stuffed:
        return None
    body = data[1:n - 1]
    if b"\x7d" in body:
        body = framing.unstuff(body)
        if body is None:
            return None
    if len(body) != body_len or binascii.crc32(body) != crc_residue:
        return None
    k = (f32_end - f32_start) // 4
    return body, math.isfinite(sum(struct.unpack_from("<%df" % k, body, f32_start)))


def port_sender(port, slow):
    """``port.send`` for a ``canbus.DirectPort``: ``slow`` (its ``DirectPort.send``) itself.
    The C one does the common case (an int ID 0..0x7FF, bytes of at most 8, room in
    ``port.tx``: append ``(can_id, data)``, True) and calls ``slow`` for everything else."""
    return slow


def put_f64(buffer, values):
    """``buffer[:] = values`` (a float64 numpy array or view)."""
    buffer[:] = values


reference = types.SimpleNamespace(
    name="python", frame_bits=frame_bits, feedback_values=feedback_values,
    bus_stream=bus_stream, apply_commands=apply_commands, bank_advance=bank_advance,
    put_f64=put_f64, direct_step=None, frame_body=frame_body, port_sender=port_sender)


# ---- loader -------------------------------------------------------------------------------

def _source_sha256():
    """SHA-256 of the _accel.c beside this file, or None (an installed wheel has none)."""
    path = os.path.join(os.path.dirname(os.path.abspath(__file__)), "_accel.c")
    try:
        with open(path, "rb") as f:
            return hashlib.sha256(f.read()).hexdigest()
    except OSError:
        return None


def _load_native():
    try:
        from . import _accel
    except ImportError as e:
        return None, "sim_hil._accel is not built (%s)" % e
    src = _source_sha256()
    if src is not None and getattr(_accel, "SOURCE_SHA256", None) != src:
        return None, ("sim_hil._accel is stale (built from another _accel.c): rebuild with "
                      "'python3 -m pip install -e .' or 'python3 setup.py build_ext --inplace'")
    if (_accel.COUNTS_PER_OUTPUT_RAD != _COUNTS_PER_OUTPUT_RAD
            or _accel.RPM_PER_OUTPUT_RAD_S != _RPM_PER_OUTPUT_RAD_S
            or _accel.WINDUP_COUNTS_PER_A != _WINDUP
            or _accel.COUNTS_PER_TURN != _COUNTS):
        return None, "sim_hil._accel was built for other C610 constants"
    ns = types.SimpleNamespace(
        name="c", frame_bits=_accel.frame_bits, feedback_values=_accel.feedback_values,
        bus_stream=_accel.bus_stream, apply_commands=_accel.apply_commands,
        bank_advance=_accel.bank_advance, put_f64=_accel.put_f64,
        direct_step=_accel.direct_step, frame_body=_accel.frame_body,
        port_sender=_accel.port_sender)
    return ns, None


native, NATIVE_ERROR = _load_native()
ENV_DISABLED = os.environ.get("PUPPER_SIM_ACCEL", "").strip() == "0"
if native is not None and not ENV_DISABLED:
    BACKEND = "c"
    _active = native
else:
    BACKEND = "python"
    _active = reference


@functools.lru_cache(maxsize=None)
def _mujoco_step_address():
    """(address of the C function mj_step in the libmujoco the mujoco package loaded, None),
    or (None, why not); looked up once."""
    try:
        import ctypes
        import glob

        import mujoco
        libs = sorted(glob.glob(os.path.join(os.path.dirname(mujoco.__file__), "libmujoco.so*")))
        if not libs:
            return None, "no libmujoco.so beside the mujoco package"
        lib = ctypes.CDLL(libs[-1])      # the library mujoco loaded: the same handle
        lib.mj_version.restype = ctypes.c_int
        if lib.mj_version() != mujoco.mj_version():
            return None, "%s is not the libmujoco the bindings use" % libs[-1]
        return ctypes.cast(lib.mj_step, ctypes.c_void_p).value, None
    except (ImportError, OSError, AttributeError) as e:
        return None, "mj_step not found (%s)" % e


def async_step_address():
    """The physics worker's mj_step address, or None: then ``Plant.set_async`` does
    nothing. None without the C kernels, with ``PUPPER_SIM_ASYNC=0``, or with fewer than
    two CPUs to run on (the worker would only take turns with the main thread);
    ``ASYNC_ERROR`` says why."""
    global ASYNC_ERROR
    if BACKEND != "c":
        ASYNC_ERROR = "the C kernels are not in use"
        return None
    if os.environ.get("PUPPER_SIM_ASYNC", "").strip() == "0":
        ASYNC_ERROR = "PUPPER_SIM_ASYNC=0"
        return None
    try:
        cpus = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        cpus = os.cpu_count() or 1
    if cpus < 2:
        ASYNC_ERROR = "one CPU to run on"
        return None
    addr, ASYNC_ERROR = _mujoco_step_address()
    return addr


ASYNC_ERROR = None


def native_module():
    """The compiled module ``sim_hil._accel`` (None when not available): the physics
    worker's ``async_stats()`` and ``async_reset()``."""
    if native is None:
        return None
    from . import _accel
    return _accel


def kernels(backend=None):
    """The kernel namespace of ``backend`` ("c", "python"; default: the one in use)."""
    if backend is None:
        return _active
    if backend == "python":
        return reference
    if backend == "c":
        if native is None:
            raise SimError("accel: the C kernels are not available: %s" % NATIVE_ERROR)
        return native
    raise SimError("accel: backend must be 'c' or 'python', got %r" % (backend,))


def set_backend(backend):
    """Make ``backend`` the one new plants, banks and physics use; returns the previous."""
    global BACKEND, _active
    ns = kernels(backend)
    prev = BACKEND
    BACKEND = ns.name
    _active = ns
    return prev
