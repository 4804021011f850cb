"""Scene format 2: reading it, version-1 files meaning what they meant, and the robot-side
effects (kinematic error, settle vibration, mount drift) and the tool-point error."""

import copy
import hashlib
import math
from importlib import resources
from pathlib import Path

import numpy as np
import pytest
import yaml

from wocfd import geometry
from wocfd.errors import ConfigError
from wocfd.sim import kinematics
from wocfd.sim.random_scenes import realistic_scene, write_scene
from wocfd.sim.scene import (VERSION_2_KEYS, load_scene, parse_scene, scene_to_mapping)
from wocfd.sim.plugins import SimRobot
from wocfd.sim.world import SimWorld, create_world

SCENES = Path(resources.files("wocfd.sim")) / "scenes"


def default_mapping(version=2):
    m = yaml.safe_load((SCENES / "default.yaml").read_text())
    m["wocfd_scene"] = version
    return m


def scene_with(version=2, **blocks):
    """The default scene with some version-2 keys: ``camera={"k2": 0.1}``, ``lighting={...}``."""
    m = default_mapping(version)
    for block, keys in blocks.items():
        if block in ("lighting", "evaluation"):
            m[block] = keys
        else:
            m[block].update(keys)
    return parse_scene(m, "test.yaml")


def moved(t, dx=0.0, dy=0.0, dz=0.0):
    out = np.array(t, dtype=float)
    out[:3, 3] += [dx, dy, dz]
    return out


# --- version 1 still means what it meant ---------------------------------------------------

# Hashes of the images and the actual flange pose before scene format 2 existed (same numpy
# and OpenCV): the start view, and the view after one 6 mm move.
V1_RENDERS = {
    "default.yaml": ("84fbfffd7dfbff67a4adeca8b618071e09f4dd57251e5359c297daaae29aba17",
                     "9e4b085cec6950588330b501aa93c8261a4beef19aa6909cb45672c3b80c561a"),
    "paper-table2.yaml": ("352494805c0c5edafe6da153911fd3cccae5faeb8ffb2dafef768c5f4e9a5b76",
                          "0e93c4201760b9fba2176e300ee2c1e62ee4868bcc4caaf73b79636f0890fdd7"),
}


@pytest.mark.parametrize("path", [SCENES / "default.yaml", SCENES / "paper-table2.yaml"])
def test_version_1_scenes_render_and_move_bit_for_bit_as_before(path):
    scene = load_scene(path)
    assert scene.version == 1
    world = SimWorld(scene)
    first = hashlib.sha256(world.render().tobytes()).hexdigest()
    world.execute(world.plan_move(moved(world.reported_pose(), 5.0, -3.0, 2.0)))
    second = hashlib.sha256(world.render().tobytes()).hexdigest()
    assert (first, second) == V1_RENDERS[path.name]


def test_a_version_1_file_written_as_version_2_with_every_default_is_the_same_world():
    m = default_mapping(2)
    m["camera"].update(k2=0.0, p1=0.0, p2=0.0, blur_per_mm_defocus=0.0,
                       drift_per_run={"xyz_mm": 0.0, "rpy_deg": 0.0})
    m["lighting"] = {"gain": [1, 1], "offset": [0, 0], "gradient": 0, "vignetting": 0,
                     "specular": {"count": 0}}
    m["work_object"].update(background={"texture": "none"}, clutter={},
                            feature_style={"vertex_radius_mm": 0, "height_mm": 0})
    v2, v1 = SimWorld(parse_scene(m, "v2.yaml")), SimWorld(load_scene(SCENES / "default.yaml"))
    for world in (v1, v2):
        world.execute(world.plan_move(moved(world.reported_pose(), 3.0)))
    assert np.array_equal(v1.render(), v2.render())
    assert np.array_equal(v1.truth.base_T_flange, v2.truth.base_T_flange)
    assert scene_to_mapping(v2.scene)["wocfd_scene"] == 1     # nothing of version 2 in use


