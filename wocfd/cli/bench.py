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
    p.add_argument("--adversarial", metavar="KINDS", nargs="?", const="all",
                   help="run the adversarial set instead (--scenes cases of each kind: "
                        "distractor, noisy, capture, bump, or 'all'); reports calibrated, "
                        "refusals by reason, silent wrong answers, coverage and tightness of "
                        "the bound, capture-range successes and robot time")
    p.add_argument("--coverage", action="store_true",
                   help="measure the 95 %% bound instead: --scenes random scenes with robot "
                        "repeatability 0.005-0.3 mm and grey noise 1-12 (the repeatability "
                        "configured, gates off); reports how often the true error is inside "
                        "the bound and the p95 of error / bound, for position and orientation")
    p.add_argument("--world", choices=("clean", "realistic"), default="clean",
                   help="clean: the random scenes as they are (default); realistic: the same "
                        "cells with a real cell's imperfections (docs/benchmarks.md), two runs "
                        "each, scored by the tool-point error")
    p.add_argument("--accept", nargs=2, type=float, metavar=("MM", "DEG"),
                   help="with --world realistic: the acceptance gates max_uncertainty_mm and "
                        "max_uncertainty_deg (default: the calibration's defaults)")
    p.add_argument("--arm-accuracy", type=float, default=0.0, metavar="MM",
                   help="with --world realistic: calibration.arm_accuracy_mm, the arm's "
                        "pose-dependent error the bound assumes (default 0)")
    p.add_argument("--arm-error-scale", type=float, default=1.0, metavar="S",
                   help="with --world realistic: the simulated arm's kinematic error, S times "
                        "the realistic level (0: a perfect arm; default 1)")
    p.set_defaults(func=run)


def calibrate_in_world(name: str, scene, params=None, cached=None):
    """One calibration of ``scene`` in a fresh simulated world ``name`` (dropped afterwards):
    ``(world, result, error)``. A refusal by the acceptance gates keeps its result; any other
    refusal has none."""
    from ..calibration.engine import GateRefusal, calibrate
    from ..calibration.model import CalibrationParams
    from ..errors import CalibrationError
    from ..sim.plugins import SimCamera, SimRobot
    from ..sim.world import create_world, drop_world

    drop_world(name)
    world = create_world(name, scene)
    robot, camera = SimRobot(world=name), SimCamera(world=name)
    robot.connect()
    camera.open()
    try:
        return world, calibrate(robot, camera, scene.work_object_spec(),
                                params or CalibrationParams(),
                                camera_calibration=cached), None
    except GateRefusal as err:
        return world, err.result, err
    except CalibrationError as err:
        return world, None, err
    finally:
        drop_world(name)


def run_one(seed: int, method: str) -> dict:
    """One calibration of random scene ``seed``; a dict of numbers (``ok`` False on failure)."""
    from .. import geometry
    from ..calibration.model import CalibrationParams
    from ..sim import random_scenes

    scene = random_scenes.random_scene(seed)
    out = {"seed": seed, "method": method}
    world, result, err = calibrate_in_world(f"bench-{seed}-{method}", scene,
                                            CalibrationParams(method=method))
    if err is not None:
        out.update(ok=False, reason=str(err))
        return out
    pos, ang = geometry.frame_error(result.base_T_wobj, scene.work_object.base_T_wobj)
    tool = world.score(result.base_T_wobj,
                       result.camera_calibration.view1_base_R_flange)["tool_point_error"]
    s = result.stats
    out.update(tool_points_max_mm=tool["calibrated"]["points_max_mm"],
               tool_grid_mean_mm=tool["calibrated"]["grid_mean_mm"])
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
    ("tool-point error, designated points, max per run (mm)", "tool_points_max_mm", "{:.4f}"),
    ("tool-point error, 5x5 grid, mean per run (mm)", "tool_grid_mean_mm", "{:.4f}"),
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


#: a success is wrong when its true error exceeds this many times its bound, or this floor
WRONG_FACTOR = 3.0
WRONG_FLOOR_MM = 0.5


