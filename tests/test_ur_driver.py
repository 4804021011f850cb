"""The ur_rtde driver: its unit conversions, and what only a UR does (the contract suite in
tests/contract covers what every robot plugin does)."""

import math
import threading
import time

import numpy as np
import pytest

from polling import wait_for
from wocfd import geometry
from wocfd.errors import (ConfigError, ConnectionLostError, DriverInitializationError,
                          DriverTimeoutError, RobotFaultError, UnreachableError)
from wocfd.plugins import ROBOT_GROUP, RobotFault, create_plugin, load_plugin
from wocfd.safety import MotionSpeed, SafetyLimits
from wocfd.drivers.ur import (ControllerClock, UrRobot, fault_from_status, movel_duration,
                              movel_speed, pose_from_ur, pose_to_ur)
from wocfd.sim.ur.control import UrEmulatorProcess

HOST = "127.0.0.23"
SLOW = MotionSpeed(10.0, math.radians(2.0))


def moved(pose, dx=0.0, dy=0.0, dz=0.0):
    out = np.array(pose, dtype=float)
    out[:3, 3] += [dx, dy, dz]
    return out


# --- pure functions --------------------------------------------------------------------------

def test_pose_conversion_round_trip_and_units():
    rng = np.random.default_rng(4)
    for _ in range(50):
        rotvec = rng.normal(size=3)
        rotvec *= rng.uniform(0.0, math.pi) / np.linalg.norm(rotvec)
        pose = geometry.pose_from_xyz_rotvec(rng.uniform(-900, 900, 3), rotvec)
        ur = pose_to_ur(pose)
        assert np.allclose(ur[:3], pose[:3, 3] / 1000.0)
        back = pose_from_ur(ur)
        dist, ang = geometry.pose_distance(back, pose)
        assert dist < 1e-9 and ang < 1e-9
    # near pi the rotation vector may flip sign: the rotation is what must survive
    flip = geometry.pose_from_xyz_rotvec([400.0, 0.0, 300.0], [math.pi, 0.0, 0.0])
    assert geometry.pose_distance(pose_from_ur([0.4, 0.0, 0.3, -math.pi, 0.0, 0.0]), flip)[1] \
        < 1e-12


def test_malformed_pose_from_the_controller_is_an_error():
    with pytest.raises(Exception, match="malformed pose"):
        pose_from_ur([0.0, 0.0, float("nan"), 0.0, 0.0, 0.0])
    with pytest.raises(Exception, match="malformed pose"):
        pose_from_ur([0.0] * 5)


def test_movel_speed_keeps_both_flange_limits():
    """Under URScript's movel model (orientation speed k * v, the longer part sets the time) the
    chosen tool speed never exceeds either limit."""
    rng = np.random.default_rng(7)
    k = 4.0
    for _ in range(500):
        step_mm = rng.choice([0.0, rng.uniform(0.0, 1.0), rng.uniform(0.0, 300.0)])
        step_rad = rng.choice([0.0, rng.uniform(0.0, 0.01), rng.uniform(0.0, 2.0)])
        if step_mm == 0.0 and step_rad == 0.0:
            continue
        limit = MotionSpeed(rng.uniform(1.0, 250.0), rng.uniform(0.01, 1.0))
        v = movel_speed(step_mm, step_rad, limit, k)
        t = max(step_mm / 1000.0 / v, step_rad / (k * v))
        assert step_mm / t <= limit.linear_mm_s * (1 + 1e-9)
        assert step_rad / t <= limit.angular_rad_s * (1 + 1e-9)
        assert 0.0 < v <= 3.0
    # pure translation runs at the linear limit
    assert movel_speed(100.0, 0.0, MotionSpeed(200.0, 0.1), k) == pytest.approx(0.2)
    assert movel_duration(100.0, 0.0, 0.2, 0.5, k) == pytest.approx(0.5 + 0.4)


def test_fault_from_status():
    normal = (1, 7, 2)
    assert fault_from_status(*normal) == (None, "")
    assert fault_from_status(1 << 2, 7, 4)[0] == RobotFault.PROTECTIVE_STOP
    assert fault_from_status(1 << 4, 7, 2)[0] == RobotFault.PROTECTIVE_STOP     # safeguard
    assert fault_from_status((1 << 6) | (1 << 7), 3, 1)[0] == RobotFault.EMERGENCY_STOP
    assert fault_from_status(1 << 5, 7, 2)[0] == RobotFault.EMERGENCY_STOP      # system e-stop
    assert fault_from_status(1 << 9, 7, 2)[0] == RobotFault.CONTROLLER_ERROR
    assert fault_from_status(1, 3, 2) == (RobotFault.CONTROLLER_ERROR,
                                          "robot mode is power off, not running")
    assert fault_from_status(1, 7, 1) == (RobotFault.PROGRAM_STOPPED,
                                          "the control program is stopped")


