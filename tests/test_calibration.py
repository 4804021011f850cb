"""Whole calibrations and single steps in the simulator: real renderer, real detector, the sim
robot with its 7A6 kinematics and repeatability, all from fixed seeds."""

import math
import threading
from pathlib import Path

import numpy as np
import pytest

from wocfd import geometry
from wocfd.calibration import CalibrationParams, calibrate
from wocfd.calibration.engine import ImprovedRun
from wocfd.errors import CalibrationAborted, CalibrationError
from wocfd.safety import SafetyLimits
from wocfd.sim import random_scenes
from wocfd.sim.plugins import SimCamera, SimRobot
from wocfd.sim.scene import default_scene, load_scene
from wocfd.sim.world import create_world

SCENES = Path(__file__).resolve().parents[1] / "sim" / "scenes"  # the bundled scenes


def cell(scene, name="cell", limits=None):
    world = create_world(name, scene)
    robot = SimRobot(world=name, limits=limits)
    camera = SimCamera(world=name)
    robot.connect()
    camera.open()
    return world, robot, camera


def errors(result, scene):
    pos, ang = geometry.frame_error(result.base_T_wobj, scene.work_object.base_T_wobj)
    return pos, math.degrees(ang)


class Recorder:
    def __init__(self):
        self.transitions, self.moves, self.images, self.progress = [], [], [], []

    def on_transition(self, old, new, reason):
        self.transitions.append((old, new))

    def on_move(self, commanded, reached, duration_s):
        self.moves.append(duration_s)

    def on_image(self, image, stamp, detection, purpose):
        self.images.append(purpose)

    def on_progress(self, fraction, message):
        self.progress.append(fraction)


@pytest.mark.parametrize("seed", [3, 8, 21, 34])
def test_random_scenes_calibrate_within_the_targets(seed):
    scene = random_scenes.random_scene(seed)
    _, robot, camera = cell(scene)
    result = calibrate(robot, camera, scene.work_object_spec())
    pos, ang = errors(result, scene)
    assert pos < 0.12 and ang < 0.08          # the benchmark's p95 targets, per scene
    assert result.stats.robot_time_s < 20.0
    assert result.uncertainty_mm > 0 and result.uncertainty_rad > 0


def test_paper_table2_scene():
    scene = load_scene(SCENES / "paper-table2.yaml")
    _, robot, camera = cell(scene)
    rec = Recorder()
    result = calibrate(robot, camera, scene.work_object_spec(), observer=rec)
    pos, ang = errors(result, scene)
    assert pos < 0.08 and ang < 0.05
    assert [new for _, new in rec.transitions] == [
        "CAMERA_ORIENTATION", "VIRTUAL_TCP", "SECOND_VIEW", "POINTS", "FRAME", "DONE"]
    assert len(rec.moves) == result.stats.moves and len(rec.images) == result.stats.images
    assert rec.progress == sorted(rec.progress) and rec.progress[-1] == 1.0
    assert set(result.points_mm) == {"origin", "x_axis", "xy_plane"}
    truth = {n: geometry.transform_points(scene.work_object.base_T_wobj, p)
             for n, p in scene.work_object.features.items()}
    for name, point in result.points_mm.items():
        assert np.linalg.norm(point - truth[name]) < 0.12


def test_default_scene():
    scene = default_scene()
    _, robot, camera = cell(scene)
    run = ImprovedRun(robot, camera, scene.work_object_spec(), CalibrationParams(), None, None,
                      None)
    declared = set(vars(run))
    pos, ang = errors(run.run(), scene)
    assert pos < 0.12 and ang < 0.08
    assert set(vars(run)) == declared          # the run's state is what __init__ declares
    assert [type(r).__name__ for r in (run.orientation, run.tcp, run.second, run.points)] == [
        "OrientationResult", "VirtualTcpResult", "SecondViewResult", "PointsResult"]


def test_extra_points_are_fitted_by_least_squares_with_residuals():
    base = random_scenes.random_scene(5)
    nominal = base.nominal
    scene = base.replace(nominal=type(nominal)(base_T_wobj=nominal.base_T_wobj,
                                               designated_points=nominal.designated_points,
                                               extra_points=("p4",)))
    _, robot, camera = cell(scene)
    result = calibrate(robot, camera, scene.work_object_spec())
    assert set(result.residuals_mm) == {"origin", "x_axis", "xy_plane", "p4"}
    assert 0.0 < result.residual_mm < 0.1
    pos, ang = errors(result, scene)
    assert pos < 0.12 and ang < 0.08


