"""Drivers that stop when in doubt (issue 11, items 4-5), against their emulators: each test is
named after the behaviour that failed before its fix."""

import math
import time

import pytest

from test_itri7a6 import offset, robot_for as itri_robot_for, start as itri_start, verbs
from test_modbus import robot_for as modbus_robot_for, start as modbus_start
from wocfd.drivers.itri7a6 import RasDialect
from wocfd.errors import DriverTimeoutError, RobotFaultError
from wocfd.safety import MotionSpeed
from wocfd.sim.scene import default_scene
from wocfd.sim.world import SimWorld

SLOW = MotionSpeed(50.0, math.radians(20.0))


@pytest.fixture
def world():
    return SimWorld(default_scene())


# --- ITRI -------------------------------------------------------------------------------------

def test_itri_movl_without_an_acknowledgement_is_stopped(world):
    with itri_start(world, time_scale=1.0) as emu, itri_robot_for(emu) as robot:
        start = robot.flange_pose()
        emu.faults.silent_verbs = frozenset({"MOVL"})
        with pytest.raises(DriverTimeoutError):
            robot.move_linear(offset(start, dx=150.0), SLOW)
        emu.faults.silent_verbs = frozenset()
        history = verbs(emu)
        assert "STOP" in history[history.index("MOVL"):], history[-10:]
        moved = world.reported_pose()[0, 3] - start[0, 3]
        time.sleep(0.5)
        assert world.reported_pose()[0, 3] - start[0, 3] == pytest.approx(moved, abs=0.5), \
            "the robot kept moving after the failed MOVL"
        assert moved < 100.0


@pytest.mark.parametrize("switch", ["protective_stop", "emergency_stop"])
def test_itri_refusals_7_and_8_are_robot_faults(world, switch):
    # a dialect that does not know the fault run statuses: the MOVL refusal must say it
    with itri_start(world) as emu, itri_robot_for(
            emu, dialect={"run_status_idle": [0, 2, 3], "run_status_protective_stop": [92],
                          "run_status_emergency_stop": [93]}) as robot:
        start = robot.flange_pose()
        setattr(world.faults, switch, True)
        with pytest.raises(RobotFaultError):
            robot.move_linear(offset(start, dx=5.0), SLOW)


def test_itri_unreachable_codes_are_the_documented_ones():
    d = RasDialect()
    assert d.unreachable_error_codes == (3,) and set(d.fault_error_codes) == {7, 8}


# --- Modbus -----------------------------------------------------------------------------------

def test_modbus_move_not_acknowledged_is_disarmed_with_stop(world):
    with modbus_start(world, time_scale=1.0) as emu, \
            modbus_robot_for(emu, ack_timeout_s=0.3) as robot:
        start = robot.flange_pose()
        emu.faults.ignore_commands = True
        with pytest.raises(DriverTimeoutError, match="not acknowledged"):
            robot.move_linear(offset(start, dx=100.0), SLOW)
        assert emu.image[emu.map.address("cmd_code")] == 2, "the MOVE stays armed"
        # a controller program that restarts and wrongly takes 0 as its last sequence number
        emu.faults.ignore_commands = False
        emu.restart_program(last_seq=0)
        time.sleep(0.5)
        assert abs(world.reported_pose()[0, 3] - start[0, 3]) < 0.5, "the failed move ran"


def test_modbus_controller_halts_a_move_when_wocfds_heartbeat_stops(world):
    import threading
    from wocfd.errors import DriverOperationError
    with modbus_start(world, time_scale=1.0, wocfd_heartbeat_address=20,
                      wocfd_heartbeat_timeout_s=0.3) as emu, \
            modbus_robot_for(emu, wocfd_heartbeat_address=20) as robot:
        robot.state()
        first = emu.image[20]
        time.sleep(0.15)
        robot.state()
        assert emu.image[20] != first, "wocfd's heartbeat register does not count"
        start = robot.flange_pose()
        threading.Timer(0.4, setattr, (robot, "_send_beat", lambda: None)).start()  # wocfd hangs
        t0 = time.monotonic()
        with pytest.raises(DriverOperationError, match="stopped before the target"):
            robot.move_linear(offset(start, dx=150.0), SLOW)
        assert time.monotonic() - t0 < 1.5
        assert world.reported_pose()[0, 3] - start[0, 3] < 100.0
