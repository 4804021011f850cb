"""Cusp detection in realistic frames (scene format 2): accuracy and time per frame.

Each frame is a view of ``realistic_scene(seed)`` (seeds seed..seed+N-1: lens k1, k2, p1, p2,
defocus, shop lighting with reflections, a machined plate with clutter, rounded and raised
corners; docs/benchmarks.md states the levels), rendered by the simulator: the designated
point 'origin' (or 'x_axis', 'xy_plane' in turn) seen from 220-300 mm, tilted up to 45 deg,
any roll, within +-150 x +-100 px of the centre. Per frame it times

* ROI: ``find_cusp(image, predicted, gate_px=30)`` with the prediction off by U(+-20) px per
  axis (every image of a calibration after its first), error against the true projection;
* first: ``find_cusp(image)`` (a calibration's first image: the cusp nearest the centre);

wall and CPU time (this process, all threads), ms. Usage:
``python benchmarks/realistic_vision.py [--frames 60] [--seed 1]``
"""

from __future__ import annotations

import argparse
import math
import os
import time

import numpy as np

from wocfd.sim.random_scenes import realistic_scene
from wocfd.sim.render import SceneRenderer, looking_at, project_point
from wocfd.vision import find_cusp

NAMES = ("origin", "x_axis", "xy_plane")


def timed(function, *args, **kwargs):
    wall, cpu = time.perf_counter(), time.process_time()
    result = function(*args, **kwargs)
    return result, (time.perf_counter() - wall) * 1e3, (time.process_time() - cpu) * 1e3


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=60)
    p.add_argument("--seed", type=int, default=1)
    args = p.parse_args()
    rng = np.random.default_rng(args.seed)
    err, roi_wall, roi_cpu, first_wall, first_cpu, failed = [], [], [], [], [], []
    for k in range(args.frames):
        scene = realistic_scene(args.seed + k // 3)
        name = NAMES[k % 3]
        point = scene.work_object.features[name]
        camera_T_wobj = looking_at(
            scene.camera, point, rng.uniform(220, 300), math.radians(rng.uniform(0, 45)),
            rng.uniform(0, 2 * math.pi), rng.uniform(0, 2 * math.pi),
            (rng.uniform(-150, 150), rng.uniform(-100, 100)))
        renderer = SceneRenderer(scene)
        image = renderer.render(scene.camera, camera_T_wobj, scene.work_object.features,
                                np.random.default_rng(k), np.random.default_rng(k + 1))
        r, t = camera_T_wobj[:3, :3], camera_T_wobj[:3, 3]
        truth = np.array(project_point(scene.camera, r @ point + t))
        predicted = truth + rng.uniform(-20, 20, 2)
        try:
            d, wall, cpu = timed(find_cusp, image, tuple(predicted), gate_px=30.0)
            err.append(d.distance_to(truth))
            roi_wall.append(wall)
            roi_cpu.append(cpu)
        except Exception as e:  # noqa: BLE001 - counted, not fatal
            failed.append(f"frame {k} ({name}, scene {args.seed + k // 3}): {e}")
        try:
            _, wall, cpu = timed(find_cusp, image)
            first_wall.append(wall)
            first_cpu.append(cpu)
        except Exception:  # noqa: BLE001
            pass

    def s(a, fmt="{:.1f}"):
        a = np.asarray(a)
        return "/".join(fmt.format(v) for v in (np.median(a), np.percentile(a, 95))) \
            if len(a) else "-"

    e = np.asarray(err)
    last = args.seed + (args.frames - 1) // 3
    print(f"# {args.frames} realistic frames, seeds {args.seed}..{last}, "
          f"load {os.getloadavg()[0]:.1f}")
    print("| ROI error px mean/p95/max | found | ROI ms wall median/p95 (CPU) | first image ms "
          "wall median/p95 (CPU) |")
    print("|-|-|-|-|")
    print(f"| {e.mean():.3f}/{np.percentile(e, 95):.3f}/{e.max():.3f} | {len(err)}/{args.frames}"
          f" | {s(roi_wall)} ({s(roi_cpu)}) | {s(first_wall)} ({s(first_cpu)}) |")
    for line in failed:
        print("-", line)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