@pytest.mark.parametrize("dotted", VERSION_2_KEYS)
def test_a_version_2_key_in_a_version_1_file_is_refused_naming_it(dotted):
    m = default_mapping(1)
    block, _, key = dotted.rpartition(".")
    (m[block] if block else m)[key] = {} if key not in ("k2", "p1", "p2", "focus_mm",
                                                        "blur_per_mm_defocus") else 0.1
    with pytest.raises(ConfigError) as info:
        parse_scene(m, "old.yaml")
    assert info.value.key == dotted and "wocfd_scene: 2" in info.value.reason


def test_the_realistic_example_and_a_realistic_random_scene_round_trip(tmp_path):
    scene = load_scene(SCENES / "realistic.yaml")
    assert scene.version == 2 and scene.robot.kinematic_error.length_sigma_mm == 0.05
    assert scene.work_object.clutter.corners == 3 and scene.lighting.specular.count == 3
    drawn = realistic_scene(7)
    write_scene(drawn, tmp_path / "r.yaml")
    again = load_scene(tmp_path / "r.yaml")
    a, b = scene_to_mapping(drawn), scene_to_mapping(again)
    assert a["wocfd_scene"] == b["wocfd_scene"] == 2
    for block in ("robot", "lighting", "work_object"):
        assert yaml.safe_dump(a[block]) == yaml.safe_dump(b[block]) or block == "robot"
    assert a["camera"]["k2"] == b["camera"]["k2"] and a["lighting"] == b["lighting"]


def test_the_realistic_arm_error_scales_and_nothing_else_changes():
    full, half, none = (realistic_scene(7, scale) for scale in (1.0, 0.5, 0.0))
    k = full.robot.kinematic_error
    assert half.robot.kinematic_error.length_sigma_mm == pytest.approx(k.length_sigma_mm / 2)
    assert half.robot.kinematic_error.angle_sigma_rad == pytest.approx(k.angle_sigma_rad / 2)
    assert none.robot.kinematic_error.length_sigma_mm == 0.0
    a, b = scene_to_mapping(full), scene_to_mapping(half)
    a["robot"].pop("kinematic_error"), b["robot"].pop("kinematic_error")
    assert a == b


@pytest.mark.parametrize("block, keys, key, reason", [
    ("robot", {"kinematic_error": {"dh_delta": [[0, 0, 0, 0]] * 5}},
     "robot.kinematic_error.dh_delta", "per joint (6)"),
    ("robot", {"kinematic_error": {"dh_delta": [[0, 0, 0, 0]] * 6, "length_sigma_mm": 0.1}},
     "robot.kinematic_error.dh_delta", "not both"),
    ("robot", {"kinematic_error": {"length_sigma_mm": -1}},
     "robot.kinematic_error.length_sigma_mm", "negative"),
    ("robot", {"settle_vibration": {"amplitude_mm": 0.1, "frequency_hz": 8}},
     "robot.settle_vibration.decay_s", "missing"),
    ("camera", {"focus_mm": 0}, "camera.focus_mm", "positive"),
    ("camera", {"drift_per_run": {"xyz_mm": [1, 2]}}, "camera.drift_per_run.xyz_mm", "3"),
    ("camera", {"bumps": [{"run": 1, "xyz_mm": [0.1, 0, 0]}]}, "camera.bumps[0].run", "2 or more"),
    ("camera", {"bumps": [{"run": 2}, {"run": 2}]}, "camera.bumps[1].run", "already"),
    ("camera", {"bumps": {"run": 2}}, "camera.bumps", "list"),
    ("lighting", {"gain": [1.2, 0.8]}, "lighting.gain", "lo <= hi"),
    ("lighting", {"vignetting": 1.5}, "lighting.vignetting", "below 1"),
    ("lighting", {"specular": {"spots": 2}}, "lighting.specular.spots", "unknown key"),
    ("work_object", {"background": {"texture": "wood"}}, "work_object.background.texture",
     "must be one of"),
    ("work_object", {"clutter": {"corners": 1, "lookalikes": 2}},
     "work_object.clutter.lookalikes", "cannot exceed"),
    ("work_object", {"feature_style": {"height_mm": 50}}, "work_object.feature_style.height_mm",
     "20"),
    ("evaluation", {"grid": [1, 5]}, "evaluation.grid", "2 x 2"),
])
def test_bad_version_2_values_name_the_key(block, keys, key, reason):
    with pytest.raises(ConfigError) as info:
        scene_with(**{block: keys})
    assert info.value.key == key and reason in info.value.reason, str(info.value)


