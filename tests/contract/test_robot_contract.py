"""The robot contract: every plugin, through its controller, behaves the same.

Run against each plugin of ``conftest.PLUGINS`` (the sim in-process, the others against their
loopback emulators). Bounds on elapsed time are generous: they prove that nothing hangs, not
how fast anything is (docs/benchmarks.md has the numbers).
"""

import math
import re
import threading
import time

import numpy as np
import pytest

from wocfd import geometry
from wocfd.errors import (ConnectionLostError, DriverOperationError, DriverTimeoutError,
                          LimitViolation, RobotFaultError, StaleStateError)
from wocfd.plugins import RobotFault
from wocfd.safety import MotionSpeed

#: nothing a driver does on a fault or a lost connection may take longer than this (s)
BOUND_S = 10.0


def moved(pose, dx=0.0, dy=0.0, dz=0.0, rz=0.0):
    out = np.array(pose, dtype=float)
    out[:3, 3] += [dx, dy, dz]
    if rz:
        out[:3, :3] = out[:3, :3] @ geometry.rot_z(rz)
    return out


def requires(contract, *needs):
    for need in needs:
        if need == "wall_time_motion":
            if not contract.wall_time_motion:
                pytest.skip(f"{contract.name}: moves complete at once, nothing to interrupt")
        elif need not in contract.faults:
            pytest.skip(f"{contract.name}: no {need} switch")


def run_bounded(fn, bound_s=BOUND_S):
    """Run ``fn`` on a thread; return (result or exception, seconds); fail if it hangs."""
    box = {}

    def target():
        try:
            box["value"] = fn()
        except BaseException as err:  # noqa: BLE001 (handed back to the test)
            box["value"] = err

    t0 = time.monotonic()
    th = threading.Thread(target=target, daemon=True)
    th.start()
    th.join(bound_s * 2)
    assert not th.is_alive(), f"still blocked after {bound_s * 2:.0f} s"
    return box["value"], time.monotonic() - t0


def close_to(a, b, contract):
    dist, ang = geometry.pose_distance(a, b)
    return dist <= contract.repeatability_mm and ang <= contract.repeatability_rad


# --- connect, read, move ---------------------------------------------------------------------

def test_connect_and_read_the_pose(contract, robot):
    assert robot.connected
    pose = robot.flange_pose()
    assert pose.shape == (4, 4)
    r = pose[:3, :3]
    assert np.allclose(r.T @ r, np.eye(3), atol=1e-9) and np.linalg.det(r) > 0.0
    assert close_to(pose, contract.controller_pose(), contract)
    st = robot.state()
    assert st.fault is None and not st.moving
    assert robot.clock.now() - st.stamp <= contract.limits.max_state_age_s


def test_connect_and_close_are_idempotent(contract, robot):
    robot.connect()
    assert robot.connected
    robot.close()
    robot.close()
    assert not robot.connected
    with pytest.raises(DriverOperationError, match="not connected"):
        robot.flange_pose()
    robot.connect()
    assert close_to(robot.flange_pose(), contract.controller_pose(), contract)


def test_move_and_read_back(contract, robot):
    start = robot.flange_pose()
    target = moved(start, dx=25.0, dy=-15.0, dz=-10.0, rz=math.radians(10.0))
    reached = robot.move_linear(target)
    assert close_to(reached, target, contract)
    assert close_to(robot.flange_pose(), target, contract)
    assert close_to(contract.controller_pose(), target, contract)
    back = robot.move_linear(start, MotionSpeed(100.0, math.radians(30.0)))
    assert close_to(back, start, contract)


def test_zero_length_move(contract, robot):
    here = robot.flange_pose()
    assert close_to(robot.move_linear(here), here, contract)


def test_stop_when_idle_is_harmless(contract, robot):
    here = robot.flange_pose()
    robot.stop()
    robot.stop()
    assert close_to(robot.flange_pose(), here, contract)
    assert robot.state().fault is None


def test_stop_interrupts_a_move(contract, robot):
    requires(contract, "wall_time_motion")
    start = robot.flange_pose()
    target = moved(start, dy=100.0)
    timer = in_a_while(0.3, robot.stop)
    result, elapsed = run_bounded(lambda: robot.move_linear(target, contract.slow_speed))
    timer.cancel()
    assert isinstance(result, DriverOperationError), result
    assert re.search(contract.stopped_match, str(result)), result
    assert elapsed < BOUND_S
    here = robot.flange_pose()
    assert 0.5 < here[1, 3] - start[1, 3] < 99.5       # stopped on the way
    assert close_to(here, contract.controller_pose(), contract)
    assert not robot.state().moving