def run_case(kind: str, seed: int) -> dict:
    """One adversarial case (``wocfd.sim.adversarial``): its outcome, true errors and bound."""
    from .. import geometry
    from ..sim.adversarial import adversarial_case

    case = adversarial_case(kind, seed)
    out = {"kind": kind, "seed": seed, "note": case.note}
    _, result, err = calibrate_in_world(f"adv-{kind}-{seed}", case.scene)
    scene = case.scene
    if case.bumped is not None and err is None:
        first = result
        _, result, err = calibrate_in_world(f"adv-{kind}-{seed}-b", case.bumped,
                                            cached=first.camera_calibration)
        scene = case.bumped
        out["camera_moved_detected"] = bool(result is not None and result.camera_steps_run)
    if result is not None:
        pos, ang = geometry.frame_error(result.base_T_wobj, scene.work_object.base_T_wobj)
        out.update(position_mm=pos, orientation_deg=math.degrees(ang),
                   bound_mm=result.uncertainty_mm,
                   bound_deg=math.degrees(result.uncertainty_rad),
                   robot_time_s=result.stats.robot_time_s)
    if err is None:
        wrong = out["position_mm"] > max(WRONG_FLOOR_MM, WRONG_FACTOR * out["bound_mm"]) or \
            out["orientation_deg"] > WRONG_FACTOR * out["bound_deg"]
        out.update(outcome="silent wrong" if wrong else "calibrated")
    else:
        out.update(outcome="refused", reason=str(err))
    return out


def adversarial_report(runs: list[dict]) -> str:
    """The adversarial table (Markdown), the bound's coverage and tightness over every run that
    reached a frame (accepted or refused by the gates), and the refusals by reason."""
    kinds = list(dict.fromkeys(r["kind"] for r in runs))
    lines = ["| set | cases | calibrated | refused | silent wrong | robot time (s) mean |",
             "|---|---|---|---|---|---|"]
    for kind in kinds + ["all"]:
        rs = [r for r in runs if kind in ("all", r["kind"])]
        count = {o: sum(r["outcome"] == o for r in rs) for o in
                 ("calibrated", "refused", "silent wrong")}
        times = [r["robot_time_s"] for r in rs if r["outcome"] == "calibrated"]
        mean_t = f"{np.mean(times):.1f}" if times else "-"
        lines.append(f"| {kind} | {len(rs)} | {count['calibrated']} | {count['refused']} | "
                     f"{count['silent wrong']} | {mean_t} |")
    framed = [r for r in runs if "bound_mm" in r]
    if framed:
        pos = np.array([r["position_mm"] / r["bound_mm"] for r in framed])
        ang = np.array([r["orientation_deg"] / r["bound_deg"] for r in framed])
        lines += ["", f"Bound (95 %) over the {len(framed)} runs that reached a frame: true "
                      f"position error inside it in {100 * np.mean(pos <= 1):.0f} %, orientation "
                      f"{100 * np.mean(ang <= 1):.0f} %; p95 of error / bound: position "
                      f"{np.percentile(pos, 95):.2f}, orientation {np.percentile(ang, 95):.2f}."]
    capture = [r for r in runs if r["kind"] == "capture"]
    if capture:
        lines.append(f"Capture range (nominal up to 50 mm / 15 deg off): "
                     f"{sum(r['outcome'] == 'calibrated' for r in capture)}/{len(capture)} "
                     "calibrated.")
    bumps = [r for r in runs if r["kind"] == "bump"]
    if bumps:
        lines.append(f"Camera bumps detected (camera steps re-run): "
                     f"{sum(bool(r.get('camera_moved_detected')) for r in bumps)}/{len(bumps)}.")
    refused = [r for r in runs if r["outcome"] == "refused"]
    if refused:
        lines += ["", "Refusals, by reason (set, seeds):"]
        groups: dict[str, list[str]] = {}
        for r in refused:
            groups.setdefault(_reason_kind(r["reason"]), []).append(f"{r['kind']} {r['seed']}")
        for reason, cases in sorted(groups.items(), key=lambda kv: -len(kv[1])):
            lines.append(f"- {len(cases)} x {reason} ({', '.join(cases)})")
    wrong = [r for r in runs if r["outcome"] == "silent wrong"]
    for r in wrong:
        lines.append(f"- SILENT WRONG: {r['kind']} {r['seed']} ({r['note']}): "
                     f"{r['position_mm']:.3f} mm, {r['orientation_deg']:.4f} deg against a bound "
                     f"of {r['bound_mm']:.3f} mm, {r['bound_deg']:.4f} deg")
    return "\n".join(lines)


