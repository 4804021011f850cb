"""Random, feasible scenes for the benchmark: ``random_scene(seed)`` is the same scene for the
same seed on every machine; ``realistic_scene(seed)`` is that cell with a real cell's
imperfections (scene format 2) at the levels of :data:`REALISTIC`.

What varies (uniform unless stated): camera tilt 10-25 deg from the flange axis towards any
azimuth, its centre 40-100 mm off the flange axis on the opposite side and 20-60 mm along it, any
roll about its own axis; fx = fy 900-1400 px; principal point within 20 px of the image centre
(uniform over the disc); 1280x720, k1 0; blur 0.7-1.5 px; grey noise 1-4. Work object at x
400-650, y +-200, z 0-150 mm, any yaw, tilts up to 3 deg about x and y; its nominal pose off by
up to 8 mm per axis and up to 3 deg about a random axis. Features origin (0,0,0), x_axis
(180,0,0), xy_plane (0,120,0) and a distractor p4 (180,120,0). Robot: itri-7a6, schema defaults;
the start pose is tool down (base_R_flange = Rx(180) Rz(yaw), any yaw) with the origin seen at a
pixel offset U(+-150) x U(+-100) from the image centre at a working distance U(220, 300) mm.

Feasible means: the 7A6 reaches, inside its joint limits and in the start's arm configuration,
the start pose and, for each designated point, the pose that centres it at the working distance
with the start orientation, and that pose tilted +-45 deg about the second-view axis through the
point (camera axis x flange z, as the calibration tilts); the centred origin also turned +-90 deg
about its line of sight (the virtual-TCP rotations). The straight-line moves start -> each centred
pose -> its tilted and turned poses must pass the same checks as ``SimWorld.plan_move`` (limits
and no flip of the arm configuration along the path). A draw that fails is redrawn from the same
generator, so the result depends on the seed alone. With the 7A6's short reach about 1 draw in
12 passes; the +-45 deg tilts reject most, and objects beyond x = 580 mm are rarely feasible.
"""

from __future__ import annotations

import dataclasses
import math
import os
import tempfile
from pathlib import Path

import numpy as np
import yaml

from wocfd import geometry
from wocfd.errors import UnreachableError

from .kinematics import Itri7A6
from .scene import (Scene, SceneCamera, SceneNominal, SceneRobot, SceneWorkObject,
                    scene_to_mapping)

RESOLUTION = (1280, 720)
FEATURES = {"origin": (0.0, 0.0, 0.0), "x_axis": (180.0, 0.0, 0.0),
            "xy_plane": (0.0, 120.0, 0.0), "p4": (180.0, 120.0, 0.0)}
DESIGNATED = {"origin": "origin", "x_axis": "x_axis", "xy_plane": "xy_plane"}
#: tilt of the second view and turn about the line of sight that every point must allow
CHECK_TILT_RAD = math.radians(45.0)
CHECK_TURN_RAD = math.radians(90.0)
MAX_ATTEMPTS = 10_000


def random_scene(seed: int) -> Scene:
    """A feasible random scene, determined by ``seed`` (also its noise seed).

    :raises RuntimeError: if no feasible draw is found (not seen in practice)
    """
    return draw_feasible(seed)[0]


def draw_feasible(seed: int) -> tuple[Scene, int]:
    """:func:`random_scene` and the number of draws it took."""
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x5CE7E]))
    arm = Itri7A6()
    for attempt in range(1, MAX_ATTEMPTS + 1):
        scene = _draw(rng, int(seed))
        if feasibility_problem(scene, arm) is None:
            return scene, attempt
    raise RuntimeError(f"no feasible random scene for seed {seed} in {MAX_ATTEMPTS} draws")


def _u(rng: np.random.Generator, lo: float, hi: float) -> float:
    return float(rng.uniform(lo, hi))


