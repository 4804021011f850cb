import math
from pathlib import Path

import numpy as np
import pytest

from wocfd import geometry
from wocfd.clock import SimClock, SystemClock
from wocfd.errors import (CameraError, ConfigError, LimitViolation, RobotFaultError,
                          StaleStateError, UnreachableError)
from wocfd.plugins import (CAMERA_GROUP, ROBOT_GROUP, Frame, RobotFault, create_plugin,
                           load_plugin)
from wocfd.safety import MotionSpeed, SafetyLimits
from wocfd.sim.plugins import SimCamera, SimRobot
from wocfd.sim.world import SimWorld, Truth, get_world

PAPER = str(Path(__file__).resolve().parents[1] / "sim" / "scenes" / "paper-table2.yaml")
DEG = math.pi / 180.0


@pytest.fixture
def cell():
    robot = SimRobot(world="cell")
    camera = SimCamera(world="cell")
    robot.connect()
    camera.open()
    yield robot, camera, get_world("cell")
    camera.close()
    robot.close()


def moved(t, dx=0.0, dy=0.0, dz=0.0):
    out = np.array(t, dtype=float)
    out[:3, 3] += [dx, dy, dz]
    return out


def test_entry_points_name_the_sim_plugins():
    assert load_plugin(ROBOT_GROUP, "sim") is SimRobot
    assert load_plugin(CAMERA_GROUP, "sim") is SimCamera


def test_create_plugin_from_config_options():
    robot = create_plugin(ROBOT_GROUP, {"driver": "sim", "world": "c1", "scene": PAPER,
                                        "settle_s": 0.1},
                          file="wocfd.yaml", key="robot", clock=SystemClock(),
                          limits=SafetyLimits(max_step_mm=100.0))
    camera = create_plugin(CAMERA_GROUP, {"driver": "sim", "world": "c1"}, file="wocfd.yaml",
                           key="camera")
    world = get_world("c1")
    assert world.scene.name == "paper-table2"
    assert robot.clock is world.clock and camera.clock is world.clock   # not the injected one
    assert robot.gate.limits.max_step_mm == 100.0 and robot.settle_s == 0.1
    with pytest.raises(ConfigError, match="robot.scene_file: unknown option"):
        create_plugin(ROBOT_GROUP, {"driver": "sim", "scene_file": PAPER}, file="wocfd.yaml",
                      key="robot")
    with pytest.raises(ConfigError, match="already runs scene"):
        create_plugin(CAMERA_GROUP, {"driver": "sim", "world": "c1",
                                     "scene": "tests/data/other.yaml"},
                      file="wocfd.yaml", key="camera")
    with pytest.raises(ConfigError, match="nope.yaml: \\(file\\): cannot read"):
        SimRobot(world="c2", scene="nope.yaml")


def test_robot_and_camera_share_one_world(cell):
    robot, camera, world = cell
    assert robot.clock is camera.clock is world.clock
    assert isinstance(world.clock, SimClock)
    np.testing.assert_array_equal(robot.flange_pose(), world.scene.robot.start)
    before = camera.grab().image
    robot.move_linear(moved(robot.flange_pose(), dx=30.0))
    after = camera.grab().image
    assert np.mean(np.abs(before.astype(int) - after.astype(int))) > 1.0


def test_move_linear_takes_sim_time_and_reports_the_commanded_pose(cell):
    robot, camera, world = cell
    start = robot.flange_pose()
    target = moved(start, dx=40.0, dy=-20.0, dz=-60.0)
    reached = robot.move_linear(target, MotionSpeed(100.0, 30 * DEG))
    distance = math.sqrt(40 ** 2 + 20 ** 2 + 60 ** 2)
    expected = distance / 100.0 + 100.0 / 1200.0 + 0.2
    assert world.clock.now() == pytest.approx(expected)
    np.testing.assert_array_equal(reached, target)             # reported = commanded
    actual = world.truth.base_T_flange
    assert 0.0 < np.linalg.norm(actual[:3, 3] - target[:3, 3]) < 0.2   # repeatability


def test_state_stamp_is_the_sim_time_of_the_sample(cell):
    robot, _, world = cell
    world.clock.advance(3.25)
    assert robot.state().stamp == 3.25


