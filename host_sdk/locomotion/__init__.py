"""Stand up and trot: the locomotion driver shared by ``pupper trot``, ``pupper demo``,
``pupper teleop`` and the paper's benchmarks (``host_sdk.paper_benchmarks``).

    from host_sdk.locomotion import open_session, run_trot, GaitParams
    with open_session("sim") as session:            # lockstep emulator, firmware in the loop
        traj = run_trot(session, vx=0.4, seconds=5.0)
    print(traj.forward_distance_m(), traj.average_speed_m_s())

One module per concern:

- ``gait``: ``GaitParams``, everything a gait is (planner parameters, command gains, the
  driver's settings), validated, and its JSON form;
- ``session``: ``open_session`` and ``Session``, a connected ``host_sdk.Pupper`` on its
  transport's clock (the emulator in lockstep, or a robot / the real-time emulator on the
  wall clock);
- ``driver``: ``run_trot`` (arm, stand up, trot with the planner) and ``command_for`` (the
  firmware command of a planner output);
- ``trajectory``: ``Trajectory`` (what a run recorded: time, commands, telemetry, leg
  odometry and, in the emulator, ground truth and energy) and ``LegOdometry``;
- ``progress``: ``ProgressLine``, the command line's progress display.
"""
from host_sdk.locomotion.driver import (CONTROL_MODES, NUM_JOINTS, command_for, fall_monitor,
                                        run_trot, stand_up_pose)
from host_sdk.locomotion.gait import MODES, GaitParams, LocomotionError
from host_sdk.locomotion.progress import ProgressLine
from host_sdk.locomotion.session import Sample, Session, is_sim_port, open_session
from host_sdk.locomotion.trajectory import (PHASE_STAND, PHASE_TROT, LegOdometry, Trajectory,
                                            roll_pitch_yaw, wrap_angle)

__all__ = ["CONTROL_MODES", "MODES", "NUM_JOINTS", "PHASE_STAND", "PHASE_TROT", "GaitParams",
           "LegOdometry", "LocomotionError", "ProgressLine", "Sample", "Session",
           "Trajectory", "command_for", "fall_monitor", "is_sim_port", "open_session",
           "roll_pitch_yaw", "run_trot", "stand_up_pose", "wrap_angle"]