# --- faults ----------------------------------------------------------------------------------

@pytest.mark.parametrize("fault, reported", [
    ("protective_stop", RobotFault.PROTECTIVE_STOP),
    ("emergency_stop", RobotFault.EMERGENCY_STOP),
    ("program_stopped", RobotFault.PROGRAM_STOPPED),
])
def test_a_fault_is_reported_and_refuses_motion_without_sending(contract, robot, fault, reported):
    requires(contract, fault)
    target = moved(robot.flange_pose(), dz=-5.0)
    contract.set_fault(fault)
    deadline = time.monotonic() + BOUND_S
    while robot.state().fault is None:
        assert time.monotonic() < deadline, "the fault never showed in the state"
        time.sleep(0.01)
    assert robot.state().fault == reported
    with pytest.raises(RobotFaultError, match=reported.value):
        robot.flange_pose()
    before = contract.received()
    with pytest.raises(RobotFaultError, match=reported.value):
        robot.move_linear(target)
    assert contract.received() == before
    if contract.resumes_after_faults:
        contract.set_fault(fault, False)
        while robot.state().fault is not None:
            assert time.monotonic() < deadline, "the fault never cleared in the state"
            time.sleep(0.01)
        assert close_to(robot.move_linear(target), target, contract)


def in_a_while(seconds, fn, *args):
    """``fn(*args)`` on a timer thread; cancel the returned timer when the test is done
    with it, so that it cannot fire into the next test."""
    timer = threading.Timer(seconds, fn, args)
    timer.start()
    return timer


def test_protective_stop_during_a_move(contract, robot):
    requires(contract, "protective_stop", "wall_time_motion")
    start = robot.flange_pose()
    timer = in_a_while(0.3, contract.set_fault, "protective_stop")
    result, elapsed = run_bounded(lambda: robot.move_linear(moved(start, dy=100.0),
                                                            contract.slow_speed))
    timer.cancel()
    assert isinstance(result, RobotFaultError), result
    assert "protective stop" in str(result)
    assert elapsed < contract.fault_bound_s
    assert robot.state().fault == RobotFault.PROTECTIVE_STOP
    assert contract.controller_pose()[1, 3] - start[1, 3] < 99.5     # halted on the way


@pytest.mark.parametrize("loss", ["connection_lost", "controller_gone"])
def test_connection_lost_during_a_move_fails_in_bounded_time(contract, robot, loss):
    requires(contract, loss, "wall_time_motion")
    start = robot.flange_pose()
    lo, hi = contract.limits.envelope_min_mm, contract.limits.envelope_max_mm
    # towards the middle, so that moves interrupted one after another stay in the envelope
    dy = 100.0 if start[1, 3] < (lo[1] + hi[1]) / 2 else -100.0
    timer = in_a_while(0.3, contract.set_fault, loss)
    result, elapsed = run_bounded(lambda: robot.move_linear(moved(start, dy=dy),
                                                            contract.slow_speed))
    timer.cancel()
    assert isinstance(result, (ConnectionLostError, DriverTimeoutError)), result
    assert elapsed < contract.lost_bound_s
    result, elapsed = run_bounded(robot.stop)
    assert not isinstance(result, BaseException) and elapsed < BOUND_S
    result, elapsed = run_bounded(robot.close)
    assert not isinstance(result, BaseException) and elapsed < BOUND_S


def test_stale_state_refuses_motion_without_sending(contract, robot):
    requires(contract, "connection_lost")
    target = moved(robot.flange_pose(), dz=-5.0)
    contract.set_fault("connection_lost")
    contract.elapse(contract.limits.max_state_age_s + 0.3)
    before = contract.received()
    with pytest.raises((LimitViolation, StaleStateError, RobotFaultError, DriverOperationError)):
        robot.move_linear(target)
    # A streamed state (RTDE) goes stale; a polled one (Modbus, RAS) has no old sample to
    # refuse: the read itself gets no answer, which is a timeout.
    with pytest.raises((StaleStateError, RobotFaultError, DriverTimeoutError)):
        robot.flange_pose()
    assert contract.received() == before


def test_refused_connection(contract):
    robot = contract.unreachable_robot()
    if robot is None:
        pytest.skip(f"{contract.name}: no wire to refuse")
    result, elapsed = run_bounded(robot.connect)
    assert isinstance(result, ConnectionLostError), result
    assert "cannot connect" in str(result)
    assert elapsed < contract.refused_bound_s
    assert not robot.connected


