"""The pictures of docs/scenes.md: the same view of the default cell in scene format 1 (clean)
and with every format-2 effect of ``sim/scenes/realistic.yaml``, side by side, at 2/5 size.

    .venv/bin/python benchmarks/scene_pictures.py    # writes docs/img/scene-clean-vs-realistic.png
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np

from wocfd import geometry
from wocfd.sim.scene import load_scene
from wocfd.sim.world import SimWorld

ROOT = Path(__file__).resolve().parents[1]


def view(path: Path, tilt_deg: float) -> np.ndarray:
    """The scene's start view after a tilt of ``tilt_deg`` about the flange x axis (so that the
    walls of raised corners and the lens show), grey uint8."""
    world = SimWorld(load_scene(path))
    start = world.reported_pose()
    turn = geometry.make_transform(geometry.rot_x(np.radians(tilt_deg)))
    world.execute(world.plan_move(start @ turn))
    return world.render()


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default=str(ROOT / "docs" / "img" / "scene-clean-vs-realistic.png"))
    p.add_argument("--tilt-deg", type=float, default=4.0)
    args = p.parse_args()
    clean = view(ROOT / "sim" / "scenes" / "default.yaml", args.tilt_deg)
    real = view(ROOT / "sim" / "scenes" / "realistic.yaml", args.tilt_deg)
    gap = np.full((clean.shape[0], 16), 255, np.uint8)
    both = np.hstack([clean, gap, real])
    small = cv2.resize(both, (both.shape[1] * 2 // 5, both.shape[0] * 2 // 5),
                       interpolation=cv2.INTER_AREA)
    cv2.imwrite(args.out, small, [cv2.IMWRITE_PNG_COMPRESSION, 9])
    print(f"wrote {args.out} ({Path(args.out).stat().st_size // 1024} KiB)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
