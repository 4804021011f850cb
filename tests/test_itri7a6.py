"""The ITRI 7A6 (RAS dialect) driver against the RAS emulator: TCP through pyserial's
``socket://`` handler, the serial path through a pseudo-terminal, framing through ``loop://``."""

import math
import socket
from dataclasses import fields

import numpy as np
import pytest
from driver_helpers import emulator_fixture, offset, robot_fixture

from wocfd import geometry
from wocfd.drivers.itri7a6 import (ControllerRefusal, Itri7a6Robot, RasDialect, RasLink,
                                   dialect_from_mapping, parse_numbers, resolve_client_ip)
from wocfd.errors import (ConfigError, ConnectionLostError, DriverTimeoutError, LimitViolation,
                          ProtocolError, UnreachableError)
from wocfd.plugins import ROBOT_GROUP, create_plugin
from wocfd.safety import MotionSpeed, SafetyLimits
from wocfd.sim import itri_emulator
from wocfd.sim.scene import default_scene
from wocfd.sim.world import SimWorld

HOST = "127.0.0.1"
SLOW = MotionSpeed(100.0, math.radians(30.0))


# --- dialect and parsing (pure) ------------------------------------------------------------

def test_default_dialect_renders_the_documented_commands():
    d = RasDialect()
    assert d.render("move_linear", x=1.0, y=-2.5, z=3.0, rx=180.0, ry=0.0, rz=-90.0) == \
        "MOVL 1.000 -2.500 3.000 180.000 0.000 -90.000"
    assert d.render("get_pose", ip="192.168.1.20") == "NETS_GETPOS 192.168.1.20"
    assert d.render("set_line_speed", mm_s=50.0) == "SETLINESPEED 50.000"
    assert d.terminator == "\0" and d.ack_token == "IRA"


def test_driver_and_emulator_take_the_documented_dialect_keys():
    emulator_keys = [f.name for f in fields(itri_emulator.Dialect)]
    driver_only = ("unreachable_error_codes", "fault_error_codes")     # how it reads refusals
    assert emulator_keys == [f.name for f in fields(RasDialect) if f.name not in driver_only]
    assert itri_emulator.Dialect() == itri_emulator.Dialect(
        **{k: getattr(RasDialect(), k) for k in emulator_keys})          # the same defaults


def test_dialect_overrides_are_checked():
    dialect = dialect_from_mapping({"get_pose": "NETS_GETDEG {ip}",
                                    "get_joints": "NETS_GETPOS {ip}"})
    assert dialect.verb("get_pose") == "NETS_GETDEG"
    with pytest.raises(ValueError, match="dialect.get_pos: unknown key"):
        dialect_from_mapping({"get_pos": "X"})
    with pytest.raises(ValueError, match="unknown placeholder"):
        dialect_from_mapping({"move_linear": "MOVL {a} {b}"})
    with pytest.raises(ValueError, match="distinct verbs"):
        dialect_from_mapping({"get_pose": "NETS_GETDEG {ip}"})
    with pytest.raises(ValueError, match="euler"):
        dialect_from_mapping({"euler": "xyx"})


def test_create_plugin_through_the_entry_point():
    robot = create_plugin(ROBOT_GROUP, {"driver": "itri7a6", "url": "socket://127.0.0.1:4000",
                                        "dialect": {"euler": "ZYX"}},
                          file="cell.yaml", key="robot")
    assert isinstance(robot, Itri7a6Robot) and robot.dialect.euler == "ZYX"
    with pytest.raises(ConfigError, match=r"dialect\.bogus"):
        create_plugin(ROBOT_GROUP, {"driver": "itri7a6", "url": "socket://127.0.0.1:4000",
                                    "dialect": {"bogus": 1}}, file="cell.yaml", key="robot")
    with pytest.raises(ConfigError, match="client_ip"):
        create_plugin(ROBOT_GROUP, {"driver": "itri7a6", "url": "/dev/ttyUSB0"},
                      file="cell.yaml", key="robot")


def test_parse_numbers():
    assert parse_numbers("1.5, -2,3e2 4\t5,6", 6, "pose") == [1.5, -2.0, 300.0, 4.0, 5.0, 6.0]
    with pytest.raises(ProtocolError, match="does not hold 6 numbers"):
        parse_numbers("1,2,3", 6, "pose")
    with pytest.raises(ProtocolError):
        parse_numbers("1,2,3,4,5,nan", 6, "pose")


