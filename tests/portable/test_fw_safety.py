"""Safety state machine, every transition, through the core with fake buses, a fake plant,
a fake host stream (frames from protocol.wire.encode) and a scripted 1 ms clock."""
from _fw_fakes import Rig, stance_r
from firmware_py import actuator
from firmware_py import safety as S
from protocol import schema

IDLE = schema.MODE_IDLE
DAMPING = schema.MODE_DAMPING
TORQUE = schema.MODE_TORQUE
JPD = schema.MODE_JOINT_PD
CART = schema.MODE_CARTESIAN_IMPEDANCE


def _mA(i):
    """Set-point of a joint-side current: x1000, rounded half away from zero."""
    v = i * 1000.0
    return int(v + 0.5) if v >= 0 else -int(0.5 - v)


def faults(msgs, code=None):
    return [m for m in msgs if m.name == "FAULT" and (code is None or m.code == code)]


def nack_for(msgs, seq):
    n = [m for m in msgs if m.name == "NACK" and m.ack_seq == seq]
    return n[0] if n else None


def rehome(r, joints):
    """Re-index ``joints`` in a known pose (the plant's true angles): SET_CONFIG with
    zero_offset[j] = raw angle (q + zero_offset) - true angle, the rest of the
    configuration unchanged."""
    from firmware_py import config as config_mod
    cfg = r.core.config
    m = r.core.motors
    fields = {}
    for name in config_mod.FIELD_NAMES:
        fields[name] = getattr(cfg, name)
    zero = list(cfg.zero_offset)
    for j in joints:
        zero[j] = m.q[j] + zero[j] - r.plant.q[j]
    fields["zero_offset"] = zero
    seq = r.send("SET_CONFIG", persist=0, **fields)
    r.run(1)
    msgs = r.out()
    assert [m.name for m in msgs if getattr(m, "ack_seq", None) == seq][:1] == ["ACK"], msgs
    for j in range(12):
        assert abs(r.core.motors.q[j] - r.plant.q[j]) < 1e-4, (j, r.core.motors.q[j])


def zero_frames(rig):
    for b in range(2):
        for can_id in (0x200, 0x1FF):
            if rig.buses[b].last.get(can_id) != bytes(8):
                return False
    return True


def test_boot_idle_zero_current_and_commands_refused():
    r = Rig()
    r.run(3)
    assert r.core.mode == IDLE and r.core.status == 0
    assert zero_frames(r)
    r.hello()
    seq = r.torque([0.5] * 12)
    r.run(1)
    n = nack_for(r.out(), seq)
    assert n.code == schema.ERR_WRONG_STATE and n.detail == "not armed"
    assert r.core.mode == IDLE and zero_frames(r)


def test_arm_requires_hello_and_enters_damping():
    r = Rig()
    r.run(3)
    ok, bad, msgs = r.arm(expect_ok=False)
    assert bad and "HELLO" in bad[0].detail and r.core.mode == IDLE
    r.hello()
    r.arm()
    assert r.core.mode == DAMPING and r.core.status & schema.STATUS_ARMED
    # armed but no motion command yet: DAMPING, never a stale mode
    r.run(1)
    assert r.telemetry().mode == DAMPING
    ok, bad, _ = r.arm()                 # ARM again while armed: accepted, no change
    assert r.core.mode == DAMPING


def test_command_selects_mode_and_current_follows_model():
    r = Rig(damping_timeout_ms=100)
    r.start()
    tau = [0.1 * (j % 3) - 0.1 for j in range(12)]
    r.torque(tau)
    r.run(1)
    assert r.core.mode == TORQUE
    m = r.core.motors
    sp = r.sent_setpoints()
    for j in range(12):
        i = actuator.current_for_torque(tau[j], m.dq[j])
        assert sp[j] == _mA(r.plant.signs[j] * i), (j, sp[j], i)
    t = r.telemetry()
    assert t.mode == TORQUE and t.status == schema.STATUS_ARMED
    for j in range(12):
        assert abs(t.tau[j] - tau[j]) < 1e-6