def test_controller_clock_stamps_arrival_and_ages_a_frozen_stream():
    cc = ControllerClock()
    # controller time 100 s arrives at local 5.0 s, then one package every 2 ms, read late
    assert cc.stamp(100.0, 5.0) == pytest.approx(5.0)
    assert cc.stamp(100.002, 5.0021) == pytest.approx(5.0020)
    # a sample looked at 0.3 s late keeps the stamp of its arrival, not of the read
    assert cc.stamp(100.004, 5.3) == pytest.approx(5.004, abs=1e-3)
    # the stream stops: the same package ages with the local clock
    assert 10.0 - cc.stamp(100.004, 10.0) > 4.9
    # the controller restarts (its time goes back): start afresh
    assert cc.stamp(1.0, 11.0) == pytest.approx(11.0)
    for stamp_is in (cc.stamp(1.0 + i * 0.002, 11.0 + i * 0.002) for i in range(1, 100)):
        assert stamp_is <= 11.0 + 0.2


def test_constructor_validates_options():
    with pytest.raises(ValueError, match="host"):
        UrRobot(host="")
    with pytest.raises(ValueError, match="remote_control mode only"):
        UrRobot(host="127.0.0.23", mode="external_control", handback_program="x.urp")
    with pytest.raises(ValueError, match="lost_after_s"):
        UrRobot(host="127.0.0.23", lost_after_s=0.0)


def test_plugin_is_built_from_a_config_block():
    assert load_plugin(ROBOT_GROUP, "ur_rtde") is UrRobot
    robot = create_plugin(ROBOT_GROUP, {"driver": "ur_rtde", "host": "127.0.0.23",
                                        "mode": "external_control", "acceleration_mm_s2": 300},
                          file="wocfd.yaml", key="robot", limits=SafetyLimits(max_step_mm=50.0))
    assert robot.mode == "external_control" and robot.acceleration_m_s2 == 0.3
    assert robot.gate.limits.max_step_mm == 50.0
    with pytest.raises(ConfigError, match="robot.mode: must be one of"):
        create_plugin(ROBOT_GROUP, {"driver": "ur_rtde", "host": "h", "mode": "remote"},
                      file="wocfd.yaml", key="robot")


# --- against the emulator --------------------------------------------------------------------

@pytest.fixture(scope="module")
def emulator():
    with UrEmulatorProcess(HOST, time_scale=10.0) as emu:
        yield emu


@pytest.fixture
def ctl(emulator):
    emulator.control.reset()
    yield emulator.control
    emulator.control.reset()
    emulator.control.tcp_offset([0.0] * 6)
    emulator.control.time_scale(10.0)


def controller_flange(ctl):
    return np.array(ctl.status()["base_T_flange"])


def test_a_controller_tcp_does_not_change_the_flange_pose(ctl):
    offset = [0.01, -0.02, 0.15, 0.0, 0.0, math.radians(30.0)]
    ctl.tcp_offset(offset)
    with UrRobot(host=HOST) as robot:
        flange = robot.flange_pose()
        assert geometry.pose_distance(flange, controller_flange(ctl))[0] < 1e-4
        target = moved(flange, dx=15.0, dz=-10.0)
        robot.move_linear(target)
        assert geometry.pose_distance(controller_flange(ctl), target)[0] < 1e-4
        # the controller moved its TCP: flange @ offset
        tcp = geometry.pose_from_xyz_rotvec(np.array(ctl.status()["tcp_pose"][:3]) * 1000.0,
                                            ctl.status()["tcp_pose"][3:])
        flange_T_tcp = geometry.pose_from_xyz_rotvec(np.array(offset[:3]) * 1000.0, offset[3:])
        assert geometry.pose_distance(tcp, target @ flange_T_tcp)[0] < 1e-4


def test_close_stops_the_control_script(ctl):
    robot = UrRobot(host=HOST)
    robot.connect()
    assert ctl.status()["script_running"]
    robot.close()
    st = ctl.status()
    assert not st["script_running"] and st["runtime_state"] == "STOPPED"


def test_close_hands_the_robot_back_to_a_program(ctl):
    robot = UrRobot(host=HOST, handback_program="wocfd_handback.urp")
    robot.connect()
    robot.move_linear(moved(robot.flange_pose(), dz=-5.0))
    mark = ctl.last_event()
    robot.close()
    st = ctl.status()
    assert st["playing_program"] == "wocfd_handback.urp" and st["runtime_state"] == "PLAYING"
    said = [e.get("command") or e.get("event") for e in ctl.events(mark)
            if e.get("port") in ("dashboard", "script")]
    assert said.index("stop_script") < said.index("load wocfd_handback.urp") < said.index("play")


