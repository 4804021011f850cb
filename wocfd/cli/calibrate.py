"""``wocfd calibrate``: one calibration from the command line, in the simulator or on a cell.

Progress goes to stderr (state, step, moves so far); ``--json`` prints the result object of
the scene-file README on stdout. A failure exits non-zero with one line naming the step and why.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import math
import signal
import sys
import threading
from typing import Any

import numpy as np

from .. import geometry
from ..calibration.engine import calibrate
from ..calibration.model import CalibrationParams, CalibrationResult
from ..errors import CalibrationError, ConfigError


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "calibrate", help="calibrate one work object (simulated with --sim)",
        description="Calibrate one work object: in the built-in simulator (--sim, optionally "
                    "--scene FILE) or on the cell a config file describes (--config FILE).")
    source = p.add_mutually_exclusive_group(required=True)
    source.add_argument("--sim", action="store_true",
                        help="run in the simulator (default scene unless --scene)")
    source.add_argument("--config", metavar="FILE", help="wocfd.yaml of a real or emulated cell")
    p.add_argument("--scene", metavar="FILE", help="scene file for --sim")
    p.add_argument("--work-object", type=int, default=1, metavar="N",
                   help="work object id in the config (default 1)")
    p.add_argument("--method", choices=["improved", "paper"], default=None,
                   help="procedure (default: improved; 'paper' runs the paper as written)")
    p.add_argument("--json", action="store_true", help="print the result as JSON on stdout")
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")
    p.set_defaults(func=run)


class ProgressPrinter:
    """Human-readable progress on stderr: each state change with the moves so far."""

    def __init__(self, stream=sys.stderr):
        self.stream = stream
        self.moves = 0
        self.robot_s = 0.0

    def on_transition(self, old: str, new: str, reason: str) -> None:
        note = f"  ({reason})" if reason else ""
        print(f"wocfd: {old} -> {new}  [moves {self.moves}, robot {self.robot_s:.1f} s]{note}",
              file=self.stream, flush=True)

    def on_move(self, commanded, reached, duration_s: float) -> None:
        self.moves += 1
        self.robot_s += duration_s

    def on_progress(self, fraction: float, message: str) -> None:
        print(f"wocfd:   {100 * fraction:3.0f}%  {message}", file=self.stream, flush=True)


def run(args: argparse.Namespace) -> int:
    if args.scene and not args.sim:
        raise ConfigError("<command line>", "--scene", "only with --sim")
    observer = None if args.quiet else ProgressPrinter()
    if args.sim:
        robot, camera, wobj, params, scene = _sim_cell(args)
    else:
        robot, camera, wobj, params, scene = _config_cell(args)
    if args.method:
        params = _replace(params, method=args.method)
    robot.connect()
    camera.open()
    try:
        robot.run_started(wobj.id)
        result, interrupted = _calibrate_stoppable(robot, camera, wobj, params, observer)
    except CalibrationError as err:
        print(f"wocfd calibrate: failed in {err}", file=sys.stderr)
        return 1
    finally:
        camera.close()
        robot.close()
    if interrupted:
        return interrupted
    out = result_to_json(result)
    out["stats"]["robot_time_clock"] = "simulated" if args.sim else "wall"
    if scene is not None:
        pos, ang = geometry.frame_error(result.base_T_wobj, scene.work_object.base_T_wobj)
        out["truth_error"] = {"position_mm": round(pos, 6),
                              "orientation_deg": round(math.degrees(ang), 6)}
        out["tool_point_error"] = _sim_world().score(
            result.base_T_wobj, result.camera_calibration.view1_base_R_flange)["tool_point_error"]
    if args.json:
        json.dump(out, sys.stdout, indent=2)
        sys.stdout.write("\n")
    else:
        print(summary(result, out.get("truth_error"), out["stats"]["robot_time_clock"]))
        if "tool_point_error" in out:
            print(tool_point_line(out["tool_point_error"]))
    return 0


def _calibrate_stoppable(robot, camera, wobj, params, observer):
    """``(result, 0)``, or ``(None, exit code)`` after SIGINT/SIGTERM: the robot is stopped
    first, as ``wocfd serve`` does. The run goes on in a thread, so the signal is handled at
    once even while a driver blocks inside a move (a blocking vendor call would otherwise hold
    off Python's signal handler until the move has ended)."""
    abort = threading.Event()
    got: dict[str, Any] = {}

    def work():
        try:
            got["result"] = calibrate(robot, camera, wobj, params, observer=observer,
                                      abort=abort)
        except BaseException as err:  # noqa: BLE001 - handed to the main thread
            got["error"] = err

    signals = {signal.SIGINT: "SIGINT", signal.SIGTERM: "SIGTERM"}
    caught: list[int] = []

    def on_signal(signum, _frame):
        if caught:
            return
        caught.append(signum)
        abort.set()
        try:  # at once, also in the middle of a move; the engine stops it again when it sees abort
            robot.stop()
            got["stop"] = "robot stopped"
        except Exception as err:  # noqa: BLE001 - reported below
            got["stop"] = f"the robot may still be moving: stop failed: {err}"

    previous = {s: signal.signal(s, on_signal) for s in signals}
    thread = threading.Thread(target=work, name="calibrate", daemon=True)
    try:
        thread.start()
        while thread.is_alive():
            thread.join(0.1)
            if caught:  # let the run see the abort (it stops the robot again) before closing
                thread.join(10.0)
                break
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
    if caught:
        print(f"wocfd calibrate: interrupted ({signals[caught[0]]}): {got.get('stop')}",
              file=sys.stderr)
        return None, 128 + caught[0]
    if "error" in got:
        raise got["error"]
    return got["result"], 0


def _replace(params: CalibrationParams, **changes) -> CalibrationParams:
    import dataclasses
    return dataclasses.replace(params, **changes)


def _sim_world():
    from ..sim.world import get_world
    return get_world("calibrate-cli")


def _sim_cell(args):
    from ..sim.plugins import SimCamera, SimRobot
    from ..sim.scene import default_scene, load_scene
    from ..sim.world import create_world, drop_world
    scene = load_scene(args.scene) if args.scene else default_scene()
    name = "calibrate-cli"
    drop_world(name)
    create_world(name, scene)
    robot = SimRobot(world=name)
    camera = SimCamera(world=name)
    if args.work_object != 1:
        raise ConfigError(str(scene.source), "--work-object",
                          f"the scene has one work object, 1; got {args.work_object}")
    return robot, camera, scene.work_object_spec(id=1), CalibrationParams(), scene


def _config_cell(args):
    from ..config import load_config
    cfg = load_config(args.config)
    robot = cfg.build_robot()
    camera = cfg.build_camera(clock=robot.clock)
    return robot, camera, cfg.work_object(args.work_object), cfg.calibration, None


def result_to_json(result: CalibrationResult) -> dict[str, Any]:
    """The result object of the scene-file README (plus uncertainty and diagnostics)."""
    d = result.to_dict()
    xyz, rpy = geometry.pose_to_xyz_rpy_deg(result.base_T_wobj)
    d["pose"] = {"xyz": [round(float(v), 6) for v in xyz],
                 "rpy_deg": [round(float(v), 6) for v in rpy]}
    d["base_T_wobj"] = [[round(float(v), 6) for v in row] for row in np.asarray(result.base_T_wobj)]
    d["points_mm"] = {k: [round(float(v), 6) for v in p] for k, p in result.points_mm.items()}
    # what QUALITY,<wobj> reports on the command port for a stored result
    d["quality"] = {"uncertainty_mm": round(float(result.uncertainty_mm), 6),
                    "uncertainty_deg": round(math.degrees(result.uncertainty_rad), 6),
                    "residual_mm": round(float(result.residual_mm), 6),
                    "points": len(result.points_mm),
                    "time_utc": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")}
    return d


def summary(result: CalibrationResult, truth: dict | None, clock: str = "simulated") -> str:
    """The result for people; ``clock`` says what the robot time was measured with (a cell
    emulated at another time scale moves faster or slower than this PC's wall clock)."""
    xyz, rpy = geometry.pose_to_xyz_rpy_deg(result.base_T_wobj)
    s = result.stats
    lines = [
        f"work object {result.work_object}:",
        f"  base_T_wobj  xyz {xyz[0]:.3f} {xyz[1]:.3f} {xyz[2]:.3f} mm, "
        f"rpy {rpy[0]:.4f} {rpy[1]:.4f} {rpy[2]:.4f} deg",
        f"  uncertainty  {result.uncertainty_mm:.3f} mm, "
        f"{math.degrees(result.uncertainty_rad):.4f} deg (95 %)",
        (f"  residual     {result.residual_mm:.3f} mm rms over {len(result.points_mm)} points"
         if len(result.points_mm) > 3 else "  residual     none: three points define the frame"),
        f"  {s.moves} moves, {s.images} images, {s.servo_iterations} servo iterations, "
        f"robot {s.robot_time_s:.1f} s ({clock} clock), compute {s.compute_time_s:.2f} s",
    ]
    if truth:
        lines.append(f"  truth error  {truth['position_mm']:.4f} mm, "
                     f"{truth['orientation_deg']:.4f} deg")
    return "\n".join(lines)


def tool_point_line(tool: dict) -> str:
    """One line of the simulator's tool-point error: designated points (max) and the grid (mean
    / max), through the calibrated frame and through the true one."""
    def mm(v):
        return "n/a" if v is None else f"{v:.4f}"
    c, t = tool["calibrated"], tool["true_frame"]
    return (f"  tool point   designated max {mm(c['points_max_mm'])} mm (true frame "
            f"{mm(t['points_max_mm'])}), grid mean/max {mm(c['grid_mean_mm'])}/"
            f"{mm(c['grid_max_mm'])} mm (true frame {mm(t['grid_mean_mm'])}/"
            f"{mm(t['grid_max_mm'])})")