def test_watchdog_damping_then_idle_latched_until_rearm():
    r = Rig(damping_timeout_ms=100)
    r.start()
    r.jpd([0.0] * 12)
    r.run(1)
    assert r.core.mode == JPD
    r.run(49)                              # 50 ms since the command: still in force
    assert r.core.mode == JPD and r.core.status & schema.STATUS_ARMED
    r.out()
    r.run(1)                               # 51 ms: watchdog
    msgs = r.out()
    f = faults(msgs, 2)
    assert len(f) == 1 and f[0].joint == -1 and abs(f[0].value - 0.051) < 1e-6
    assert r.core.mode == DAMPING and not r.core.status & schema.STATUS_ARMED
    assert r.core.status & schema.STATUS_WATCHDOG
    assert r.telemetry(msgs).status & schema.STATUS_WATCHDOG
    seq = r.jpd([0.0] * 12)
    r.run(98)
    assert nack_for(r.out(), seq).code == schema.ERR_WRONG_STATE
    assert r.core.mode == DAMPING
    r.run(1)                               # damping_timeout_ms after the trip: IDLE
    assert r.core.mode == IDLE and zero_frames(r)
    assert r.core.status & schema.STATUS_WATCHDOG          # still latched
    ok, bad, _ = r.arm(expect_ok=False)   # the trip ended the session: HELLO again first
    assert bad and bad[0].detail == "no session (watchdog): HELLO", bad
    r.hello()
    r.arm()
    assert not r.core.status & schema.STATUS_WATCHDOG and r.core.mode == DAMPING


def test_watchdog_counts_from_arm():
    r = Rig()
    r.start()
    r.run(50)
    assert r.core.status & schema.STATUS_WATCHDOG and r.core.mode == DAMPING


def test_disarm_damping_then_idle():
    r = Rig(damping_timeout_ms=100)
    r.start()
    r.torque([0.2] * 12)
    r.run(2)
    seq = r.send("DISARM")
    r.run(1)
    msgs = r.out()
    assert [m for m in msgs if m.name == "ACK" and m.ack_seq == seq]
    assert r.core.mode == DAMPING and not r.core.status & schema.STATUS_ARMED
    assert r.core.status == 0                  # DISARM is not a fault
    # damping only: tau = -kd dq whatever the host sends
    seq = r.torque([1.0] * 12)
    r.run(1)
    assert nack_for(r.out(), seq).code == schema.ERR_WRONG_STATE
    kd = r.core.config.damping_kd
    for j in range(12):
        assert abs(r.core.tau[j] + kd * r.core.motors.dq[j]) < 1e-9
    r.run(97)                              # 99 ticks of DAMPING, counting the DISARM tick
    assert r.core.mode == DAMPING
    r.run(1)
    assert r.core.mode == IDLE and zero_frames(r)


def test_estop_same_tick_latched_until_clear_then_arm():
    r = Rig()
    r.start()
    r.torque([0.5] * 12)
    r.run(2)
    assert not zero_frames(r)
    seq = r.send("ESTOP")
    r.core.tick(r.now_us)                  # one tick: the frames it sends are zero
    r.now_us += 1000
    assert zero_frames(r) and r.core.mode == IDLE
    msgs = r.out()
    assert [m for m in msgs if m.name == "ACK" and m.ack_seq == seq]
    assert faults(msgs, 1) and r.core.status & schema.STATUS_ESTOP
    assert r.telemetry(msgs).status & schema.STATUS_ESTOP
    s1 = r.torque([0.5] * 12)
    s2 = r.send("ARM")
    s3 = r.send("DISARM")
    r.run(3)
    msgs = r.out()
    assert nack_for(msgs, s1).detail == "estop latched"
    assert "CLEAR_ESTOP" in nack_for(msgs, s2).detail
    assert nack_for(msgs, s3) is None and r.core.mode == IDLE   # DISARM under e-stop: IDLE
    assert zero_frames(r)
    seq = r.send("CLEAR_ESTOP")
    r.run(1)
    msgs = r.out()
    assert [m for m in msgs if m.name == "ACK" and m.ack_seq == seq]
    assert not r.core.status & schema.STATUS_ESTOP
    assert r.core.mode == IDLE and not r.core.status & schema.STATUS_ARMED
    s = r.torque([0.5] * 12)
    r.run(1)
    assert nack_for(r.out(), s).detail == "not armed"
    r.hello()                              # (the DISARM above ended the session)
    r.arm()
    r.torque([0.5] * 12)
    r.run(1)
    assert r.core.mode == TORQUE and not zero_frames(r)


