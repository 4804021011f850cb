"""Rendered views of cusps for the renderer and vision tests: a camera record and random
camera poses around a work object with the math note's CAD points."""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from wocfd.sim.render import looking_at, project_point


@dataclass(frozen=True)
class Camera:
    """The fields of a scene camera record that the renderer reads."""

    resolution: tuple[int, int] = (1280, 720)
    fx: float = 1000.0
    fy: float = 1000.0
    cx: float = 640.0
    cy: float = 360.0
    k1: float = 0.0
    blur_px: float = 1.0
    grey_noise: float = 2.0

    def with_(self, **changes) -> Camera:
        return replace(self, **changes)


# calibration-math.md section 7: the designated points and two raised ones.
FEATURES = {"origin": (0.0, 0.0, 0.0), "x_axis": (180.0, 0.0, 0.0), "xy_plane": (0.0, 120.0, 0.0),
            "p4": (180.0, 120.0, 0.0), "p5": (60.0, 40.0, 25.0), "p6": (130.0, 90.0, 25.0)}


def random_view(rng: np.random.Generator, camera: Camera, name: str = "origin",
                features=FEATURES, max_tilt_deg: float = 45.0,
                offset_px: tuple[float, float] = (150.0, 100.0)) -> np.ndarray:
    """camera_T_wobj: ``name`` seen from 220-300 mm, tilted up to ``max_tilt_deg``, any roll,
    landing within +-offset_px of the principal point."""
    return looking_at(camera, features[name], rng.uniform(220.0, 300.0),
                      math.radians(rng.uniform(0.0, max_tilt_deg)), rng.uniform(0.0, 2 * math.pi),
                      rng.uniform(0.0, 2 * math.pi),
                      (rng.uniform(-offset_px[0], offset_px[0]),
                       rng.uniform(-offset_px[1], offset_px[1])))


def truth_px(camera: Camera, camera_T_wobj: np.ndarray, features=FEATURES) -> dict:
    """Where each feature lands in the image (NaN when behind the camera)."""
    rotation, translation = camera_T_wobj[:3, :3], camera_T_wobj[:3, 3]
    return {name: project_point(camera, rotation @ np.asarray(p, float) + translation)
            for name, p in features.items()}
