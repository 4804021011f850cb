"""The simulated camera's image: analytic pinhole projection of the work object's cusps.

The scene is a light plate (grey ``PLATE_GREY``) with one dark cusp (grey ``CUSP_GREY``) per
feature: a planar wedge in the plane through the feature parallel to the work object's XY plane.
Its sharp vertex *is* the feature point; its two straight legs are ``CUSP_LEG_MM`` long and the
far side is a circular arc joined to the legs by fillets, so the vertex is the only sharp corner
of the shape. Opening (60-150 deg) and orientation come from the feature's name
(:func:`cusp_shape`), so a cusp looks the same in every image and turns with the part.

Image model, in this order: projection x = X/Z, y = Y/Z; radial distortion
x_d = x (1 + k1 r^2) on normalised coordinates; u = fx x_d + cx, v = fy y_d + cy (OpenCV pixel
convention: the centre of the top-left pixel is (0, 0)); exact area coverage of each pixel by the
projected outline (edges are subdivided before projection, so distortion curves them); a Gaussian
point-spread of sigma ``blur_px``; additive Gaussian grey noise of sigma ``grey_noise``; rounding
and clipping to 0..255.

Only the neighbourhood of each visible cusp is rasterised; the plate and its noise are one table
look-up, which keeps a 1280x720 frame at a few milliseconds (``benchmarks/vision_bench.py``).
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Collection, Mapping
from dataclasses import dataclass
from functools import lru_cache
from typing import Any

import cv2
import numpy as np

from wocfd import geometry

PLATE_GREY = 200.0
CUSP_GREY = 40.0
CUSP_LEG_MM = 25.0             # straight length of each leg, from the vertex to the fillet
CUSP_FILLET_MM = 4.0           # radius of the fillets joining the legs to the far arc
OPENING_RANGE_DEG = (60.0, 150.0)
NEAR_MM = 1.0                  # outline points closer to the camera plane than this: not drawn

_LEG_STEP_MM = 0.5             # subdivision before projection, so that distortion bends edges
_ARC_STEP_RAD = math.radians(2.0)
_NOISE_LEVELS = 65536          # noise is drawn as uint16 indices into a table of normal quantiles


@dataclass(frozen=True)
class CuspShape:
    """A cusp's shape in its plane: opening angle and direction of its bisector, measured from
    the work object's +X axis towards +Y (radians)."""

    opening_rad: float
    bisector_rad: float


def cusp_shape(name: str) -> CuspShape:
    """The opening and orientation of the cusp drawn for feature ``name``; a pure function of
    the name (SHA-256, not Python's salted ``hash``)."""
    digest = hashlib.sha256(name.encode("utf-8")).digest()
    u1 = int.from_bytes(digest[0:8], "big") / 2.0**64
    u2 = int.from_bytes(digest[8:16], "big") / 2.0**64
    low, high = OPENING_RANGE_DEG
    return CuspShape(math.radians(low + (high - low) * u1), 2.0 * math.pi * u2)


@lru_cache(maxsize=256)
def cusp_outline_mm(name: str) -> np.ndarray:
    """The closed outline of feature ``name``'s cusp, (N, 2) mm in the work object's XY
    directions, vertex at (0, 0), counter-clockwise, finely subdivided."""
    shape = cusp_shape(name)
    half = shape.opening_rad / 2.0
    leg, fillet = CUSP_LEG_MM, CUSP_FILLET_MM
    radius = math.hypot(leg, fillet) + fillet            # far arc, centred on the vertex
    beta = math.asin(fillet / (radius - fillet))         # fillet centre's angle inside each leg

    def arc(centre: np.ndarray, r: float, start: float, stop: float) -> np.ndarray:
        n = max(2, int(math.ceil(abs(stop - start) / _ARC_STEP_RAD)) + 1)
        a = np.linspace(start, stop, n)
        return centre + r * np.column_stack([np.cos(a), np.sin(a)])

    def unit(angle: float) -> np.ndarray:
        return np.array([math.cos(angle), math.sin(angle)])

    n_leg = int(math.ceil(leg / _LEG_STEP_MM)) + 1
    s = np.linspace(0.0, leg, n_leg)[:, None]
    leg_out = s * unit(-half)                            # vertex -> along the lower leg
    leg_back = s[::-1] * unit(half)                      # upper leg -> back to the vertex
    c_low = (radius - fillet) * unit(-(half - beta))
    c_high = (radius - fillet) * unit(half - beta)
    pieces = [
        leg_out,
        arc(c_low, fillet, -half - math.pi / 2, -(half - beta))[1:],
        arc(np.zeros(2), radius, -(half - beta), half - beta)[1:],
        arc(c_high, fillet, half - beta, half + math.pi / 2)[1:],
        leg_back[1:-1],
    ]
    outline = np.concatenate(pieces)
    c, s_ = math.cos(shape.bisector_rad), math.sin(shape.bisector_rad)
    return outline @ np.array([[c, s_], [-s_, c]])       # rotate by the bisector direction


