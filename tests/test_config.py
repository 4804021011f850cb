import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from wocfd import geometry
from wocfd.config import check_config, load_config, parse_config, plugin_option_errors
from wocfd.errors import ConfigError
from wocfd.plugins import CAMERA_GROUP, ROBOT_GROUP, Camera, Robot, available

EXAMPLE = Path(__file__).resolve().parents[1] / "systemd" / "wocfd.yaml"

GOOD = """
robot:
  driver: sim
  world: cfg-test
camera:
  driver: sim
  world: cfg-test
work_objects:
  - id: 1
    name: fixture-a
    nominal: {xyz: [490.0, 70.0, 90.0], rpy_deg: [180.0, 0.0, -36.0]}
    points:
      origin: [0, 0, 0]
      x_axis: [180.0, 0.0, 0.0]
      xy_plane: {name: corner-y, xyz: [0.0, 120.0, 0.0]}
    extra_points:
      p4: [180.0, 120.0, 0.0]
    search_pose: {xyz: [450, 0, 450], rpy_deg: [180, 0, 0]}
    standoff_mm: 300
  - id: 7
    nominal: {xyz: [400, -100, 50], rpy_deg: [180, 0, 0]}
    points: {origin: [0, 0, 0], x_axis: [100, 0, 0], xy_plane: [0, 50, 0]}
calibration:
  orientation_step_mm: 30
  vtcp_rotation_deg: 60
safety:
  max_speed_mm_s: 100
  max_step_deg: 90
server:
  bind: 0.0.0.0
  port: 6000
  allow: [127.0.0.0/8, 192.168.1.0/24]
  terminator: LF
verify:
  position_tolerance_mm: 0.3
  angle_tolerance_deg: 0.05
audit:
  keep_runs: 10
  keep_days: 30
state_dir: /tmp/wocfd-state
log_level: debug
"""


def write(tmp_path, text, name="wocfd.yaml"):
    path = tmp_path / name
    path.write_text(text)
    return path


def test_good_config_maps_onto_the_model(tmp_path):
    config = load_config(write(tmp_path, GOOD))
    wobj = config.work_object(1)
    assert wobj.name == "fixture-a"
    assert [p.role for p in wobj.points] == ["origin", "x_axis", "xy_plane", "extra"]
    assert [p.name for p in wobj.points] == ["origin", "x_axis", "corner-y", "p4"]
    np.testing.assert_allclose(wobj.point("x_axis").nominal_mm, [180, 0, 0])
    np.testing.assert_allclose(
        wobj.nominal_base_T_wobj, geometry.pose_from_xyz_rpy_deg([490, 70, 90], [180, 0, -36]))
    np.testing.assert_allclose(wobj.search_pose[:3, 3], [450, 0, 450])
    assert wobj.standoff_mm == 300.0
    assert config.work_object(7).name == "wobj7"
    assert config.calibration.orientation_step_mm == 30.0
    assert config.calibration.vtcp_rotation_rad == pytest.approx(math.radians(60))
    assert config.safety.max_speed_mm_s == 100.0
    assert config.safety.max_step_rad == pytest.approx(math.radians(90))
    assert (config.server.bind, config.server.port, config.server.terminator_bytes) == \
        ("0.0.0.0", 6000, b"\n")
    assert len(config.server.networks) == 2
    assert config.verify.angle_tolerance_rad == pytest.approx(math.radians(0.05))
    assert (config.audit.keep_runs, config.audit.keep_days) == (10, 30.0)
    assert str(config.state_dir) == "/tmp/wocfd-state"
    assert config.log_level == "debug"


def test_defaults(tmp_path):
    text = """
robot: {driver: sim}
camera: {driver: sim}
work_objects:
  - id: 1
    nominal: {xyz: [0, 0, 0], rpy_deg: [0, 0, 0]}
    points: {origin: [0, 0, 0], x_axis: [1, 0, 0], xy_plane: [0, 1, 0]}
"""
    config = load_config(write(tmp_path, text))
    assert (config.server.bind, config.server.port, config.server.terminator) == \
        ("127.0.0.1", 5020, "CRLF")
    assert str(config.state_dir) == "/var/lib/wocfd"
    assert config.log_level == "info"
    assert config.work_object(1).search_pose is None


