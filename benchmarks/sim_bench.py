"""What the simulator itself costs: render time per frame, move planning, random scenes.

Run: ``.venv/bin/python benchmarks/sim_bench.py [--scenes N] [--frames N]``. Prints numbers;
docs/benchmarks.md records them.
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np

from wocfd import geometry
from wocfd.sim.random_scenes import check_poses, draw_feasible
from wocfd.sim.scene import default_scene
from wocfd.sim.world import SimWorld


def ms(samples):
    a = np.asarray(samples) * 1000.0
    return (f"median {np.median(a):6.2f} ms  p95 {np.percentile(a, 95):6.2f} ms  "
            f"max {a.max():6.2f} ms")


def timed(fn, n):
    out = []
    for _ in range(n):
        t = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=50, help="random scenes (seeds 1000..)")
    parser.add_argument("--frames", type=int, default=200, help="frames per render measurement")
    args = parser.parse_args()

    t = time.perf_counter()
    drawn = [draw_feasible(1000 + k) for k in range(args.scenes)]
    gen_s = time.perf_counter() - t
    attempts = np.array([a for _, a in drawn])
    print(f"random scenes: {args.scenes} in {gen_s:.2f} s ({gen_s / args.scenes * 1000:.0f} ms "
          f"each); draws per feasible scene mean {attempts.mean():.1f}, max {attempts.max()} "
          f"(acceptance {args.scenes / attempts.sum():.1%})")
    xs = np.array([s.work_object.base_T_wobj[:3, 3] for s, _ in drawn])
    print(f"  work-object position min {xs.min(0).round(0)} max {xs.max(0).round(0)} mm")

    world = SimWorld(default_scene())
    print(f"render, default scene (3 cusps):     {ms(timed(world.render, args.frames))}")
    scene = drawn[0][0]
    world = SimWorld(scene)
    print(f"render, random-1000 (4 cusps):       {ms(timed(world.render, args.frames))}")
    world.faults.hidden_features.update(scene.work_object.features)
    print(f"render, plate only (noise only):     {ms(timed(world.render, args.frames))}")

    world = SimWorld(scene)
    poses = check_poses(scene)
    start = world.reported_pose()
    small = start.copy()
    small[:3, 3] += [20.0, 0.0, 0.0]
    tilt = poses["origin centred, then tilted +45 deg"]
    centred = poses["origin centred"]
    print(f"plan_move 20 mm:                     {ms(timed(lambda: world.plan_move(small), 50))}")
    world.execute(world.plan_move(centred))
    print(f"plan_move 45 deg tilt about a point: {ms(timed(lambda: world.plan_move(tilt), 20))}")
    free = SimWorld(scene.replace(robot=type(scene.robot)(model="free", start=scene.robot.start)))
    print(f"plan_move 20 mm, 'free' robot:       {ms(timed(lambda: free.plan_move(small), 200))}")
    dist, ang = geometry.pose_distance(centred, tilt)
    m = world.plan_move(tilt)
    print(f"  the 45 deg tilt: {dist:.0f} mm, {math.degrees(ang):.0f} deg, "
          f"{len(m.fractions)} path samples, {m.duration_s:.2f} s + {m.settle_s:.1f} s settle")


if __name__ == "__main__":
    main()