def test_feedback_lost_names_joint_damping_idle_and_blocks_arm():
    r = Rig(damping_timeout_ms=50)
    r.start()
    r.jpd([0.0] * 12)
    r.run(2)
    r.out()
    r.plant.silent[7] = True
    for _ in range(11):
        r.jpd([0.0] * 12)
        r.run(1)
    assert r.core.mode == JPD
    r.jpd([0.0] * 12)
    r.run(1)
    msgs = r.out()
    f = faults(msgs, 3)
    assert len(f) == 1 and f[0].joint == 7 and abs(f[0].value - 0.011) < 1e-6, f
    assert r.core.status & schema.STATUS_FEEDBACK_LOST
    assert r.core.mode == DAMPING and not r.core.status & schema.STATUS_ARMED
    r.run(1)
    assert r.sent_setpoints()[7] == 0
    ok, bad, _ = r.arm(expect_ok=False)
    assert bad and bad[0].detail == "no feedback from joint 7"
    r.run(50)
    assert r.core.mode == IDLE
    r.plant.silent[7] = False
    r.run(2)
    assert r.core.status & schema.STATUS_FEEDBACK_LOST   # latched until re-arm
    # 65 ms without feedback: the rotor turn is unknown (TURN_COUNT_LOST, value the gap),
    # and ARM is refused until joint 7 is re-homed (a new zero offset)
    f = faults(r.out(), 12)
    assert len(f) == 1 and f[0].joint == 7 and abs(f[0].value - 0.065) < 1e-6, f
    r.hello()                              # (52 ms without a host frame ended the session)
    ok, bad, _ = r.arm(expect_ok=False)
    assert bad and bad[0].detail == "joint 7 turn count lost: rehome", bad
    rehome(r, [7])
    r.arm()
    assert not r.core.status & (schema.STATUS_FEEDBACK_LOST | schema.STATUS_TURN_COUNT_LOST)


def test_feedback_never_seen_at_boot():
    r = Rig(plant=False, calibrate=False)
    r.run(1)
    r.hello()
    ok, bad, _ = r.arm(expect_ok=False)        # within 10 ms of boot, still refused
    assert bad and bad[0].detail == "no feedback from joint 0"
    r.run(10)
    f = faults(r.out(), 3)
    assert sorted(m.joint for m in f) == list(range(12))
    assert zero_frames(r)


def test_position_limit_restoring_torque():
    q_max = [2.0] * 12
    q_max[2] = 0.05
    r = Rig(q_max=q_max)
    r.start()
    tau = [0.0] * 12
    tau[2] = 0.3
    seen_restoring = False
    peak = 0.0
    for _ in range(300):
        r.torque(tau)
        r.run(1)
        q = r.core.motors.q[2]
        if q > 0.05:
            t = r.core.tau[2]
            assert t <= -S.LIMIT_STIFFNESS_NM_PER_RAD * (q - 0.05) + 1e-6, (q, t)
            seen_restoring = True
        peak = max(peak, r.plant.q[2])
    assert seen_restoring
    assert peak < 0.2 and r.plant.q[2] < 0.12, (peak, r.plant.q[2])
    assert r.core.status & schema.STATUS_POSITION_LIMIT and r.core.mode == TORQUE
    r.out()
    f = faults(r.log, 4)
    assert len(f) == 1 and f[0].joint == 2 and f[0].value > 0.05


