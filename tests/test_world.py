import math
import threading
from pathlib import Path

import numpy as np
import pytest

from wocfd import geometry
from wocfd.clock import SimClock
from wocfd.errors import CameraError, DriverOperationError, RobotFaultError, UnreachableError
from wocfd.plugins import RobotFault
from wocfd.safety import MotionSpeed
from wocfd.sim.render import CUSP_GREY, PLATE_GREY, cusp_shape
from wocfd.sim.scene import SceneCamera, SceneRobot, default_scene
from wocfd.sim.world import (SimWorld, clear_worlds, create_world, drop_world, get_world,
                             open_world, trapezoid_duration, trapezoid_position, world_names)

DEG = math.pi / 180.0
START = geometry.pose_from_xyz_rpy_deg([450.0, 0.0, 400.0], [180.0, 0.0, 0.0])  # the default start


def free_world(**robot):
    """The default scene with a 'free' robot (no reach limits), robot options overridden."""
    scene = default_scene()
    scene = scene.replace(robot=SceneRobot(model="free", start=START, **robot))
    return SimWorld(scene)


def moved(t, dx=0.0, dy=0.0, dz=0.0, axis=(0, 0, 1), angle=0.0):
    out = np.array(t, dtype=float)
    out[:3, 3] += [dx, dy, dz]
    out[:3, :3] = out[:3, :3] @ geometry.axis_angle_to_matrix(axis, angle)
    return out


# --- motion-time model -----------------------------------------------------------------------

def test_trapezoid_numbers():
    # 100 mm at 250 mm/s, 1200 mm/s^2: ramps of 0.2083 s, cruise 0.1917 s
    assert trapezoid_duration(100.0, 250.0, 1200.0) == pytest.approx(100 / 250 + 250 / 1200)
    # 20 mm never reaches 250 mm/s (needs 52.1 mm): triangular, 2 sqrt(d/a)
    assert trapezoid_duration(20.0, 250.0, 1200.0) == pytest.approx(2 * math.sqrt(20 / 1200))
    assert trapezoid_duration(0.0, 250.0, 1200.0) == 0.0
    # exactly at the boundary both formulas agree
    d = 250.0 ** 2 / 1200.0
    assert trapezoid_duration(d, 250.0, 1200.0) == pytest.approx(2 * math.sqrt(d / 1200))


@pytest.mark.parametrize("distance", [20.0, 52.0, 100.0, 400.0])
def test_trapezoid_position_is_continuous_and_monotonic(distance):
    total = trapezoid_duration(distance, 250.0, 1200.0)
    t = np.linspace(-0.1, total + 0.1, 2001)
    s = np.array([trapezoid_position(x, distance, 250.0, 1200.0) for x in t])
    assert s[0] == 0.0 and s[-1] == distance
    assert np.all(np.diff(s) >= -1e-12)
    assert np.max(np.abs(np.diff(s))) < 250.0 * (t[1] - t[0]) * 1.0001   # never above speed
    assert trapezoid_position(total / 2, distance, 250.0, 1200.0) == pytest.approx(distance / 2)


def test_motion_times_of_the_world():
    w = free_world()
    # translation only
    m = w.plan_move(moved(START, dx=100.0))
    assert m.duration_s == pytest.approx(0.4 + 250 / 1200)
    assert m.settle_s == 0.2 and m.total_s == pytest.approx(0.8083333, abs=1e-6)
    # rotation only: 90 deg at 60 deg/s, same 0.2083 s ramp => 288 deg/s^2
    m = w.plan_move(moved(START, angle=90 * DEG))
    assert m.duration_s == pytest.approx(1.5 + 250 / 1200)
    # both: the longer wins
    m = w.plan_move(moved(START, dx=10.0, angle=90 * DEG))
    assert m.duration_s == pytest.approx(1.5 + 250 / 1200)
    # short rotation: triangular, 2 sqrt(5 deg / 288 deg/s^2)
    m = w.plan_move(moved(START, angle=5 * DEG))
    assert m.duration_s == pytest.approx(2 * math.sqrt(5 / 288))
    # a slower requested speed is used, a faster one capped at the scene's
    m = w.plan_move(moved(START, dx=100.0), MotionSpeed(100.0, 10 * DEG))
    assert m.duration_s == pytest.approx(1.0 + 100 / 1200)
    assert m.speed.linear_mm_s == 100.0
    m = w.plan_move(moved(START, dx=100.0), MotionSpeed(1000.0, 10.0))
    assert m.duration_s == pytest.approx(0.4 + 250 / 1200)
    assert m.speed == MotionSpeed(250.0, 60 * DEG)
    # a zero-length move takes no time but still settles
    m = w.plan_move(START)
    assert (m.duration_s, m.total_s) == (0.0, 0.2)