def test_an_unresponsive_controller_times_out_and_is_used_again(contract, robot):
    requires(contract, "connection_lost")
    if not contract.reconnects_on_demand:
        pytest.skip(f"{contract.name}: does not reconnect by itself")
    contract.set_fault("connection_lost")
    result, elapsed = run_bounded(robot.flange_pose)
    assert isinstance(result, DriverTimeoutError) and "no reply" in str(result), result
    assert elapsed < contract.request_bound_s
    contract.reset()
    assert close_to(robot.flange_pose(), contract.controller_pose(), contract)


def _fails_once_gone(contract, robot):
    """The next pose read fails; for a streamed state, the first one after the last sample
    has aged (it polls)."""
    def first_failure():
        while True:
            robot.flange_pose()
            if not contract.streams_state:
                return "a polled state was read from a controller that is gone"
            time.sleep(0.01)
    result, elapsed = run_bounded(first_failure)
    assert isinstance(result, contract.lost_errors), result
    assert elapsed < contract.lost_bound_s


def test_a_controller_that_went_away_is_used_again_once_it_is_back(contract, robot):
    requires(contract, "controller_gone")
    robot.move_linear(moved(robot.flange_pose(), dx=10.0))
    contract.set_fault("controller_gone")
    _fails_once_gone(contract, robot)
    contract.reset()
    if not contract.reconnects_on_demand:
        run_bounded(robot.close)
        result, _ = run_bounded(robot.connect)
        assert not isinstance(result, BaseException), result
    target = moved(robot.flange_pose(), dx=10.0)
    assert close_to(robot.move_linear(target), target, contract)


def test_without_auto_reconnect_a_lost_link_stays_lost(contract):
    requires(contract, "controller_gone")
    robot = contract.robot_without_reconnect()
    if robot is None:
        pytest.skip(f"{contract.name}: no auto_reconnect option")
    contract.reset()
    robot.connect()
    try:
        contract.set_fault("controller_gone")
        _fails_once_gone(contract, robot)
        contract.reset()
        for _ in range(2):
            with pytest.raises(ConnectionLostError):
                robot.flange_pose()
    finally:
        robot.close()


def test_reconnect_after_the_controller_was_lost(contract, robot):
    requires(contract, "connection_lost")
    contract.set_fault("connection_lost")
    contract.elapse(contract.limits.max_state_age_s + 0.3)
    run_bounded(robot.close)
    contract.reset()
    result, elapsed = run_bounded(robot.connect)
    assert not isinstance(result, BaseException), result
    here = robot.flange_pose()
    assert close_to(here, contract.controller_pose(), contract)
    target = moved(here, dx=-10.0)
    assert close_to(robot.move_linear(target), target, contract)


# --- safety: refused before a single byte reaches the controller -----------------------------

def _refused(contract, robot, target, speed=None, match=""):
    start = robot.flange_pose()
    before = contract.received()
    with pytest.raises(LimitViolation, match=match):
        robot.move_linear(target, speed)
    assert contract.received() == before, "the controller heard from a refused move"
    assert close_to(robot.flange_pose(), start, contract)


def test_target_outside_the_envelope_is_refused(contract, robot):
    here = robot.flange_pose()
    hi = contract.limits.envelope_max_mm
    _refused(contract, robot, moved(here, dx=hi[0] - here[0, 3] + 20.0), match="envelope")


def test_step_beyond_the_maximum_is_refused(contract, robot):
    here = robot.flange_pose()
    lo, hi = contract.limits.envelope_min_mm, contract.limits.envelope_max_mm
    # inside the envelope, but further than one step
    target = here.copy()
    target[:3, 3] = [lo[0] + 5.0, hi[1] - 5.0, here[2, 3]]
    assert np.linalg.norm(target[:3, 3] - here[:3, 3]) > contract.limits.max_step_mm
    _refused(contract, robot, target, match="maximum step")


def test_rotation_beyond_the_maximum_is_refused(contract, robot):
    here = robot.flange_pose()
    _refused(contract, robot, moved(here, rz=contract.limits.max_step_rad + 0.1),
             match="maximum step")


def test_speed_beyond_the_limit_is_refused(contract, robot):
    here = robot.flange_pose()
    too_fast = MotionSpeed(contract.limits.max_speed_mm_s * 1.5, math.radians(10.0))
    _refused(contract, robot, moved(here, dx=5.0), too_fast, match="speed")
