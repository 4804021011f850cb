"""The Modbus/TCP driver against the pymodbus-server controller emulator (real client, real
server, loopback, ephemeral ports), plus the register map's encodings."""

import inspect
import math
from dataclasses import fields

import numpy as np
import pytest
from pymodbus.client import ModbusTcpClient

from polling import wait_for
from driver_helpers import emulator_fixture, offset, robot_fixture

from wocfd import geometry
from wocfd.drivers.modbus import (Command, ControllerError, Heartbeat, HeartbeatMonitor,
                                  ModbusMap, ModbusRobot, StatusBit, next_sequence)
from wocfd.errors import (ConfigError, ConnectionLostError, DriverOperationError,
                          LimitViolation, ProtocolError, RobotFaultError, UnreachableError)
from wocfd.plugins import ROBOT_GROUP, RobotFault, create_plugin
from wocfd.safety import MotionSpeed, SafetyLimits
from wocfd.sim import modbus_emulator

HOST = "127.0.0.1"
SLOW = MotionSpeed(100.0, math.radians(30.0))


# --- encodings (pure) --------------------------------------------------------------------------

@pytest.mark.parametrize("word_order, byte_order, registers", [
    ("big", "big", [0x3FC0, 0x0000]),        # ABCD
    ("little", "big", [0x0000, 0x3FC0]),     # CDAB (word-swapped)
    ("big", "little", [0xC03F, 0x0000]),     # BADC (byte-swapped)
    ("little", "little", [0x0000, 0xC03F]),  # DCBA
])
@pytest.mark.parametrize("side", [ModbusMap, modbus_emulator.RegisterMap])
def test_float32_orders_match_known_registers(side, word_order, byte_order, registers):
    # the values of docs/modbus.md, for the driver and the emulator (each written from it)
    m = side(word_order=word_order, byte_order=byte_order)
    assert m.encode([1.5], "l") == registers
    assert m.decode(registers, "l") == [1.5]


@pytest.mark.parametrize("side", [ModbusMap, modbus_emulator.RegisterMap])
def test_int16_scaling_is_tenth_mm_and_hundredth_degree(side):
    m = side(encoding="int16")
    assert m.encode([123.44, -0.1, 12.34], "lla") == [1234, 0xFFFF, 1234]
    assert m.decode([0x7FFF, 0x8000], "la") == pytest.approx([3276.7, -327.68])
    with pytest.raises(ValueError, match="does not fit a scaled int16"):
        m.encode([3300.0], "l")


def test_driver_and_emulator_take_the_documented_map_options():
    assert [f.name for f in fields(ModbusMap)] == \
        [f.name for f in fields(modbus_emulator.RegisterMap)]


@pytest.mark.parametrize("options", [
    {}, {"word_order": "little"}, {"byte_order": "little", "word_order": "little"},
    {"rotation": "ZYX"}, {"rotation": "rotvec"}, {"angle_unit": "rad"},
    {"encoding": "int16"}, {"encoding": "int16", "rotation": "zyx"},
])
def test_pose_round_trip(options):
    m = ModbusMap(**options)
    rng = np.random.default_rng(7)
    for _ in range(20):
        pose = geometry.make_transform(geometry.rotvec_to_matrix(rng.uniform(-1.5, 1.5, 3)),
                                       rng.uniform(-900.0, 900.0, 3))
        back = m.pose_from_registers(m.pose_registers(pose))
        dist_mm, dist_rad = geometry.pose_distance(pose, back)
        if m.encoding == "int16":   # half a count: 0.05 mm per axis, 0.005 deg per angle
            assert dist_mm <= 0.05 * math.sqrt(3) + 1e-9
            assert dist_rad <= math.radians(0.005) * 3
        else:                       # float32 keeps ~7 digits
            assert dist_mm < 1e-3 and dist_rad < 1e-6


@pytest.mark.parametrize("side", [ModbusMap, modbus_emulator.RegisterMap])
def test_default_layouts(side):
    f, i = side(), side(encoding="int16")
    assert [f.address(n) for n in ("cmd_code", "target", "speed", "cmd_seq")] == [0, 1, 13, 17]
    assert [i.address(n) for n in ("cmd_code", "target", "speed", "cmd_seq")] == [0, 1, 7, 9]
    status = ("status_bits", "ack_seq", "done_seq", "error_code", "heartbeat", "pose")
    assert [f.address(n) for n in status] == [100, 101, 102, 103, 104, 105]
    assert f.span("pose") == range(105, 117) and i.span("pose") == range(105, 111)


def test_overlapping_or_invalid_map_is_refused():
    with pytest.raises(ValueError, match="overlap"):
        ModbusMap(heartbeat_address=106)
    with pytest.raises(ValueError, match="overlap"):
        ModbusMap(status_address=10)            # holding: commands and status share a table
    ModbusMap(status_address=10, status_table="input")   # separate tables may share addresses
    with pytest.raises(ValueError, match="Euler"):
        ModbusMap(rotation="xyx")
    with pytest.raises(ValueError, match="outside"):
        ModbusMap(status_address=65530)


