"""The vision work of whole calibrations in realistic cells, per frame: every image a
calibration of ``realistic_scene(seed)`` takes, with the very calls it makes.

Each scene (seeds seed..seed+N-1) is calibrated once from scratch (run 1 of the realistic
benchmark, the one with the most vision: the first image searched without a prediction, the
camera steps' wide gates, the identity checks' detections); every call of the calibration's
vision seams (``wocfd.calibration.run.locate_feature`` and ``detect_features``) is recorded
with its image. Then each call is replayed ``--repeat`` times and its smallest CPU time kept
(this process, all threads): on a shared machine that is the closest to the work itself. The
run's *vision per frame* is the sum over its calls divided by its images, as
``wocfd bench --world realistic`` reports it. With ``--against REV`` every call is also replayed
on ``wocfd/vision.py`` as it was at git revision REV, alternating call by call, so that both
see the same load. Usage:
``python benchmarks/calibration_vision.py [--scenes 8] [--seed 1] [--repeat 3] [--against REV]``
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
import types
from pathlib import Path

import numpy as np

from wocfd import vision
from wocfd.calibration import run as seams
from wocfd.calibration.engine import calibrate
from wocfd.errors import CalibrationError
from wocfd.sim.plugins import SimCamera, SimRobot
from wocfd.sim.random_scenes import realistic_scene
from wocfd.sim.world import create_world, drop_world

SEAMS = ("locate_feature", "detect_features")


def record(seeds) -> list[tuple[int, str, np.ndarray, tuple]]:
    """(seed, seam, image, arguments) of every vision call of one calibration per seed."""
    calls: list[tuple[int, str, np.ndarray, tuple]] = []
    saved = {name: getattr(seams, name) for name in SEAMS}

    def recording(name, seed):
        def seam(image, *args):
            calls.append((seed, name, image.copy(), args))
            return saved[name](image, *args)
        return seam

    try:
        for seed in seeds:
            for name in SEAMS:
                setattr(seams, name, recording(name, seed))
            scene = realistic_scene(seed)
            world = f"calibration-vision-{seed}"
            create_world(world, scene)
            robot, camera = SimRobot(world=world), SimCamera(world=world)
            robot.connect()
            camera.open()
            try:
                calibrate(robot, camera, scene.work_object_spec())
            except CalibrationError:
                pass          # its images were taken all the same
            finally:
                drop_world(world)
    finally:
        for name, seam in saved.items():
            setattr(seams, name, seam)
    return calls


def vision_at(revision: str) -> types.ModuleType:
    """``wocfd/vision.py`` as it was at git ``revision``, as a module beside ``wocfd.vision``."""
    root = Path(__file__).resolve().parents[1]
    source = subprocess.run(["git", "show", f"{revision}:wocfd/vision.py"], cwd=root,
                            capture_output=True, text=True, check=True).stdout
    name = f"wocfd.vision_at_{revision.replace('-', '_').replace('~', '_')}"
    module = types.ModuleType(name)
    module.__package__ = "wocfd"
    sys.modules[name] = module          # dataclasses look their module up
    exec(compile(source, f"{revision}:wocfd/vision.py", "exec"), module.__dict__)
    return module


def replay(calls, repeat: int, modules: dict) -> dict[str, list[float]]:
    """Per module, the smallest CPU time (ms) of each call over ``repeat`` replays (the
    modules take turns, call by call)."""
    out: dict[str, list[float]] = {label: [] for label in modules}
    for _, name, image, args in calls:
        best = dict.fromkeys(modules, float("inf"))
        for _ in range(repeat):
            for label, module in modules.items():
                t0 = time.process_time()
                try:
                    if name == "locate_feature":
                        module.find_cusp(image, None if args[0] is None else tuple(args[0]),
                                         gate_px=args[1])
                    else:
                        module.detect_cusps(image, args[0])
                except Exception:  # noqa: BLE001 - a refused look costs time too
                    pass
                best[label] = min(best[label], time.process_time() - t0)
        for label in modules:
            out[label].append(1e3 * best[label])
    return out


KINDS = {"find_cusp, first image (no prediction)":
         lambda c: c[1] == "locate_feature" and c[3][0] is None,
         "find_cusp with a prediction": lambda c: c[1] == "locate_feature" and
         c[3][0] is not None,
         "detect_cusps, whole first image (rivals of the anchor)":
         lambda c: c[1] == "detect_features" and c[3][0] is None,
         "detect_cusps, a point's region (identity)":
         lambda c: c[1] == "detect_features" and c[3][0] is not None}


def per_frame(calls, ms, seeds) -> list[float]:
    """Each calibration's vision CPU time per image (ms)."""
    out = []
    for seed in seeds:
        mine = [(c, t) for c, t in zip(calls, ms) if c[0] == seed]
        # an image is counted once: a widening search looks at its frame again
        images = sum(1 for i, (c, _) in enumerate(mine)
                     if i == 0 or not np.array_equal(c[2], mine[i - 1][0][2]))
        if images:
            out.append(sum(t for _, t in mine) / images)
    return out


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scenes", type=int, default=8)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--repeat", type=int, default=3)
    p.add_argument("--against", metavar="REV", help="also replay on wocfd/vision.py at REV")
    args = p.parse_args()
    seeds = range(args.seed, args.seed + args.scenes)
    modules = {"now": vision}
    if args.against:
        modules[args.against] = vision_at(args.against)
    calls = record(seeds)
    ms = replay(calls, args.repeat, modules)

    def s(a):
        a = np.asarray(a)
        return " / ".join(f"{v:.1f}" for v in (np.median(a), np.percentile(a, 95), a.max()))

    labels = list(modules)
    print(f"{len(calls)} vision calls of {args.scenes} calibrations (realistic scenes "
          f"{seeds.start}-{seeds.stop - 1}), CPU ms (best of {args.repeat}), "
          f"median / p95 / max:")
    print("| call | n | " + " | ".join(labels) + " |")
    print("|-|-|" + "-|" * len(labels))
    for label, match in KINDS.items():
        picked = [i for i, c in enumerate(calls) if match(c)]
        if picked:
            print(f"| {label} | {len(picked)} | " +
                  " | ".join(s([ms[m][i] for i in picked]) for m in labels) + " |")
    print()
    for m in labels:
        frames = per_frame(calls, ms[m], seeds)
        print(f"{m}: vision per frame, by calibration: {' '.join(f'{v:.1f}' for v in frames)} "
              f"ms; mean {np.mean(frames):.1f}, p95 {np.percentile(frames, 95):.1f}, "
              f"max {np.max(frames):.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