def test_a_cached_camera_calibration_skips_the_camera_steps():
    scene = random_scenes.random_scene(8)
    _, robot, camera = cell(scene, "first")
    first = calibrate(robot, camera, scene.work_object_spec())
    _, robot, camera = cell(scene.replace(seed=scene.seed + 1), "second")
    rec = Recorder()
    again = calibrate(robot, camera, scene.work_object_spec(),
                      camera_calibration=first.camera_calibration, observer=rec)
    assert rec.transitions == [("IDLE", "POINTS"), ("POINTS", "CAMERA_CHECK"),
                               ("CAMERA_CHECK", "FRAME"), ("FRAME", "DONE")]
    assert again.stats.robot_time_s < 0.7 * first.stats.robot_time_s
    pos, ang = errors(again, scene)
    assert pos < 0.12 and ang < 0.08


def step_run(scene):
    """A run whose steps a test calls one at a time, with the scene's origin as the anchor."""
    _, robot, camera = cell(scene)
    run = ImprovedRun(robot, camera, scene.work_object_spec(), CalibrationParams(), None, None,
                      None)
    anchor = geometry.transform_points(scene.work_object.base_T_wobj,
                                       scene.work_object.features["origin"])
    return run, anchor


def test_camera_orientation_alone_finds_the_line_of_sight_and_scale():
    scene = random_scenes.random_scene(13)
    run, anchor = step_run(scene)
    o = run.camera_orientation()
    cam = scene.camera
    u, v = o.target_px
    ray = np.array([(u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, 1.0])
    ray_flange = cam.flange_T_camera[:3, :3] @ (ray / np.linalg.norm(ray))
    assert math.degrees(math.acos(ray_flange @ o.flange_R_camera[:, 2])) < 0.2
    distance = np.linalg.norm(geometry.transform_points(
        geometry.invert(o.view1_pose @ cam.flange_T_camera), anchor))
    assert o.scale_px_per_mm == pytest.approx(cam.fx / distance, rel=0.01)
    assert o.depth_mm == pytest.approx(distance, rel=0.15)   # from q: noisy, a correction only
    assert run.stats.moves == 6


def test_virtual_tcp_and_second_view_find_the_anchor_on_the_line_of_sight():
    run, anchor = step_run(random_scenes.random_scene(13))
    o = run.camera_orientation()
    second = run.second_view(o, run.virtual_tcp(o))
    assert np.linalg.norm(second.base_p_anchor - anchor) < 0.1
    assert second.anchor_point == "origin"
    # the virtual TCP is the anchor's flange position at the first view
    in_flange = geometry.transform_points(geometry.invert(o.view1_pose), anchor)
    assert np.linalg.norm(second.flange_p_vtcp - in_flange) < 0.1


def test_abort_stops_between_moves():
    scene = random_scenes.random_scene(3)
    world, robot, camera = cell(scene)
    abort = threading.Event()

    class AbortAfterFive(Recorder):
        def on_move(self, commanded, reached, duration_s):
            super().on_move(commanded, reached, duration_s)
            if len(self.moves) == 5:
                abort.set()

    rec = AbortAfterFive()
    with pytest.raises(CalibrationAborted, match="aborted by request"):
        calibrate(robot, camera, scene.work_object_spec(), observer=rec, abort=abort)
    assert len(rec.moves) == 5 and world.moves == 5
    assert rec.transitions[-1] == ("CAMERA_ORIENTATION", "ABORTED")


@pytest.mark.parametrize("error", [ConnectionResetError("reset by peer"),
                                   RuntimeError("a library's own error")])
def test_any_failure_in_a_run_stops_the_robot(error):
    """Not only wocfd's own errors: a library's exception that escapes a plugin (a socket
    error) or a bug still sends a stop before it propagates."""
    scene = random_scenes.random_scene(3)
    world, robot, camera = cell(scene)
    stops = []
    real_stop = robot.stop

    def stop():
        stops.append(world.moves)
        real_stop()
    robot.stop = stop

    class FailOnMoveFour(Recorder):
        def on_move(self, commanded, reached, duration_s):
            super().on_move(commanded, reached, duration_s)
            if len(self.moves) == 4:
                raise error

    with pytest.raises(type(error)):
        calibrate(robot, camera, scene.work_object_spec(), observer=FailOnMoveFour())
    assert stops == [4]


def test_a_lost_feature_fails_the_step_with_the_reason():
    scene = random_scenes.random_scene(3)
    world, robot, camera = cell(scene)

    class HideEverything(Recorder):
        def on_transition(self, old, new, reason):
            super().on_transition(old, new, reason)
            if new == "POINTS":
                world.faults.hidden_features.update(scene.work_object.features)

    rec = HideEverything()
    with pytest.raises(CalibrationError) as info:
        calibrate(robot, camera, scene.work_object_spec(), observer=rec)
    assert info.value.step == "POINTS"
    assert "feature lost" in info.value.reason
    assert rec.transitions[-1] == ("POINTS", "FAILED")


def test_an_unreachable_point_fails_with_the_reason():
    base = random_scenes.random_scene(3)
    features = dict(base.work_object.features)
    wobj_T_base = geometry.invert(base.work_object.base_T_wobj)
    features["far"] = geometry.transform_points(wobj_T_base, [1500.0, 0.0, 90.0])  # out of reach
    scene = base.replace(
        work_object=type(base.work_object)(base_T_wobj=base.work_object.base_T_wobj,
                                           features=features),
        nominal=type(base.nominal)(base_T_wobj=base.nominal.base_T_wobj,
                                   designated_points=base.nominal.designated_points,
                                   extra_points=("far",)))
    _, robot, camera = cell(scene, limits=SafetyLimits(max_step_mm=2000.0,
                                                       envelope_min_mm=(-2000, -2000, -500),
                                                       envelope_max_mm=(2000, 2000, 2000)))
    with pytest.raises(CalibrationError) as info:
        calibrate(robot, camera, scene.work_object_spec())
    assert info.value.step == "POINTS"
    assert "point far is out of the robot's reach" in info.value.reason


def test_the_safety_gate_refuses_a_big_step_and_nothing_moves_past_it():
    scene = random_scenes.random_scene(3)
    world, robot, camera = cell(scene, limits=SafetyLimits(max_step_mm=100.0))
    with pytest.raises(CalibrationError) as info:
        calibrate(robot, camera, scene.work_object_spec())
    assert "safety gate refused" in info.value.reason
    assert "exceeds the maximum step 100.0 mm" in info.value.reason
    before = world.reported_pose()
    assert np.allclose(robot.flange_pose(), before)


def test_the_paper_procedure_as_written_converges_slowly_where_it_converges():
    scene = random_scenes.random_scene(0)
    _, robot, camera = cell(scene)
    result = calibrate(robot, camera, scene.work_object_spec(), CalibrationParams(method="paper"))
    pos, _ = errors(result, scene)
    assert pos < 2.0
    assert result.stats.moves > 60


def test_the_paper_procedure_fails_with_a_clear_reason_where_it_stalls():
    scene = load_scene(SCENES / "paper-table2.yaml")
    _, robot, camera = cell(scene)
    with pytest.raises(CalibrationError, match="did not converge"):
        calibrate(robot, camera, scene.work_object_spec(), CalibrationParams(method="paper"))


def test_a_configured_target_pixel_centres_the_anchor_first():
    scene = random_scenes.random_scene(8)
    _, robot, camera = cell(scene)
    params = CalibrationParams(target_px=(639.5, 359.5))
    result = calibrate(robot, camera, scene.work_object_spec(), params)
    assert result.camera_calibration.target_px == (639.5, 359.5)
    pos, ang = errors(result, scene)
    assert pos < 0.12 and ang < 0.08


def test_with_nothing_in_view_it_tries_the_stand_off_pose_above_the_nominal_origin():
    scene = load_scene(SCENES / "paper-table2.yaml")
    start = scene.robot.start.copy()
    start[:3, 3] += [0.0, 250.0, 0.0]                   # the part is out of view from here
    scene = scene.replace(robot=type(scene.robot)(**{**scene.robot.__dict__, "start": start}))
    _, robot, camera = cell(scene)
    rec = Recorder()
    wobj = scene.work_object_spec()
    result = calibrate(robot, camera, wobj, observer=rec)
    assert rec.images[:2] == ["the anchor feature", "the anchor feature"]
    pos, ang = errors(result, scene)
    assert pos < 0.12 and ang < 0.08
    world, robot, camera = cell(scene, "blind")
    world.faults.hidden_features.update(scene.work_object.features)    # nothing anywhere
    with pytest.raises(CalibrationError, match="mm above the nominal origin; teach a search_pose"):
        calibrate(robot, camera, wobj)