def test_constructor_spells_out_every_map_option():
    params = inspect.signature(ModbusRobot.__init__).parameters
    for f in fields(ModbusMap):
        assert params[f.name].default == f.default, f.name


def test_sequence_numbers_skip_zero():
    assert next_sequence(0) == 1 and next_sequence(41) == 42 and next_sequence(0xFFFF) == 1


def test_heartbeat_monitor():
    hb = HeartbeatMonitor(1.0)
    assert hb.verdict(0.0) is Heartbeat.UNKNOWN
    hb.observe(5, 0.0)
    assert hb.verdict(0.0) is Heartbeat.UNKNOWN
    hb.observe(6, 0.1)
    assert hb.verdict(0.1) is Heartbeat.ALIVE
    for t in np.arange(0.2, 1.2, 0.1):
        hb.observe(6, t)
    assert hb.verdict(1.15) is Heartbeat.DEAD
    hb.observe(6, 5.0)   # a long gap loses track: not dead, not alive
    assert hb.verdict(5.0) is Heartbeat.UNKNOWN
    hb.observe(7, 5.1)
    assert hb.verdict(5.1) is Heartbeat.ALIVE


def test_create_plugin_through_the_entry_point():
    robot = create_plugin(ROBOT_GROUP, {"driver": "modbus", "host": HOST, "port": 1502,
                                        "encoding": "int16", "word_order": "little"},
                          file="cell.yaml", key="robot")
    assert isinstance(robot, ModbusRobot) and robot.map.encoding == "int16"
    with pytest.raises(ConfigError, match=r"robot\.word_order"):
        create_plugin(ROBOT_GROUP, {"driver": "modbus", "host": HOST, "word_order": "middle"},
                      file="cell.yaml", key="robot")
    with pytest.raises(ConfigError, match="overlap"):
        create_plugin(ROBOT_GROUP, {"driver": "modbus", "host": HOST, "pose_address": 100},
                      file="cell.yaml", key="robot")


# --- against the emulator ------------------------------------------------------------------

def start(world, time_scale=20.0, **options):
    return modbus_emulator.start(world, HOST, 0, {"time_scale": time_scale, **options})


emulator = emulator_fixture(start)


def robot_for(emu, **options):
    map_keys = {f.name for f in fields(ModbusMap)}
    emu_map = {k: getattr(emu.map, k) for k in map_keys}
    return ModbusRobot(host=HOST, port=emu.port, timeout_s=0.3, **{**emu_map, **options})


robot = robot_fixture(robot_for)


def test_connect_and_read_pose(robot, world):
    st = robot.state()
    assert st.fault is None and not st.moving
    assert geometry.pose_distance(st.base_T_flange, world.reported_pose())[0] < 1e-3
    before = robot.clock.now()
    st = robot.state()
    assert before <= st.stamp <= robot.clock.now()


def test_move_and_read_back(robot, world):
    target = offset(robot.flange_pose(), dx=40.0, dy=-25.0, dz=10.0)
    target[:3, :3] = target[:3, :3] @ geometry.rot_z(math.radians(10.0))
    reached = robot.move_linear(target, SLOW)
    assert geometry.pose_distance(reached, target)[0] < 1e-3
    dist_mm, dist_rad = geometry.pose_distance(world.reported_pose(), target)
    assert dist_mm < 1e-3 and dist_rad < 1e-6      # both ends read the rotation alike
    assert world.moves == 1


def test_zero_length_move(robot, world):
    here = robot.flange_pose()
    robot.move_linear(here)
    assert world.moves == 1


@pytest.mark.parametrize("options", [
    {"word_order": "little"}, {"byte_order": "little"},
    {"encoding": "int16"}, {"encoding": "int16", "rotation": "ZYX", "status_table": "input"},
    {"rotation": "rotvec", "angle_unit": "rad", "command_address": 300, "status_address": 400},
])
def test_encodings_end_to_end(world, options):
    with start(world, **options) as emu:
        with robot_for(emu) as r:
            target = offset(r.flange_pose(), dx=-30.0, dz=15.0)
            target[:3, :3] = target[:3, :3] @ geometry.rot_z(math.radians(10.0))
            r.move_linear(target, SLOW)
            tol_mm, tol_rad = (0.1, 1e-3) if emu.map.encoding == "int16" else (1e-3, 1e-6)
            dist_mm, dist_rad = geometry.pose_distance(world.reported_pose(), target)
            assert dist_mm < tol_mm and dist_rad < tol_rad


def test_unreachable_target_is_reported_by_the_controller(world, emulator):
    with robot_for(emulator, limits=SafetyLimits(max_step_mm=600.0)) as r:
        with pytest.raises(UnreachableError, match="out of reach"):
            r.move_linear(offset(r.flange_pose(), dz=330.0))
        assert r.state().fault is None       # a refused move is not a fault
        r.move_linear(offset(r.flange_pose(), dx=10.0))


