"""Camera benchmark: "robot settled" to "fresh frame in hand" on the sim MJPEG stream, and the
snapshot detector on rendered images against the truth.

    .venv/bin/python benchmarks/camera_latency.py                  # defaults below
    .venv/bin/python benchmarks/camera_latency.py --fps 15 --latency-s 0.2 --moves 100

Latency: a SimWorld (default scene, or --scene) is served by ``wocfd.sim.stream`` and read by
the ``stream`` camera plugin through OpenCV's FFmpeg backend, as a network camera would be. Each
round moves the simulated robot (in-process, so it has settled when ``execute`` returns), waits a
random fraction of a frame period (a robot does not settle in step with the camera), notes
``settled = time.monotonic()``, and calls ``grab(not_before=settled)``. Printed: settled-to-in-
hand latency, the pipeline latency (render start, from the frame stamp, to in hand: what
``latency_s`` must bound), and the number of stale frames (stamp before ``settled``; must be 0).

Detection: random camera poses over the default scene's work object; each view is rendered,
then detected on the raw render, as ``wocfd snapshot`` does on a replayed PNG, and after JPEG
round trips at several qualities (the sim stream's default is 95); the error is the distance to
the truth projection of the feature.
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import sys
import time

import cv2
import numpy as np


def percentile(values, q):
    return float(np.percentile(np.asarray(values), q)) if values else float("nan")


def latency_run(args) -> dict:
    from wocfd.drivers.stream import StreamCamera
    from wocfd.sim.scene import default_scene, load_scene
    from wocfd.sim.stream import read_stamp, start_stream
    from wocfd.sim.world import SimWorld

    scene = load_scene(args.scene) if args.scene else default_scene()
    world = SimWorld(scene)
    rng = np.random.default_rng(args.seed)
    home = world.reported_pose()
    in_hand, pipeline, received, stale, unreadable = [], [], [], 0, 0
    with start_stream(world, fps=args.fps, quality=args.quality) as handle, \
            StreamCamera(url=handle.url, latency_s=args.latency_s, grab_timeout_s=5.0) as cam:
        cam.grab()                                   # warm up
        for _ in range(args.moves):
            target = home.copy()
            target[:3, 3] += (*rng.uniform(-10.0, 10.0, 2), 0.0)
            world.execute(world.plan_move(target))
            time.sleep(rng.uniform(0.0, 1.0 / args.fps))
            settled = time.monotonic()
            frame = cam.grab(not_before=settled)
            got = time.monotonic()
            stamp = read_stamp(frame.image)
            if stamp is None:
                unreadable += 1
                continue
            in_hand.append(got - settled)
            pipeline.append(got - stamp.mono_s)
            # the plugin stamps receive time - latency_s (system clock = time.monotonic)
            received.append(frame.stamp + args.latency_s - stamp.mono_s)
            stale += stamp.mono_s < settled
        stats = cam.stats
    return {"in_hand": in_hand, "pipeline": pipeline, "received": received, "stale": stale,
            "unreadable": unreadable, "frames": stats.frames,
            "resolution": scene.camera.resolution}


def detection_run(args) -> dict | None:
    try:
        from wocfd import vision
    except ImportError as err:
        print(f"detection: skipped, wocfd.vision is not available ({err})", file=sys.stderr)
        return None
    from wocfd import geometry
    from wocfd.errors import VisionError
    from wocfd.sim.render import project_point, render_view
    from wocfd.sim.scene import default_scene

    scene = default_scene()
    rng = np.random.default_rng(args.seed)
    features = scene.work_object.features
    base_T_wobj = np.array(scene.work_object.base_T_wobj)
    kinds = ["raw"] + [f"q{q}" for q in args.jpeg_qualities]
    errors = {k: [] for k in kinds}
    failures = dict.fromkeys(kinds, 0)
    for _ in range(args.views):
        # a camera 250-400 mm above a random feature, looking roughly down at it
        name = list(features)[rng.integers(len(features))]
        p_base = (base_T_wobj @ np.r_[features[name], 1.0])[:3]
        tilt = geometry.rot_x(math.pi + rng.uniform(-0.15, 0.15)) @ \
            geometry.rot_y(rng.uniform(-0.15, 0.15))
        base_T_camera = np.eye(4)
        base_T_camera[:3, :3] = geometry.rot_z(rng.uniform(-math.pi, math.pi)) @ tilt
        base_T_camera[:3, 3] = p_base + rng.uniform(-30.0, 30.0, 3) + (0.0, 0.0,
                                                                      rng.uniform(250.0, 400.0))
        camera_T_wobj = geometry.invert(base_T_camera) @ base_T_wobj
        image = render_view(scene.camera, camera_T_wobj, {name: features[name]}, rng)
        truth = project_point(scene.camera, (camera_T_wobj @ np.r_[features[name], 1.0])[:3])
        inputs = [("raw", image)]
        for q in args.jpeg_qualities:
            ok, jpeg = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, q])
            inputs.append((f"q{q}", cv2.imdecode(jpeg, cv2.IMREAD_GRAYSCALE)))
        for kind, img in inputs:
            try:
                det = vision.find_cusp(img)
            except VisionError:
                failures[kind] += 1
                continue
            xy = np.array(det.uv)
            errors[kind].append(float(np.linalg.norm(xy - np.array(truth))))
    return {"errors": errors, "failures": failures, "kinds": kinds}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--moves", type=int, default=200)
    parser.add_argument("--fps", type=float, default=15.0)
    parser.add_argument("--latency-s", type=float, default=0.2)
    parser.add_argument("--quality", type=int, default=95)
    parser.add_argument("--views", type=int, default=200)
    parser.add_argument("--jpeg-qualities", type=lambda t: [int(q) for q in t.split(",")],
                        default=[95, 85, 75, 50], help="JPEG qualities to compare detection at")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--scene", default=None)
    parser.add_argument("--skip-detection", action="store_true")
    args = parser.parse_args(argv)

    lat = latency_run(args)
    ms = lambda v: 1000.0 * v  # noqa: E731
    w, h = lat["resolution"]
    print(f"## Camera latency: sim stream {w}x{h} @ {args.fps:g} fps, JPEG q{args.quality}, "
          f"stream plugin latency_s={args.latency_s:g} s, {args.moves} moves, seed {args.seed}")
    print("| measure | median ms | p99 ms | max ms |")
    print("|---|---|---|---|")
    for label, key in (("settled -> fresh frame in hand", "in_hand"),
                       ("render start -> received (what latency_s must bound)", "received"),
                       ("render start -> in hand", "pipeline")):
        v = lat[key]
        print(f"| {label} | {ms(statistics.median(v)):.1f} | {ms(percentile(v, 99)):.1f} | "
              f"{ms(max(v)):.1f} |")
    print(f"stale frames (rendered before settled): {lat['stale']} of {len(lat['in_hand'])}; "
          f"unreadable stamps: {lat['unreadable']}; frames read: {lat['frames']}; "
          f"receive latency over latency_s: "
          f"{sum(r > args.latency_s for r in lat['received'])}; "
          f"load average at the end: {os.getloadavg()[0]:.2f} on {os.cpu_count()} CPUs")

    if not args.skip_detection:
        det = detection_run(args)
        if det is not None:
            print(f"\n## Snapshot detection vs truth: {args.views} rendered views "
                  f"(default scene camera), seed {args.seed}")
            print("| input | found | mean px | p95 px | max px | within 0.1 px |")
            print("|---|---|---|---|---|---|")
            for kind in det["kinds"]:
                label = "rendered PNG" if kind == "raw" else f"after JPEG {kind}"
                e = det["errors"][kind]
                if not e:
                    print(f"| {label} | 0/{args.views} | - | - | - | - |")
                    continue
                within = sum(x <= 0.1 for x in e)
                print(f"| {label} | {len(e)}/{args.views} | {statistics.mean(e):.3f} | "
                      f"{percentile(e, 95):.3f} | {max(e):.3f} | {within}/{len(e)} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
