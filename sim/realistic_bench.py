"""The realistic benchmark of ``wocfd bench --world realistic``: whole calibrations in
``realistic_scene(seed)`` worlds, scored against the hidden truth.

Each scene is calibrated twice in one world: run 1 from scratch, then (after the camera mount
drifted, :meth:`SimWorld.next_run`) run 2 from the start pose as its search pose, with run 1's
cached camera calibration, as a cell recalibrating a new part would. A run is one of

- *calibrated*: a result, and the tool commanded through it lands within ``WRONG_MM`` of where
  it lands through the true frame, at every designated point and grid point;
- *refused*: a :class:`~wocfd.errors.CalibrationError` naming the step and the cause (clean);
- *silent wrong answer*: a result whose tool-point error exceeds the true frame's by more than
  ``WRONG_MM`` somewhere (what the issue forbids);
- *crash*: any other exception (a bug; not clean).

Frame errors are against the hidden truth; with kinematic errors no frame in the controller's
coordinates can match it, which is why the tool-point error is scored against the true frame's.
"""

from __future__ import annotations

import logging
import math
import re
import time
import traceback

import numpy as np

log = logging.getLogger(__name__)

#: a result whose tool lands this much further from a point than through the true frame is wrong
WRONG_MM = 0.25
RUNS = ("run 1", "run 2")
#: the issue's target: the tool lands within this of where it lands through the true frame
TOOL_TARGET_MM = 0.05


def run_scene(seed: int, method: str = "improved",
              accept: tuple[float, float] | None = None,
              arm_accuracy_mm: float = 0.0, arm_error_scale: float = 1.0) -> list[dict]:
    """Both runs of realistic scene ``seed``: one dict of numbers per run.

    :param accept: acceptance gates (max_uncertainty_mm, max_uncertainty_deg); None = defaults
    :param arm_accuracy_mm: ``calibration.arm_accuracy_mm`` (the arm's pose-dependent error)
    :param arm_error_scale: the simulated arm's kinematic error, times the realistic level
    """
    import dataclasses

    from wocfd.calibration.engine import calibrate
    from wocfd.calibration.model import CalibrationParams
    from wocfd.errors import CalibrationError

    from .plugins import SimCamera, SimRobot
    from .random_scenes import realistic_scene
    from .world import create_world, drop_world

    from wocfd.calibration import run as seams

    scene = realistic_scene(seed, arm_error_scale)
    params = CalibrationParams(method=method, arm_accuracy_mm=arm_accuracy_mm)
    if accept is not None:
        params = dataclasses.replace(params, accept=dataclasses.replace(
            params.accept, max_uncertainty_mm=accept[0],
            max_uncertainty_rad=math.radians(accept[1])))
    name = f"bench-realistic-{seed}-{method}"
    drop_world(name)
    world = create_world(name, scene)
    robot, camera = SimRobot(world=name), SimCamera(world=name)
    robot.connect()
    camera.open()
    out, cached = [], None
    try:
        for run in RUNS:
            spec = scene.work_object_spec()
            if run != RUNS[0]:
                # a cell program starts every calibration from its search pose, not from
                # wherever the last run stopped, and brings the robot there on its own path
                go_home(robot, np.array(scene.robot.start))
                spec = dataclasses.replace(spec, search_pose=np.array(scene.robot.start))
            robot.run_started(spec.id)   # the mount drifts before every run after the first
            row = {"seed": seed, "method": method, "run": run}
            cpu = _VisionCpu(seams)
            try:
                result = calibrate(robot, camera, spec, params, camera_calibration=cached)
            except CalibrationError as err:
                row.update(outcome="refused", reason=str(err), code=err.code)
                out.append(row)
                continue
            except Exception as err:  # noqa: BLE001 - a bug: counted, shown, never hidden
                row.update(outcome="crash", reason=f"{type(err).__name__}: {err}",
                           trace=traceback.format_exc(limit=3))
                out.append(row)
                continue
            finally:
                cpu.restore()
            cached = cached or result.camera_calibration
            row.update(_score(world, result))
            if cpu.seconds:
                row["vision_cpu_ms_per_frame"] = 1e3 * cpu.seconds / max(1, result.stats.images)
            out.append(row)
    finally:
        drop_world(name)
    return out


def go_home(robot, home: np.ndarray) -> None:
    """What a cell program does between two calibrations: bring the robot back to its home
    (the search pose) in straight pieces that each pass the same safety gate (a refused run,
    or one that ended at view 2, may have left it further away than one step allows). When
    the way is out of reach the robot stays where it is: the calibration then says why."""
    from wocfd import geometry
    from wocfd.errors import WocfdError

    start = robot.flange_pose()
    limits = robot.gate.limits
    dist, ang = geometry.pose_distance(start, home)
    n = max(1, math.ceil(max(dist / (0.9 * limits.max_step_mm),
                             ang / (0.9 * limits.max_step_rad))))
    try:
        for k in range(1, n + 1):
            robot.move_linear(geometry.interpolate_pose(start, home, k / n))
    except WocfdError as err:
        log.info("the way home is blocked (%s); run 2 starts from here", err)