def test_a_missing_handback_program_is_logged_not_raised(ctl, caplog):
    robot = UrRobot(host=HOST, handback_program="not_on_the_robot.urp")
    robot.connect()
    robot.close()
    assert not robot.connected
    assert "handing the robot back failed" in caplog.text
    assert ctl.status()["runtime_state"] == "STOPPED"


def test_local_control_is_a_clear_error(ctl):
    ctl.fault("remote_control_off")
    robot = UrRobot(host=HOST)
    with pytest.raises(DriverInitializationError, match="remote control"):
        robot.connect()
    assert not robot.connected


def test_a_protective_stop_refuses_connect_at_once(ctl):
    ctl.fault("protective_stop")
    robot = UrRobot(host=HOST)
    t0 = time.monotonic()
    with pytest.raises(RobotFaultError, match="protective stop"):
        robot.connect()
    assert time.monotonic() - t0 < 2.0    # ur_rtde itself would wait 5 s for the program
    assert ctl.status()["received"]["script"] == 0 or not ctl.status()["script_running"]


@pytest.mark.parametrize("fault, reported", [("emergency_stop", "emergency stop"),
                                             ("program_stopped", "program stopped")])
def test_a_fault_during_a_move(ctl, fault, reported):
    with UrRobot(host=HOST) as robot:
        start = robot.flange_pose()
        threading.Timer(0.3, ctl.fault, (fault,)).start()
        t0 = time.monotonic()
        with pytest.raises(RobotFaultError, match=reported):
            robot.move_linear(moved(start, dy=100.0), SLOW)
        assert time.monotonic() - t0 < 3.0
        assert not ctl.status()["moving"]


def test_dropped_connection_during_a_move(ctl):
    """The driver cannot send a stop over a link that is gone; the control script's RTDE
    watchdog, which the driver armed and fed, stops the program and the move instead."""
    robot = UrRobot(host=HOST)
    robot.connect()
    start = robot.flange_pose()
    since = ctl.last_event()
    threading.Timer(0.3, ctl.fault, ("controller_lost", True, "drop")).start()
    t0 = time.monotonic()
    with pytest.raises(ConnectionLostError):
        robot.move_linear(moved(start, dy=100.0), SLOW)
    assert time.monotonic() - t0 < 3.0
    assert robot.state().fault == RobotFault.CONNECTION_LOST
    wait_for(lambda: not ctl.status()["moving"], timeout_s=2.0, what="the robot stopped")
    events = ctl.events(since)
    [dropped] = [e["seq"] for e in events if e.get("event") == "fault" and e["on"]]
    [stopped] = [e for e in events if e.get("event") == "watchdog"]
    assert stopped["seq"] > dropped and stopped["silent_s"] < 0.55    # 1 / 2 Hz, one cycle late
    halted = [e for e in events if e.get("event") == "halted"]
    assert halted and not any(e.get("event") == "arrived" for e in events)
    t0 = time.monotonic()
    robot.close()
    assert time.monotonic() - t0 < 6.0


def test_the_watchdog_is_fed_while_the_driver_holds_the_robot(ctl):
    """Armed at connect (2 Hz in remote_control) and fed by the driver's own thread: idle for
    many periods, the program keeps running and the next move is an ordinary move."""
    since = ctl.last_event()
    with UrRobot(host=HOST) as robot:
        [armed] = [e for e in ctl.events(since) if e.get("event") == "set_watchdog"]
        assert armed["min_frequency"] == 2.0 and armed["variable"] == "input_int_register_0"
        time.sleep(2.0)                                     # four periods without a command
        assert ctl.status()["script_running"]
        start = robot.flange_pose()
        robot.move_linear(moved(start, dx=5.0))
        assert robot.flange_pose()[0, 3] == pytest.approx(start[0, 3] + 5.0, abs=1e-6)
    assert not any(e.get("event") == "watchdog" for e in ctl.events(since))


def test_watchdog_defaults_and_bounds():
    assert UrRobot(host=HOST).watchdog_hz == 2.0
    # the UR program goes on after the External Control node: no watchdog left armed for it
    assert UrRobot(host=HOST, mode="external_control").watchdog_hz == 0.0
    assert UrRobot(host=HOST, watchdog_hz=0).watchdog_hz == 0.0
    with pytest.raises(ValueError, match="watchdog_hz"):
        UrRobot(host=HOST, watchdog_hz=-1.0)