def test_scene_speeds_change_the_motion_time():
    w = free_world(speed_mm_s=100.0, accel_mm_s2=500.0, settle_s=0.5)
    m = w.plan_move(moved(START, dx=100.0))
    assert m.duration_s == pytest.approx(1.0 + 100 / 500)
    assert m.total_s == pytest.approx(1.7)


def test_execute_advances_the_clock_and_arrives():
    w = free_world(repeatability_mm=0.0, repeatability_rad=0.0)
    target = moved(START, dx=100.0, dy=-30.0, angle=10 * DEG)
    m = w.plan_move(target)
    assert w.clock.now() == 0.0 and np.array_equal(w.reported_pose(), START)  # plan changes nothing
    w.execute(m)
    assert w.clock.now() == pytest.approx(m.duration_s + 0.2)
    np.testing.assert_allclose(w.reported_pose(), target)
    np.testing.assert_allclose(w.truth.base_T_flange, target)
    assert w.moves == 1


def test_pose_at_follows_the_straight_line():
    w = free_world()
    target = moved(START, dx=200.0, dz=-100.0, axis=(1, 0, 0), angle=30 * DEG)
    m = w.plan_move(target)
    np.testing.assert_allclose(m.pose_at(-1.0), START)
    np.testing.assert_allclose(m.pose_at(0.0), START)
    np.testing.assert_allclose(m.pose_at(m.duration_s), target)
    mid = m.pose_at(m.duration_s / 2)
    np.testing.assert_allclose(mid[:3, 3], (START[:3, 3] + target[:3, 3]) / 2, atol=1e-9)
    assert geometry.rotation_between(START, mid) == pytest.approx(15 * DEG)
    # position and rotation stay in step: same fraction of the way
    for t in np.linspace(0, m.duration_s, 7):
        p = m.pose_at(t)
        f = np.linalg.norm(p[:3, 3] - START[:3, 3]) / np.linalg.norm(target[:3, 3] - START[:3, 3])
        assert geometry.rotation_between(START, p) == pytest.approx(f * 30 * DEG, abs=1e-9)


def test_a_stale_motion_is_refused():
    w = free_world()
    first = w.plan_move(moved(START, dx=10.0))
    second = w.plan_move(moved(START, dx=20.0))
    w.execute(first)
    with pytest.raises(DriverOperationError, match="planned from another pose"):
        w.execute(second)


def test_halt_stops_part_way():
    w = free_world(repeatability_mm=0.0, repeatability_rad=0.0)
    m = w.plan_move(moved(START, dx=100.0))
    w.halt(m, m.duration_s / 2)
    np.testing.assert_allclose(w.reported_pose()[:3, 3], START[:3, 3] + [50.0, 0, 0], atol=1e-9)
    w2 = free_world(repeatability_mm=0.0, repeatability_rad=0.0)
    m2 = w2.plan_move(moved(START, dx=100.0))
    w2.halt(m2, 99.0)
    np.testing.assert_allclose(w2.reported_pose(), m2.target)


# --- 7A6 reach along the path ----------------------------------------------------------------

def test_plan_move_checks_reach_and_changes_nothing():
    w = SimWorld(default_scene())
    q0 = w.joint_positions()
    with pytest.raises(UnreachableError, match=r"target flange pose \(750.0, 0.0, 300.0\) mm "
                                               r"is out of reach by 37.9 mm"):
        w.plan_move(moved(START, dx=300.0, dz=-100.0))
    with pytest.raises(UnreachableError, match=r"joint 5 at 1\d\d\.\d deg is outside its limits"):
        w.plan_move(moved(START, dz=300.0))
    assert np.array_equal(w.reported_pose(), START) and w.clock.now() == 0.0
    np.testing.assert_array_equal(w.joint_positions(), q0)