class _VisionCpu:
    """Wraps the calibration's vision seams (``locate_feature``, ``detect_features`` of
    ``wocfd.calibration.run``, where they exist) and adds up their CPU time (this process, all
    threads): on a shared machine the wall time per frame measures the load as much as the
    work. ``restore`` puts the seams back."""

    SEAMS = ("locate_feature", "detect_features")

    def __init__(self, module):
        self.module, self.seconds = module, 0.0
        self.saved = {n: getattr(module, n) for n in self.SEAMS if hasattr(module, n)}
        for name, seam in self.saved.items():
            setattr(module, name, self._timed(seam))

    def _timed(self, seam):
        def timed(*args, **kwargs):
            t0 = time.process_time()
            try:
                return seam(*args, **kwargs)
            finally:
                self.seconds += time.process_time() - t0
        return timed

    def restore(self) -> None:
        for name, seam in self.saved.items():
            setattr(self.module, name, seam)


def _score(world, result) -> dict:
    cal = result.camera_calibration
    score = world.score(result.base_T_wobj, cal.view1_base_R_flange)
    tool = score["tool_point_error"]
    c, t = tool["calibrated"], tool["true_frame"]
    excess_points = tool["excess_max_mm"]
    excess_grid = (c["grid_max_mm"] - t["grid_max_mm"]
                   if c["grid_max_mm"] is not None and t["grid_max_mm"] is not None else None)
    worst = max(v for v in (excess_points, excess_grid) if v is not None) \
        if excess_points is not None or excess_grid is not None else math.inf
    s = result.stats
    pos = score["truth_error"]["position_mm"]
    ctrl = controller_frame_error(world, result.base_T_wobj, cal.view1_base_R_flange)
    bound_deg = math.degrees(result.uncertainty_rad)
    return {
        "outcome": "wrong" if worst > WRONG_MM else "calibrated",
        "position_mm": pos, "orientation_deg": score["truth_error"]["orientation_deg"],
        "uncertainty_mm": result.uncertainty_mm, "uncertainty_deg": bound_deg,
        "within_bound": pos <= result.uncertainty_mm,
        **ctrl,
        "within_bound_controller": ctrl["controller_position_mm"] <= result.uncertainty_mm
        and ctrl["controller_orientation_deg"] <= bound_deg,
        "tool_points_max_mm": c["points_max_mm"], "tool_points_true_max_mm": t["points_max_mm"],
        "tool_excess_mm": excess_points, "tool_grid_mean_mm": c["grid_mean_mm"],
        "tool_grid_true_mean_mm": t["grid_mean_mm"], "tool_grid_excess_mm": excess_grid,
        "moves": s.moves, "images": s.images, "robot_time_s": s.robot_time_s,
        "compute_time_s": s.compute_time_s,
        "vision_ms_per_frame": 1e3 * s.vision_time_s / max(1, s.images),
    }


def controller_frame(world, base_R_approach: np.ndarray) -> np.ndarray:
    """The true frame as this controller sees it: fitted (as the calibration fits its points)
    to the designated points in the controller's coordinates
    (:meth:`SimWorld.controller_points`, view 1's orientation). Without a kinematic error it is
    the hidden frame."""
    from wocfd.calibration.steps import fit_work_object_frame

    points = world.scene.work_object_spec().points
    seen = world.controller_points(base_R_approach)
    nominal = np.array([p.nominal_mm for p in points])
    measured = np.array([seen[p.name] for p in points])
    return fit_work_object_frame(nominal, measured, len(points) == 3)[0]


def controller_frame_error(world, base_T_wobj: np.ndarray, base_R_approach: np.ndarray) -> dict:
    """A calibrated frame against :func:`controller_frame` (what a tool commanded through this
    controller needs), and how far that frame is from the hidden physical one (the arm's own
    error at the part)."""
    from wocfd import geometry

    ctrl = controller_frame(world, base_R_approach)
    pos, ang = geometry.frame_error(base_T_wobj, ctrl)
    arm_pos, arm_ang = geometry.frame_error(ctrl, world.scene.work_object.base_T_wobj)
    return {"controller_position_mm": pos, "controller_orientation_deg": math.degrees(ang),
            "arm_frame_position_mm": arm_pos, "arm_frame_orientation_deg": math.degrees(arm_ang)}


def _stats(values, fmt: str = "{:.4f}") -> str:
    a = np.asarray([v for v in values if v is not None], dtype=float)
    if a.size == 0:
        return "-"
    return " / ".join(fmt.format(v) for v in (a.mean(), np.percentile(a, 95), a.max()))


