"""Driver latency: each robot plugin against its emulator on loopback.

Per driver, what calibration code pays per call:

* pose read: ``robot.flange_pose()`` (with its freshness and fault checks), and the age of the
  sample it returns (how old the newest controller state is when it is read);
* zero-length move: ``robot.move_linear(current pose)``, the round trip of one command through
  the driver's protocol and the controller's handshake, with nothing to move.

The scene is the default one with ``settle_s: 0`` and the emulators run at time scale 1, so the
numbers are protocol, not simulated robot time. For ur_rtde the raw library's blocking
``moveL`` to the current pose is measured too, the floor the driver's own checks add to.

    .venv/bin/python benchmarks/driver_latency.py --n 300
"""

from __future__ import annotations

import argparse
import contextlib
import tempfile
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import yaml

from wocfd.plugins import Robot

UR_HOST = "127.0.0.41"


def _scene_without_settle(directory: str) -> str:
    from importlib import resources

    text = resources.files("wocfd.sim").joinpath("scenes/default.yaml").read_text()
    scene = yaml.safe_load(text)
    scene["robot"]["settle_s"] = 0.0
    path = Path(directory) / "bench-no-settle.yaml"
    path.write_text(yaml.safe_dump(scene))
    return str(path)


@contextlib.contextmanager
def sim_robot(scene: str) -> Iterator[Robot]:
    from wocfd.sim.plugins import SimRobot

    with SimRobot(world="bench", scene=scene) as robot:
        yield robot


@contextlib.contextmanager
def ur_robot(scene: str, **options) -> Iterator[Robot]:
    from wocfd.drivers.ur import UrRobot
    from wocfd.sim.ur.control import UrEmulatorProcess

    with UrEmulatorProcess(UR_HOST, scene, time_scale=1.0):
        with UrRobot(host=UR_HOST, **options) as robot:
            yield robot


#: driver name -> context manager yielding a connected robot on its emulator
TARGETS: dict[str, Callable[[str], contextlib.AbstractContextManager[Robot]]] = {
    "sim": sim_robot,
    "ur_rtde": ur_robot,
    "ur_rtde, check_reach off": lambda scene: ur_robot(scene, check_reach=False),
}


def _stats(samples_s: list[float]) -> tuple[float, float]:
    ms = np.asarray(samples_s) * 1000.0
    return float(np.median(ms)), float(np.percentile(ms, 99))


def measure(robot: Robot, n: int) -> dict[str, tuple[float, float]]:
    for _ in range(10):                       # warm up
        robot.move_linear(robot.flange_pose())
    reads, ages = [], []
    for _ in range(n):
        t0 = time.perf_counter()
        robot.flange_pose()
        reads.append(time.perf_counter() - t0)
        st = robot.state()
        ages.append(robot.clock.now() - st.stamp)
        time.sleep(0.0005)                    # do not read faster than anyone would
    moves = []
    for _ in range(n):
        here = robot.flange_pose()
        t0 = time.perf_counter()
        robot.move_linear(here)
        moves.append(time.perf_counter() - t0)
    return {"pose read": _stats(reads), "sample age at read": _stats(ages),
            "zero-length move": _stats(moves)}


def raw_ur_rtde(n: int, scene: str) -> dict[str, tuple[float, float]]:
    """ur_rtde alone: blocking moveL to the current pose, and getActualTCPPose."""
    import rtde_control
    import rtde_receive
    from wocfd.sim.ur.control import UrEmulatorProcess

    with UrEmulatorProcess(UR_HOST, scene, time_scale=1.0):
        r = rtde_receive.RTDEReceiveInterface(UR_HOST)
        c = rtde_control.RTDEControlInterface(UR_HOST)
        try:
            pose = r.getActualTCPPose()
            moves, reads = [], []
            for _ in range(n):
                t0 = time.perf_counter()
                c.moveL(pose, 0.25, 1.2)
                moves.append(time.perf_counter() - t0)
                t0 = time.perf_counter()
                r.getActualTCPPose()
                reads.append(time.perf_counter() - t0)
        finally:
            c.disconnect()
            r.disconnect()
    return {"getActualTCPPose": _stats(reads), "moveL(current pose)": _stats(moves)}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--n", type=int, default=300, help="samples per measurement")
    p.add_argument("--drivers", default=";".join(TARGETS),
                   help=f"semicolon-separated (default {';'.join(TARGETS)})")
    a = p.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        scene = _scene_without_settle(tmp)
        for name in a.drivers.split(";"):
            with TARGETS[name](scene) as robot:
                for what, (med, p99) in measure(robot, a.n).items():
                    rows.append((name, what, med, p99))
            if name == "ur_rtde":
                for what, (med, p99) in raw_ur_rtde(a.n, scene).items():
                    rows.append(("ur_rtde library alone", what, med, p99))
    print(f"|driver|measurement (n={a.n})|median|p99|")
    print("|-|-|-|-|")
    for name, what, med, p99 in rows:
        print(f"|{name}|{what}|{med:.3f} ms|{p99:.3f} ms|")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
