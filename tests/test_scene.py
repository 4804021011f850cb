import copy
import math
from importlib import resources
from pathlib import Path

import numpy as np
import pytest
import yaml

from wocfd import geometry
from wocfd.errors import ConfigError
from wocfd.sim.random_scenes import random_scene, write_scene
from wocfd.sim.scene import (default_scene, load_scene, parse_scene, scene_to_mapping)

SCENES = Path(__file__).resolve().parents[1] / "sim" / "scenes"  # the bundled scenes
PAPER = SCENES / "paper-table2.yaml"


def pose(xyz, rpy):
    return geometry.pose_from_xyz_rpy_deg(xyz, rpy)


def default_mapping():
    text = (resources.files("wocfd.sim") / "scenes" / "default.yaml").read_text()
    return yaml.safe_load(text)


# --- the shipped scenes ----------------------------------------------------------------------

def test_default_scene_is_the_readme_example_started_50_mm_lower():
    s = default_scene()
    assert s.seed == 42
    assert s.name == "default"
    cam = s.camera
    assert cam.resolution == (1280, 720)
    assert (cam.fx, cam.fy, cam.cx, cam.cy, cam.k1) == (1000.0, 1000.0, 640.0, 360.0, 0.0)
    assert (cam.blur_px, cam.grey_noise) == (1.0, 2.0)
    np.testing.assert_allclose(cam.flange_T_camera, pose([-70, 0, 40], [0, 16, 0]), atol=1e-12)
    rob = s.robot
    assert rob.model == "itri-7a6"
    np.testing.assert_allclose(rob.start, pose([450, 0, 400], [180, 0, 0]), atol=1e-12)
    assert rob.repeatability_mm == 0.02
    assert rob.repeatability_rad == pytest.approx(math.radians(0.001))
    assert rob.speed_mm_s == 250.0
    assert rob.speed_rad_s == pytest.approx(math.radians(60.0))
    assert (rob.accel_mm_s2, rob.settle_s) == (1200.0, 0.2)
    np.testing.assert_allclose(s.work_object.base_T_wobj,
                               pose([497.105, 65.8, 88.004], [180, 0, -38.86]), atol=1e-12)
    assert {k: v.tolist() for k, v in s.work_object.features.items()} == {
        "origin": [0, 0, 0], "x_axis": [180, 0, 0], "xy_plane": [0, 120, 0]}
    np.testing.assert_allclose(s.nominal.base_T_wobj, pose([490, 70, 90], [180, 0, -36]),
                               atol=1e-12)
    assert s.nominal.designated_points == {"origin": "origin", "x_axis": "x_axis",
                                           "xy_plane": "xy_plane"}
    assert s.nominal.extra_points == ()


def test_default_scene_is_package_data():
    ref = resources.files("wocfd.sim") / "scenes" / "default.yaml"
    assert ref.is_file()
    assert default_scene().source == str(ref)


def test_paper_scene_takes_every_default():
    s = load_scene(PAPER)
    assert s.seed == 2020 and s.name == "paper-table2" and s.source == str(PAPER)
    cam = s.camera
    assert (cam.cx, cam.cy) == (640.0, 360.0)          # the image centre
    assert (cam.k1, cam.blur_px, cam.grey_noise) == (0.0, 1.0, 2.0)
    np.testing.assert_allclose(cam.flange_T_camera, pose([-70, 0, 40], [0, 16.3, 0]),
                               atol=1e-12)
    rob = s.robot
    assert rob.repeatability_mm == 0.02
    assert rob.repeatability_rad == pytest.approx(math.radians(0.001))
    assert rob.speed_mm_s == 250.0
    assert rob.speed_rad_s == pytest.approx(math.radians(60.0))
    assert (rob.accel_mm_s2, rob.settle_s) == (1200.0, 0.2)
    assert s.nominal.extra_points == ()
    assert s.work_object.features["xy_plane"].tolist() == [191.688, 133.256, 0.0]


