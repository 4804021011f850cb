"""``wocfd bench``: the calibration benchmark.

Runs N random simulated scenes (``wocfd.sim.random_scenes``, seeds seed..seed+N-1) with the
improved procedure and, on the same scenes, the paper's procedure as written, and prints success
rate, frame errors against the hidden truth, moves, images, servo iterations, robot time, compute
time and vision time per frame, with the ratios paper / improved. Numbers, not a pass/fail.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from concurrent.futures import ProcessPoolExecutor

import numpy as np

METHODS = ("improved", "paper")


def register(subparsers) -> None:
    p = subparsers.add_parser("bench", help="benchmark the calibration on random simulated scenes",
                              description=__doc__.splitlines()[0])
    p.add_argument("--scenes", type=int, default=50, help="number of random scenes (default 50)")
    p.add_argument("--seed", type=int, default=1, help="seed of the first scene (default 1)")
    p.add_argument("--methods", default=",".join(METHODS),
                   help="comma-separated procedures to run (default: improved,paper)")
    p.add_argument("--jobs", type=int, default=1, help="parallel worker processes (default 1)")
    p.add_argument("--json", metavar="FILE", help="also write every run's numbers to FILE")
    p.add_argument("--world", choices=("clean", "realistic"), default="clean",
                   help="clean: the random scenes as they are (default); realistic: the same "
                        "cells with a real cell's imperfections (docs/benchmarks.md), two runs "
                        "each, scored by the tool-point error")
    p.set_defaults(func=run)


def run_one(seed: int, method: str) -> dict:
    """One calibration of random scene ``seed``; a dict of numbers (``ok`` False on failure)."""
    from .. import geometry
    from ..calibration.engine import calibrate
    from ..calibration.model import CalibrationParams
    from ..errors import CalibrationError
    from ..sim import random_scenes
    from ..sim.plugins import SimCamera, SimRobot
    from ..sim.world import create_world, drop_world

    scene = random_scenes.random_scene(seed)
    name = f"bench-{seed}-{method}"
    drop_world(name)
    create_world(name, scene)
    robot, camera = SimRobot(world=name), SimCamera(world=name)
    robot.connect()
    camera.open()
    out = {"seed": seed, "method": method}
    try:
        result = calibrate(robot, camera, scene.work_object_spec(),
                           CalibrationParams(method=method))
    except CalibrationError as err:
        out.update(ok=False, reason=str(err))
        return out
    finally:
        drop_world(name)
    pos, ang = geometry.frame_error(result.base_T_wobj, scene.work_object.base_T_wobj)
    s = result.stats
    out.update(ok=True, position_mm=pos, orientation_deg=math.degrees(ang), moves=s.moves,
               images=s.images, servo_iterations=s.servo_iterations, robot_time_s=s.robot_time_s,
               compute_time_s=s.compute_time_s,
               vision_ms_per_frame=1e3 * s.vision_time_s / max(1, s.images))
    return out


def _stats(values: list[float]) -> tuple[float, float, float]:
    a = np.asarray(values, dtype=float)
    if a.size == 0:
        return (math.nan,) * 3
    return float(a.mean()), float(np.percentile(a, 95)), float(a.max())


ROWS = [
    ("position error (mm)", "position_mm", "{:.4f}"),
    ("orientation error (deg)", "orientation_deg", "{:.4f}"),
    ("moves", "moves", "{:.1f}"),
    ("images", "images", "{:.1f}"),
    ("servo iterations", "servo_iterations", "{:.1f}"),
    ("robot time (s)", "robot_time_s", "{:.1f}"),
    ("compute time (s)", "compute_time_s", "{:.2f}"),
    ("vision time per frame (ms)", "vision_ms_per_frame", "{:.1f}"),
]


def report(runs: list[dict], methods: list[str]) -> str:
    """The benchmark table (Markdown): mean / p95 / max per method over its successful runs, and
    the ratio of the means paper / improved."""
    by = {m: [r for r in runs if r["method"] == m] for m in methods}
    ok = {m: [r for r in by[m] if r["ok"]] for m in methods}
    head = "| quantity | " + " | ".join(f"{m}: mean / p95 / max" for m in methods)
    if len(methods) == 2:
        head += f" | ratio {methods[1]} / {methods[0]} (means)"
    lines = [head + " |", "|" + "---|" * (len(methods) + 1 + (len(methods) == 2))]
    rates = [f"{len(ok[m])}/{len(by[m])} ({100 * len(ok[m]) / max(1, len(by[m])):.0f} %)"
             for m in methods]
    lines.append("| calibrated | " + " | ".join(rates) + (" | |" if len(methods) == 2 else " |"))
    for label, key, fmt in ROWS:
        cells, means = [], []
        for m in methods:
            mean, p95, mx = _stats([r[key] for r in ok[m]])
            means.append(mean)
            cells.append(" / ".join(fmt.format(v) for v in (mean, p95, mx)))
        row = f"| {label} | " + " | ".join(cells)
        if len(methods) == 2:
            ratio = means[1] / means[0] if means[0] and not math.isnan(means[1]) else math.nan
            row += f" | {ratio:.2f}"
        lines.append(row + " |")
    failures = [r for r in runs if not r["ok"]]
    if failures:
        lines.append("")
        lines.append("Failures, by method and reason (scene seeds):")
        groups: dict[tuple[str, str], list[int]] = {}
        for r in failures:
            groups.setdefault((r["method"], _reason_kind(r["reason"])), []).append(r["seed"])
        for (method, reason), seeds in sorted(groups.items(), key=lambda kv: -len(kv[1])):
            lines.append(f"- {method}, {len(seeds)} x {reason} ({', '.join(map(str, seeds))})")
    return "\n".join(lines)


def _reason_kind(reason: str) -> str:
    """A failure reason without the numbers that differ from scene to scene."""
    import re
    return re.sub(r"\(?-?\d+(\.\d+)?(, -?\d+(\.\d+)?)*\)?( (mm|deg))?", "N", reason)


def run(args: argparse.Namespace) -> int:
    if getattr(args, "world", "clean") == "realistic":
        return run_realistic(args)
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    unknown = [m for m in methods if m not in METHODS]
    if unknown or not methods:
        print(f"wocfd bench: unknown method {unknown}; choose from {', '.join(METHODS)}",
              file=sys.stderr)
        return 2
    jobs = [(args.seed + i, m) for i in range(args.scenes) for m in methods]
    t0 = time.perf_counter()
    if args.jobs > 1:
        with ProcessPoolExecutor(args.jobs) as pool:
            runs = list(pool.map(run_one, *zip(*jobs)))
    else:
        runs = []
        for k, (seed, m) in enumerate(jobs, 1):
            runs.append(run_one(seed, m))
            print(f"wocfd bench: {k}/{len(jobs)} scene {seed} {m}: "
                  f"{'ok' if runs[-1]['ok'] else 'failed'}", file=sys.stderr, flush=True)
    wall = time.perf_counter() - t0
    print(f"wocfd bench --scenes {args.scenes} --seed {args.seed} --methods {','.join(methods)}"
          f" ({wall:.0f} s wall)\n")
    print(report(runs, methods))
    if args.json:
        with open(args.json, "w", encoding="utf-8") as f:
            json.dump(runs, f, indent=1)
    return 0


def run_realistic(args: argparse.Namespace) -> int:
    """``--world realistic``: the improved procedure in realistic scenes (sim.realistic_bench)."""
    from ..sim import realistic_bench
    seeds = [args.seed + i for i in range(args.scenes)]
    t0 = time.perf_counter()
    if args.jobs > 1:
        with ProcessPoolExecutor(args.jobs) as pool:
            runs = [r for rows in pool.map(realistic_bench.run_scene, seeds) for r in rows]
    else:
        runs = []
        for k, seed in enumerate(seeds, 1):
            rows = realistic_bench.run_scene(seed)
            runs += rows
            print(f"wocfd bench: {k}/{len(seeds)} realistic scene {seed}: "
                  + ", ".join(f"{r['run']} {r['outcome']}" for r in rows),
                  file=sys.stderr, flush=True)
    wall = time.perf_counter() - t0
    print(f"wocfd bench --world realistic --scenes {args.scenes} --seed {args.seed}"
          f" ({wall:.0f} s wall)\n")
    print(realistic_bench.report(runs))
    if args.json:
        with open(args.json, "w", encoding="utf-8") as f:
            json.dump(runs, f, indent=1)
    return 0