# --- projection ------------------------------------------------------------------------------

def _intrinsics(camera: Any) -> tuple[int, int, float, float, float, float, float]:
    width, height = (int(n) for n in camera.resolution)
    cx = (width - 1) / 2.0 if camera.cx is None else float(camera.cx)
    cy = (height - 1) / 2.0 if camera.cy is None else float(camera.cy)
    return width, height, float(camera.fx), float(camera.fy), cx, cy, float(camera.k1 or 0.0)


def _distortion_limit_r2(k1: float) -> float:
    """Largest r^2 for which x (1 + k1 r^2) still grows with r (beyond it the model folds)."""
    return math.inf if k1 >= 0.0 else 1.0 / (3.0 * -k1)


def project_points(camera: Any, camera_p: np.ndarray) -> np.ndarray:
    """Pixel coordinates (N, 2) of camera-frame points (N, 3) mm, pinhole + k1; points behind
    the camera or beyond the fold of the distortion model come back as NaN."""
    _, _, fx, fy, cx, cy, k1 = _intrinsics(camera)
    p = np.asarray(camera_p, dtype=float).reshape(-1, 3)
    z = p[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        x, y = p[:, 0] / z, p[:, 1] / z
    r2 = x * x + y * y
    factor = 1.0 + k1 * r2
    uv = np.column_stack([fx * x * factor + cx, fy * y * factor + cy])
    bad = (z < NEAR_MM) | (r2 >= _distortion_limit_r2(k1))
    uv[bad] = np.nan
    return uv


def project_point(camera: Any, camera_p: np.ndarray) -> tuple[float, float]:
    """Where the camera-frame point ``camera_p`` (mm) lands in the image, (u, v) px (NaN when
    it is behind the camera). Same model as :func:`render_view`."""
    u, v = project_points(camera, np.asarray(camera_p, dtype=float)[None, :3])[0]
    return float(u), float(v)


def looking_at(camera: Any, point: Any, distance_mm: float, tilt_rad: float = 0.0,
               azimuth_rad: float = 0.0, roll_rad: float = 0.0,
               offset_px: tuple[float, float] = (0.0, 0.0)) -> np.ndarray:
    """``camera_T_wobj`` for a camera ``distance_mm`` from the work-object point ``point``,
    its optical axis tilted ``tilt_rad`` from the plate normal (towards ``azimuth_rad``,
    measured in the work object's XY plane), turned ``roll_rad`` about that axis, and aimed so
    that the point lands ``offset_px`` from the principal point (distortion aside). For tests
    and benchmarks; the simulator derives its poses from the robot."""
    st = math.sin(tilt_rad)
    z_axis = np.array([st * math.cos(azimuth_rad), st * math.sin(azimuth_rad),
                       -math.cos(tilt_rad)])
    helper = np.array([1.0, 0.0, 0.0]) if abs(z_axis[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x_axis = np.cross(helper, z_axis)
    x_axis /= np.linalg.norm(x_axis)
    camera_R_wobj = np.vstack([x_axis, np.cross(z_axis, x_axis), z_axis])
    camera_R_wobj = geometry.rot_z(roll_rad) @ camera_R_wobj
    centre = np.asarray(point, dtype=float)[:3] - distance_mm * z_axis
    # Turn the camera about its centre so that the point's ray goes through offset_px.
    ray = np.array([offset_px[0] / float(camera.fx), offset_px[1] / float(camera.fy), 1.0])
    ray /= np.linalg.norm(ray)
    axis = np.cross([0.0, 0.0, 1.0], ray)
    sin_angle = float(np.linalg.norm(axis))
    if sin_angle > 1e-12:
        turn = geometry.axis_angle_to_matrix(axis, math.asin(min(sin_angle, 1.0)))
        camera_R_wobj = turn @ camera_R_wobj
    camera_T_wobj = geometry.make_transform(camera_R_wobj, -camera_R_wobj @ centre)
    return camera_T_wobj


# --- rasterisation ---------------------------------------------------------------------------

def polygon_coverage(polygon_px: np.ndarray, x0: int, y0: int, width: int,
                     height: int) -> np.ndarray:
    """Exact fraction of each pixel covered by a closed polygon (N, 2) in pixel coordinates.

    Returns (height, width) float32 for the pixels with centres x0..x0+width-1,
    y0..y0+height-1; pixel (x, y) is the square [x - 0.5, x + 0.5] x [y - 0.5, y + 0.5].
    Each edge is cut at every pixel boundary; each piece adds its signed area to the right of it
    in its row to an accumulation buffer whose running sum along the row is the coverage
    (non-zero winding, either orientation).
    """
    p = np.asarray(polygon_px, dtype=float)
    # Cell coordinates: pixel column i covers gx in [i, i+1). Clamping x to [0, width] keeps
    # everything right of each point unchanged, which is all the running sum needs.
    gx = np.clip(p[:, 0] - x0 + 0.5, 0.0, float(width))
    gy = p[:, 1] - y0 + 0.5
    ax, ay = gx, gy
    bx, by = np.roll(gx, -1), np.roll(gy, -1)
    n_edges = len(gx)
    edge = np.arange(n_edges)

    owners, params = [edge, edge], [np.zeros(n_edges), np.ones(n_edges)]  # each edge's ends
    for a, b in ((ax, bx), (ay, by)):
        lo, hi = np.minimum(a, b), np.maximum(a, b)
        first = np.floor(lo) + 1.0
        count = np.maximum(np.ceil(hi) - first, 0).astype(int)
        total = int(count.sum())
        if total == 0:
            continue
        owner = np.repeat(edge, count)
        offsets = np.arange(total) - np.repeat(np.cumsum(count) - count, count)
        level = first[owner] + offsets
        owners.append(owner)
        params.append(np.clip((level - a[owner]) / (b[owner] - a[owner]), 0.0, 1.0))
    owner, t = np.concatenate(owners), np.concatenate(params)
    order = np.lexsort((t, owner))
    owner, t = owner[order], t[order]
    same = owner[1:] == owner[:-1]
    k, t0, t1 = owner[:-1][same], t[:-1][same], t[1:][same]
    dx, dy = bx[k] - ax[k], by[k] - ay[k]
    xa, ya = ax[k] + t0 * dx, ay[k] + t0 * dy
    xb, yb = ax[k] + t1 * dx, ay[k] + t1 * dy
    xm, ym = (xa + xb) / 2.0, (ya + yb) / 2.0
    col = np.minimum(np.floor(xm), width).astype(int)
    row = np.floor(ym).astype(int)
    piece_dy = yb - ya
    frac = xm - col
    keep = (row >= 0) & (row < height) & (piece_dy != 0.0)
    row, col, piece_dy, frac = row[keep], col[keep], piece_dy[keep], frac[keep]
    stride = width + 2
    index = np.concatenate([row * stride + col, row * stride + col + 1])
    weight = np.concatenate([piece_dy * (1.0 - frac), piece_dy * frac])
    acc = np.bincount(index, weights=weight, minlength=height * stride)
    acc = acc[: height * stride].reshape(height, stride)
    coverage = np.abs(np.cumsum(acc, axis=1)[:, :width])
    return np.minimum(coverage, 1.0).astype(np.float32)


@lru_cache(maxsize=1)
def _normal_quantiles() -> np.ndarray:
    """Standard normal quantiles at the centres of ``_NOISE_LEVELS`` equal-probability bins."""
    z = np.linspace(-6.0, 6.0, 24001)
    cdf = 0.5 * (1.0 + np.vectorize(math.erf)(z / math.sqrt(2.0)))
    p = (np.arange(_NOISE_LEVELS) + 0.5) / _NOISE_LEVELS
    return np.interp(p, cdf, z).astype(np.float32)


@lru_cache(maxsize=16)
def _plate_table(sigma: float) -> np.ndarray:
    return np.clip(np.rint(PLATE_GREY + sigma * _normal_quantiles()), 0, 255).astype(np.uint8)


# --- the view --------------------------------------------------------------------------------

def _visible_outlines(camera: Any, camera_T_wobj: np.ndarray, features: Mapping[str, Any],
                      hidden: Collection[str], margin: int) -> list[np.ndarray]:
    """Projected outlines (pixel coordinates) of the cusps that can touch the image."""
    width, height, *_ = _intrinsics(camera)
    rotation, translation = camera_T_wobj[:3, :3], camera_T_wobj[:3, 3]
    outlines = []
    for name, point in features.items():
        if name in hidden:
            continue
        local = cusp_outline_mm(name)
        wobj_p = np.column_stack([local, np.zeros(len(local))]) + np.asarray(point, float)[:3]
        uv = project_points(camera, wobj_p @ rotation.T + translation)
        if np.isnan(uv).any():           # partly behind the camera or past the distortion fold
            continue
        lo, hi = uv.min(axis=0), uv.max(axis=0)
        if hi[0] < -margin or hi[1] < -margin or lo[0] > width + margin or lo[1] > height + margin:
            continue
        outlines.append(uv)
    return outlines


def _merged_boxes(boxes: list[list[int]]) -> list[tuple[list[int], list[int]]]:
    """Merge overlapping boxes [x0, y0, x1, y1]; returns (box, member indices) groups."""
    groups = [(list(b), [i]) for i, b in enumerate(boxes)]
    merged = True
    while merged:
        merged = False
        for i in range(len(groups)):
            for j in range(i + 1, len(groups)):
                a, b = groups[i][0], groups[j][0]
                if a[0] <= b[2] and b[0] <= a[2] and a[1] <= b[3] and b[1] <= a[3]:
                    box = [min(a[0], b[0]), min(a[1], b[1]), max(a[2], b[2]), max(a[3], b[3])]
                    groups[i] = (box, groups[i][1] + groups[j][1])
                    del groups[j]
                    merged = True
                    break
            if merged:
                break
    return groups


def render_view(camera: Any, camera_T_wobj: np.ndarray, features: Mapping[str, Any],
                rng: np.random.Generator, hidden: Collection[str] = ()) -> np.ndarray:
    """The grey image (uint8, height x width) the camera sees of the work object's cusps.

    :param camera: has ``resolution`` (w, h), ``fx``, ``fy``, ``cx``, ``cy``, ``k1``,
        ``blur_px``, ``grey_noise`` (the scene's camera record).
    :param camera_T_wobj: 4x4 pose of the work object in the OpenCV camera frame (x right,
        y down, z forward), mm.
    :param features: feature name -> point in the work-object frame, mm.
    :param rng: source of the grey noise (one draw per pixel per call).
    :param hidden: names of features not to draw.
    """
    width, height, *_ = _intrinsics(camera)
    blur = float(camera.blur_px or 0.0)
    sigma_noise = float(camera.grey_noise or 0.0)
    camera_T_wobj = np.asarray(camera_T_wobj, dtype=float)

    noise_index = rng.integers(0, _NOISE_LEVELS, size=(height, width), dtype=np.uint16)
    image = np.take(_plate_table(sigma_noise), noise_index)

    pad = int(math.ceil(4.0 * blur)) + 2
    outlines = _visible_outlines(camera, camera_T_wobj, features, hidden, pad)
    boxes = []
    for uv in outlines:
        lo, hi = np.floor(uv.min(axis=0)) - pad, np.ceil(uv.max(axis=0)) + pad
        boxes.append([int(max(lo[0], -pad)), int(max(lo[1], -pad)),
                      int(min(hi[0], width - 1 + pad)), int(min(hi[1], height - 1 + pad))])
    for box, members in _merged_boxes(boxes):
        x0, y0, x1, y1 = box
        w, h = x1 - x0 + 1, y1 - y0 + 1
        coverage = np.zeros((h, w), np.float32)
        for i in members:
            coverage += polygon_coverage(outlines[i], x0, y0, w, h)
        np.minimum(coverage, 1.0, out=coverage)
        if blur > 0.0:
            coverage = cv2.GaussianBlur(coverage, (0, 0), blur, borderType=cv2.BORDER_CONSTANT)
        # Crop the padding that lies outside the image (it was there so the blur sees the cusp
        # continue past the border).
        cx0, cy0 = max(x0, 0), max(y0, 0)
        cx1, cy1 = min(x1, width - 1), min(y1, height - 1)
        if cx1 < cx0 or cy1 < cy0:
            continue
        cov = coverage[cy0 - y0: cy1 - y0 + 1, cx0 - x0: cx1 - x0 + 1]
        noise = _normal_quantiles()[noise_index[cy0: cy1 + 1, cx0: cx1 + 1]]
        grey = PLATE_GREY - (PLATE_GREY - CUSP_GREY) * cov + sigma_noise * noise
        image[cy0: cy1 + 1, cx0: cx1 + 1] = np.clip(np.rint(grey), 0, 255).astype(np.uint8)
    return image