def test_plan_move_checks_the_path_not_only_the_ends():
    scene = default_scene()
    a = geometry.pose_from_xyz_rpy_deg([-200.0, 300.0, 400.0], [180.0, 0.0, 0.0])
    b = geometry.pose_from_xyz_rpy_deg([-200.0, -300.0, 400.0], [180.0, 0.0, 0.0])
    w = SimWorld(scene.replace(robot=SceneRobot(model="itri-7a6", start=a)))
    SimWorld(scene.replace(robot=SceneRobot(model="itri-7a6", start=b)))   # b is reachable
    with pytest.raises(UnreachableError, match="the path passes"):
        w.plan_move(b)


def test_joint_positions_follow_the_moves():
    w = SimWorld(default_scene())
    arm = w._arm
    np.testing.assert_allclose(arm.forward(w.joint_positions()), START, atol=1e-9)
    target = moved(START, dx=40.0, dy=60.0, dz=-80.0, axis=(0, 1, 0), angle=15 * DEG)
    m = w.plan_move(target)
    assert m.joints.shape == (len(m.fractions), 6)
    assert np.max(np.abs(np.diff(m.joints, axis=0))) < 2 * DEG
    w.execute(m)
    np.testing.assert_allclose(arm.forward(w.joint_positions()), target, atol=1e-9)
    np.testing.assert_allclose(arm.forward(m.joints_at(m.duration_s / 3)),
                               m.pose_at(m.duration_s / 3), atol=1e-9)
    assert free_world().joint_positions() is None


# --- repeatability ---------------------------------------------------------------------------

def deviations(world, n, render_every=0):
    """(translation mm (n, 3), rotation rad (n, 3)) of actual vs reported after n moves."""
    dt, dr = [], []
    for k in range(n):
        target = moved(START, dx=20.0 * ((k % 3) - 1), dy=10.0 * (k % 2))
        world.execute(world.plan_move(target))
        actual, reported = world.truth.base_T_flange, world.reported_pose()
        dt.append(actual[:3, 3] - reported[:3, 3])
        dr.append(geometry.matrix_to_rotvec(reported[:3, :3].T @ actual[:3, :3]))
        if render_every and k % render_every == 0:
            world.render()
    return np.array(dt), np.array(dr)


def test_repeatability_statistics():
    w = free_world(repeatability_mm=0.05, repeatability_rad=0.002 * DEG)
    dt, dr = deviations(w, 3000)
    # sigma per axis within 5 % (3000 draws: the standard error of sigma is 1.3 %)
    np.testing.assert_allclose(dt.std(axis=0), 0.05, rtol=0.05)
    np.testing.assert_allclose(dr.std(axis=0), 0.002 * DEG, rtol=0.05)
    assert np.all(np.abs(dt.mean(axis=0)) < 4 * 0.05 / math.sqrt(3000))
    assert abs(np.corrcoef(dt[:, 0], dt[:, 1])[0, 1]) < 0.08
    # the reported pose is the commanded one, never the actual
    assert np.all(np.linalg.norm(dt, axis=1) > 0.0)


def test_repeatability_is_seeded_and_independent_of_images():
    a, _ = deviations(free_world(), 20)
    b, _ = deviations(free_world(), 20, render_every=1)      # images in between
    np.testing.assert_array_equal(a, b)
    other = default_scene().replace(seed=43, robot=SceneRobot(model="free", start=START))
    c, _ = deviations(SimWorld(other), 20)
    assert not np.allclose(a, c)


def test_zero_repeatability_arrives_exactly():
    w = free_world(repeatability_mm=0.0, repeatability_rad=0.0)
    dt, dr = deviations(w, 5)
    assert np.all(dt == 0.0) and np.all(dr == 0.0)


# --- faults ----------------------------------------------------------------------------------

@pytest.mark.parametrize("switch, fault", [("protective_stop", RobotFault.PROTECTIVE_STOP),
                                           ("emergency_stop", RobotFault.EMERGENCY_STOP),
                                           ("program_stopped", RobotFault.PROGRAM_STOPPED)])
def test_robot_faults_refuse_moves_and_show_in_the_state(switch, fault):
    w = free_world()
    m = w.plan_move(moved(START, dx=10.0))
    setattr(w.faults, switch, True)
    assert w.robot_state().fault is fault
    with pytest.raises(RobotFaultError, match=fault.value):
        w.plan_move(moved(START, dx=10.0))
    with pytest.raises(RobotFaultError):
        w.execute(m)
    assert w.moves == 0 and w.clock.now() == 0.0
    w.faults.clear()
    assert w.robot_state().fault is None
    w.execute(m)


