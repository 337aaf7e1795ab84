"""The emulator's dyno scene is usable with the firmware in the loop, through the SDK
client: it can ARM (eleven parked C610s beside the actuator under test) and a TORQUE
command drives the dyno shaft."""
import pytest

from firmware_py import robot as robot_desc
from host_sdk import TorqueCommand
from protocol import schema
from sim_hil.runner import Emulator
from sim_hil.sdk_port import lockstep_client


@pytest.mark.parametrize("firmware", ["cpython", "micropython"])
def test_dyno_scene_arms_and_a_torque_command_drives_the_shaft(firmware):
    emu = Emulator(scene="dyno", link="queue", firmware=firmware, seed=4)
    with lockstep_client(emu) as robot:
        nacks = []
        robot.on_event(lambda ev: nacks.append(ev) if ev["type"] == "NACK" else None)
        robot.arm()                         # raises CommandRejected on a NACK
        emu.plant.set_load_free()
        tau = [0.0] * robot_desc.NUM_JOINTS
        tau[0] = 0.3                        # Nm at joint 0 (the actuator under test)
        command = TorqueCommand(tau=tau)
        for _ in range(300):
            robot.send(command)
            robot.transport.clock.sleep(0.001)
        st = emu.plant.state()
        assert emu.mode_name == "TORQUE"
        # joint-side speed of the shaft: driven positive by the positive joint torque
        assert st.dq[0] > 1.0, st.dq[0]
        assert robot.telemetry().dq[0] > 1.0
        # the parked controllers keep reporting: no lost feedback, no fault on their joints
        # (joint 0 itself runs into its position limit with the load free: that is expected)
        assert not nacks, nacks
        lost = [n for n, _ in schema.STATUS_BITS].index("FEEDBACK_LOST")
        assert all(f["joint"] == 0 and f["code"] != lost for f in robot.faults), robot.faults
        assert emu.status & schema.STATUS_ARMED