def test_a_move_past_its_deadline_is_stopped(ctl):
    ctl.time_scale(0.05)        # the robot moves 20x slower than the driver expects
    with UrRobot(host=HOST, move_timeout_margin_s=0.2) as robot:
        start = robot.flange_pose()
        t0 = time.monotonic()
        with pytest.raises(DriverTimeoutError, match="did not finish"):
            robot.move_linear(moved(start, dx=20.0))
        assert time.monotonic() - t0 < 5.0
        assert not ctl.status()["moving"]
        here = robot.flange_pose()
        assert 0.0 < here[0, 3] - start[0, 3] < 20.0


def test_external_control_hands_over_and_back():
    host = "127.0.0.24"
    with UrEmulatorProcess(host, time_scale=10.0) as emu:
        for _attempt in range(2):      # a second session must find the URCap port free again
            robot = UrRobot(host=host, mode="external_control", external_control_wait_s=10.0)
            # wocfd listens for the URCap (the daemon stays responsive while it waits), then
            # the operator presses Play and the External Control node fetches the script
            connecting = threading.Thread(target=robot.connect)
            connecting.start()
            time.sleep(0.2)
            assert emu.control.pendant("play", "wocfd_external_control.urp") == \
                "Starting program"
            connecting.join(10.0)
            assert robot.connected
            st = emu.control.status()
            assert st["script_running"] and st["script_source"] == "external control"
            target = moved(robot.flange_pose(), dz=-5.0)
            robot.move_linear(target)
            robot.close()
            # the script's end reaches the status a tick later, later still on a loaded machine
            wait_for(lambda: not emu.control.status()["script_running"], 3.0,
                     "the control script ended")
            st = emu.control.status()
            assert st["playing_program"] == "after External Control node"
            assert st["runtime_state"] == "PLAYING"
            assert st["received"]["script"] == 0       # nothing uploaded on the script port
            emu.control.pendant("stop")


def test_external_control_gives_up_when_nobody_presses_play():
    host = "127.0.0.24"
    with UrEmulatorProcess(host, time_scale=10.0):
        robot = UrRobot(host=host, mode="external_control", external_control_wait_s=0.5)
        t0 = time.monotonic()
        with pytest.raises(DriverTimeoutError, match="External Control node"):
            robot.connect()
        assert time.monotonic() - t0 < 4.0
        assert not robot.connected


def test_play_without_wocfd_listening_fails_on_the_robot(ctl):
    assert ctl.pendant("play", "wocfd_external_control.urp") == "Starting program"
    deadline = time.monotonic() + 10.0
    while not ctl.status()["popups"]:
        assert time.monotonic() < deadline
        time.sleep(0.05)
    assert "could not connect" in ctl.status()["popups"][-1]
    assert ctl.status()["runtime_state"] == "STOPPED"


def test_a_playing_program_is_stopped_through_the_dashboard_first(ctl):
    # a previous control script left output_int_register_0 at "ready": ur_rtde alone would
    # send its stop command into the void and wait 300 s in its constructor
    with UrRobot(host=HOST):
        pass
    assert ctl.pendant("play", "wocfd_handback.urp") == "Starting program"
    robot = UrRobot(host=HOST)
    t0 = time.monotonic()
    robot.connect()
    assert time.monotonic() - t0 < 2.0
    st = ctl.status()
    assert st["script_running"] and st["playing_program"] is None
    robot.close()


def test_external_control_refuses_when_a_program_is_playing(ctl):
    ctl.pendant("play", "wocfd_handback.urp")
    robot = UrRobot(host=HOST, mode="external_control")
    with pytest.raises(Exception, match="already playing"):
        robot.connect()
    assert ctl.status()["playing_program"] == "wocfd_handback.urp"


def test_an_unreachable_target_is_refused_before_the_robot_moves(ctl):
    # (750, 0, 400) mm passes the default safety gate but is out of the 7A6's reach
    with UrRobot(host=HOST) as robot:
        start = robot.flange_pose()
        with pytest.raises(UnreachableError, match="out of reach"):
            robot.move_linear(moved(start, dx=300.0))
        st = ctl.status()
        assert st["script_running"] and not st["moving"] and not st["popups"]
        assert geometry.pose_distance(robot.flange_pose(), start)[0] < 1e-6
        robot.move_linear(moved(start, dx=10.0))         # and the robot is still usable
        robot.move_linear(start)


def test_without_the_reach_check_the_robot_halts_its_program(ctl):
    with UrRobot(host=HOST, check_reach=False) as robot:
        start = robot.flange_pose()
        with pytest.raises(RobotFaultError, match="runtime error on the robot"):
            robot.move_linear(moved(start, dx=300.0))
        assert "out of reach" in ctl.status()["popups"][-1]
