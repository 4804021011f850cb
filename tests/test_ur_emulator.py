"""The UR controller emulator against the real ur_rtde 1.6.5 client library (no wocfd driver)."""

import math
import time

import numpy as np
import pytest

import dashboard_client
import rtde_control
import rtde_receive
from polling import wait_for
from wocfd import geometry
from wocfd.sim.ur.control import UrEmulatorProcess

HOST = "127.0.0.21"
Control = rtde_control.RTDEControlInterface


@pytest.fixture(scope="module")
def emulator():
    with UrEmulatorProcess(HOST, time_scale=10.0) as emu:
        yield emu


@pytest.fixture(scope="module")
def receive(emulator):
    r = rtde_receive.RTDEReceiveInterface(HOST)
    yield r
    r.disconnect()


@pytest.fixture(scope="module")
def control(emulator):
    c = Control(HOST)
    yield c
    c.disconnect()


@pytest.fixture(autouse=True)
def _healthy(emulator, control):
    """Every test starts with the control script running and no fault."""
    emulator.control.reset()
    st = emulator.control.status()
    if st["runtime_state"] == "PAUSED":
        emulator.control.pendant("play")          # resume after a protective stop
    elif not st["script_running"]:
        control.reuploadScript()                  # a dashboard test stopped it
    wait_for(control.isProgramRunning)
    yield
    emulator.control.reset()


def caught_up(receive, emulator):
    """Wait until the receive stream carries a sample the controller took after this moment
    (what the controller did before is in it)."""
    now = emulator.control.status()["timestamp"]
    wait_for(lambda: receive.getTimestamp() >= now, what="the stream caught up")


def _rotation_close(a, b, tol=1e-9):
    ra = geometry.rotvec_to_matrix(a[3:])
    rb = geometry.rotvec_to_matrix(b[3:])
    return geometry.rotation_between(ra, rb) < tol


def test_constructors_connect_and_run_the_script(receive, control, emulator):
    assert receive.isConnected() and control.isConnected()
    assert control.isProgramRunning()
    st = emulator.control.status()
    assert st["script_running"] and st["script_source"] == "script port"
    assert st["runtime_state"] == "PLAYING"


def test_blocking_movel_ends_exactly_on_the_target(receive, control, emulator):
    start = receive.getActualTCPPose()
    target = list(start)
    target[0] += 0.03
    target[2] -= 0.02
    world_before = emulator.control.status()["world_time_s"]
    assert control.moveL(target, 0.25, 1.2)
    caught_up(receive, emulator)      # the receive interface streams on its own connection
    reached = receive.getActualTCPPose()
    assert np.allclose(reached[:3], target[:3], atol=1e-12)
    assert _rotation_close(reached, target)
    assert control.isSteady()
    # the world's clock advanced by the whole robot time, not the scaled wall time
    robot_time = emulator.control.status()["world_time_s"] - world_before
    assert robot_time >= math.hypot(0.03, 0.02) / 0.25


def test_async_movel_reports_progress_and_stopl_stops_it(receive, control, emulator):
    start = receive.getActualTCPPose()
    target = list(start)
    target[1] += 0.15
    before = control.getAsyncOperationProgressEx()
    assert control.moveL(target, 0.05, 1.2, True)     # 3 s robot time = 0.3 s wall
    wait_for(lambda: control.getAsyncOperationProgressEx().operationId()
             != before.operationId(), what="a new async operation")
    assert control.getAsyncOperationProgressEx().isAsyncOperationRunning()
    wait_for(lambda: receive.getActualTCPPose()[1] >= start[1] + 0.01,   # streams mid-move
             what="the pose moving")
    assert not control.isSteady()
    control.stopL(2.0)
    stopped = emulator.control.status()["tcp_pose"]  # stopL has returned: the robot is still
    assert start[1] + 0.01 <= stopped[1] < target[1] - 0.01
    assert not control.getAsyncOperationProgressEx().isAsyncOperationRunning()
    assert control.getAsyncOperationProgress() < 0
    caught_up(receive, emulator)
    assert receive.getActualTCPPose() == stopped
    caught_up(receive, emulator)                     # and stays still
    assert receive.getActualTCPPose() == stopped
    assert control.isSteady()


def test_set_tcp_moves_the_reported_tcp_along_the_tool_axis(receive, control, emulator):
    flange = receive.getActualTCPPose()       # TCP = flange, tool z points down
    try:
        assert control.setTcp([0.0, 0.0, 0.1, 0.0, 0.0, 0.0])
        assert control.getTCPOffset() == pytest.approx([0.0, 0.0, 0.1, 0.0, 0.0, 0.0])
        caught_up(receive, emulator)
        tcp = receive.getActualTCPPose()
        assert tcp[2] == pytest.approx(flange[2] - 0.1, abs=1e-12)
        assert tcp[:2] == pytest.approx(flange[:2], abs=1e-12)
    finally:
        control.setTcp([0.0] * 6)
    caught_up(receive, emulator)
    assert receive.getActualTCPPose() == pytest.approx(flange, abs=1e-12)


def test_flange_pose_getter(receive, control):
    # a realtime command: each call returns at once what the registers hold, so the first
    # one returns stale values (the pitfall); the flange pose arrives a cycle or two later
    control.getActualToolFlangePose()
    wait_for(lambda: control.getActualToolFlangePose() == pytest.approx(
        receive.getActualTCPPose(), abs=1e-12), what="the flange pose in the registers")


def test_a_second_control_interface_is_refused_in_use(control):
    with pytest.raises(RuntimeError, match="already in use"):
        Control(HOST)
    assert control.isProgramRunning()


