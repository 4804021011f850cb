"""Whole calibrations where the robot's own program moves: ``wocfd serve`` with the ``program``
plugin and the ``stream`` camera, against ``python -m wocfd.sim.robot_program`` (a separate
process playing the controller program of docs/program.md, in each convention)."""

import json
import math
import subprocess
import sys
import time
from importlib import resources
from pathlib import Path

import numpy as np
import pytest
import yaml

from wocfd import geometry
from wocfd.calibration.engine import calibrate
from wocfd.sim.plugins import SimCamera, SimRobot
from wocfd.sim.scene import load_scene
from wocfd.sim.world import create_world, drop_world

SCENE = str(resources.files("wocfd.sim").joinpath("scenes/paper-table2.yaml"))
COMMAND_PORT, PROGRAM_PORT, STREAM_PORT = 15020, 15021, 18090


EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "program-sim-cell.yaml"


def write_config(tmp_path, move_timeout_s=60.0):
    """examples/program-sim-cell.yaml on this test's ports and state directory."""
    config = yaml.safe_load(EXAMPLE.read_text())
    config["robot"].update(port=PROGRAM_PORT, move_timeout_s=move_timeout_s)
    config["camera"]["url"] = f"http://127.0.0.1:{STREAM_PORT}/stream.mjpg"
    config["server"]["port"] = COMMAND_PORT
    config["state_dir"] = str(tmp_path / "state")
    path = tmp_path / "program-cell.yaml"
    path.write_text(yaml.safe_dump(config))
    return path


class Cell:
    """The simulated robot program (started first: it serves the camera) and the daemon."""

    def __init__(self, tmp_path, convention, *program_args, move_timeout_s=60.0):
        self.log_path = tmp_path / "daemon.log"
        self.program = subprocess.Popen(
            [sys.executable, "-m", "wocfd.sim.robot_program", "--convention", convention,
             "--scene", SCENE, "--command", f"127.0.0.1:{COMMAND_PORT}",
             "--program", f"127.0.0.1:{PROGRAM_PORT}", "--stream-port", str(STREAM_PORT),
             "--time-scale", "10", "--json", "--transcript", str(tmp_path / "transcript.txt"),
             *program_args],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        assert "camera stream" in self.program.stdout.readline()
        self._log = open(self.log_path, "wb")  # noqa: SIM115 (closed when the cell stops)
        self.daemon = subprocess.Popen(
            [sys.executable, "-m", "wocfd", "serve", "--config",
             str(write_config(tmp_path, move_timeout_s))],
            stdin=subprocess.DEVNULL, stdout=self._log, stderr=self._log)

    def ask(self, line):
        from daemonproc import Client

        with Client(COMMAND_PORT) as c:
            return c.ask(line)

    def outcomes(self, timeout=120.0):
        out, err = self.program.communicate(timeout=timeout)
        assert out.strip(), err
        return [json.loads(line) for line in out.strip().splitlines() if line.startswith("{")]

    def outcome(self, timeout=120.0):
        return self.outcomes(timeout)[-1]

    def close(self):
        for proc in (self.program, self.daemon):
            if proc.poll() is None:
                proc.terminate()
                try:
                    proc.wait(20)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait(10)
        for stream in (self.program.stdout, self.program.stderr):
            if stream and not stream.closed:
                stream.close()
        self._log.close()

    @property
    def log(self):
        return self.log_path.read_text(errors="replace")


@pytest.fixture
def cell(tmp_path):
    cells = []

    def start(convention, *args, **kw):
        c = Cell(tmp_path, convention, *args, **kw)
        cells.append(c)
        return c

    yield start
    for c in cells:
        c.close()


@pytest.fixture(scope="module")
def reference():
    """The in-process simulator's calibration of the same scene: the accuracy to match."""
    scene = load_scene(SCENE)
    create_world("program-reference", scene)
    try:
        robot, camera = SimRobot(world="program-reference"), SimCamera(world="program-reference")
        with robot, camera:
            result = calibrate(robot, camera, scene.work_object_spec(id=1))
        return geometry.frame_error(result.base_T_wobj, scene.work_object.base_T_wobj)
    finally:
        drop_world("program-reference")


CONVENTIONS = ["UR", "ABB", "KUKA", "FANUC", "RPY"]


def test_whole_calibrations_moved_by_the_robot_program_in_each_convention(cell, reference,
                                                                          tmp_path):
    """One simulated program process, one daemon: five programs one after the other (each
    connects, says HELLO in its convention, runs CAL,1,FULL and reads FRAME in it)."""
    c = cell(",".join(CONVENTIONS), "--full")
    outcomes = c.outcomes(timeout=400.0)
    assert [o["convention"] for o in outcomes] == CONVENTIONS, (outcomes, c.log[-3000:])
    transcript = (tmp_path / "transcript.txt").read_text().splitlines()
    lines = [line.split(None, 1)[1] for line in transcript]     # without the time stamp
    assert all(len(line.split(" ", 2)[2]) <= 79 for line in lines)
    frames = [line for line in lines if line.startswith("command < OK,FRAME,1,")]
    assert len(frames) == len(CONVENTIONS)
    ref_mm, ref_rad = reference
    for outcome, frame_line in zip(outcomes, frames):
        assert outcome["ok"], (outcome, c.log[-3000:])
        assert outcome["moves"] >= 10
        # JPEG stream images and another noise draw than in-process: docs/benchmarks.md
        # compares means over seeds (the 10 % target); one run is held to the contract
        # suite's bound.
        assert outcome["error_mm"] <= 2.0 * ref_mm + 0.05, (outcome, ref_mm)
        assert math.radians(outcome["error_deg"]) <= 2.0 * ref_rad + math.radians(0.02)
        assert [float(f) for f in frame_line.split(",")[3:]] == outcome["frame"]
    moves = [line for line in lines if line.startswith("program < (1,")]
    assert moves, "the UR program got its MOVEs as tuples"
    assert any(line.startswith("program < MOVE,") for line in lines)
    # the paper-table2 45 deg second view is out of the 7A6's reach: refused, another one taken
    assert any(line.startswith("program > REFUSE,") for line in lines)
    # the last frame the program read is the daemon's stored result
    result = [float(v) for v in c.ask("RESULT,1").split(",")[3:6]]
    assert np.allclose(outcomes[-1]["frame"][:3], result, atol=2e-3)


def test_abort_from_another_client_tells_the_program_to_stop(cell):
    c = cell("KUKA")
    deadline = time.monotonic() + 60.0
    while True:
        try:
            status = c.ask("STATUS")
        except OSError:
            status = ""
        if status.startswith("OK,STATUS,BUSY"):
            break
        assert time.monotonic() < deadline, status
        time.sleep(0.2)
    assert c.ask("ABORT") == "OK,ABORT"
    outcome = c.outcome(60.0)
    assert not outcome["ok"]
    assert outcome["message"].startswith("FAIL,12,aborted"), outcome


def test_a_program_that_stops_asking_fails_the_run_as_a_lost_robot(cell):
    c = cell("ABB", "--vanish-after", "3", move_timeout_s=2.0)
    deadline = time.monotonic() + 60.0
    while "CAL of work object 1 failed" not in c.log:
        assert time.monotonic() < deadline, c.log[-2000:]
        time.sleep(0.3)
    assert "failed (10 timeout)" in c.log
    assert "took more than 2 s to report the end of move 4" in c.log
    # the robot is gone: STATUS says so (until the program connects again)
    assert c.ask("STATUS") == "OK,STATUS,NOTREADY,robot"