def test_principal_point_defaults_to_the_centre_of_any_resolution():
    m = default_mapping()
    m["camera"]["resolution"] = [640, 480]
    del m["camera"]["cx"], m["camera"]["cy"]
    cam = parse_scene(m, "x.yaml").camera
    assert (cam.cx, cam.cy) == (320.0, 240.0)


def test_pose_convention_is_fixed_axes_x_then_y_then_z():
    m = default_mapping()
    m["work_object"]["base_T_wobj"] = {"xyz": [1, 2, 3], "rpy_deg": [10, 20, 30]}
    t = parse_scene(m, "x.yaml").work_object.base_T_wobj
    r = geometry.rot_z(math.radians(30)) @ geometry.rot_y(math.radians(20)) @ \
        geometry.rot_x(math.radians(10))
    np.testing.assert_allclose(t[:3, :3], r, atol=1e-15)
    assert t[:3, 3].tolist() == [1, 2, 3]
    m["work_object"]["base_T_wobj"] = {"xyz": [0, 0, 0], "rpy_deg": [0, 0, 90]}
    t = parse_scene(m, "x.yaml").work_object.base_T_wobj
    np.testing.assert_allclose(t[:3, :3] @ [1, 0, 0], [0, 1, 0], atol=1e-15)  # yaw: x -> y


def test_scene_arrays_are_read_only():
    s = default_scene()
    with pytest.raises(ValueError):
        s.work_object.base_T_wobj[0, 3] = 0.0
    with pytest.raises(ValueError):
        s.work_object.features["origin"][0] = 1.0


def test_work_object_spec_has_the_designated_points_in_role_order():
    m = default_mapping()
    m["work_object"]["features"]["p4"] = [180.0, 120.0, 0.0]
    m["work_object"]["features"]["p5"] = [60.0, 40.0, 25.0]
    m["nominal"]["extra_points"] = ["p5", "p4"]
    s = parse_scene(m, "cell.yaml")
    spec = s.work_object_spec(id=3)
    assert spec.id == 3 and spec.name == "cell"
    assert [(p.role, p.name) for p in spec.points] == [
        ("origin", "origin"), ("x_axis", "x_axis"), ("xy_plane", "xy_plane"),
        ("extra", "p5"), ("extra", "p4")]
    assert spec.points[3].nominal_mm.tolist() == [60.0, 40.0, 25.0]
    np.testing.assert_allclose(spec.nominal_base_T_wobj, s.nominal.base_T_wobj)
    assert spec.search_pose is None


# --- round trips -----------------------------------------------------------------------------

@pytest.mark.parametrize("make", [default_scene, lambda: load_scene(PAPER),
                                  lambda: random_scene(1000)])
def test_scene_to_mapping_round_trips(make, tmp_path):
    s = make()
    m = scene_to_mapping(s)
    again = parse_scene(copy.deepcopy(m), "again.yaml")
    assert_same_mapping(scene_to_mapping(again), m)
    for a, b in [(s.camera.flange_T_camera, again.camera.flange_T_camera),
                 (s.robot.start, again.robot.start),
                 (s.work_object.base_T_wobj, again.work_object.base_T_wobj),
                 (s.nominal.base_T_wobj, again.nominal.base_T_wobj)]:
        np.testing.assert_allclose(a, b, atol=1e-9)
    path = tmp_path / "scene.yaml"
    write_scene(s, path)
    loaded = load_scene(path)
    assert_same_mapping(scene_to_mapping(loaded), m)
    assert list(tmp_path.iterdir()) == [path]         # no temporary file left behind


def assert_same_mapping(a, b, where="scene"):
    """Equal keys and values; floats within 1e-9 (angles go through a matrix and back)."""
    assert type(a) is type(b), where
    if isinstance(a, dict):
        assert list(a) == list(b), where
        for k in a:
            assert_same_mapping(a[k], b[k], f"{where}.{k}")
    elif isinstance(a, list):
        assert len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b)):
            assert_same_mapping(x, y, f"{where}[{i}]")
    elif isinstance(a, float):
        assert a == pytest.approx(b, abs=1e-9), where
    else:
        assert a == b, where


