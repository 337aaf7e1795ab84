"""``pupper trot``: stand up and trot with the trot planner (robot or emulator)."""
import math
import sys

from host_sdk.view import add_view_arguments

NAME = "trot"
HELP = "stand up from lying and trot with the trot planner (JOINT_PD or CARTESIAN_IMPEDANCE)"


def add_arguments(parser):
    from host_sdk.cli_cmds._sdk_common import add_gait_arguments, add_session_arguments

    add_session_arguments(parser, "serial path (/dev/ttyACM0, an emulator pty), pyserial URL, "
                          "or 'sim' / 'sim:OPTIONS' for the emulator in lockstep (default: "
                          "$PUPPER_PORT or 'sim')")
    parser.add_argument("--vx", type=float, default=0.4, help="forward speed, m/s "
                        "(default: %(default)s)")
    parser.add_argument("--vy", type=float, default=0.0, help="sideways speed (left), m/s "
                        "(default: %(default)s)")
    parser.add_argument("--yaw", type=float, default=0.0, help="yaw rate (counter-clockwise), "
                        "rad/s (default: %(default)s)")
    parser.add_argument("--seconds", type=float, default=10.0,
                        help="seconds of trotting after the stand-up (default: %(default)s)")
    add_gait_arguments(parser)
    parser.add_argument("--kp", type=float, default=None, metavar="NM_PER_RAD",
                        help="JOINT_PD stiffness for every joint (overrides the gait)")
    parser.add_argument("--kd", type=float, default=None, metavar="NM_S_PER_RAD",
                        help="JOINT_PD damping for every joint (overrides the gait)")
    parser.add_argument("--json", metavar="FILE", help="write the summary and the trajectory "
                        "(every 5th row) as JSON")
    parser.add_argument("--quiet", action="store_true", help="no progress display")
    add_view_arguments(parser)


def summary(traj):
    """Distance, speed, drift, link statistics of a trajectory (dict)."""
    sl = traj.trot_slice()
    p = traj.position()[max(0, sl.start - 1):sl.stop]
    return {
        "trot_seconds": traj.trot_seconds(),
        "forward_distance_m": traj.forward_distance_m(),
        "lateral_m": float(p[-1, 1] - p[0, 1]) if len(p) else 0.0,
        "average_speed_m_s": traj.average_speed_m_s(),
        "failed": traj.failed, "failure_reason": traj.failure_reason,
        "final_mode": traj.modes[-1] if traj.modes else None,
        "ground_truth": traj.has_ground_truth,
        "energy_j": traj.energy_j_total,
        "link": traj.link,
        "faults": traj.faults,
        "wall_s": traj.wall_s,
    }


def print_link(link, out=None):
    out = sys.stdout if out is None else out
    fw = link.get("firmware") or {}
    out.write("link: %d frames received, %d CRC errors, %d malformed, %d telemetry frames, "
              "%d dropped; %d frames sent, %d NACKs; firmware rx %s frames, %s CRC errors, "
              "%s seq gaps\n" % (
                  link.get("frames_rx", 0), link.get("crc_errors", 0), link.get("malformed", 0),
                  link.get("telemetry_frames", 0), link.get("telemetry_dropped", 0),
                  link.get("frames_tx", 0), link.get("nacks", 0), fw.get("rx_frames", "?"),
                  fw.get("rx_crc_errors", "?"), fw.get("rx_seq_gaps", "?")))


class ViewedSession:
    """A ``run_trot`` session that also publishes every controller period to a live view:
    the telemetry, the commanded velocity, the foot targets of the command just sent and
    the emulator's ground truth (``progress(callback)`` wraps the progress display).
    Everything else is the wrapped session's."""

    def __init__(self, session, view):
        self._session = session
        self._view = view
        self._targets = None

    def __getattr__(self, name):
        return getattr(self._session, name)

    def send(self, command):
        from host_sdk.scene import foot_targets_from_command

        self._targets = foot_targets_from_command(*command.to_wire())
        return self._session.send(command)

    def progress(self, progress):
        def callback(t_s, total_s, phase, row=None):
            progress(t_s, total_s, phase, row)
            if row is None:
                return
            commanded = {"vx": row["cmd"][0], "vy": row["cmd"][1], "yaw_rate": row["cmd"][2],
                         "foot_targets": self._targets}
            gt = None
            if math.isfinite(row["base_pos"][0]):
                gt = {"base_pos": row["base_pos"], "base_quat": row["base_quat"],
                      "base_lin_vel": row["base_vel"]}
            self._view.publish_telemetry(self._session.telemetry(), commanded=commanded,
                                         ground_truth=gt)
        return callback


def run(args):
    from host_sdk.paper_benchmarks.common import write_json
    from host_sdk.cli_cmds._sdk_common import DEFAULT_PORT, fail
    from host_sdk.errors import PupperError
    from host_sdk.locomotion import GaitParams, ProgressLine, open_session, run_trot
    from host_sdk.view import open_view_from_args

    view = None

    port = args.port or DEFAULT_PORT
    for name in ("vx", "vy", "yaw", "seconds"):
        v = getattr(args, name)
        if not math.isfinite(v) or (name == "seconds" and v <= 0):
            return fail(NAME, "--%s must be a %s number, got %r" % (
                name, "positive" if name == "seconds" else "finite", v))
    try:
        gait = GaitParams.load(args.gait) if args.gait else GaitParams()
        gains = {}
        if args.kp is not None:
            gains["kp_nm_per_rad"] = args.kp
        if args.kd is not None:
            gains["kd_nm_s_per_rad"] = args.kd
        progress = ProgressLine(enabled=not args.quiet)
        view = open_view_from_args(args)
        with open_session(port, realtime=args.realtime, firmware=args.firmware,
                          seed=args.seed, timeout_s=args.timeout) as session:
            driven = session if view is None else ViewedSession(session, view)
            traj = run_trot(driven, vx=args.vx, vy=args.vy, yaw=args.yaw,
                            seconds=args.seconds, mode=args.mode, gains=gains, gait=gait,
                            progress=progress if view is None else driven.progress(progress),
                            disarm_at_end=True)
        progress.done()
    except PupperError as e:
        return fail(NAME, e)
    finally:
        if view is not None:
            view.close()
    s = summary(traj)
    src = "ground truth" if s["ground_truth"] else "leg odometry"
    print("trot %.2f s (%s, %s): forward %.3f m, lateral %+.3f m, average %.3f m/s (%s)" % (
        s["trot_seconds"], session.kind, args.mode or gait.mode, s["forward_distance_m"],
        s["lateral_m"], s["average_speed_m_s"], src))
    print_link(s["link"])
    if s["failed"]:
        print("FAILED: %s" % s["failure_reason"])
    if args.json:
        d = dict(s, trajectory=traj.to_dict(every=5), port=port)
        write_json(args.json, d)
        print("report: %s" % args.json)
    return 1 if s["failed"] else 0