def test_builds_the_plugins_with_the_safety_limits(tmp_path):
    config = load_config(write(tmp_path, GOOD))
    robot = config.build_robot()
    camera = config.build_camera()
    assert isinstance(robot, Robot) and isinstance(camera, Camera)
    assert robot.gate.limits.max_speed_mm_s == 100.0


def test_unknown_work_object_names_what_exists(tmp_path):
    config = load_config(write(tmp_path, GOOD))
    with pytest.raises(ConfigError, match=r"no work object with id 3 \(configured: 1, 7\)"):
        config.work_object(3)


BAD = """
robot:
  driver: sim
  wrold: x
  settle_s: fast
camera:
  driver: no-such-camera
work_objects:
  - id: 1
    nominal: {xyz: [490.0, 70.0], rpy_deg: [180.0, 0.0, -36.0]}
    points:
      origin: [0, 0, 0]
      x_axis: [0, 0, 0, 1]
  - id: 1
    nominal: {xyz: [0, 0, 0], rpy_deg: [0, 0, 0]}
    points: {origin: [0, 0, 0], x_axis: [1, 0, 0], xy_plane: [0, 1, 0]}
    colour: blue
calibration:
  orientation_step_mm: forty
  method: magic
safety:
  max_speed_mm_s: -5
server:
  port: 70000
  terminator: CRCR
  allow: [not-a-network]
verify:
  position_tolerance_mm: 0
audit:
  keep_runs: 0
state_dir: relative/dir
log_level: loud
extra_section: 1
"""

EXPECTED_BAD_KEYS = {
    "robot.wrold", "robot.settle_s", "camera.driver",
    "work_objects[0].nominal.xyz", "work_objects[0].points.x_axis",
    "work_objects[0].points.xy_plane", "work_objects[1].colour",
    "calibration.orientation_step_mm", "calibration.method", "safety.max_speed_mm_s",
    "server.port", "server.terminator", "server.allow", "verify.position_tolerance_mm",
    "audit.keep_runs", "state_dir", "log_level",
    "extra_section",
}


def test_check_config_lists_every_error_with_file_key_and_reason(tmp_path):
    path = write(tmp_path, BAD)
    errors = check_config(path)
    keys = {e.key for e in errors}
    assert keys >= EXPECTED_BAD_KEYS, EXPECTED_BAD_KEYS - keys
    assert all(e.file == str(path) and e.reason for e in errors)
    text = {e.key: e.reason for e in errors}
    assert "unknown option" in text["robot.wrold"] and "world" in text["robot.wrold"]
    assert "no camera plugin named 'no-such-camera'" in text["camera.driver"]
    assert "3 entries" in text["work_objects[0].nominal.xyz"]
    assert "missing" in text["work_objects[0].points.xy_plane"]
    with pytest.raises(ConfigError) as first:
        load_config(path)
    assert str(first.value).startswith(f"{path}: ")


def test_an_empty_allow_list_is_an_error(tmp_path):
    errors = check_config(write(tmp_path, GOOD.replace("allow: [127.0.0.0/8, 192.168.1.0/24]",
                                                       "allow: []")))
    assert [(e.key, "at least one network" in e.reason) for e in errors] == \
        [("server.allow", True)]


def test_a_duplicate_id_is_an_error(tmp_path):
    text = GOOD.replace("  - id: 7", "  - id: 1")
    errors = check_config(write(tmp_path, text))
    assert [(e.key, e.reason) for e in errors] == [("work_objects[1].id", "id 1 is used twice")]


@pytest.mark.parametrize("text, key, reason", [
    ("robot: [1, 2", "line 1, column 13", "not valid YAML"),
    ("- just\n- a list\n", "(top level)", "must be a mapping"),
    ("", "(top level)", "must be a mapping"),
])
def test_unparseable_files(tmp_path, text, key, reason):
    errors = check_config(write(tmp_path, text))
    assert len(errors) == 1
    assert errors[0].key == key and reason in errors[0].reason


