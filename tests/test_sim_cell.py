"""``wocfd sim-cell``: one emulator (and the camera stream) in the foreground, stopped cleanly."""

import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from wocfd.drivers.ur import UrRobot
from wocfd.errors import ConfigError
from wocfd.sim import cell

HOST = "127.0.0.25"
SCENE = str(Path(__file__).resolve().parents[1] / "sim" / "scenes" / "paper-table2.yaml")


SimCell = cell.SimCellProcess


def test_sim_cell_is_a_cli_subcommand():
    from wocfd.cli import main

    assert "wocfd.cli.sim_cell" in main.SUBCOMMAND_MODULES
    assert set(cell.EMULATORS) == {"ur", "modbus", "itri7a6"}


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_ur_sim_cell_serves_ur_rtde_and_stops_cleanly(sig):
    sim = SimCell("ur", "--scene", SCENE, "--host", HOST, "--time-scale", "10", "--no-stream")
    try:
        assert any(f"on {HOST}: RTDE 30004" in line for line in sim.lines)
        assert any("paper-table2.yaml" in line for line in sim.lines)
        with UrRobot(host=HOST) as robot:
            start = robot.flange_pose()
            assert np.allclose(start[:3, 3], [450.0, 0.0, 400.0])   # the scene's start pose
            target = start.copy()
            target[2, 3] -= 10.0
            robot.move_linear(target)
    finally:
        code = sim.stop(sig)
    assert code == 0
    assert "sim-cell: stopping" in sim.rest


def test_ur_sim_cell_streams_the_camera_view():
    import cv2

    sim = SimCell("ur", "--scene", SCENE, "--host", HOST, "--time-scale", "10",
                  "--stream-port", "18080")
    try:
        url = sim.stream_url
        assert url == f"http://{HOST}:18080/stream.mjpg"
        cap = cv2.VideoCapture(url, cv2.CAP_FFMPEG)
        ok, frame = cap.read()
        cap.release()
        assert ok and frame.shape[:2] == (720, 1280)
    finally:
        code = sim.stop()
    assert code == 0


def test_bad_arguments_are_clear_errors():
    with pytest.raises(ConfigError, match="loopback only"):
        cell._loopback("192.168.1.10")
    with pytest.raises(ConfigError, match="KEY=VALUE"):
        cell._parse_options(["time_scale"])
    assert cell._parse_options(["cycle_hz=125", "tcp_offset=[0, 0, 0.1, 0, 0, 0]"]) == \
        {"cycle_hz": 125, "tcp_offset": [0, 0, 0.1, 0, 0, 0]}
    with pytest.raises(ConfigError, match="unknown emulator"):
        cell.start_emulator("abb", None, HOST, None, {})
    with pytest.raises(ConfigError, match="fixed"):
        from wocfd.sim.ur.servers import start
        start(None, HOST, 1234, {})


def test_unknown_emulator_option_exits_with_a_clear_error():
    proc = subprocess.run([sys.executable, "-m", "wocfd.sim.cell", "ur", "--host", HOST,
                           "--no-stream", "--option", "colour=red"], capture_output=True,
                          text=True, timeout=30)
    assert proc.returncode == 2
    assert "colour: unknown option" in proc.stderr


EXAMPLE = Path(__file__).parent.parent / "examples" / "ur-sim-cell.yaml"


def test_the_example_config_calibrates_through_the_sim_cell(tmp_path):
    """examples/ur-sim-cell.yaml, moved to this test's address, through the front door:
    ``wocfd sim-cell ur`` and ``wocfd calibrate --config ... --json``."""
    import json

    import yaml

    host, port = "127.0.0.34", "18034"
    config = yaml.safe_load(EXAMPLE.read_text())
    config["robot"]["host"] = host
    config["camera"]["url"] = f"http://{host}:{port}/stream.mjpg"
    config["state_dir"] = str(tmp_path / "state")
    path = tmp_path / "ur-sim-cell.yaml"
    path.write_text(yaml.safe_dump(config))
    with SimCell("ur", "--scene", SCENE, "--host", host, "--time-scale", "10",
                 "--stream-port", port):
        proc = subprocess.run([sys.executable, "-m", "wocfd", "calibrate", "--config",
                               str(path), "--json", "--quiet"], capture_output=True, text=True,
                              timeout=120)
    assert proc.returncode == 0, proc.stderr
    result = json.loads(proc.stdout)
    truth = [497.105, 65.8, 88.004]          # the scene's hidden base_T_wobj
    assert np.allclose(result["pose"]["xyz"], truth, atol=0.2)
    # at --time-scale 10 the robot's own time is not what this PC's clock saw: say which
    assert result["stats"]["robot_time_clock"] == "wall"


def test_sigusr1_starts_a_new_run_and_the_mount_moves_as_the_scene_says(tmp_path):
    import time

    import yaml

    from wocfd.sim.scene import load_scene, scene_to_mapping

    mapping = scene_to_mapping(load_scene(SCENE))
    mapping["wocfd_scene"] = 2
    mapping["camera"]["bumps"] = [{"run": 3, "xyz_mm": [0.0, 0.1, 0.0],
                                   "rpy_deg": [0.0, 0.0, 0.1]}]
    scene = tmp_path / "bumped.yaml"
    scene.write_text(yaml.safe_dump(mapping))
    sim = SimCell("modbus", "--scene", str(scene), "--host", "127.0.0.26", "--no-stream")
    try:
        for _ in range(2):
            sim.proc.send_signal(signal.SIGUSR1)
            time.sleep(0.5)
    finally:
        code = sim.stop()
    assert code == 0
    assert "sim-cell: run 2: the camera mount moved 0.000 mm, 0.000 deg" in sim.rest
    assert "sim-cell: run 3: the camera mount moved 0.100 mm, 0.100 deg" in sim.rest