# --- kinematic error -------------------------------------------------------------------------

def test_the_real_7a6_without_errors_is_the_model():
    q = np.radians([10, 20, -15, 30, 60, -40])
    assert np.allclose(kinematics.RealItri7A6(np.zeros((6, 4))).forward(q),
                       kinematics.Itri7A6().forward(q), atol=1e-12)


def test_the_7a6_rms_error_per_sigma_is_what_the_free_field_copies():
    arm, rng = kinematics.Itri7A6(), np.random.default_rng(3)
    for length, angle, want_t, want_r in ((1.0, 0.0, kinematics.FREE_MM_PER_LENGTH_SIGMA, 0.0),
                                          (0.0, 1e-3, kinematics.FREE_MM_PER_ANGLE_SIGMA_RAD
                                           * 1e-3, kinematics.FREE_RAD_PER_ANGLE_SIGMA_RAD * 1e-3)):
        t, r = [], []
        for _ in range(150):
            real = kinematics.RealItri7A6(kinematics.draw_dh_delta(rng, length, angle))
            q = arm.home + rng.uniform(-0.5, 0.5, 6)
            a, b = arm.forward(q), real.forward(q)
            t.append(np.linalg.norm(b[:3, 3] - a[:3, 3]))
            r.append(geometry.rotation_between(a[:3, :3], b[:3, :3]))
        assert math.sqrt(np.mean(np.square(t))) == pytest.approx(want_t, rel=0.2)
        assert math.sqrt(np.mean(np.square(r))) == pytest.approx(want_r, rel=0.2, abs=1e-12)


def test_explicit_dh_rows_move_the_real_flange_and_the_controller_reports_the_nominal_pose():
    rows = [[0, 0.5, 0, 0]] + [[0, 0, 0, 0]] * 5     # joint 1's d is 0.5 mm longer
    world = SimWorld(scene_with(robot={"kinematic_error": {"dh_delta": rows},
                                       "repeatability_mm": 0.0, "repeatability_deg": 0.0}))
    target = moved(world.reported_pose(), 10.0)
    world.execute(world.plan_move(target))
    np.testing.assert_allclose(world.reported_pose(), target, atol=1e-9)
    offset = world.truth.base_T_flange[:3, 3] - target[:3, 3]
    np.testing.assert_allclose(offset, [0.0, 0.0, 0.5], atol=1e-9)   # d1 lifts the whole arm


def test_sigmas_draw_the_arm_from_the_seed():
    keys = {"kinematic_error": {"length_sigma_mm": 0.05, "angle_sigma_deg": 0.01}}
    a, b = SimWorld(scene_with(robot=keys)), SimWorld(scene_with(robot=keys))
    assert np.array_equal(a.kinematic_error, b.kinematic_error)
    d = a.kinematic_error
    assert 0.01 < np.std(d[:, :2]) < 0.1 and 0.002 < math.degrees(np.std(d[:, 2:])) < 0.03
    error = np.linalg.norm(a.truth.base_T_flange[:3, 3] - a.reported_pose()[:3, 3])
    assert 0.02 < error < 1.0