ROWS = [
    ("frame position error against the physical frame (mm)", "position_mm"),
    ("frame orientation error against the physical frame (deg)", "orientation_deg"),
    ("frame position error in the controller's coordinates (mm)", "controller_position_mm"),
    ("frame orientation error in the controller's coordinates (deg)",
     "controller_orientation_deg"),
    ("... the controller's true frame against the physical one (mm)", "arm_frame_position_mm"),
    ("stated 95 % bound, position (mm)", "uncertainty_mm"),
    ("stated 95 % bound, orientation (deg)", "uncertainty_deg"),
    ("tool-point error at the designated points, max per run (mm)", "tool_points_max_mm"),
    ("... the same through the true frame (mm)", "tool_points_true_max_mm"),
    ("... calibrated minus true frame, worst point (mm)", "tool_excess_mm"),
    ("tool-point error over the 5x5 grid, mean per run (mm)", "tool_grid_mean_mm"),
    ("... the same through the true frame (mm)", "tool_grid_true_mean_mm"),
    ("moves", "moves", "{:.1f}"),
    ("images", "images", "{:.1f}"),
    ("robot time (s)", "robot_time_s", "{:.1f}"),
    ("compute time (s)", "compute_time_s", "{:.2f}"),
    ("vision time per frame, wall (ms)", "vision_ms_per_frame", "{:.1f}"),
    ("vision time per frame, CPU (ms)", "vision_cpu_ms_per_frame", "{:.1f}"),
]


def report(runs: list[dict]) -> str:
    """The realistic benchmark table (Markdown): outcomes, then mean / p95 / max of each
    quantity over the runs that calibrated (silent wrong answers included, so they show)."""
    by = {r: [x for x in runs if x["run"] == r] for r in RUNS}
    head = "| quantity | " + " | ".join(f"{r}: mean / p95 / max" for r in RUNS) + " |"
    lines = [head, "|---|" + "---|" * len(RUNS)]

    def share(rows, outcome):
        n = sum(1 for x in rows if x["outcome"] == outcome)
        return f"{n}/{len(rows)} ({100 * n / max(1, len(rows)):.0f} %)"

    for label, outcome in (("calibrated", "calibrated"), ("refused with a named cause", "refused"),
                           ("silent wrong answers", "wrong"), ("crashes", "crash")):
        lines.append(f"| {label} | " + " | ".join(share(by[r], outcome) for r in RUNS) + " |")
    def near(rows):
        scored = [x["tool_excess_mm"] for x in rows if x.get("tool_excess_mm") is not None]
        return f"{sum(1 for e in scored if e <= TOOL_TARGET_MM)}/{len(scored)}"

    lines.append(f"| tool-point error within {TOOL_TARGET_MM} mm of the true frame's at every "
                 "designated point | " + " | ".join(near(by[r]) for r in RUNS) + " |")
    lines.append("| frame position error within its stated 95 % bound, physical frame | " +
                 " | ".join(f"{sum(1 for x in by[r] if x.get('within_bound'))}/"
                            f"{sum(1 for x in by[r] if 'within_bound' in x)}" for r in RUNS) +
                 " |")
    lines.append("| frame error within its stated 95 % bounds (position and orientation), "
                 "controller's coordinates | " + " | ".join(
                     f"{sum(1 for x in by[r] if x.get('within_bound_controller'))}/"
                     f"{sum(1 for x in by[r] if 'within_bound_controller' in x)}"
                     for r in RUNS) + " |")
    for label, key, *fmt in ROWS:
        cells = [_stats((x.get(key) for x in by[r] if x["outcome"] in ("calibrated", "wrong")),
                        *fmt) for r in RUNS]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    others = [x for x in runs if x["outcome"] in ("refused", "crash", "wrong")]
    if others:
        lines += ["", "Refusals, silent wrong answers and crashes, by run and cause (scene seeds):"]
        groups: dict[tuple[str, str, str], list[int]] = {}
        for x in others:
            cause = _kind(x.get("reason", f"tool-point excess {x.get('tool_excess_mm')}"))
            groups.setdefault((x["run"], x["outcome"], cause), []).append(x["seed"])
        for (run, outcome, cause), seeds in sorted(groups.items(), key=lambda kv: -len(kv[1])):
            lines.append(f"- {run}, {outcome}, {len(seeds)} x {cause} "
                         f"({', '.join(map(str, seeds))})")
    return "\n".join(lines)


def _kind(reason: str) -> str:
    """A cause without the numbers that differ from scene to scene."""
    return re.sub(r"\(?-?\d+(\.\d+)?(, -?\d+(\.\d+)?)*\)?( (mm|deg|px))?", "N", reason)