def test_out_of_range_commands_nacked_previous_stays():
    q_max = [2.0] * 12
    q_max[2] = 0.05
    r = Rig(q_max=q_max)
    r.start()
    r.jpd([0.0] * 12, kp=1.0)
    r.run(1)
    q_ref = [0.0] * 12
    q_ref[2] = 0.1
    checks = [
        (r.jpd(q_ref), "q_ref[2]=0.1 > q_max 0.05"),
        (r.jpd([0.0] * 12, kp=25.0), "kp[0]=25 > 20"),
        (r.jpd([0.0] * 12, kd=-0.1), "kd[0]=-0.1 < 0"),
        (r.torque([5.0] * 12), "tau[0]=5 > 4"),
        (r.cart([0.5, 0.0, 0.0] * 4), "r_ref[0]: reach 0.4"),
        (r.cart(stance_r(), kp=6000.0), "kp[0]=6000 > 5000"),
    ]
    r.run(1)
    msgs = r.out()
    for seq, text in checks:
        n = nack_for(msgs, seq)
        assert n is not None and n.code == schema.ERR_OUT_OF_RANGE, (seq, text)
        assert n.detail.startswith(text), (n.detail, text)
    assert r.core.mode == JPD and tuple(r.core._p_kp) == tuple([1.0] * 12)
    assert r.telemetry(msgs).rx_rejected == len(checks)


def test_mode_switch_needs_valid_command_no_stale_targets():
    r = Rig()
    r.start()
    r.jpd([0.1] * 12, kp=1.0)
    r.run(1)
    assert r.core.mode == JPD
    r.cart(stance_r())
    r.run(1)
    assert r.core.mode == CART
    bad = [0.0] * 12
    bad[0] = float("nan")
    seq = r.jpd(bad)
    r.run(1)
    assert nack_for(r.out(), seq).code == schema.ERR_NON_FINITE
    assert r.core.mode == CART                       # not back to the old JPD targets
    r.torque([0.05] * 12)
    r.run(1)
    assert r.core.mode == TORQUE
    seq = r.cart([0.9, 0.0, 0.0] * 4)
    r.run(1)
    assert nack_for(r.out(), seq).code == schema.ERR_OUT_OF_RANGE and r.core.mode == TORQUE
    # re-arming forgets every target: DAMPING until a new command
    r.send("DISARM")
    r.run(1)
    r.hello()
    r.arm()
    assert r.core.mode == DAMPING and tuple(r.core._t_tau) == tuple([0.0] * 12)
    assert tuple(r.core._p_q) == tuple([0.0] * 12)


def _refused_arm(r):
    ok, bad, _ = r.arm(expect_ok=False)
    assert bad and not ok and bad[0].code == schema.ERR_WRONG_STATE, bad
    assert not r.core.status & schema.STATUS_ARMED
    return bad[0].detail


def test_disarm_ends_the_session():
    r = Rig()
    r.start()
    r.torque([0.1] * 12)
    r.run(1)
    seq = r.send("DISARM")
    r.run(1)
    assert [m for m in r.out() if m.name == "ACK" and m.ack_seq == seq]
    assert not r.core.session and not r.core.link.session
    assert _refused_arm(r) == "no session (DISARM): send HELLO"
    seq = r.torque([0.1] * 12)
    r.run(1)
    assert nack_for(r.out(), seq).detail == "not armed"
    r.hello()
    r.arm()
    r.torque([0.1] * 12)
    r.run(1)
    assert r.core.mode == TORQUE


def test_host_silence_ends_the_session_after_the_watchdog_time():
    # disarmed, in a session: no intact frame for watchdog_timeout_ms (50) ends it
    r = Rig()
    r.run(3)
    r.hello()                              # handled in the tick it arrived in
    r.run(50)                              # 50 ms of silence: the session holds
    assert r.core.session
    r.run(1)                               # 51 ms
    assert not r.core.session
    assert _refused_arm(r) == "no session (host silent): HELLO"
    # any intact frame keeps it (PING every 40 ms for 400 ms); a frame with a bad CRC
    # does not count
    r.hello()
    for _ in range(10):
        r.run(39)
        r.send("PING", nonce=1)
        r.run(1)
    assert r.core.session
    for _ in range(51):
        r.send_raw(b"\x7e\x08\x01\x00garbage\x7e")
        r.run(1)
    assert not r.core.session
    # the threshold is the configured watchdog time
    r2 = Rig(watchdog_timeout_ms=200)
    r2.run(3)
    r2.hello()
    r2.run(200)
    assert r2.core.session
    r2.run(1)
    assert not r2.core.session


