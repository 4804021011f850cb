"""``wocfd calibrate`` and ``wocfd bench`` as a user runs them: the installed console script."""

import json
import subprocess
from pathlib import Path

import numpy as np
import yaml
from cli_helpers import installed_wocfd

SCENES = Path(__file__).resolve().parents[1] / "sim" / "scenes"  # the bundled scenes


def wocfd(*args, timeout=120):
    exe = installed_wocfd()
    return subprocess.run([exe, *args], capture_output=True, text=True, timeout=timeout)


def test_calibrate_sim_json_prints_the_scene_readme_object():
    proc = wocfd("calibrate", "--sim", "--scene", str(SCENES / "paper-table2.yaml"), "--json")
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    for key in ("work_object", "base_T_wobj", "points_mm", "residual_mm", "stats"):
        assert key in out
    for key in ("moves", "images", "servo_iterations", "robot_time_s", "compute_time_s"):
        assert key in out["stats"]
    frame = np.array(out["base_T_wobj"])
    assert frame.shape == (4, 4) and np.allclose(frame[3], [0, 0, 0, 1])
    assert set(out["points_mm"]) == {"origin", "x_axis", "xy_plane"}
    assert out["truth_error"]["position_mm"] < 0.08
    quality = out["quality"]                       # what QUALITY,<wobj> reports
    assert quality["points"] == 3 and quality["residual_mm"] == 0.0
    assert 0.0 < quality["uncertainty_mm"] < 0.3 and 0.0 < quality["uncertainty_deg"] < 0.15
    assert quality["time_utc"].endswith("+00:00")
    assert out["truth_error"]["orientation_deg"] < 0.05
    tool = out["tool_point_error"]        # an exact arm: through the true frame it is zero
    assert tool["true_frame"]["points_max_mm"] < 1e-6
    assert set(tool["calibrated"]["points_mm"]) == {"origin", "x_axis", "xy_plane"}
    assert tool["calibrated"]["points_max_mm"] < 0.15 and tool["calibrated"]["unreachable"] == 0
    assert out["stats"]["robot_time_s"] < 20.0
    # progress on stderr: states and moves so far
    assert "CAMERA_ORIENTATION -> VIRTUAL_TCP  [moves 6," in proc.stderr
    assert "FRAME -> DONE" in proc.stderr


def test_calibrate_sim_without_a_file_uses_the_built_in_scene():
    proc = wocfd("calibrate", "--sim")
    assert proc.returncode == 0, proc.stderr
    assert "work object default" in proc.stdout
    assert "truth error" in proc.stdout


def test_a_failed_calibration_exits_non_zero_with_one_clear_line(tmp_path):
    scene = yaml.safe_load((SCENES / "paper-table2.yaml").read_text())
    scene["work_object"]["base_T_wobj"]["xyz"] = [900.0, 600.0, 88.0]   # nothing in view
    path = tmp_path / "empty.yaml"
    path.write_text(yaml.safe_dump(scene))
    proc = wocfd("calibrate", "--sim", "--scene", str(path), "--quiet")
    assert proc.returncode == 1
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1
    assert lines[0].startswith("wocfd calibrate: failed in CAMERA_ORIENTATION: no cusp in view")
    assert "teach a search_pose" in lines[0]
    assert proc.stdout == ""


def test_a_bad_scene_file_names_the_key(tmp_path):
    scene = yaml.safe_load((SCENES / "paper-table2.yaml").read_text())
    scene["camera"]["fxx"] = 1000.0
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(scene))
    proc = wocfd("calibrate", "--sim", "--scene", str(path))
    assert proc.returncode == 2
    assert "camera.fxx" in proc.stderr and str(path) in proc.stderr


def test_bench_prints_the_table():
    proc = wocfd("bench", "--scenes", "1", "--seed", "3", "--methods", "improved", timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert "| calibrated | 1/1 (100 %) |" in proc.stdout
    assert "| position error (mm) |" in proc.stdout
    assert "| tool-point error, designated points, max per run (mm) |" in proc.stdout
    assert "| vision time per frame (ms) |" in proc.stdout