def test_protective_stop_shows_and_refuses_motion(receive, control, emulator):
    emulator.control.fault("protective_stop")
    caught_up(receive, emulator)
    assert receive.isProtectiveStopped()
    assert receive.getSafetyStatusBits() & (1 << 2)
    target = receive.getActualTCPPose()
    target[2] -= 0.01
    n = emulator.control.status()["commands_received"]
    assert not control.moveL(target)
    assert emulator.control.status()["commands_received"] == n
    assert emulator.control.status()["moving"] is False


def test_dashboard_loads_and_plays_a_program(emulator):
    d = dashboard_client.DashboardClient(HOST)
    d.connect()
    try:
        assert d.polyscopeVersion() == "5.11.1.108318"
        assert d.isInRemoteControl()
        d.loadURP("wocfd_handback.urp")
        d.play()
        assert "PLAYING" in d.programState()
        with pytest.raises(RuntimeError, match="File not found"):
            d.loadURP("no_such_program.urp")
        d.stop()
    finally:
        d.disconnect()


def test_remote_control_off_refuses_the_control_interface():
    host = "127.0.0.26"
    with UrEmulatorProcess(host) as emu:
        emu.control.fault("remote_control_off")
        with pytest.raises(RuntimeError, match="remote control"):
            Control(host)
        assert emu.control.status()["received"]["script"] == 0


def test_upper_range_registers():
    host = "127.0.0.27"
    with UrEmulatorProcess(host, time_scale=10.0) as emu:
        c = Control(host, -1.0, Control.FLAG_UPLOAD_SCRIPT | Control.FLAG_UPPER_RANGE_REGISTERS)
        r = rtde_receive.RTDEReceiveInterface(host)
        try:
            target = r.getActualTCPPose()
            target[2] -= 0.01
            assert c.moveL(target)
            caught_up(r, emu)
            assert r.getActualTCPPose()[2] == pytest.approx(target[2], abs=1e-12)
            program = [e for e in emu.control.events() if e.get("event") == "program"][-1]
            assert program["int_offset"] == 24 and program["float_offset"] == 24
        finally:
            c.disconnect()
            r.disconnect()


def test_protective_stop_pauses_and_play_resumes_the_move(receive, control, emulator):
    start = receive.getActualTCPPose()
    target = list(start)
    target[0] += 0.1
    assert control.moveL(target, 0.05, 1.2, True)         # 2 s robot time, 0.2 s wall
    wait_for(lambda: receive.getActualTCPPose()[0] > start[0] + 0.005, what="the move going")
    emulator.control.fault("protective_stop")             # the next controller cycle halts
    wait_for(lambda: not emulator.control.status()["moving"], what="the robot halted")
    halted = emulator.control.status()["tcp_pose"]
    assert start[0] < halted[0] < target[0]
    caught_up(receive, emulator)
    assert receive.getActualTCPPose() == halted
    assert receive.getRuntimeState() == 4                 # PAUSED
    d = dashboard_client.DashboardClient(HOST)
    d.connect()
    try:
        d.unlockProtectiveStop()
        wait_for(lambda: not receive.isProtectiveStopped())
        assert receive.getRuntimeState() == 4             # still paused until someone plays
        d.play()
    finally:
        d.disconnect()
    wait_for(lambda: receive.getActualTCPPose()[0] >= target[0] - 1e-12, what="the move done")
    assert receive.getRuntimeState() == 2


def test_the_rtde_watchdog_stops_a_silent_program_and_its_move(receive, control, emulator):
    """``setWatchdog`` is ur_rtde's ``rtde_set_watchdog("input_int_register_0", f, "stop")``:
    fed (``kickWatchdog``), the program runs on; silent for more than 1/f, the controller stops
    the program, and the move it was in."""
    since = emulator.control.last_event()
    assert control.setWatchdog(5.0)                    # 0.2 s
    fed_until = time.monotonic() + 0.6
    while time.monotonic() < fed_until:                # three periods, kicked at 50 Hz
        assert control.kickWatchdog()
        time.sleep(0.02)
    assert control.isProgramRunning()
    start = receive.getActualTCPPose()
    target = list(start)
    target[1] += 0.2
    assert control.moveL(target, 0.02, 1.2, True)      # 10 s of robot time, 1 s of wall time
    t0 = time.monotonic()                               # from here on nobody feeds it
    wait_for(lambda: not emulator.control.status()["script_running"], timeout_s=2.0,
             what="the watchdog stopped the program")
    assert 0.15 < time.monotonic() - t0 < 0.6
    events = emulator.control.events(since)
    assert any(e.get("event") == "set_watchdog" and e["min_frequency"] == 5.0 for e in events)
    assert any(e.get("event") == "watchdog" for e in events)
    caught_up(receive, emulator)
    stopped_at = receive.getActualTCPPose()[1]
    assert start[1] < stopped_at < target[1] - 0.05     # halted early in the move
    assert not emulator.control.status()["moving"]
    control.reuploadScript()                           # a new program has no watchdog
    wait_for(control.isProgramRunning)
    time.sleep(0.4)
    assert control.isProgramRunning()


def test_fault_switches_from_the_command_line(emulator):
    import subprocess
    import sys

    def ctl(*words):
        return subprocess.run([sys.executable, "-m", "wocfd.sim.ur", "--host", HOST,
                               "--ctl", *words], capture_output=True, text=True, timeout=30)

    assert ctl("fault", "protective_stop", "on").returncode == 0
    assert emulator.control.status()["faults"]["protective_stop"]
    assert ctl("reset").returncode == 0
    assert not emulator.control.status()["faults"]["protective_stop"]
    bad = ctl("fault", "wobble", "on")
    assert bad.returncode == 1 and "unknown fault" in bad.stderr
