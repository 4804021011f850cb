"""The simulator's view of a frame in the controller's coordinates (the error that matters to a
tool commanded through this controller), the start pose's stop error, and the coverage bench."""

from __future__ import annotations

import dataclasses
import math
from importlib import resources
from pathlib import Path

import numpy as np
import pytest
import yaml

from wocfd import geometry
from wocfd.cli.bench import coverage_report, run_coverage_case
from wocfd.errors import ConfigError
from wocfd.sim.random_scenes import random_scene, realistic_scene
from wocfd.sim.realistic_bench import controller_frame, controller_frame_error
from wocfd.sim.scene import load_scene, parse_scene
from wocfd.sim.world import SimWorld

SCENES = Path(resources.files("wocfd.sim")) / "scenes"


def _points(scene):
    return {p.name: geometry.transform_points(scene.work_object.base_T_wobj, p.nominal_mm)
            for p in scene.work_object_spec().points}


def test_without_a_kinematic_error_the_controller_sees_the_points_where_they_are():
    scene = random_scene(3)
    world = SimWorld(scene)
    r = np.asarray(scene.robot.start)[:3, :3]
    seen = world.controller_points(r)
    for name, p in _points(scene).items():
        assert np.linalg.norm(seen[name] - p) < 1e-6
    pos, ang = geometry.frame_error(controller_frame(world, r), scene.work_object.base_T_wobj)
    assert pos < 1e-6 and ang < 1e-9


def test_a_tool_commanded_onto_the_controller_points_lands_on_the_real_points():
    scene = realistic_scene(3)          # a calibrated arm: ~0.2 mm of kinematic error
    world = SimWorld(scene)
    r = np.asarray(scene.robot.start)[:3, :3]
    seen = world.controller_points(r)
    tool = np.asarray(scene.evaluation.flange_T_tool)
    offsets = []
    for name, p in _points(scene).items():
        offsets.append(np.linalg.norm(seen[name] - p))
        flange = geometry.make_transform(r @ tool[:3, :3], seen[name]) @ geometry.invert(tool)
        tip = (world.real_flange(flange, world._arm.inverse(flange, world._start_joints))
               @ tool)[:3, 3]
        assert np.linalg.norm(tip - p) < 1e-3
    assert max(offsets) > 0.01          # the arm's error is there, and the controller sees it
    err = controller_frame_error(world, scene.work_object.base_T_wobj, r)
    assert err["arm_frame_position_mm"] == pytest.approx(err["controller_position_mm"])


def test_the_start_pose_carries_a_stop_error_only_when_the_scene_says_so():
    scene = random_scene(5)
    exact = SimWorld(scene)
    assert np.array_equal(exact.truth.base_T_flange, np.asarray(scene.robot.start))
    robot = dataclasses.replace(scene.robot, repeatability_mm=0.1, repeatability_at_start=True)
    moved = SimWorld(scene.replace(robot=robot))
    off = np.linalg.norm(moved.truth.base_T_flange[:3, 3] - np.asarray(scene.robot.start)[:3, 3])
    assert 0.0 < off < 1.0
    assert np.array_equal(moved.reported_pose(), np.asarray(scene.robot.start))


def test_repeatability_at_start_is_a_version_2_key():
    m = yaml.safe_load((SCENES / "default.yaml").read_text())
    m["robot"]["repeatability_at_start"] = True
    with pytest.raises(ConfigError, match="repeatability_at_start"):
        parse_scene(m, "v1.yaml")
    m["wocfd_scene"] = 2
    assert parse_scene(m, "v2.yaml").robot.repeatability_at_start
    assert not load_scene(SCENES / "default.yaml").robot.repeatability_at_start


def test_the_coverage_bench_reports_coverage_and_tightness():
    run = run_coverage_case(2)
    assert run["ok"] and run["bound_mm"] > 0.0 and run["bound_deg"] > 0.0
    assert run["position_mm"] < 3 * run["bound_mm"]
    text = coverage_report([run, {"seed": 9, "ok": False, "reason": "POINTS: feature lost"}])
    assert "| all | 1 |" in text and "POINTS: feature lost (9)" in text
    assert math.isfinite(run["repeatability_mm"])