def test_emergency_stop_outranks_the_other_faults():
    w = free_world()
    w.faults.program_stopped = w.faults.protective_stop = w.faults.emergency_stop = True
    assert w.robot_state().fault is RobotFault.EMERGENCY_STOP


def test_drop_feedback_freezes_the_state():
    w = free_world()
    assert w.robot_state().stamp == 0.0
    w.clock.advance(1.0)
    assert w.robot_state().stamp == 1.0
    w.faults.drop_feedback = True
    w.execute(w.plan_move(moved(START, dx=50.0)))
    state = w.robot_state()
    assert state.stamp == 1.0
    np.testing.assert_array_equal(state.base_T_flange, START)       # the old sample
    assert w.reported_pose()[0, 3] == pytest.approx(500.0)          # the controller moved
    w.faults.drop_feedback = False
    assert w.robot_state().stamp == w.clock.now() > 1.0


def test_camera_lost():
    w = free_world()
    w.faults.camera_lost = True
    with pytest.raises(CameraError):
        w.render()


# --- the camera ------------------------------------------------------------------------------

def plain_camera(k1=0.0, cx=640.0, cy=360.0):
    return SceneCamera(resolution=(1280, 720), fx=1100.0, fy=1050.0, cx=cx, cy=cy, k1=k1,
                       flange_T_camera=geometry.pose_from_xyz_rpy_deg([-70, 0, 40], [0, 16, 0]),
                       blur_px=0.0, grey_noise=0.0)


def world_with_camera(camera, start=START):
    scene = default_scene()
    return SimWorld(scene.replace(camera=camera,
                                  robot=SceneRobot(model="free", start=start,
                                                   repeatability_mm=0.0, repeatability_rad=0.0)))


def expected_corner_coverage(camera, truth, name, point, window, sub=16):
    """Coverage of the pixels in ``window`` (x0, y0, size) by the cusp's wedge near its vertex,
    from this test's own pinhole + k1 projection (SceneCamera.project) of the vertex and of a
    point 2 mm along each leg; supersampled ``sub`` x ``sub`` per pixel."""
    shape = cusp_shape(name)
    legs = [shape.bisector_rad - shape.opening_rad / 2, shape.bisector_rad + shape.opening_rad / 2]
    ct = truth.camera_T_wobj
    pts = [np.asarray(point)] + [np.asarray(point) + 2.0 * np.array([math.cos(a), math.sin(a), 0])
                                 for a in legs]
    uv = camera.project(geometry.transform_points(ct, np.array(pts)))
    vertex, d1, d2 = uv[0], uv[1] - uv[0], uv[2] - uv[0]
    x0, y0, size = window
    offsets = (np.arange(sub) + 0.5) / sub - 0.5
    gx, gy = np.meshgrid(np.arange(x0, x0 + size), np.arange(y0, y0 + size))
    sx = (gx[..., None, None] + offsets[None, None, None, :]) - vertex[0]
    sy = (gy[..., None, None] + offsets[None, None, :, None]) - vertex[1]
    c1 = d1[0] * sy - d1[1] * sx            # side of leg 1, leg 2 and the wedge between them
    c2 = d2[0] * sy - d2[1] * sx
    inside_sign = np.sign(d1[0] * d2[1] - d1[1] * d2[0])
    inside = (c1 * inside_sign >= 0) & (c2 * inside_sign <= 0)
    return inside.mean(axis=(2, 3)), vertex


@pytest.mark.parametrize("k1, pixel", [(0.0, (640.0, 360.0)), (0.0, (900.0, 150.0)),
                                       (-0.2, (1000.0, 560.0)), (0.15, (300.0, 200.0))])
def test_rendered_cusp_corner_lands_where_the_pinhole_model_puts_it(k1, pixel):
    from wocfd.sim.random_scenes import viewing_pose
    camera = plain_camera(k1=k1, cx=652.0, cy=347.0)
    scene = default_scene()
    origin = scene.work_object.base_T_wobj[:3, 3]
    # look at the origin from 250 mm so that (undistorted) it lands at ``pixel``
    start = viewing_pose(origin, START[:3, :3], camera, pixel, 250.0)
    w = world_with_camera(camera, start)
    image = w.render().astype(float)
    coverage = (PLATE_GREY - image) / (PLATE_GREY - CUSP_GREY)
    truth = w.truth
    _, vertex = expected_corner_coverage(camera, truth, "origin", [0, 0, 0], (0, 0, 1))
    if k1 == 0.0:
        assert vertex == pytest.approx(pixel, abs=1e-9)
    x0, y0 = int(round(vertex[0])) - 6, int(round(vertex[1])) - 6
    expected, _ = expected_corner_coverage(camera, truth, "origin", [0, 0, 0], (x0, y0, 13))
    measured = coverage[y0:y0 + 13, x0:x0 + 13]
    # rounding to grey levels: 0.5 / 160 coverage; supersampling: ~1/256 at edge pixels
    assert np.max(np.abs(measured - expected)) < 0.03
    assert abs(measured.sum() - expected.sum()) < 0.2          # 0.05 px of shift would be ~0.3