def test_host_silence_while_armed_disarms_and_a_new_client_cannot_arm():
    # a client that armed and vanished; the next one sends frames but never HELLO
    r = Rig(damping_timeout_ms=20)
    r.start()
    r.jpd([0.0] * 12)
    r.run(1)
    r.run(50)                              # watchdog and silence: both at 51 ms
    assert not r.core.status & schema.STATUS_ARMED and not r.core.session
    r.out()
    for _ in range(5):                     # the new client pings, then tries
        r.send("PING", nonce=2)
        r.run(1)
    assert _refused_arm(r).startswith("no session")
    seq = r.jpd([0.0] * 12)
    r.run(1)
    assert nack_for(r.out(), seq).detail == "not armed"
    r.run(30)
    assert r.core.mode == IDLE and zero_frames(r)


def test_host_disconnect_reported_by_the_board_ends_the_session():
    r = Rig()
    r.host.attached = True
    r.start()
    r.torque([0.1] * 12)
    r.run(1)
    checks = r.host.checks
    r.run(20)
    assert r.host.checks - checks == 2     # every HOST_CHECK_TICKS (10) ticks, not each tick
    for _ in range(3):
        r.torque([0.1] * 12)
        r.run(1)
    r.host.attached = False                # the client closed the port (DTR dropped)
    n = 0
    while r.core.session:
        r.torque([0.1] * 12)               # (frames still coming: it is not the silence)
        r.run(1)
        n += 1
        assert n <= 10
    assert not r.core.status & schema.STATUS_ARMED and r.core.mode == DAMPING
    assert not r.core.status & schema.STATUS_WATCHDOG       # not a fault
    # the next client attaches and never sends HELLO: it cannot ARM or command
    r.host.attached = True
    r.run(10)
    assert _refused_arm(r) == "no session (disconnect): HELLO"
    seq = r.torque([0.1] * 12)
    r.run(1)
    assert nack_for(r.out(), seq).detail == "not armed"
    r.hello()
    r.arm()
    r.torque([0.1] * 12)
    r.run(1)
    assert r.core.mode == TORQUE
    # unknown (None) after that: ignored
    r.host.attached = None
    for _ in range(10):
        r.torque([0.1] * 12)
        r.run(3)
    assert r.core.session and r.core.mode == TORQUE
    # a board that always answers False never ends a session by it (no True -> False)
    q = Rig()
    q.host.attached = False
    q.start()
    for _ in range(10):
        q.torque([0.1] * 12)
        q.run(3)
    assert q.core.session and q.core.mode == TORQUE


def test_a_disconnect_before_the_hello_does_not_end_the_new_session():
    # the board reports a close that happened before the new client's HELLO (a previous
    # client closed the port, the next opened it and said HELLO within one check period):
    # the session that HELLO opens survives the next periodic check
    r = Rig()
    r.host.attached = True
    r.start()
    r.torque([0.1] * 12)
    r.run(12)
    pending = [False]                      # one "closed since" answer, then attached

    def connected():
        r.host.checks += 1
        return pending.pop() if pending else r.host.attached
    r.host.connected = connected
    r.core._host_connected = connected
    r.hello()
    r.arm()
    for _ in range(30):
        r.torque([0.1] * 12)
        r.run(1)
    assert r.core.session and r.core.mode == TORQUE
    assert not pending                     # the board was asked at the HELLO


def test_refused_hello_ends_the_session():
    r = Rig()
    r.start()
    assert r.hello(major=schema.PROTOCOL_MAJOR + 1).result == schema.ERR_VERSION_MISMATCH
    assert not r.core.session and not r.core.status & schema.STATUS_ARMED
    assert _refused_arm(r) == "no session (HELLO refused)"


def test_hello_while_armed_disarms():
    r = Rig()
    r.start()
    r.torque([0.1] * 12)
    r.run(1)
    r.hello()
    assert r.core.mode == DAMPING and not r.core.status & schema.STATUS_ARMED