def test_stale_state_is_refused_before_the_world_moves(cell):
    robot, _, world = cell
    world.faults.drop_feedback = True
    world.clock.advance(1.0)                  # the last sample is now 1 s old
    start = world.reported_pose()
    with pytest.raises(StaleStateError, match="1.000 s old"):
        robot.flange_pose()
    with pytest.raises(LimitViolation, match="stale"):
        robot.move_linear(moved(start, dx=10.0))
    assert world.moves == 0 and world.clock.now() == 1.0
    np.testing.assert_array_equal(world.reported_pose(), start)


def test_feedback_lost_during_a_move_is_noticed_after_it(cell):
    robot, _, world = cell
    world.faults.drop_feedback = True
    with pytest.raises(StaleStateError):
        robot.move_linear(moved(robot.state().base_T_flange, dx=100.0))   # 0.8 s incl. settle
    assert world.moves == 1


@pytest.mark.parametrize("switch, fault", [("protective_stop", RobotFault.PROTECTIVE_STOP),
                                           ("emergency_stop", RobotFault.EMERGENCY_STOP),
                                           ("program_stopped", RobotFault.PROGRAM_STOPPED)])
def test_faults_refuse_moves(cell, switch, fault):
    robot, _, world = cell
    start = world.reported_pose()
    setattr(world.faults, switch, True)
    assert robot.state().fault is fault
    with pytest.raises(RobotFaultError, match=fault.value):
        robot.move_linear(moved(start, dx=10.0))
    with pytest.raises(RobotFaultError):
        robot.flange_pose()
    assert world.moves == 0
    world.faults.clear()
    robot.move_linear(moved(start, dx=10.0))
    assert world.moves == 1


def test_unreachable_target_is_refused_and_nothing_moves(cell):
    robot, _, world = cell
    start = robot.flange_pose()
    with pytest.raises(UnreachableError, match="out of reach"):
        robot.move_linear(moved(start, dx=300.0, dz=-150.0))
    assert world.moves == 0 and world.clock.now() == 0.0
    np.testing.assert_array_equal(robot.flange_pose(), start)


@pytest.mark.parametrize("target, speed, reason", [
    (lambda s: moved(s, dz=-460.0), None, "outside the workspace envelope"),
    (lambda s: moved(s, dx=-360.0), None, "exceeds the maximum step"),
    (lambda s: s @ geometry.make_transform(geometry.rot_z(130 * DEG)), None, "maximum step"),
    (lambda s: moved(s, dx=10.0), MotionSpeed(400.0, 0.1), "speed 400.0 mm/s exceeds"),
])
def test_the_gate_refuses_before_the_world_moves(cell, target, speed, reason):
    robot, _, world = cell
    start = robot.flange_pose()
    with pytest.raises(LimitViolation, match=reason):
        robot.move_linear(target(start), speed)
    assert world.moves == 0 and world.clock.now() == 0.0
    np.testing.assert_array_equal(world.reported_pose(), start)


def test_grab_stamps_frames_with_sim_time(cell):
    _, camera, world = cell
    world.clock.advance(2.0)
    frame = camera.grab()
    assert isinstance(frame, Frame) and frame.stamp == 2.0 and frame.sequence == 1
    assert frame.image.shape == (720, 1280) and frame.image.dtype == np.uint8
    later = camera.grab(not_before=2.5)       # waits on the sim clock
    assert later.stamp == 2.5 == world.clock.now() and later.sequence == 2
    with pytest.raises(CameraError, match="within"):
        camera.grab(not_before=10.0, timeout_s=1.0)
    world.faults.camera_lost = True
    with pytest.raises(CameraError, match="lost"):
        camera.grab()


def test_hidden_truth_is_not_reachable_through_the_plugins(cell):
    robot, camera, world = cell
    robot.move_linear(moved(robot.flange_pose(), dx=20.0))
    for plugin in (robot, camera):
        public = {name: getattr(plugin, name) for name in dir(plugin) if not name.startswith("_")}
        assert not any(isinstance(v, (SimWorld, Truth)) for v in public.values())
        assert plugin.world_name == "cell"
    # the pose the robot reports is the commanded one, not where the flange really is
    assert not np.array_equal(robot.flange_pose(), world.truth.base_T_flange)


def test_a_scene_file_names_the_world(tmp_path):
    robot = SimRobot(world="paper", scene=PAPER)
    camera = SimCamera(world="paper", scene=PAPER)      # the same file joins the same world
    assert get_world("paper").scene.seed == 2020
    robot.connect()
    np.testing.assert_allclose(robot.flange_pose()[:3, 3], [450.0, 0.0, 400.0])
    camera.open()
    assert camera.grab().image.min() < 100              # the paper's origin cusp is in view