def test_client_ip_auto_is_the_route_source_address():
    assert resolve_client_ip("socket://127.0.0.1:4000") == "127.0.0.1"


def test_framing_over_pyserial_loop_url():
    """loop:// returns what is written: the link's NUL framing, ack-with-data and error tokens
    go through the real pyserial URL path without any server."""
    link = RasLink("loop://", RasDialect(), timeout_s=0.2)
    link.open()
    try:
        assert link.request("IRA", replies=0) == []
        assert link.request("IRA 1,2,3", replies=1) == ["1,2,3"]   # ack and data in one token
        with pytest.raises(ControllerRefusal) as refused:
            link.request("ERR,3,out of reach", replies=0)
        assert refused.value.error_code == 3 and refused.value.text == "out of reach"
        with pytest.raises(ProtocolError, match="expected 'IRA'"):
            link.request("HELLO", replies=0)
    finally:
        link.close()


# --- against the emulator ------------------------------------------------------------------

def start(world, time_scale=20.0, **options):
    return itri_emulator.start(world, HOST, 0, {"time_scale": time_scale, **options})


emulator = emulator_fixture(start)


def robot_for(emu, **options):
    options.setdefault("timeout_s", 0.3)
    options.setdefault("line_speed_mm_s", 200.0)
    return Itri7a6Robot(url=emu.url, **options)


robot = robot_fixture(robot_for)


@pytest.fixture(scope="module")
def cell():
    """One world, emulator and connected robot for the tests that leave them as they found
    them (pyserial's socket:// close sleeps 0.3 s, so fewer connections keep the suite quick)."""
    world = SimWorld(default_scene())
    emu = itri_emulator.start(world, HOST, 0, {"time_scale": 20.0})
    r = robot_for(emu)
    r.connect()
    yield world, emu, r
    r.close()
    emu.close()


def verbs(emu):
    return [line.split()[0] for line in emu.controller.history]


def test_raw_protocol_nul_framing_ack_and_ip_check(cell):
    emulator = cell[1]
    with socket.create_connection((HOST, emulator.port), timeout=1.0) as s:
        s.sendall(b"NETS_GETRUNSTATUS 127.0.0.1\0")
        data = b""
        while data.count(b"\0") < 2:
            data += s.recv(100)
        assert data == b"IRA\x000\x00"
        s.sendall(b"SETLINESPEED 20\nSETPTPSPEED 5\0")      # two commands in one message
        data = b""
        while data.count(b"\0") < 2:
            data += s.recv(100)
        assert data == b"IRA\x00IRA\x00"
        s.sendall(b"FLY 1\0")
        assert s.recv(100).startswith(b"ERR,1,")
        s.sendall(b"NETS_GETPOS 10.9.9.9\0")                 # not this client's IP: silence
        s.settimeout(0.2)
        with pytest.raises(socket.timeout):
            s.recv(100)


def test_connect_sets_conservative_speeds_first(cell):
    world, emulator, robot = cell
    assert list(emulator.controller.history)[:2] == ["SETPTPSPEED 5.000", "SETLINESPEED 200.000"]


def test_read_pose_and_joints(cell):
    world, emulator, robot = cell
    st = robot.state()
    assert st.fault is None and not st.moving
    dist_mm, dist_rad = geometry.pose_distance(st.base_T_flange, world.reported_pose())
    assert dist_mm < 1e-3 and dist_rad < 1e-5
    assert np.allclose(robot.joint_positions(), world.joint_positions(), atol=math.radians(1e-3))


def test_move_and_read_back(cell):
    world, emulator, robot = cell
    target = offset(robot.flange_pose(), dx=40.0, dy=-25.0, dz=10.0)
    target[:3, :3] = target[:3, :3] @ geometry.rot_z(math.radians(10.0))
    reached = robot.move_linear(target, SLOW)
    assert geometry.pose_distance(reached, target)[0] < 1e-2
    dist_mm, dist_rad = geometry.pose_distance(world.reported_pose(), target)
    assert dist_mm < 1e-2 and dist_rad < 1e-4      # both ends read the Euler angles alike
    assert "MOVJ" not in verbs(emulator)


def test_zero_length_move(cell):
    world, emulator, robot = cell
    moves = world.moves
    robot.move_linear(robot.flange_pose())
    assert world.moves == moves + 1