def test_the_pinhole_model_would_notice_a_wrong_k1():
    # The check above can fail: predicting with k1 = 0 a view rendered with k1 = -0.2 misses.
    from wocfd.sim.random_scenes import viewing_pose
    camera = plain_camera(k1=-0.2)
    origin = default_scene().work_object.base_T_wobj[:3, 3]
    w = world_with_camera(camera, viewing_pose(origin, START[:3, :3], camera, (1000, 560), 250))
    coverage = (PLATE_GREY - w.render().astype(float)) / (PLATE_GREY - CUSP_GREY)
    wrong = plain_camera(k1=0.0)
    _, vertex = expected_corner_coverage(wrong, w.truth, "origin", [0, 0, 0], (0, 0, 1))
    x0, y0 = int(round(vertex[0])) - 6, int(round(vertex[1])) - 6
    expected, _ = expected_corner_coverage(wrong, w.truth, "origin", [0, 0, 0], (x0, y0, 13))
    assert np.max(np.abs(coverage[y0:y0 + 13, x0:x0 + 13] - expected)) > 0.5


def test_render_uses_the_actual_pose_and_hides_features():
    w = SimWorld(default_scene())
    image = w.render()
    assert image.shape == (720, 1280) and image.dtype == np.uint8
    truth = w.truth
    u, v = w.scene.camera.project(geometry.transform_points(truth.camera_T_wobj, [0, 0, 0]))[0]
    assert 0 < u < 1280 and 0 < v < 720
    near = (slice(int(v) - 15, int(v) + 16), slice(int(u) - 15, int(u) + 16))
    assert image[near].min() < 100                    # a dark cusp at the origin
    w.faults.hidden_features.add("origin")
    assert w.render()[near].min() > 170               # plate only
    assert w.frames == 2


def test_images_are_noisy_and_seeded():
    a, b = SimWorld(default_scene()), SimWorld(default_scene())
    ia, ib = a.render(), b.render()
    np.testing.assert_array_equal(ia, ib)
    assert not np.array_equal(ia, a.render())         # fresh noise every frame
    plate = ia[600:700, 50:250].astype(float)         # no cusp there
    assert plate.std() == pytest.approx(2.0, rel=0.1)


# --- registry --------------------------------------------------------------------------------

def test_registry():
    assert world_names() == []
    w = create_world("cell-1")
    assert get_world("cell-1") is w and w.scene.name == "default"
    with pytest.raises(ValueError, match="exists already"):
        create_world("cell-1")
    with pytest.raises(LookupError, match="no simulated world named 'cell-2'.*cell-1"):
        get_world("cell-2")
    assert open_world("cell-1") is w
    drop_world("cell-1")
    drop_world("cell-1")                               # dropping twice is fine
    assert world_names() == []
    create_world("a", clock=SimClock(5.0))
    assert get_world("a").clock.now() == 5.0
    clear_worlds()
    assert world_names() == []


def test_registry_is_thread_safe():
    made = []

    def make(i):
        made.append(open_world("shared"))

    threads = [threading.Thread(target=make, args=(i,)) for i in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=10)
    assert len(made) == 8 and all(w is made[0] for w in made)


def test_open_world_refuses_a_second_scene(tmp_path):
    from wocfd.sim.random_scenes import write_scene
    from wocfd.sim.scene import load_scene
    path = tmp_path / "a.yaml"
    write_scene(default_scene().replace(seed=7), path)
    w = open_world("x", str(path))
    assert w.scene.seed == 7 and open_world("x", str(path)) is w
    assert open_world("x") is w
    with pytest.raises(ValueError, match="already runs scene"):
        open_world("x", str(Path(__file__).resolve().parents[1] / "sim" / "scenes"
                            / "paper-table2.yaml"))
    assert load_scene(path).seed == 7