def run_jobs(fn, jobs: list[tuple], workers: int, progress) -> tuple[list, float]:
    """``fn(*job)`` for every job, in ``workers`` processes, or here one after another with
    ``progress(job, result)`` on stderr after each; the results in the jobs' order and the wall
    time (s)."""
    t0 = time.perf_counter()
    if workers > 1:
        with ProcessPoolExecutor(workers) as pool:
            results = list(pool.map(fn, *zip(*jobs)))
    else:
        results = []
        for n, job in enumerate(jobs, 1):
            results.append(fn(*job))
            print(f"wocfd bench: {n}/{len(jobs)} {progress(job, results[-1])}",
                  file=sys.stderr, flush=True)
    return results, time.perf_counter() - t0


def run_adversarial(args: argparse.Namespace) -> int:
    from ..sim.adversarial import KINDS
    kinds = list(KINDS) if args.adversarial == "all" else \
        [k.strip() for k in args.adversarial.split(",") if k.strip()]
    unknown = [k for k in kinds if k not in KINDS]
    if unknown or not kinds:
        print(f"wocfd bench: unknown adversarial set {unknown}; choose from {', '.join(KINDS)} "
              "or all", file=sys.stderr)
        return 2
    jobs = [(k, args.seed + i) for k in kinds for i in range(args.scenes)]
    runs, wall = run_jobs(run_case, jobs, args.jobs,
                          lambda job, r: f"{job[0]} {job[1]}: {r['outcome']}")
    print(f"wocfd bench --adversarial {','.join(kinds)} --scenes {args.scenes} --seed "
          f"{args.seed} ({wall:.0f} s wall)\n")
    print(adversarial_report(runs))
    if args.json:
        with open(args.json, "w", encoding="utf-8") as f:
            json.dump(runs, f, indent=1)
    return 1 if any(r["outcome"] == "silent wrong" for r in runs) else 0


def run_coverage_case(seed: int) -> dict:
    """One run of ``coverage_case(seed)`` with the gates off: true errors and the 95 % bound."""
    from .. import geometry
    from ..calibration.model import AcceptanceGates, CalibrationParams
    from ..sim.adversarial import coverage_case

    scene, rep = coverage_case(seed)
    out = {"seed": seed, "repeatability_mm": rep, "grey_noise": scene.camera.grey_noise}
    off = AcceptanceGates(max_uncertainty_mm=math.inf, max_uncertainty_rad=math.inf,
                          max_residual_mm=math.inf)
    _, result, err = calibrate_in_world(
        f"coverage-{seed}", scene, CalibrationParams(robot_repeatability_mm=rep, accept=off))
    if err is not None:
        out.update(ok=False, reason=str(err))
        return out
    pos, ang = geometry.frame_error(result.base_T_wobj, scene.work_object.base_T_wobj)
    out.update(ok=True, position_mm=pos, orientation_deg=math.degrees(ang),
               bound_mm=result.uncertainty_mm, bound_deg=math.degrees(result.uncertainty_rad),
               evidence=dict(result.evidence))
    return out


#: repeatability bands of the coverage report (mm)
COVERAGE_BANDS = ((0.0, 0.02), (0.02, 0.05), (0.05, math.inf))