# --- errors ----------------------------------------------------------------------------------

def edit(path, value):
    """The default mapping with the key at dotted ``path`` set to ``value`` (DELETE removes)."""
    m = default_mapping()
    *parents, last = path.split(".")
    node = m
    for p in parents:
        node = node[p]
    if value is DELETE:
        del node[last]
    else:
        node[last] = value
    return m


DELETE = object()

ERRORS = [
    # unknown keys, at every level
    ("colour", "red", "colour", "unknown key"),
    ("camera.fxx", 1000.0, "camera.fxx", "unknown key"),
    ("robot.spead_mm_s", 100.0, "robot.spead_mm_s", "unknown key"),
    ("robot.repeatability_rad", 0.001, "robot.repeatability_rad", "unknown key"),
    ("camera.flange_T_camera.xyzz", [0, 0, 0], "camera.flange_T_camera.xyzz", "unknown key"),
    ("nominal.designated_points.z_axis", "origin", "nominal.designated_points.z_axis",
     "unknown key"),
    ("work_object.colour", "grey", "work_object.colour", "unknown key"),
    # missing required keys
    ("seed", DELETE, "seed", "required"),
    ("camera", DELETE, "camera", "required"),
    ("camera.fx", DELETE, "camera.fx", "required"),
    ("camera.resolution", DELETE, "camera.resolution", "required"),
    ("camera.flange_T_camera.rpy_deg", DELETE, "camera.flange_T_camera.rpy_deg", "required"),
    ("robot.model", DELETE, "robot.model", "required"),
    ("robot.start", DELETE, "robot.start", "required"),
    ("work_object.features", DELETE, "work_object.features", "required"),
    ("nominal.base_T_wobj", DELETE, "nominal.base_T_wobj", "required"),
    ("nominal.designated_points.xy_plane", DELETE, "nominal.designated_points.xy_plane",
     "required"),
    # wrong types and values
    ("seed", 1.5, "seed", "whole number"),
    ("seed", -1, "seed", "negative"),
    ("camera.fx", "fast", "camera.fx", "number"),
    ("camera.fx", -1000.0, "camera.fx", "positive"),
    ("camera.k1", True, "camera.k1", "number"),
    ("camera.resolution", [1280], "camera.resolution", "2 entries"),
    ("camera.resolution", [1280.5, 720], "camera.resolution[0]", "whole number"),
    ("camera.resolution", [0, 720], "camera.resolution", "positive"),
    ("camera.blur_px", -0.1, "camera.blur_px", "negative"),
    ("camera.grey_noise", "2", "camera.grey_noise", "number"),
    ("camera.flange_T_camera", [0, 0, 0], "camera.flange_T_camera", "mapping"),
    ("camera.flange_T_camera.xyz", [0, 0], "camera.flange_T_camera.xyz", "3 entries"),
    ("robot.model", "kuka", "robot.model", "itri-7a6"),
    ("robot.speed_mm_s", 0, "robot.speed_mm_s", "positive"),
    ("robot.settle_s", -0.2, "robot.settle_s", "negative"),
    ("robot.repeatability_deg", "1e-3", "robot.repeatability_deg", "number"),
    ("robot.start", {"xyz": [2000.0, 0.0, 0.0], "rpy_deg": [180, 0, 0]}, "robot.start",
     "out of reach"),
    ("work_object.features", [], "work_object.features", "mapping"),
    ("work_object.features.origin", [0, 0], "work_object.features.origin", "3 entries"),
    ("work_object.features.origin", [0, 0, "a"], "work_object.features.origin[2]", "number"),
    ("nominal.extra_points", "p4", "nominal.extra_points", "list"),
    # designated points
    ("nominal.designated_points.x_axis", "x_axes", "nominal.designated_points.x_axis",
     "names no feature 'x_axes'"),
    ("nominal.designated_points.xy_plane", "x_axis", "nominal.designated_points.xy_plane",
     "already designated"),
    ("nominal.extra_points", ["p9"], "nominal.extra_points[0]", "names no feature 'p9'"),
    ("nominal.extra_points", ["origin"], "nominal.extra_points[0]", "already"),
    ("work_object.features.origin", [1.0, 0.0, 0.0], "nominal.designated_points.origin",
     "not at the work-object origin"),
    ("work_object.features.x_axis", [180.0, 5.0, 0.0], "nominal.designated_points.x_axis",
     "+X axis"),
    ("work_object.features.xy_plane", [0.0, -120.0, 0.0], "nominal.designated_points.xy_plane",
     "+Y side"),
]