def test_line_speed_is_capped_and_set_only_when_it_changes(emulator):
    with robot_for(emulator, line_speed_mm_s=50.0) as r:
        r.move_linear(offset(r.flange_pose(), dx=5.0), MotionSpeed(200.0, 1.0))
        assert emulator.controller.line_speed_mm_s == 50.0
        r.move_linear(offset(r.flange_pose(), dx=5.0), MotionSpeed(20.0, 1.0))
        assert emulator.controller.line_speed_mm_s == 20.0
        before = verbs(emulator).count("SETLINESPEED")
        r.move_linear(offset(r.flange_pose(), dx=5.0), MotionSpeed(20.0, 1.0))
        assert verbs(emulator).count("SETLINESPEED") == before


def test_unreachable_target_is_reported_by_the_controller(emulator):
    with robot_for(emulator, limits=SafetyLimits(max_step_mm=600.0)) as r:
        with pytest.raises(UnreachableError, match="ERR,3,"):
            r.move_linear(offset(r.flange_pose(), dz=330.0))
        r.move_linear(offset(r.flange_pose(), dx=10.0))


def test_wrong_client_ip_times_out_with_a_hint(emulator):
    r = robot_for(emulator, client_ip="10.1.2.3")
    with pytest.raises(DriverTimeoutError, match="client_ip"):
        r.connect()
    assert not r.connected


def test_reconnect_after_server_restart_sets_speeds_again(world):
    emu = start(world)
    port = emu.port
    r = robot_for(emu)
    r.connect()
    try:
        emu.close()
        with pytest.raises(ConnectionLostError):
            r.flange_pose()
        emu = itri_emulator.start(world, HOST, port, {"time_scale": 20.0})
        r.move_linear(offset(r.flange_pose(), dx=10.0), SLOW)
        v = verbs(emu)
        assert v.index("SETPTPSPEED") < v.index("MOVL")
        assert v.index("SETLINESPEED") < v.index("MOVL")
    finally:
        r.close()
        emu.close()


@pytest.mark.parametrize("target_of", [
    lambda here: offset(here, dz=2000.0),     # outside the envelope
    lambda here: offset(here, dx=360.0),      # a step beyond the maximum (350 mm)
])
def test_safety_gate_refuses_before_any_command(cell, target_of):
    world, emulator, robot = cell
    here = robot.state().base_T_flange
    sent = len(emulator.controller.history)
    with pytest.raises(LimitViolation):
        robot.move_linear(target_of(here))
    new = list(emulator.controller.history)[sent:]
    assert all(line.startswith("NETS_") for line in new), new   # state queries only


@pytest.mark.parametrize("dialect", [
    {"get_pose": "NETS_GETDEG {ip}", "get_joints": "NETS_GETPOS {ip}"},   # the ROS 2 reading
    {"euler": "ZYX", "angle_unit": "rad", "number_format": "{:.6f}"},
    {"terminator": "\r", "reply_terminator": "\n", "ack_token": "OK"},
    {"commands_acked": False},
])
def test_dialect_variants_end_to_end(world, dialect):
    with start(world, dialect=dialect) as emu, robot_for(emu, dialect=dialect) as r:
        target = offset(r.flange_pose(), dx=-20.0, dz=10.0)
        target[:3, :3] = target[:3, :3] @ geometry.rot_z(math.radians(10.0))
        r.move_linear(target, SLOW)
        dist_mm, dist_rad = geometry.pose_distance(world.reported_pose(), target)
        assert dist_mm < 1e-2 and dist_rad < 1e-4


def test_serial_path_over_a_pseudo_terminal(world):
    with itri_emulator.start_pty(world, {"time_scale": 20.0, "client_ip": "192.0.2.7"}) as emu:
        with Itri7a6Robot(url=emu.device, client_ip="192.0.2.7", baudrate=115200,
                          timeout_s=0.3) as r:
            target = offset(r.flange_pose(), dy=30.0)
            r.move_linear(target, SLOW)
            assert geometry.pose_distance(world.reported_pose(), target)[0] < 1e-2
        wrong = Itri7a6Robot(url=emu.device, client_ip="192.0.2.99", timeout_s=0.2)
        with pytest.raises(DriverTimeoutError, match="client_ip"):
            wrong.connect()


def test_rfc2217_path_through_a_terminal_server(world):
    with itri_emulator.start_rfc2217(world, HOST, 0, {"time_scale": 20.0}) as emu:
        with Itri7a6Robot(url=emu.url, client_ip="127.0.0.1", timeout_s=0.5) as r:
            target = offset(r.flange_pose(), dz=-20.0)
            r.move_linear(target, SLOW)
            assert geometry.pose_distance(world.reported_pose(), target)[0] < 1e-2