def _draw(rng: np.random.Generator, seed: int) -> Scene:
    deg = math.radians
    # camera mounting: tilt towards azimuth az, centre on the opposite side of the flange axis
    tilt, az, spin = deg(_u(rng, 10, 25)), _u(rng, -math.pi, math.pi), _u(rng, -math.pi, math.pi)
    offset, along = _u(rng, 40, 100), _u(rng, 20, 60)
    flange_R_camera = geometry.rot_z(az) @ geometry.rot_y(tilt) @ geometry.rot_z(spin)
    centre = np.array([-offset * math.cos(az), -offset * math.sin(az), along])
    f = _u(rng, 900, 1400)
    pp_r, pp_a = 20.0 * math.sqrt(_u(rng, 0, 1)), _u(rng, -math.pi, math.pi)
    w, h = RESOLUTION
    camera = SceneCamera(resolution=RESOLUTION, fx=f, fy=f,
                         cx=w / 2 + pp_r * math.cos(pp_a), cy=h / 2 + pp_r * math.sin(pp_a),
                         k1=0.0, flange_T_camera=geometry.make_transform(flange_R_camera, centre),
                         blur_px=_u(rng, 0.7, 1.5), grey_noise=_u(rng, 1.0, 4.0))
    # work object and its nominal pose
    tilt_x, tilt_y, yaw = deg(_u(rng, -3, 3)), deg(_u(rng, -3, 3)), _u(rng, -math.pi, math.pi)
    wobj = geometry.make_transform(geometry.rpy_to_matrix(tilt_x, tilt_y, yaw),
                                   [_u(rng, 400, 650), _u(rng, -200, 200), _u(rng, 0, 150)])
    axis = rng.normal(size=3)
    nominal_R = wobj[:3, :3] @ geometry.axis_angle_to_matrix(axis, deg(_u(rng, 0, 3)))
    nominal = geometry.make_transform(nominal_R, wobj[:3, 3] + rng.uniform(-8.0, 8.0, 3))
    # start: tool down, the origin at a pixel offset from the image centre
    base_R_flange = geometry.rot_x(math.pi) @ geometry.rot_z(_u(rng, -math.pi, math.pi))
    du, dv, distance = _u(rng, -150, 150), _u(rng, -100, 100), _u(rng, 220, 300)
    start = viewing_pose(wobj[:3, 3], base_R_flange, camera, (w / 2 + du, h / 2 + dv), distance)
    return Scene(
        seed=seed, camera=camera,
        robot=SceneRobot(model="itri-7a6", start=start),
        work_object=SceneWorkObject(base_T_wobj=wobj, features=dict(FEATURES)),
        nominal=SceneNominal(base_T_wobj=nominal, designated_points=dict(DESIGNATED)),
        source=f"random-{seed}")


def viewing_pose(point: np.ndarray, base_R_flange: np.ndarray, camera: SceneCamera,
                 pixel: tuple[float, float], distance_mm: float) -> np.ndarray:
    """The ``base_T_flange`` with orientation ``base_R_flange`` that sees the base-frame
    ``point`` at ``pixel`` (k1 ignored) and ``distance_mm`` along the optical axis."""
    u, v = pixel
    p_cam = distance_mm * np.array([(u - camera.cx) / camera.fx, (v - camera.cy) / camera.fy, 1.0])
    flange_p = geometry.transform_points(camera.flange_T_camera, p_cam)
    return geometry.make_transform(base_R_flange, np.asarray(point) - base_R_flange @ flange_p)


def check_poses(scene: Scene) -> dict[str, np.ndarray]:
    """The poses a feasible scene must reach, by name (see the module docstring); each name but
    "start" is "<role> centred" or "<role> centred, then <tilted|turned> <angle>"."""
    cam = scene.camera
    start = np.asarray(scene.robot.start)
    r = start[:3, :3]
    w, h = cam.resolution
    # the working distance of the start: depth of the origin in the start view
    base_T_camera = start @ cam.flange_T_camera
    origin = scene.work_object.base_T_wobj[:3, 3]
    distance = float((geometry.invert(base_T_camera) @ np.append(origin, 1.0))[2])
    axis = cam.flange_T_camera[:3, 2]
    tilt_axis = np.cross(axis, [0.0, 0.0, 1.0])
    tilt_axis = r @ (tilt_axis / np.linalg.norm(tilt_axis))
    sight = r @ axis
    poses = {"start": start}
    for role, name in scene.nominal.designated_points.items():
        point = geometry.transform_points(scene.work_object.base_T_wobj,
                                          scene.work_object.features[name])
        centred = viewing_pose(point, r, cam, (w / 2, h / 2), distance)
        poses[f"{role} centred"] = centred
        for sign in (1, -1):
            poses[f"{role} centred, then tilted {sign * 45:+d} deg"] = \
                geometry.rotation_about_point(point, tilt_axis, sign * CHECK_TILT_RAD) @ centred
            if role == "origin":
                poses[f"{role} centred, then turned {sign * 90:+d} deg"] = \
                    geometry.rotation_about_point(point, sight, sign * CHECK_TURN_RAD) @ centred
    return poses


def feasibility_problem(scene: Scene, arm: Itri7A6 | None = None) -> str | None:
    """Why ``scene`` is not feasible for the 7A6, or None when it is."""
    arm = arm or Itri7A6()
    poses = check_poses(scene)
    start = poses.pop("start")
    try:
        q0 = arm.inverse(start)
    except UnreachableError as err:
        return f"start: {err}"
    for name, pose in poses.items():           # cheap end-point checks first
        try:
            arm.inverse_in_configuration(pose, q0)
        except UnreachableError as err:
            return f"{name}: {err}"
    for name, pose in poses.items():           # then the straight-line paths to them
        before = poses[name.split(", then")[0]] if ", then" in name else start
        try:
            arm.follow(_path(before, pose), arm.inverse_in_configuration(before, q0))
        except UnreachableError as err:
            return f"path to {name}: {err}"
    return None


