"""Adversarial variants of the random benchmark scenes (``wocfd bench --adversarial``): what a
real cell throws at the calibration that the clean benchmark does not.

``adversarial_case(kind, seed)`` is the same case for the same kind and seed on every machine:

- ``distractor``: a second cusp 15-40 mm from one designated point, in any direction in the
  part's plane (real parts have many corners);
- ``noisy``: robot repeatability 0.005-0.5 mm (log-uniform; its rotation scaled alike) and
  grey noise 1-12;
- ``capture``: the nominal pose up to 50 mm and 15 deg (about the part's normal) off, plus up
  to 2 deg of tilt;
- ``bump``: the camera mount bumped by 0.1 deg and 0.1 mm about and along a random axis between
  a full run and a run with its cached camera calibration (``Case.bumped`` is the second scene).

``coverage_case(seed)`` is the distribution on which the 95 % bound is judged (issue 9, ``wocfd
bench --coverage``): repeatability 0.005-0.3 mm, grey noise 1-12, the repeatability configured.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from wocfd import geometry

from .random_scenes import random_scene
from .scene import Scene

KINDS = ("distractor", "noisy", "capture", "bump")
DISTRACTOR_MM = (15.0, 40.0)
REPEATABILITY_MM = (0.005, 0.5)
GREY_NOISE = (1.0, 12.0)
CAPTURE_MM = 50.0
CAPTURE_DEG = 15.0
CAPTURE_TILT_DEG = 2.0
BUMP_DEG = 0.1
BUMP_MM = 0.1
COVERAGE_REPEATABILITY_MM = (0.005, 0.3)


@dataclass(frozen=True)
class Case:
    """One adversarial case: the scene, what was done to it, and for ``bump`` the scene after
    the bump."""

    kind: str
    seed: int
    scene: Scene
    note: str
    bumped: Scene | None = None


def adversarial_case(kind: str, seed: int) -> Case:
    """:raises ValueError: for an unknown ``kind``"""
    if kind not in KINDS:
        raise ValueError(f"unknown adversarial kind {kind!r}; choose from {', '.join(KINDS)}")
    base = random_scene(seed)
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), KINDS.index(kind), 0xAD5]))
    return globals()[f"_{kind}"](base, rng, seed)


def coverage_case(seed: int) -> tuple[Scene, float]:
    """Random scene ``seed`` with robot repeatability 0.005-0.3 mm (log-uniform; its rotation
    scaled alike; at the start pose too, as a real robot) and grey noise 1-12, and that
    repeatability (mm), which the run is told (the datasheet value,
    ``calibration.robot_repeatability_mm``)."""
    base = random_scene(seed)
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0xC0FE]))
    rep = math.exp(rng.uniform(*np.log(COVERAGE_REPEATABILITY_MM)))
    noise = rng.uniform(*GREY_NOISE)
    robot = dataclasses.replace(base.robot, repeatability_mm=rep,
                                repeatability_rad=base.robot.repeatability_rad * rep / 0.02,
                                repeatability_at_start=True)
    camera = dataclasses.replace(base.camera, grey_noise=noise)
    return base.replace(robot=robot, camera=camera), rep


def with_features(scene: Scene, extra: dict[str, np.ndarray]) -> Scene:
    """``scene`` with more cusps on the part (work-object frame, mm); not designated."""
    wo = scene.work_object
    feats = {**wo.features, **{k: np.asarray(v, dtype=float) for k, v in extra.items()}}
    return scene.replace(work_object=type(wo)(base_T_wobj=wo.base_T_wobj, features=feats))


def bump_camera(scene: Scene, deg: float, mm: float, axis: np.ndarray, seed: int) -> Scene:
    """``scene`` with its camera turned ``deg`` about and moved ``mm`` along ``axis`` (camera
    frame), and a new noise seed (a later run)."""
    axis = np.asarray(axis, dtype=float) / np.linalg.norm(axis)
    bump = geometry.make_transform(geometry.axis_angle_to_matrix(axis, math.radians(deg)),
                                   axis * mm)
    cam = scene.camera
    moved = dataclasses.replace(cam, flange_T_camera=cam.flange_T_camera @ bump)
    return scene.replace(camera=moved, seed=seed)


def _distractor(base: Scene, rng: np.random.Generator, seed: int) -> Case:
    names = list(base.nominal.designated_points.values())
    near = names[int(rng.integers(len(names)))]
    angle = rng.uniform(-math.pi, math.pi)
    distance = rng.uniform(*DISTRACTOR_MM)
    where = base.work_object.features[near] + distance * np.array([math.cos(angle),
                                                                    math.sin(angle), 0.0])
    return Case("distractor", seed, with_features(base, {"d1": where}),
                f"a second cusp {distance:.0f} mm from {near} at {math.degrees(angle):.0f} deg")


def _noisy(base: Scene, rng: np.random.Generator, seed: int) -> Case:
    rep = math.exp(rng.uniform(*np.log(REPEATABILITY_MM)))
    noise = rng.uniform(*GREY_NOISE)
    robot = dataclasses.replace(base.robot, repeatability_mm=rep,
                                repeatability_rad=base.robot.repeatability_rad * rep / 0.02)
    camera = dataclasses.replace(base.camera, grey_noise=noise)
    return Case("noisy", seed, base.replace(robot=robot, camera=camera),
                f"repeatability {rep:.3f} mm, grey noise {noise:.1f}")


def _capture(base: Scene, rng: np.random.Generator, seed: int) -> Case:
    truth = base.work_object.base_T_wobj
    direction = rng.normal(size=2)
    offset = rng.uniform(0.5, 1.0) * CAPTURE_MM * direction / np.linalg.norm(direction)
    yaw = math.radians(rng.choice([-1.0, 1.0]) * rng.uniform(0.5, 1.0) * CAPTURE_DEG)
    tilt_axis = np.array([*rng.normal(size=2), 0.0])
    tilt = math.radians(rng.uniform(0, CAPTURE_TILT_DEG))
    rot = geometry.axis_angle_to_matrix(tilt_axis / np.linalg.norm(tilt_axis), tilt) @ \
        geometry.rot_z(yaw)
    nominal = truth @ geometry.make_transform(rot, [offset[0], offset[1], 0.0])
    nom = base.nominal
    return Case("capture", seed, base.replace(nominal=type(nom)(
        base_T_wobj=nominal, designated_points=nom.designated_points,
        extra_points=nom.extra_points)),
        f"nominal {np.linalg.norm(offset):.0f} mm and {math.degrees(yaw):.0f} deg off")


def _bump(base: Scene, rng: np.random.Generator, seed: int) -> Case:
    axis = rng.normal(size=3)
    return Case("bump", seed, base, f"camera bumped {BUMP_DEG} deg / {BUMP_MM} mm",
                bump_camera(base, BUMP_DEG, BUMP_MM, axis, base.seed + 1))