def test_current_limit_scales_leg_and_latches_saturation():
    r = Rig()
    r.start()
    tau = [0.0] * 12
    tau[1] = 3.0        # FR hip: ~12 A wanted
    tau[2] = -1.0       # FR knee
    tau[4] = 0.5        # FL: within limits
    r.torque(tau)
    r.run(1)
    sp = r.sent_setpoints()
    assert max(abs(sp[0]), abs(sp[1]), abs(sp[2])) == 7000, sp
    t = r.core.tau
    a = t[1] / 3.0
    assert 0.0 < a < 1.0 and abs(t[2] / -1.0 - a) < 1e-9
    assert abs(t[4] - 0.5) < 1e-9
    msgs = r.out()
    f = faults(msgs, 9)
    assert len(f) == 1 and f[0].joint == 0 and abs(f[0].value - a) < 1e-6
    assert r.core.status & schema.STATUS_LEG_SATURATED and r.core.mode == TORQUE
    for j in range(12):
        assert abs(sp[j]) <= 7000


def test_measured_overcurrent_fault_to_idle():
    r = Rig()
    r.start()
    r.torque([0.0] * 12)
    r.run(1)
    r.plant.dq[5] = 0.5                       # (a turning rotor: the encoder is plausible)
    r.plant.current_offset_ma[5] = 9000       # the ESC reports 9 A on a 0 A set-point
    for _ in range(10):
        r.torque([0.0] * 12)
        r.run(1)
    assert r.core.mode == TORQUE
    r.torque([0.0] * 12)
    r.run(1)
    r.out()
    f = faults(r.log, 5)
    # the value: the measured current, 9 A of offset on the small set-point that friction
    # compensation of the turning joint asks for
    assert len(f) == 1 and f[0].joint == 5 and -9.2 < f[0].value < -8.8, f
    assert abs(f[0].value - r.core.motors.current[5]) < 0.01
    assert r.core.mode == IDLE and not r.core.status & schema.STATUS_ARMED
    assert r.core.status & schema.STATUS_CURRENT_LIMIT
    assert not r.core.status & schema.STATUS_ENCODER_STUCK


def test_current_jump_on_a_still_rotor_trips_encoder_stuck():
    """The ESC reports 8 A on a 0 A set-point (below the 8.5 A over-current trip) while the
    rotor's count stays the same: no spring torque fits both (the band at 0 A is +/-400
    mA, at 8 A 8000 -/+ (400 + 4445) mA), and 10 ms later the count still has not moved:
    ENCODER_STUCK naming the joint (value: how long the count stood), its turn count lost,
    DAMPING, and ARM refused until it is re-homed."""
    r = Rig()
    r.start()
    for _ in range(12):                        # the count stands for more than 10 ms
        r.torque([0.0] * 12)
        r.run(1)
    r.out()
    assert r.core.mode == TORQUE
    r.plant.current_offset_ma[5] = 8000
    for k in range(11):                        # (the frame is read one tick later)
        r.torque([0.0] * 12)
        r.run(1)
        assert r.core.mode == TORQUE, k
    r.torque([0.0] * 12)
    r.run(1)
    msgs = r.out()
    stuck = faults(msgs, 13)
    lost = faults(msgs, 12)
    assert len(stuck) == 1 and stuck[0].joint == 5 and stuck[0].value > 0.020, stuck
    assert len(lost) == 1 and lost[0].joint == 5
    assert not faults(msgs, 5)
    assert r.core.mode == DAMPING and not r.core.status & schema.STATUS_ARMED
    assert r.core.status & schema.STATUS_ENCODER_STUCK
    ok, bad, _ = r.arm(expect_ok=False)
    assert bad and bad[0].detail == "joint 5 turn count lost: rehome"
    r.plant.current_offset_ma[5] = 0
    r.run(2)                                   # (the true current read again)
    rehome(r, [5])
    r.arm()


def test_thermal_limit_derates_then_recovers():
    r = Rig()
    r.start()
    s = r.core.safety
    s.i2t[4] = S.THERMAL_TRIP_A2 * 0.9999
    tau = [0.0] * 12
    tau[4] = 1.5           # ~6 A
    for _ in range(16):
        r.torque(tau)
        r.run(1)
    assert s.derated == 1 << 4 and abs(s.i_lim[4] - actuator.CONTINUOUS_CURRENT_A) < 1e-12
    sp = r.sent_setpoints()
    assert abs(sp[4]) == round(actuator.CONTINUOUS_CURRENT_A * 1000), sp[4]
    r.out()
    f = faults(r.log, 6)
    assert len(f) == 1 and f[0].joint == 4 and f[0].value > actuator.CONTINUOUS_CURRENT_A
    assert r.core.status & schema.STATUS_THERMAL_LIMIT and r.core.mode == TORQUE
    # still hot at a re-arm: the bit stays
    r.send("DISARM")
    r.run(1)
    r.hello()
    r.arm()
    assert r.core.status & schema.STATUS_THERMAL_LIMIT
    # cooled below 80 %: full limit again
    s.i2t[4] = S.THERMAL_TRIP_A2 * 0.5
    r.torque(tau)
    r.run(9)
    assert s.derated == 0 and s.i_lim[4] == 7.0