def _path(start: np.ndarray, end: np.ndarray) -> list[np.ndarray]:
    from .world import PATH_STEP_MM, PATH_STEP_RAD
    dist, ang = geometry.pose_distance(start, end)
    n = max(1, math.ceil(dist / PATH_STEP_MM), math.ceil(ang / PATH_STEP_RAD))
    return [geometry.interpolate_pose(start, end, k / n) for k in range(1, n + 1)]


def write_scene(scene: Scene, path) -> None:
    """Write ``scene`` as a scene file, version 1 unless it uses version 2 (atomically: temp
    file, fsync, rename)."""
    path = Path(path)
    text = (f"# wocfd scene {scene.name}, written by wocfd.sim.random_scenes\n"
            + yaml.safe_dump(scene_to_mapping(scene), sort_keys=False))
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as out:
            out.write(text)
            out.flush()
            os.fsync(out.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


# --- the realistic world ---------------------------------------------------------------------

#: the levels of ``realistic_scene`` (docs/benchmarks.md states them; uniform draws per scene)
REALISTIC = {
    "length_sigma_mm": 0.05,           # a calibrated industrial arm
    "angle_sigma_deg": 0.01,
    "vibration_amplitude_mm": (0.05, 0.2),
    "vibration_frequency_hz": (5.0, 15.0),
    "vibration_decay_s": (0.05, 0.1),
    "k1": (-0.15, 0.05), "k2": (-0.05, 0.05), "p": (-0.001, 0.001),
    "focus_mm": (230.0, 290.0), "blur_per_mm_defocus": 0.02,
    "drift_xyz_mm": 0.02, "drift_rpy_deg": 0.01,
    "gain": (0.7, 1.2), "offset": (-20.0, 20.0), "gradient": 0.3, "vignetting": 0.25,
    "specular": {"count": 3, "radius_px": 40.0, "level": 60.0},
    "contrast": (0.03, 0.08),
    "clutter": {"corners": 4, "lookalikes": 1, "holes": 4, "edges": 3, "text": 2,
                "min_distance_mm": 40.0},
    "vertex_radius_mm": (0.1, 0.3), "height_mm": (-0.1, 0.05),
}


def realistic_scene(seed: int, arm_error_scale: float = 1.0) -> Scene:
    """:func:`random_scene` of ``seed`` (the same cell geometry) with a real cell's
    imperfections at the :data:`REALISTIC` levels: a calibrated industrial arm (DH errors
    0.05 mm / 0.01 deg sigma) that vibrates after each stop, a lens with k1, k2, p1, p2 and a
    fixed focus, a mount that drifts between runs, shop lighting with reflections, a machined
    plate with clutter (one clutter cusp shaped like a designated one) and rounded corners that
    stand slightly above or below the plate.

    :param arm_error_scale: multiplies the arm's DH error sigmas (0: a perfect arm; the same
        seed gives the same error pattern, scaled)"""
    from .scene import (Background, Clutter, FeatureStyle, KinematicError, Lighting, Specular,
                        Vibration)
    base = random_scene(seed)
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x2EA1]))
    lv = REALISTIC

    def u(bounds):
        return float(rng.uniform(*bounds))

    deg = math.radians
    camera = dataclasses.replace(
        base.camera, k1=u(lv["k1"]), k2=u(lv["k2"]), p1=u(lv["p"]), p2=u(lv["p"]),
        focus_mm=u(lv["focus_mm"]), blur_per_mm_defocus=lv["blur_per_mm_defocus"],
        drift_xyz_mm=(lv["drift_xyz_mm"],) * 3, drift_rpy_rad=(deg(lv["drift_rpy_deg"]),) * 3)
    robot = dataclasses.replace(
        base.robot,
        kinematic_error=KinematicError(
            length_sigma_mm=lv["length_sigma_mm"] * arm_error_scale,
            angle_sigma_rad=deg(lv["angle_sigma_deg"]) * arm_error_scale),
        settle_vibration=Vibration(amplitude_mm=u(lv["vibration_amplitude_mm"]),
                                   frequency_hz=u(lv["vibration_frequency_hz"]),
                                   decay_s=u(lv["vibration_decay_s"])),
        repeatability_at_start=True)
    work_object = dataclasses.replace(
        base.work_object,
        background=Background(texture="machined", contrast=u(lv["contrast"])),
        clutter=Clutter(**lv["clutter"]),
        feature_style=FeatureStyle(vertex_radius_mm=u(lv["vertex_radius_mm"]),
                                   height_mm=u(lv["height_mm"])))
    lighting = Lighting(gain=lv["gain"], offset=lv["offset"], gradient=lv["gradient"],
                        vignetting=lv["vignetting"], specular=Specular(**lv["specular"]))
    return dataclasses.replace(base, camera=camera, robot=robot, work_object=work_object,
                               lighting=lighting, version=2, source=f"realistic-{seed}")
