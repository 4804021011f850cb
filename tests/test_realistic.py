"""Whole calibrations in a realistic cell (scene format 2, every effect on): the calibration
survives it, and the tool commanded through its frame lands about as well as through the true
frame. Few runs: each costs seconds."""

from importlib import resources
from pathlib import Path

import numpy as np

from wocfd.calibration.engine import calibrate
from wocfd.errors import CalibrationError
from wocfd.sim.plugins import SimCamera, SimRobot
from wocfd.sim.realistic_bench import WRONG_MM, report
from wocfd.sim.scene import load_scene
from wocfd.sim.world import create_world

REALISTIC = Path(resources.files("wocfd.sim")) / "scenes" / "realistic.yaml"


def test_the_realistic_example_scene_calibrates_twice_with_the_mount_drifting_between():
    scene = load_scene(REALISTIC)
    world = create_world("realistic", scene)
    robot, camera = SimRobot(world="realistic"), SimCamera(world="realistic")
    robot.connect()
    camera.open()
    first = calibrate(robot, camera, scene.work_object_spec())
    score = world.score(first.base_T_wobj, first.camera_calibration.view1_base_R_flange)
    tool = score["tool_point_error"]
    # the arm's own error: through the true frame the tool misses by tenths of a millimetre
    assert 0.1 < tool["true_frame"]["points_max_mm"] < 0.5
    # the calibrated frame does about as well (it measured the points in the arm's coordinates)
    assert tool["excess_max_mm"] <= 0.05
    assert score["truth_error"]["position_mm"] < 0.6
    assert first.stats.robot_time_s < 20.0

    # the mount drifts; the cached camera is reused: a result as good, or a refusal that says why
    world.next_run()
    try:
        second = calibrate(robot, camera, scene.work_object_spec(),
                           camera_calibration=first.camera_calibration)
    except CalibrationError as err:
        assert err.step and err.reason, err
        return
    again = world.score(second.base_T_wobj, second.camera_calibration.view1_base_R_flange)
    assert again["tool_point_error"]["excess_max_mm"] <= 0.1
    assert second.stats.moves < first.stats.moves


def test_the_benchmark_table_counts_outcomes_and_names_causes():
    ok = {"outcome": "calibrated", "position_mm": 0.2, "orientation_deg": 0.05,
          "uncertainty_mm": 0.1, "within_bound": False, "tool_points_max_mm": 0.2,
          "tool_points_true_max_mm": 0.25, "tool_excess_mm": -0.05, "tool_grid_mean_mm": 0.15,
          "tool_grid_true_mean_mm": 0.2, "tool_grid_excess_mm": -0.05, "moves": 18,
          "images": 19, "robot_time_s": 14.0, "compute_time_s": 0.2, "vision_ms_per_frame": 5.0}
    rows = [dict(ok, seed=1, run="run 1"), dict(ok, seed=1, run="run 2"),
            {"seed": 2, "run": "run 1", "outcome": "refused",
             "reason": "POINTS: feature lost while looking for point origin: 3.2 px off"},
            dict(ok, seed=2, run="run 2", outcome="wrong", tool_excess_mm=WRONG_MM + 1.0)]
    table = report(rows)
    assert "| calibrated | 1/2 (50 %) | 1/2 (50 %) |" in table
    assert "| refused with a named cause | 1/2 (50 %) | 0/2 (0 %) |" in table
    assert "| silent wrong answers | 0/2 (0 %) | 1/2 (50 %) |" in table
    assert "run 1, refused, 1 x POINTS: feature lost while looking for point origin: N off (2)" \
        in table
    assert "run 2, wrong, 1 x tool-point excess N (2)" in table


def test_between_runs_the_bench_brings_the_robot_home_in_steps_the_gate_allows():
    from wocfd.safety import SafetyLimits
    from wocfd.sim.realistic_bench import go_home

    scene = load_scene(REALISTIC)
    world = create_world("home", scene)
    robot = SimRobot(world="home", limits=SafetyLimits(max_step_mm=40.0))
    robot.connect()
    home = world.reported_pose()
    away = home.copy()
    for _ in range(3):                                 # 105 mm away, more than one step
        away[:3, 3] += [35.0, 0.0, 0.0]
        robot.move_linear(away)
    moves = world.moves
    go_home(robot, home)
    assert world.moves - moves == 3                    # 105 mm in pieces of at most 36 mm
    np.testing.assert_allclose(world.reported_pose(), home, atol=1e-9)