def test_imu_silent_or_non_finite():
    r = Rig()
    r.run(5)
    r.imu.silent = True
    r.run(100)
    assert not r.core.status & schema.STATUS_IMU_ERROR
    r.run(2)
    f = faults(r.out(), 8)
    assert len(f) == 1 and f[0].value > 0.1
    r = Rig()
    r.run(2)
    r.imu.accel[1] = float("nan")
    r.run(1)
    assert faults(r.out(), 8) and r.core.status & schema.STATUS_IMU_ERROR
    assert r.core.estimator.q[0] == r.core.estimator.q[0]        # estimate not poisoned


def test_can_tx_error_latches_then_disarms():
    r = Rig(damping_timeout_ms=50)
    r.start()
    r.torque([0.1] * 12)
    r.run(1)
    r.out()
    r.buses[1].refuse = True
    for _ in range(10):
        r.torque([0.1] * 12)
        r.run(1)
    f = faults(r.out(), 10)
    assert len(f) == 1 and f[0].value == 1.0 and r.core.status & schema.STATUS_CAN_TX_ERROR
    assert r.core.mode == TORQUE
    # refused for longer than feedback_timeout_ms: disarm
    r.torque([0.1] * 12)
    r.run(1)
    assert r.core.mode == DAMPING and not r.core.status & schema.STATUS_ARMED


def test_internal_error_latched_zero_current_never_raises():
    r = Rig()
    r.start()
    r.torque([0.5] * 12)
    r.run(1)
    assert not zero_frames(r)

    def broken(*args):
        raise RuntimeError("bus exploded")

    r.buses[0].recv = broken
    r.core._recv_into[0] = broken           # (the batch read the core looked up)
    r.core.tick(r.now_us)                   # must not raise
    r.now_us += 1000
    assert r.core.errors == 1 and "bus exploded" in r.core.last_error
    assert r.core.status & schema.STATUS_INTERNAL_ERROR and r.core.mode == IDLE
    assert zero_frames(r)
    f = faults(r.out(), 7)
    assert len(f) == 1
    del r.buses[0].recv
    r.core._recv_into[0] = r.buses[0].recv_into
    r.run(2)
    assert r.core.errors == 1 and r.core.mode == IDLE
    r.arm()                                  # the host may re-arm after seeing it
    assert not r.core.status & schema.STATUS_INTERNAL_ERROR


def test_safety_unit_transitions():
    from firmware_py import config as C
    s = S.Safety(C.Config())
    assert s.arm() == (schema.ERR_WRONG_STATE, "no session: send HELLO first")
    s.hello(True)
    s.missing = 1 << 3
    code, detail = s.arm()
    assert code == schema.ERR_WRONG_STATE and detail == "no feedback from joint 3"
    s.missing = 0
    assert s.arm() == (0, "") and s.armed and s.mode == DAMPING
    s.command_accepted(JPD)
    assert s.mode == JPD
    s.disarm()
    assert s.mode == DAMPING and s.damping_left_us == 1000000
    s.trigger_estop()
    assert s.mode == IDLE and s.estop and s.status & schema.STATUS_ESTOP
    assert s.arm()[0] == schema.ERR_WRONG_STATE
    s.clear_estop()
    assert not s.estop and s.status == 0
    s.take_faults()
    # joint faults report once per joint while latched
    assert s.latch(S.STATUS_POSITION_LIMIT, 3, 1.0)
    assert not s.latch(S.STATUS_POSITION_LIMIT, 3, 1.1)
    assert s.latch(S.STATUS_POSITION_LIMIT, 4, 1.2)
    n = s.take_faults()
    assert n == 2 and s.fq_joint[0] == 3 and s.fq_joint[1] == 4 and s.fq_code[0] == 4
    assert S.bit_index(schema.STATUS_CONFIG_ERROR) == 11
    # a damping timeout of 0 disarms straight to IDLE
    c = C.Config()
    c.damping_timeout_ms = 0
    s = S.Safety(c)
    s.hello(True)
    s.arm()
    s.disarm()
    assert s.mode == IDLE


