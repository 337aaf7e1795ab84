"""The trot planner: the paper's reference controller (StanfordQuadruped's Pupper
controller) rebuilt as pure-Python, deterministic, robot-agnostic parts.

    from host_sdk.planner import TrotPlanner, MotionCommand
    planner = TrotPlanner()                       # PlannerConfig() defaults, dt 0.01 s
    out = planner.step(MotionCommand(vx=0.3))     # every dt_s
    out.foot_positions, out.foot_velocities       # CARTESIAN_IMPEDANCE r_ref, v_ref (4x3)
    planner.joint_targets()                       # JOINT_PD q_ref, dq_ref (12 each)

Modules: ``config`` (GaitConfig, PlannerConfig, RobotGeometry, errors), ``gait`` (contact
schedule as pure functions of the tick), ``stance``, ``swing``, ``ik`` (the firmware's IK
plus workspace and joint-limit clamping), ``trot`` (TrotPlanner, MotionCommand, PlannerOutput).
"""
from host_sdk.planner.config import (GaitConfig, PlannerConfig, PlannerConfigError,
                                     RobotGeometry, UnreachableTarget)
from host_sdk.planner.gait import Gait
from host_sdk.planner.trot import (CartesianTargets, JointTargets, MotionCommand,
                                   PlannerOutput, TrotPlanner)

__all__ = ["GaitConfig", "PlannerConfig", "PlannerConfigError", "RobotGeometry",
           "UnreachableTarget", "Gait", "CartesianTargets", "JointTargets", "MotionCommand",
           "PlannerOutput", "TrotPlanner"]