@pytest.mark.parametrize("path, value, key, reason", ERRORS, ids=[e[0] for e in ERRORS])
def test_scene_errors_name_file_key_and_reason(path, value, key, reason):
    with pytest.raises(ConfigError) as info:
        parse_scene(edit(path, value), "cell.yaml")
    err = info.value
    assert (err.file, err.key) == ("cell.yaml", key), str(err)
    assert reason in err.reason, str(err)
    assert str(err).startswith(f"cell.yaml: {key}: ")


def test_a_newer_scene_version_is_refused_with_a_clear_message():
    m = edit("wocfd_scene", 3)
    m["camera"]["some_future_key"] = 1            # the version is checked first
    with pytest.raises(ConfigError) as info:
        parse_scene(m, "new.yaml")
    assert info.value.key == "wocfd_scene"
    assert "newer" in info.value.reason and "update wocfd" in info.value.reason


@pytest.mark.parametrize("version", [0, "1", 1.0, True, None])
def test_a_wrong_scene_version_is_refused(version):
    with pytest.raises(ConfigError) as info:
        parse_scene(edit("wocfd_scene", version), "x.yaml")
    assert info.value.key == "wocfd_scene" and "must be 1" in info.value.reason


def test_a_file_without_a_version_is_not_a_scene():
    with pytest.raises(ConfigError) as info:
        parse_scene(edit("wocfd_scene", DELETE), "x.yaml")
    assert info.value.key == "wocfd_scene" and "missing" in info.value.reason


def test_file_level_errors(tmp_path):
    with pytest.raises(ConfigError) as info:
        load_scene(tmp_path / "nope.yaml")
    assert "cannot read" in info.value.reason
    bad = tmp_path / "bad.yaml"
    bad.write_text("wocfd_scene: 1\ncamera: [1, 2\n")
    with pytest.raises(ConfigError) as info:
        load_scene(bad)
    assert info.value.file == str(bad) and "invalid YAML" in info.value.reason
    assert info.value.key.startswith("line ")
    bad.write_text("- just\n- a list\n")
    with pytest.raises(ConfigError) as info:
        load_scene(bad)
    assert "mapping" in info.value.reason


def test_a_free_robot_may_start_anywhere():
    m = edit("robot.model", "free")
    m["robot"]["start"] = {"xyz": [2000.0, 0.0, 0.0], "rpy_deg": [0, 0, 0]}
    assert parse_scene(m, "x.yaml").robot.model == "free"


def test_a_bare_name_is_a_bundled_scene_from_any_directory(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    for name in ("paper-table2", "paper-table2.yaml"):
        scene = load_scene(name)
        assert scene.name == "paper-table2" and Path(scene.source).samefile(PAPER)
    (tmp_path / "paper-table2.yaml").write_text(PAPER.read_text().replace("seed: 2020", "seed: 7"))
    assert load_scene("paper-table2.yaml").seed == 7          # a file here wins
    with pytest.raises(ConfigError, match=r"nope: \(file\): cannot read .*bundled scenes: "
                                          r"default, paper-table2"):
        load_scene("nope")
    with pytest.raises(ConfigError, match="cannot read") as err:
        load_scene("./paper-table2-missing.yaml")              # a path is never a bundled name
    assert "bundled" not in str(err.value)