def test_missing_file(tmp_path):
    errors = check_config(tmp_path / "nope.yaml")
    assert [(e.key, e.reason) for e in errors] == [("(file)", "no such file")]


def test_missing_sections_are_named(tmp_path):
    errors = check_config(write(tmp_path, "log_level: info\n"))
    assert {e.key for e in errors} == {"robot", "camera", "work_objects"}


def test_parse_config_from_a_mapping():
    config = parse_config(yaml.safe_load(GOOD), "inline")
    assert config.source == "inline"
    with pytest.raises(ConfigError, match="inline: robot: required section is missing"):
        parse_config({}, "inline")


def test_the_shipped_example_is_valid_apart_from_its_hardware_plugins(tmp_path):
    mapping = yaml.safe_load(EXAMPLE.read_text())
    mapping["robot"] = mapping["camera"] = {"driver": "sim"}
    assert check_config(write(tmp_path, yaml.safe_dump(mapping))) == []


@pytest.mark.parametrize("block, group", [("robot", ROBOT_GROUP), ("camera", CAMERA_GROUP)])
def test_the_shipped_examples_plugin_options_fit_the_plugin(block, group):
    options = yaml.safe_load(EXAMPLE.read_text())[block]
    if options["driver"] not in available(group):
        pytest.skip(f"{block} plugin {options['driver']!r} is not installed")
    assert plugin_option_errors(group, options, file=str(EXAMPLE), key=block) == []


def run_cli(*args):
    return subprocess.run([sys.executable, "-m", "wocfd", *args], capture_output=True,
                          text=True, timeout=60)


def test_check_config_command(tmp_path):
    bad = run_cli("check-config", str(write(tmp_path, BAD)))
    assert bad.returncode == 78
    lines = bad.stderr.strip().splitlines()
    assert len(lines) >= len(EXPECTED_BAD_KEYS) + 1
    assert lines[-1].endswith("errors")
    assert any("server.port: " in line for line in lines)
    good = run_cli("check-config", str(write(tmp_path, GOOD, "good.yaml")))
    assert good.returncode == 0, good.stderr
    assert "OK" in good.stdout


@pytest.mark.parametrize("cls", ["CalibrationParams", "SafetyLimits", "ServerConfig",
                                 "VerifyConfig", "AuditConfig"])
def test_docs_config_md_names_every_key(cls):
    import dataclasses
    import wocfd.calibration.model
    import wocfd.config
    import wocfd.safety
    from wocfd.typed import file_key
    owner = next(m for m in (wocfd.calibration.model, wocfd.safety, wocfd.config)
                 if hasattr(m, cls))
    doc = (EXAMPLE.parents[1] / "docs" / "config.md").read_text()
    missing = [file_key(f.name) for f in dataclasses.fields(getattr(owner, cls))
               if f"`{file_key(f.name)}`" not in doc]
    assert not missing, f"docs/config.md does not describe {cls} keys {missing}"


def test_calibration_accept_gates_are_a_nested_block_in_degrees(tmp_path):
    text = GOOD.replace("  vtcp_rotation_deg: 60\n", "  vtcp_rotation_deg: 60\n  accept: "
                        "{max_uncertainty_mm: 0.2, max_uncertainty_deg: 0.1}\n")
    gates = load_config(write(tmp_path, text)).calibration.accept
    assert gates.max_uncertainty_mm == 0.2
    assert gates.max_uncertainty_rad == pytest.approx(math.radians(0.1))
    assert gates.max_residual_mm == 0.3                      # the default
    bad = GOOD.replace("  vtcp_rotation_deg: 60\n", "  vtcp_rotation_deg: 60\n  accept: "
                       "{max_uncertainty_mm: 0, max_residual: 1}\n")
    with pytest.raises(ConfigError) as info:
        load_config(write(tmp_path, bad))
    assert "calibration.accept.max_residual" in str(info.value)
