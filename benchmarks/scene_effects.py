"""What each format-2 effect costs on its own: the default cell (sim/scenes/default.yaml) with
one block of sim/scenes/realistic.yaml at a time (or several, joined by '+'), whole
calibrations, three seeds each; frame error against the hidden truth, the tool-point error
through the calibrated and the true frame, and the stated 95 % bound.

    .venv/bin/python benchmarks/scene_effects.py none kin vib lens focus light bg clutter style
    .venv/bin/python benchmarks/scene_effects.py vib+lens+focus+light+bg+clutter+style
"""

from __future__ import annotations

import argparse
import copy
from pathlib import Path

import yaml

from wocfd.calibration.engine import calibrate
from wocfd.errors import CalibrationError
from wocfd.sim.plugins import SimCamera, SimRobot
from wocfd.sim.scene import parse_scene
from wocfd.sim.world import create_world, drop_world

SCENES = Path(__file__).resolve().parents[1] / "sim" / "scenes"
#: effect name -> the (block, key) pairs it copies from the realistic scene (None: top level)
EFFECTS = {
    "kin": [("robot", "kinematic_error")],
    "vib": [("robot", "settle_vibration")],
    "lens": [("camera", "k1"), ("camera", "k2"), ("camera", "p1"), ("camera", "p2")],
    "focus": [("camera", "focus_mm"), ("camera", "blur_per_mm_defocus")],
    "light": [(None, "lighting")],
    "bg": [("work_object", "background")],
    "clutter": [("work_object", "clutter")],
    "style": [("work_object", "feature_style")],
}


def variant(names: list[str], seed: int):
    full = yaml.safe_load((SCENES / "realistic.yaml").read_text())
    m = yaml.safe_load((SCENES / "default.yaml").read_text())
    m["wocfd_scene"], m["seed"] = 2, seed
    for name in names:
        for block, key in EFFECTS[name]:
            (m[block] if block else m)[key] = copy.deepcopy((full[block] if block else full)[key])
    return parse_scene(m, f"default + {'+'.join(names) or 'nothing'}")


def one(names: list[str], seed: int) -> str:
    scene = variant(names, seed)
    drop_world("effects")
    world = create_world("effects", scene)
    robot, camera = SimRobot(world="effects"), SimCamera(world="effects")
    robot.connect()
    camera.open()
    try:
        result = calibrate(robot, camera, scene.work_object_spec())
    except CalibrationError as err:
        return f"FAIL {err}"
    score = world.score(result.base_T_wobj, result.camera_calibration.view1_base_R_flange)
    tool, truth = score["tool_point_error"], score["truth_error"]
    return (f"pos {truth['position_mm']:.3f} ang {truth['orientation_deg']:.3f} "
            f"tool {tool['calibrated']['points_max_mm']:.3f} "
            f"true {tool['true_frame']['points_max_mm']:.3f} "
            f"excess {tool['excess_max_mm']:+.3f} unc {result.uncertainty_mm:.3f}")


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("effects", nargs="+", help=f"none, or {', '.join(EFFECTS)} (join with '+')")
    p.add_argument("--seeds", type=int, nargs="+", default=[42, 43, 44])
    args = p.parse_args()
    for arg in args.effects:
        names = [] if arg == "none" else arg.split("+")
        unknown = [n for n in names if n not in EFFECTS]
        if unknown:
            p.error(f"unknown effect {unknown}; choose from none, {', '.join(EFFECTS)}")
        for seed in args.seeds:
            print(arg, seed, one(names, seed), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
