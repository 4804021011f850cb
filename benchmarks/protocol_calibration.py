"""Whole calibrations through each robot protocol against the in-process simulator.

For each seed the paper-table2 scene is written with that seed (so noise and repeatability
differ per run but match between protocols), then calibrated once in-process (``sim``) and once
per protocol through ``wocfd sim-cell`` (the real client library against the emulator, the
camera reading the cell's MJPEG stream). Prints the truth error per run and the means; the
target is that every protocol's mean error is within 10 % of the in-process one.

    .venv/bin/python benchmarks/protocol_calibration.py --seeds 5
"""

from __future__ import annotations

import argparse
import contextlib
import math
import statistics
import tempfile
import time
from collections.abc import Callable, Iterator
from importlib import resources
from pathlib import Path

import yaml

from wocfd import geometry
from wocfd.calibration.engine import calibrate

CELL_HOST = "127.0.0.42"
STREAM_PORT = "18042"


@contextlib.contextmanager
def sim_cell(scene_path: str) -> Iterator[tuple]:
    from wocfd.sim.plugins import SimCamera, SimRobot
    from wocfd.sim.scene import load_scene
    from wocfd.sim.world import create_world, drop_world

    drop_world("bench-protocol")
    create_world("bench-protocol", load_scene(scene_path))
    yield SimRobot(world="bench-protocol"), SimCamera(world="bench-protocol")


@contextlib.contextmanager
def ur_cell(scene_path: str) -> Iterator[tuple]:
    from wocfd.drivers.stream import StreamCamera
    from wocfd.drivers.ur import UrRobot
    from wocfd.sim.cell import SimCellProcess

    with SimCellProcess("ur", "--scene", scene_path, "--host", CELL_HOST, "--time-scale", "10",
                        "--stream-port", STREAM_PORT) as cell:
        yield UrRobot(host=CELL_HOST), StreamCamera(url=cell.stream_url, latency_s=0.2)


@contextlib.contextmanager
def modbus_cell(scene_path: str) -> Iterator[tuple]:
    from wocfd.drivers.modbus import ModbusRobot
    from wocfd.drivers.stream import StreamCamera
    from wocfd.sim.cell import SimCellProcess

    with SimCellProcess("modbus", "--scene", scene_path, "--host", CELL_HOST, "--port", "1502",
                        "--time-scale", "10", "--stream-port", STREAM_PORT) as cell:
        yield ModbusRobot(host=CELL_HOST, port=1502), StreamCamera(url=cell.stream_url,
                                                                    latency_s=0.2)


@contextlib.contextmanager
def itri_cell(scene_path: str) -> Iterator[tuple]:
    from wocfd.drivers.itri7a6 import Itri7a6Robot
    from wocfd.drivers.stream import StreamCamera
    from wocfd.sim.cell import SimCellProcess

    with SimCellProcess("itri7a6", "--scene", scene_path, "--host", CELL_HOST, "--port", "4000",
                        "--time-scale", "10", "--stream-port", STREAM_PORT) as cell:
        yield (Itri7a6Robot(url=f"socket://{CELL_HOST}:4000", line_speed_mm_s=250.0),
               StreamCamera(url=cell.stream_url, latency_s=0.2))


#: protocol name -> context manager yielding an unconnected (robot, camera) of a scene's cell
CELLS: dict[str, Callable[[str], contextlib.AbstractContextManager[tuple]]] = {
    "sim": sim_cell,
    "ur_rtde": ur_cell,
    "modbus": modbus_cell,
    "itri7a6": itri_cell,
}


def run_once(cell, scene_path: str) -> tuple[float, float, float]:
    from wocfd.sim.scene import load_scene

    scene = load_scene(scene_path)
    with cell(scene_path) as (robot, camera):
        robot.connect()
        camera.open()
        t0 = time.monotonic()
        try:
            result = calibrate(robot, camera, scene.work_object_spec(id=1))
        finally:
            camera.close()
            robot.close()
        wall = time.monotonic() - t0
    pos, ang = geometry.frame_error(result.base_T_wobj, scene.work_object.base_T_wobj)
    return pos, math.degrees(ang), wall


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--protocols", default=",".join(CELLS))
    a = p.parse_args()
    base = yaml.safe_load(resources.files("wocfd.sim").joinpath("scenes/paper-table2.yaml")
                          .read_text())
    errors: dict[str, list[tuple[float, float, float]]] = {n: [] for n in a.protocols.split(",")}
    with tempfile.TemporaryDirectory() as tmp:
        for seed in range(1, a.seeds + 1):
            scene = dict(base, seed=seed)
            path = Path(tmp) / f"paper-table2-seed{seed}.yaml"
            path.write_text(yaml.safe_dump(scene))
            for name in errors:
                errors[name].append(run_once(CELLS[name], str(path)))
                pos, ang, wall = errors[name][-1]
                print(f"seed {seed} {name}: {pos:.4f} mm, {ang:.4f} deg, {wall:.1f} s wall",
                      flush=True)
    ref = statistics.mean(e[0] for e in errors["sim"]) if "sim" in errors else None
    print("\n|protocol|runs|mean error mm|max error mm|mean error deg|wall s per run|vs sim|")
    print("|-|-|-|-|-|-|-|")
    for name, rows in errors.items():
        pos = [r[0] for r in rows]
        ratio = f"{statistics.mean(pos) / ref - 1:+.0%}" if ref else "-"
        print(f"|{name}|{len(rows)}|{statistics.mean(pos):.4f}|{max(pos):.4f}|"
              f"{statistics.mean(r[1] for r in rows):.4f}|"
              f"{statistics.mean(r[2] for r in rows):.1f}|{ratio}|")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