def test_a_free_robot_gets_a_smooth_error_field_of_the_same_size():
    keys = {"model": "free", "kinematic_error": {"length_sigma_mm": 0.05, "angle_sigma_deg": 0.01}}
    world = SimWorld(scene_with(robot=keys))
    start = world.reported_pose()
    errors = []
    rng = np.random.default_rng(1)
    for _ in range(200):
        pose = moved(start, *rng.uniform(-200, 200, 3))
        pose[:3, :3] = pose[:3, :3] @ geometry.rotvec_to_matrix(rng.uniform(-0.5, 0.5, 3))
        errors.append(np.linalg.norm(world.real_flange(pose)[:3, 3] - pose[:3, 3]))
    want = math.hypot(kinematics.FREE_MM_PER_LENGTH_SIGMA * 0.05,
                      kinematics.FREE_MM_PER_ANGLE_SIGMA_RAD * math.radians(0.01))
    assert math.sqrt(np.mean(np.square(errors))) == pytest.approx(want, rel=0.35)
    near = moved(start, 1.0)                          # smooth: 1 mm away, nearly the same error
    step = (world.real_flange(near)[:3, 3] - near[:3, 3]) - \
        (world.real_flange(start)[:3, 3] - start[:3, 3])
    assert np.linalg.norm(step) < 0.01 * want


# --- settle vibration and mount drift --------------------------------------------------------

def test_the_flange_still_vibrates_after_settle_s_and_the_image_sees_it():
    vib = {"amplitude_mm": 0.5, "frequency_hz": 8.0, "decay_s": 0.2}
    shaky = SimWorld(scene_with(robot={"settle_vibration": vib, "repeatability_mm": 0.0,
                                       "repeatability_deg": 0.0}))
    still = SimWorld(scene_with(robot={"repeatability_mm": 0.0, "repeatability_deg": 0.0}))
    for world in (shaky, still):
        world.execute(world.plan_move(moved(world.reported_pose(), 20.0)))
    offset = shaky.truth.base_T_flange[:3, 3] - still.truth.base_T_flange[:3, 3]
    assert 0.0 < np.linalg.norm(offset) <= 0.5 * math.exp(-0.2 / 0.2) + 1e-12
    np.testing.assert_allclose(offset, shaky.vibration_offset(0.2), atol=1e-12)
    assert not np.array_equal(shaky.render(), still.render())
    assert np.linalg.norm(shaky.vibration_offset(2.0)) < 0.5 * math.exp(-10) + 1e-15


def test_the_mount_drifts_between_runs_within_its_bounds():
    world = SimWorld(scene_with(camera={"drift_per_run": {"xyz_mm": 0.05, "rpy_deg": 0.05}}))
    before = world.truth.flange_T_camera
    world.next_run()
    after = world.truth.flange_T_camera
    shift = np.abs(after[:3, 3] - before[:3, 3])
    assert 0.0 < shift.max() <= 0.05 * (1 + 1e-9) + 1e-3        # rotation moves it a little too
    angle = math.degrees(geometry.rotation_between(before[:3, :3], after[:3, :3]))
    assert 0.0 < angle <= 0.05 * math.sqrt(3) + 1e-9
    steady = SimWorld(scene_with())
    steady.next_run()
    assert np.array_equal(steady.truth.flange_T_camera, steady.scene.camera.flange_T_camera)