def coverage_report(runs: list[dict]) -> str:
    """Coverage (share of runs whose true error is inside the 95 % bound) and tightness (p95 of
    error / bound), for position and orientation, overall and by repeatability band."""
    lines = ["| repeatability (mm) | runs | position: inside / p95 of error/bound | "
             "orientation: inside / p95 of error/bound | bound mean mm / deg |",
             "|---|---|---|---|---|"]
    ok = [r for r in runs if r["ok"]]
    bands = [("all", 0.0, math.inf)] + [(f"{lo:g}-{hi:g}" if hi < math.inf else f">= {lo:g}",
                                          lo, hi) for lo, hi in COVERAGE_BANDS]
    for label, lo, hi in bands:
        rs = [r for r in ok if lo <= r["repeatability_mm"] < hi]
        if not rs:
            continue
        pos = np.array([r["position_mm"] / r["bound_mm"] for r in rs])
        ang = np.array([r["orientation_deg"] / r["bound_deg"] for r in rs])
        lines.append(f"| {label} | {len(rs)} | {100 * np.mean(pos <= 1):.0f} % / "
                     f"{np.percentile(pos, 95):.2f} | {100 * np.mean(ang <= 1):.0f} % / "
                     f"{np.percentile(ang, 95):.2f} | "
                     f"{np.mean([r['bound_mm'] for r in rs]):.3f} / "
                     f"{np.mean([r['bound_deg'] for r in rs]):.3f} |")
    failed = [r for r in runs if not r["ok"]]
    if failed:
        lines += ["", "No frame (refused before the frame), by reason (seeds):"]
        groups: dict[str, list[int]] = {}
        for r in failed:
            groups.setdefault(_reason_kind(r["reason"]), []).append(r["seed"])
        for reason, seeds in sorted(groups.items(), key=lambda kv: -len(kv[1])):
            lines.append(f"- {len(seeds)} x {reason} ({', '.join(map(str, seeds))})")
    return "\n".join(lines)


def run_coverage(args: argparse.Namespace) -> int:
    seeds = [args.seed + i for i in range(args.scenes)]
    runs, wall = run_jobs(run_coverage_case, [(seed,) for seed in seeds], args.jobs,
                          lambda job, r: f"coverage scene {job[0]}: "
                                         f"{'ok' if r['ok'] else 'no frame'}")
    print(f"wocfd bench --coverage --scenes {args.scenes} --seed {args.seed} ({wall:.0f} s "
          "wall)\n")
    print(coverage_report(runs))
    if args.json:
        with open(args.json, "w", encoding="utf-8") as f:
            json.dump(runs, f, indent=1)
    return 0


def run(args: argparse.Namespace) -> int:
    if getattr(args, "coverage", False):
        return run_coverage(args)
    if args.adversarial:
        return run_adversarial(args)
    if getattr(args, "world", "clean") == "realistic":
        return run_realistic(args)
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    unknown = [m for m in methods if m not in METHODS]
    if unknown or not methods:
        print(f"wocfd bench: unknown method {unknown}; choose from {', '.join(METHODS)}",
              file=sys.stderr)
        return 2
    jobs = [(args.seed + i, m) for i in range(args.scenes) for m in methods]
    runs, wall = run_jobs(run_one, jobs, args.jobs,
                          lambda job, r: f"scene {job[0]} {job[1]}: "
                                         f"{'ok' if r['ok'] else 'failed'}")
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
    accept = tuple(args.accept) if args.accept else None
    jobs = [(seed, "improved", accept, args.arm_accuracy, args.arm_error_scale)
            for seed in seeds]
    per_scene, wall = run_jobs(realistic_bench.run_scene, jobs, args.jobs,
                               lambda job, rows: f"realistic scene {job[0]}: " +
                               ", ".join(f"{r['run']} {r['outcome']}" for r in rows))
    runs = [r for rows in per_scene for r in rows]
    gates = f" --accept {accept[0]:g} {accept[1]:g}" if accept else ""
    if args.arm_accuracy:
        gates += f" --arm-accuracy {args.arm_accuracy:g}"
    if args.arm_error_scale != 1.0:
        gates += f" --arm-error-scale {args.arm_error_scale:g}"
    print(f"wocfd bench --world realistic --scenes {args.scenes} --seed {args.seed}{gates}"
          f" ({wall:.0f} s wall)\n")
    print(realistic_bench.report(runs))
    if args.json:
        with open(args.json, "w", encoding="utf-8") as f:
            json.dump(runs, f, indent=1)
    return 0