def test_frozen_heartbeat_is_a_fault_and_nothing_is_sent(emulator):
    robot = robot_for(emulator, heartbeat_timeout_s=0.3)
    robot.connect()
    emulator.faults.heartbeat_frozen = True
    st = robot.state()   # samples until the heartbeat has been silent for 0.3 s
    assert st.fault is RobotFault.CONTROLLER_ERROR and "heartbeat" in st.detail
    writes = emulator.writes
    with pytest.raises(RobotFaultError, match="heartbeat"):
        robot.move_linear(offset(st.base_T_flange, dx=5.0))
    assert emulator.writes == writes
    emulator.faults.heartbeat_frozen = False
    wait_for(lambda: robot.state().fault is None, what="the heartbeat seen again")
    robot.close()


def test_heartbeat_bit_inside_status(world):
    # docs/modbus.md: the heartbeat may be a toggling bit b15 of STATUS
    with start(world, heartbeat_address=100, heartbeat_mask=0x8000) as emu:
        with robot_for(emu, heartbeat_timeout_s=0.3) as r:
            r.move_linear(offset(r.flange_pose(), dx=10.0), SLOW)
            assert r.state().fault is None
            emu.faults.heartbeat_frozen = True
            wait_for(lambda: r.state().fault is RobotFault.CONTROLLER_ERROR, 2.0,
                     "the frozen heartbeat seen")


def test_frozen_feedback_is_a_fault(world, emulator):
    with robot_for(emulator, heartbeat_timeout_s=0.3) as robot:
        world.faults.drop_feedback = True
        assert robot.state().fault is RobotFault.CONTROLLER_ERROR


def test_exception_responses_become_clear_errors(robot, emulator):
    emulator.faults.exception_code = 4
    with pytest.raises(ProtocolError, match=r"exception 4 \(DEVICE_FAILURE\)"):
        robot.flange_pose()
    emulator.faults.exception_code = None
    robot.flange_pose()


def test_wrong_register_map_is_named_at_connect(emulator):
    r = robot_for(emulator, status_address=400)
    with pytest.raises(ProtocolError, match=r"exception 2 \(ILLEGAL_ADDRESS\).*register map"):
        r.connect()
    assert not r.connected


def test_emulator_refuses_writes_to_status_and_unknown_commands(emulator):
    client = ModbusTcpClient(HOST, port=emulator.port, timeout=1, retries=0)
    assert client.connect()
    try:
        rr = client.write_register(101, 7)
        assert rr.isError() and rr.exception_code == 2
        assert client.read_holding_registers(500, count=1).isError()
        assert client.write_registers(0, [99]).isError() is False
        assert client.write_register(17, 5).isError() is False        # CMD_SEQ: the trigger
        wait_for(lambda: client.read_holding_registers(102, count=1).registers == [5], 2.0,
                 "DONE_SEQ 5")
        status, ack, done, code = client.read_holding_registers(100, count=4).registers
        assert (ack, done, code) == (5, 5, ControllerError.UNKNOWN_COMMAND)
        assert status & StatusBit.ERROR and status & StatusBit.READY
        client.write_registers(0, [Command.RESET])
        client.write_register(17, 5)      # the same seq again: no new command
        scans = emulator.scans
        wait_for(lambda: emulator.scans > scans, what="a scan after the write")
        assert client.read_holding_registers(103, count=1).registers == [
            ControllerError.UNKNOWN_COMMAND]
    finally:
        client.close()


def test_connection_dropped_by_controller(robot, emulator):
    emulator.drop_connections()
    wait_for(lambda: emulator.connections == 0, what="the connections dropped")
    with pytest.raises(ConnectionLostError):
        robot.flange_pose()
    robot.flange_pose()


def test_a_socket_error_through_pymodbus_is_a_lost_connection(robot, emulator):
    """pymodbus lets a reset during its send through as a plain OSError now and then (seen in
    the fault matrix); the driver names it a lost connection, and the next request reconnects."""
    client = robot._client
    real = client.read_holding_registers

    def reset(*args, **kwargs):
        client.read_holding_registers = real
        raise ConnectionResetError(104, "Connection reset by peer")
    client.read_holding_registers = reset
    with pytest.raises(ConnectionLostError, match="reset by peer"):
        robot.flange_pose()
    robot.flange_pose()


@pytest.mark.parametrize("target_of", [
    lambda here: offset(here, dz=2000.0),     # outside the envelope
    lambda here: offset(here, dx=360.0),      # a step beyond the maximum (350 mm)
])
def test_safety_gate_refuses_before_any_write(robot, emulator, target_of):
    here = robot.flange_pose()
    seq = emulator.image[emulator.map.address("cmd_seq")]
    with pytest.raises(LimitViolation):
        robot.move_linear(target_of(here))
    assert emulator.writes == 0
    assert emulator.image[emulator.map.address("cmd_seq")] == seq


def test_int16_target_that_does_not_fit_is_refused_before_sending(world):
    with start(world, encoding="int16", linear_scale_mm=0.02) as emu:   # ±655 mm
        with robot_for(emu) as r:
            with pytest.raises(DriverOperationError, match="does not fit"):
                r.move_linear(offset(r.flange_pose(), dx=300.0))          # x = 750 mm
            assert emu.writes == 0