class _Cur:
    def __init__(self):
        self.current = [0.0] * 12
        self.lost_new = 0               # (no feedback decoder events)
        self.fb_received = [0, 0]
        self.fb_missing = [0, 0]


def test_overcurrent_pretest_skips_only_what_the_loop_would_leave_alone():
    """Safety.update skips its over-current loop when no count runs and every current is
    within the band (a straight-line test): the counts, faults and mode equal those of the
    loop run on every tick, for currents within, at, just beyond the band and NaN."""
    from firmware_py import config
    x = 12345

    def rnd():
        nonlocal x
        x = (x * 1103515245 + 12345) & 0x7FFFFFFF
        return x / 2147483648.0

    cfg = config.Config()
    lim = cfg.current_limit_a + S.OVERCURRENT_MARGIN_A
    values = (0.0, -0.0, lim, -lim, lim + 1e-9, -lim - 1e-9, 30.0, -30.0, float("nan"))
    for seq in range(60):
        a = S.Safety(cfg)
        b = S.Safety(cfg)
        for s in (a, b):
            s.armed = True
            s.mode = JPD
        m = _Cur()
        for tick in range(40):
            c = m.current
            for j in range(12):
                r = rnd()
                c[j] = (rnd() - 0.5) * 2.0 * lim if r < 0.97 else values[int(rnd() * 9) % 9]
            if seq % 3 == 0:             # sometimes a long run beyond the band
                c[seq % 12] = lim * 1.5
            fresh = 0xFFF if rnd() < 0.8 else int(rnd() * 4096)
            b._over_any = True           # the reference: the loop on every tick
            a.update(1000, m, fresh)
            b.update(1000, m, fresh)
            assert a.over_frames == b.over_frames
            assert (a.status, a.mode, a.armed, a.fq_n) == (b.status, b.mode, b.armed, b.fq_n)
            assert a.fq_joint[:a.fq_n] == b.fq_joint[:b.fq_n]
            a.cmd_age_us = b.cmd_age_us = 0


def test_can_loss_over_a_window_latches_without_disarming():
    """CAN_LOSS: at the end of each 200 ms window, a bus that missed more than 5 % of its
    expected feedback frames (received + missing, in that window) latches it (joint -1,
    value: the missing share). 60 of 1200 is 5 % (not more), 63 of 1263 is 4.99 %, 64 of
    1264 is 5.06 %: that trips."""
    from firmware_py import config
    s = S.Safety(config.Config())
    m = _Cur()

    def window(rx0, miss0, rx1, miss1):
        for k in range(199):
            s.update(1000, m, 0xFFF)
        m.fb_received = [m.fb_received[0] + rx0, m.fb_received[1] + rx1]
        m.fb_missing = [m.fb_missing[0] + miss0, m.fb_missing[1] + miss1]
        s.update(1000, m, 0xFFF)             # the window ends
    window(1140, 60, 1200, 0)
    window(1200, 0, 1200, 63)
    assert not s.status & S.STATUS_CAN_LOSS and s.fq_n == 0
    window(1200, 0, 1200, 64)
    assert s.status & S.STATUS_CAN_LOSS
    assert s.fq_n == 1 and s.fq_code[0] == 14 and s.fq_joint[0] == -1
    assert abs(s.fq_value[0] - 64.0 / 1264.0) < 1e-12


def test_can_loss_does_not_disarm():
    r = Rig()
    r.start()
    for k in range(210):
        if k == 100:
            r.core.motors.fb_missing[0] += 500       # as if 500 frames had gone missing
        r.jpd([0.0] * 12)
        r.run(1)
    f = faults(r.out(), 14)
    assert len(f) == 1 and f[0].joint == -1 and f[0].value > 0.05, f
    assert r.core.mode == JPD and r.core.status & schema.STATUS_ARMED
