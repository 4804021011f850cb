"""Whole calibrations moved by a robot program (``driver: program``) against in-process runs.

For each seed the paper-table2 scene is written with that seed, calibrated once in-process
(``sim`` robot and camera) and then, through ``wocfd serve`` with the ``program`` plugin and
the ``stream`` camera, once per convention by ``python -m wocfd.sim.robot_program`` (a separate
process playing the robot program; ``CAL,1,FULL`` each, so every run does every step). Prints
the truth error per run and the means; the target is every convention's mean error within
10 % of the in-process one. Run it inside a private network namespace (fixed loopback ports):

    /work/bin/isolated .venv/bin/python benchmarks/program_calibration.py --seeds 3
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import subprocess
import sys
import tempfile
import time
from importlib import resources
from pathlib import Path

import yaml

from wocfd import geometry
from wocfd.calibration.engine import calibrate

CONVENTIONS = ["UR", "ABB", "KUKA", "FANUC", "RPY"]
COMMAND_PORT, PROGRAM_PORT, STREAM_PORT = 15120, 15121, 18190


def in_process(scene_path: str) -> tuple[float, float, float]:
    from wocfd.sim.plugins import SimCamera, SimRobot
    from wocfd.sim.scene import load_scene
    from wocfd.sim.world import create_world, drop_world

    scene = load_scene(scene_path)
    drop_world("bench-program")
    create_world("bench-program", scene)
    t0 = time.monotonic()
    with SimRobot(world="bench-program") as robot, SimCamera(world="bench-program") as camera:
        result = calibrate(robot, camera, scene.work_object_spec(id=1))
    pos, ang = geometry.frame_error(result.base_T_wobj, scene.work_object.base_T_wobj)
    return pos, math.degrees(ang), time.monotonic() - t0


def through_programs(scene_path: str, tmp: Path) -> list[dict]:
    config = yaml.safe_load((Path(__file__).parents[1] / "examples" /
                             "program-sim-cell.yaml").read_text())
    config["robot"]["port"] = PROGRAM_PORT
    config["camera"]["url"] = f"http://127.0.0.1:{STREAM_PORT}/stream.mjpg"
    config["server"]["port"] = COMMAND_PORT
    config["state_dir"] = str(tmp / "state")
    config["log_level"] = "warning"
    config_path = tmp / "program-cell.yaml"
    config_path.write_text(yaml.safe_dump(config))
    program = subprocess.Popen(
        [sys.executable, "-m", "wocfd.sim.robot_program", "--convention", ",".join(CONVENTIONS),
         "--full", "--scene", scene_path, "--command", f"127.0.0.1:{COMMAND_PORT}",
         "--program", f"127.0.0.1:{PROGRAM_PORT}", "--stream-port", str(STREAM_PORT),
         "--time-scale", "10", "--json"], stdout=subprocess.PIPE, text=True)
    program.stdout.readline()                  # the camera stream is up
    with open(tmp / "daemon.log", "wb") as log:
        daemon = subprocess.Popen([sys.executable, "-m", "wocfd", "serve", "--config",
                                   str(config_path)], stdout=log, stderr=log)
        try:
            out, _ = program.communicate(timeout=900)
        finally:
            daemon.terminate()
            daemon.wait(30)
    return [json.loads(line) for line in out.splitlines() if line.startswith("{")]


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seeds", type=int, default=3, help="how many seeds")
    p.add_argument("--first-seed", type=int, default=1)
    a = p.parse_args()
    base = yaml.safe_load(resources.files("wocfd.sim").joinpath("scenes/paper-table2.yaml")
                          .read_text())
    rows: dict[str, list[tuple[float, float, float]]] = {"sim": [], **{c: [] for c in
                                                                       CONVENTIONS}}
    with tempfile.TemporaryDirectory() as tmp_name:
        for seed in range(a.first_seed, a.first_seed + a.seeds):
            tmp = Path(tmp_name) / f"seed{seed}"
            tmp.mkdir()
            path = tmp / "scene.yaml"
            path.write_text(yaml.safe_dump(dict(base, seed=seed)))
            rows["sim"].append(in_process(str(path)))
            print(f"seed {seed} sim: {rows['sim'][-1][0]:.4f} mm", flush=True)
            t0 = time.monotonic()
            outcomes = through_programs(str(path), tmp)
            wall = (time.monotonic() - t0) / max(len(outcomes), 1)
            for o in outcomes:
                if not o["ok"]:
                    print(f"seed {seed} {o['convention']}: FAILED {o['message']}", flush=True)
                    continue
                rows[o["convention"]].append((o["error_mm"], o["error_deg"], wall))
                print(f"seed {seed} {o['convention']}: {o['error_mm']:.4f} mm, "
                      f"{o['error_deg']:.4f} deg, {o['moves']} moves", flush=True)
    ref = statistics.mean(r[0] for r in rows["sim"])
    print("\n|moved by|runs|mean error mm|max error mm|mean error deg|wall s per run|vs sim|")
    print("|-|-|-|-|-|-|-|")
    for name, data in rows.items():
        if not data:
            print(f"|{name}|0|-|-|-|-|-|")
            continue
        pos = [r[0] for r in data]
        print(f"|{'in-process sim' if name == 'sim' else name + ' program'}|{len(data)}|"
              f"{statistics.mean(pos):.4f}|{max(pos):.4f}|"
              f"{statistics.mean(r[1] for r in data):.4f}|"
              f"{statistics.mean(r[2] for r in data):.1f}|"
              f"{statistics.mean(pos) / ref - 1:+.0%}|")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