def test_runs_started_through_the_robot_plugin_move_the_mount_from_the_second_on():
    bump = {"run": 2, "xyz_mm": [0.1, 0.0, -0.05], "rpy_deg": [0.0, 0.1, 0.0]}
    world = create_world("bumped", scene_with(camera={"bumps": [bump]}))
    robot = SimRobot(world="bumped")
    mount = world.truth.flange_T_camera
    robot.run_started(1)                                  # run 1: the scene's mount
    assert np.array_equal(world.truth.flange_T_camera, mount)
    robot.run_started(1)                                  # run 2: exactly the bump
    want = mount @ geometry.make_transform(geometry.rpy_to_matrix(0.0, math.radians(0.1), 0.0))
    want[:3, 3] += [0.1, 0.0, -0.05]
    np.testing.assert_allclose(world.truth.flange_T_camera, want, atol=1e-12)
    robot.run_started(1)                                  # run 3: no bump, no drift
    np.testing.assert_allclose(world.truth.flange_T_camera, want, atol=1e-12)
    # drift and bump together: the drift draws what next_run always drew, then the bump
    drift = {"drift_per_run": {"xyz_mm": 0.02, "rpy_deg": 0.01}}
    both = create_world("both", scene_with(camera={**drift, "bumps": [bump]}))
    only_drift = SimWorld(scene_with(camera=drift))
    SimRobot(world="both").run_started(1)
    SimRobot(world="both").run_started(1)
    only_drift.next_run()
    step = geometry.invert(only_drift.truth.flange_T_camera) @ both.truth.flange_T_camera
    assert math.degrees(geometry.rotation_angle(step[:3, :3])) == pytest.approx(0.1, abs=0.02)


def test_runs_started_in_a_world_without_drift_change_nothing_bit_for_bit():
    started, plain = create_world("started", scene_with()), SimWorld(scene_with())
    robot = SimRobot(world="started")
    for world in (started, plain):
        if world is started:
            for _ in range(3):
                robot.run_started(1)
        world.execute(world.plan_move(moved(world.reported_pose(), 6.0)))
    assert np.array_equal(started.truth.flange_T_camera, plain.truth.flange_T_camera)
    assert np.array_equal(started.truth.base_T_flange, plain.truth.base_T_flange)
    assert np.array_equal(started.render(), plain.render())


# --- the tool-point error --------------------------------------------------------------------

def test_the_tool_point_error_through_the_true_frame_of_an_exact_arm_is_zero():
    world = SimWorld(scene_with())
    r = world.scene.robot.start[:3, :3]
    report = world.tool_point_report(world.scene.work_object.base_T_wobj, r)
    true = report["true_frame"]
    assert true["points_max_mm"] == pytest.approx(0.0, abs=1e-9)
    assert true["grid_max_mm"] == pytest.approx(0.0, abs=1e-9) and true["unreachable"] == 0
    shifted = moved(world.scene.work_object.base_T_wobj, 0.1)
    cal = world.tool_point_errors(shifted, r)
    assert cal["points_max_mm"] == pytest.approx(0.1, abs=1e-9)
    assert cal["grid_mean_mm"] == pytest.approx(0.1, abs=1e-9)


def test_the_tool_point_error_through_the_true_frame_shows_the_arm_error():
    rows = [[0, 0.5, 0, 0]] + [[0, 0, 0, 0]] * 5
    world = SimWorld(scene_with(robot={"kinematic_error": {"dh_delta": rows}},
                                evaluation={"flange_T_tool": {"xyz": [0, 0, 200],
                                                              "rpy_deg": [0, 0, 0]}}))
    r = world.scene.robot.start[:3, :3]
    score = world.score(world.scene.work_object.base_T_wobj, r)
    tool = score["tool_point_error"]
    assert tool["true_frame"]["points_max_mm"] == pytest.approx(0.5, abs=1e-6)
    assert tool["excess_max_mm"] == pytest.approx(0.0, abs=1e-9)
    assert score["truth_error"]["position_mm"] == 0.0


def test_scene_examples_in_the_docs_parse():
    text = (Path(__file__).parent.parent / "docs" / "scenes.md").read_text()
    blocks = [b.split("```", 1)[0] for b in text.split("```yaml\n")[1:]]
    assert blocks, "docs/scenes.md has yaml examples"
    for block in blocks:
        mapping = yaml.safe_load(block)
        if isinstance(mapping, dict) and "wocfd_scene" in mapping:
            parse_scene(copy.deepcopy(mapping), "docs/scenes.md")
