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
def cusp_outline_mm(name: str, vertex_radius_mm: float = 0.0) -> np.ndarray:
    """The closed outline of feature ``name``'s cusp, (N, 2) mm in the work object's XY
    directions, vertex at (0, 0), counter-clockwise, finely subdivided. With
    ``vertex_radius_mm`` the vertex is rounded by an arc of that radius tangent to both legs
    (the legs' intersection stays at (0, 0))."""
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
    if vertex_radius_mm > 0.0:
        tangent = vertex_radius_mm / math.tan(half)      # vertex to each tangent point
        start = np.linspace(tangent, leg, max(2, int(math.ceil((leg - tangent) / _LEG_STEP_MM))
                                              + 1))[:, None]
        centre = (vertex_radius_mm / math.sin(half)) * unit(0.0)
        rounding = arc(centre, vertex_radius_mm, math.pi / 2 + half, 3 * math.pi / 2 - half)
        leg_out = np.concatenate([rounding[-1:], start[1:] * unit(-half)])
        leg_back = np.concatenate([start[::-1] * unit(half), rounding[:-1]])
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


def _lens(camera: Any) -> tuple[float, float, float]:
    """The distortion terms beyond k1 (k2, p1, p2); a camera record without them has none."""
    return tuple(float(getattr(camera, name, 0.0) or 0.0) for name in ("k2", "p1", "p2"))


def _distortion_limit_r2(k1: float, k2: float = 0.0) -> float:
    """Largest r^2 for which r (1 + k1 r^2 + k2 r^4) still grows with r (beyond it the model
    folds): the smallest positive root of 1 + 3 k1 s + 5 k2 s^2 (s = r^2)."""
    if k2 == 0.0:
        return math.inf if k1 >= 0.0 else 1.0 / (3.0 * -k1)
    roots = np.roots([5.0 * k2, 3.0 * k1, 1.0])
    positive = [r.real for r in roots if abs(r.imag) < 1e-12 and r.real > 0.0]
    return min(positive) if positive else math.inf


def project_points(camera: Any, camera_p: np.ndarray) -> np.ndarray:
    """Pixel coordinates (N, 2) of camera-frame points (N, 3) mm: pinhole and OpenCV's lens
    model (k1, k2, p1, p2); points behind the camera or beyond the fold of the radial model come
    back as NaN."""
    _, _, fx, fy, cx, cy, k1 = _intrinsics(camera)
    k2, p1, p2 = _lens(camera)
    p = np.asarray(camera_p, dtype=float).reshape(-1, 3)
    z = p[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        x, y = p[:, 0] / z, p[:, 1] / z
    r2 = x * x + y * y
    if k2 == 0.0 and p1 == 0.0 and p2 == 0.0:
        factor = 1.0 + k1 * r2       # version 1's expression, kept bit for bit
        uv = np.column_stack([fx * x * factor + cx, fy * y * factor + cy])
    else:
        radial = 1.0 + r2 * (k1 + k2 * r2)
        xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
        yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
        uv = np.column_stack([fx * xd + cx, fy * yd + cy])
    bad = (z < NEAR_MM) | (r2 >= _distortion_limit_r2(k1, k2))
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


# --- version 2: a real part under shop lighting ----------------------------------------------
#
# The same cusps (exact polygon coverage), on a plate whose surface (background texture, holes,
# grooves, engraved text) is a texture in the work-object plane, sampled through each pixel's
# line of sight; the whole view blurred by the defocus at its depth, then lit. Used only for
# scenes with a version-2 appearance: version-1 scenes keep ``render_view`` bit for bit.

TEXEL_MM = 0.2                 # plate texture resolution
TEXTURE_MARGIN_MM = 60.0       # the texture reaches this far beyond every feature and clutter
HOLE_GREY = 30.0
GROOVE_GREY = 70.0
TEXT_GREY = 110.0
WALL_GREY = 120.0              # the side walls of a pocket (a boss's walls are dark as its face)
LIGHT_HEIGHT_MM = (800.0, 1500.0)   # specular lights above the plate, any place within
LIGHT_SPREAD_MM = 500.0             # this distance of the part's origin (each axis)
_MAP_STEP = 4                  # per-pixel plate coordinates are computed on a 1/4 grid


@dataclass(frozen=True)
class ClutterLayout:
    """What a scene's clutter puts on the part (work-object frame, mm), drawn from its seed:
    cusps (point, shape name), holes (centre xy, radius), grooves (two xy ends, width) and
    engraved strings (xy, text, height, angle rad)."""

    corners: tuple[tuple[np.ndarray, str], ...] = ()
    holes: tuple[tuple[np.ndarray, float], ...] = ()
    grooves: tuple[tuple[np.ndarray, np.ndarray, float], ...] = ()
    text: tuple[tuple[np.ndarray, str, float, float], ...] = ()


def _segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    ab = b - a
    t = float(np.clip(np.dot(p - a, ab) / max(float(np.dot(ab, ab)), 1e-12), 0.0, 1.0))
    return float(np.linalg.norm(p - (a + t * ab)))


def clutter_layout(scene: Any) -> ClutterLayout:
    """The clutter of ``scene`` (a pure function of its seed and clutter block). Everything lies
    in the features' bounding box grown by 40 mm, at least ``min_distance_mm`` (in the plate
    plane) from every feature; clutter cusps also keep 35 mm from each other (a cusp reaches
    29 mm from its vertex). ``lookalikes`` of the corners take the shape of a designated
    feature (in turn), the rest a shape of their own."""
    c = scene.work_object.clutter
    if c.empty:
        return ClutterLayout()
    rng = np.random.default_rng(np.random.SeedSequence([int(scene.seed), 0xC1A77E]))
    feats = np.array([p[:2] for p in scene.work_object.features.values()])
    z = float(np.mean([p[2] for p in scene.work_object.features.values()]))
    lo, hi = feats.min(axis=0) - 40.0, feats.max(axis=0) + 40.0
    far = c.min_distance_mm

    def clear(p, extra=()):
        return all(np.linalg.norm(p - f) >= far for f in feats) and \
            all(np.linalg.norm(p - q) >= 35.0 for q in extra)

    def place(extra=(), tries=400):
        for _ in range(tries):
            p = rng.uniform(lo, hi)
            if clear(p, extra):
                return p
        return None

    designated = list(scene.nominal.designated_points.values())
    corners, taken = [], []
    for i in range(c.corners):
        p = place(taken)
        if p is None:
            continue
        taken.append(p)
        shape = designated[i % len(designated)] if i < c.lookalikes else f"clutter-{i}"
        corners.append((np.array([p[0], p[1], z]), shape))
    holes = []
    for _ in range(c.holes):
        p = place()
        if p is not None:
            holes.append((p, float(rng.uniform(1.5, 5.0))))
    grooves = []
    for _ in range(c.edges):
        for _ in range(400):
            a = rng.uniform(lo, hi)
            angle = rng.uniform(0.0, math.pi)
            b = a + rng.uniform(30.0, 150.0) * np.array([math.cos(angle), math.sin(angle)])
            if all(_segment_distance(f, a, b) >= far for f in feats):
                grooves.append((a, b, float(rng.uniform(0.4, 1.5))))
                break
    text = []
    for _ in range(c.text):
        p = place()
        if p is not None:
            label = f"{''.join(rng.choice(list('ABCDEFHKLMNPRSTXZ'), 2))}-{rng.integers(10, 999)}"
            text.append((p, label, float(rng.uniform(3.0, 6.0)),
                         float(rng.uniform(0, 2 * math.pi))))
    return ClutterLayout(tuple(corners), tuple(holes), tuple(grooves), tuple(text))


def plate_texture(scene: Any, layout: ClutterLayout, from_below: bool = False
                  ) -> tuple[np.ndarray, np.ndarray] | None:
    """The plate's surface as a texture of relative brightness (float32, 1 = plain plate) over
    the part, and the work-object xy (mm) of its texel (0, 0); None when the plate is plain.
    ``from_below``: the plate is seen from its -z side. Text is engraved so that it reads right
    from the camera's side (texture rows run along +y, which a camera on the +z side sees
    upwards)."""
    wo = scene.work_object
    bg = wo.background
    if bg.texture == "none" and not (layout.holes or layout.grooves or layout.text):
        return None
    pts = [p[:2] for p in wo.features.values()] + [p[:2] for p, _ in layout.corners]
    pts += [p for p, _ in layout.holes] + [p for p, _, _, _ in layout.text]
    pts += [e for a, b, _ in layout.grooves for e in (a, b)]
    pts = np.array(pts)
    origin = pts.min(axis=0) - TEXTURE_MARGIN_MM
    size = np.ceil((pts.max(axis=0) + TEXTURE_MARGIN_MM - origin) / TEXEL_MM).astype(int)
    w, h = int(size[0]), int(size[1])
    rng = np.random.default_rng(np.random.SeedSequence([int(scene.seed), 0x7E47]))
    tex = np.ones((h, w), np.float32)
    if bg.texture == "noise":
        grain = cv2.GaussianBlur(rng.standard_normal((h, w)).astype(np.float32), (0, 0), 2.0)
        tex += bg.contrast * grain / max(float(np.abs(grain).max()), 1e-6)
    elif bg.texture == "machined":
        # face milling: concentric tool marks around a centre beside the part, period ~1 mm,
        # and a slow waviness across them
        centre = np.array([rng.uniform(-300, -150), rng.uniform(-100, 300)]) - origin
        yy, xx = np.mgrid[0:h, 0:w].astype(np.float32) * TEXEL_MM
        r = np.hypot(xx - centre[0], yy - centre[1])
        period = rng.uniform(0.8, 1.6)
        marks = 0.6 * np.sin(2 * math.pi * r / period) + 0.4 * np.sin(2 * math.pi * r / 23.0)
        tex += bg.contrast * cv2.GaussianBlur(marks.astype(np.float32), (0, 0), 0.8)
    ink = np.zeros((h, w), np.uint8)      # what the clutter covers, and how dark it is
    level = np.ones((h, w), np.float32)
    shift = 4                             # cv2 drawing with 1/16-texel precision

    def fx(p):
        q = (np.asarray(p) - origin) / TEXEL_MM * (1 << shift)
        return int(round(q[0])), int(round(q[1]))

    for centre, radius in layout.holes:
        cv2.circle(ink, fx(centre), int(round(radius / TEXEL_MM * (1 << shift))), 255,
                   -1, cv2.LINE_AA, shift)
    _composite(tex, level, ink, HOLE_GREY / PLATE_GREY)
    ink[:] = 0
    for a, b, width in layout.grooves:
        cv2.line(ink, fx(a), fx(b), 255, max(1, int(round(width / TEXEL_MM))), cv2.LINE_AA, shift)
    _composite(tex, level, ink, GROOVE_GREY / PLATE_GREY)
    ink[:] = 0
    for p, label, height, angle in layout.text:
        scale = height / TEXEL_MM / 22.0           # Hershey simplex: 22 units per cap height
        patch = np.zeros((int(height / TEXEL_MM * 2), int(height / TEXEL_MM * len(label))),
                         np.uint8)
        cv2.putText(patch, label, (0, int(height / TEXEL_MM * 1.3)), cv2.FONT_HERSHEY_SIMPLEX,
                    scale, 255, max(1, int(round(0.4 / TEXEL_MM))), cv2.LINE_AA)
        if not from_below:
            patch = patch[::-1].copy()
        turn = cv2.getRotationMatrix2D((0.0, 0.0), math.degrees(angle), 1.0)
        turn[:, 2] = (np.asarray(p) - origin) / TEXEL_MM
        ink = np.maximum(ink, cv2.warpAffine(patch, turn, (w, h)))
    _composite(tex, level, ink, TEXT_GREY / PLATE_GREY)
    # the texture fades into the plain plate over its outer 20 mm (no edge where it ends)
    ramp = int(20.0 / TEXEL_MM)
    fade_x = np.clip(np.minimum(np.arange(w), np.arange(w)[::-1]) / ramp, 0.0, 1.0)
    fade_y = np.clip(np.minimum(np.arange(h), np.arange(h)[::-1]) / ramp, 0.0, 1.0)
    tex = 1.0 + (tex - 1.0) * (fade_y[:, None] * fade_x[None, :]).astype(np.float32)
    return cv2.GaussianBlur(tex, (0, 0), 0.6), origin


def _composite(tex: np.ndarray, level: np.ndarray, ink: np.ndarray, grey: float) -> None:
    alpha = ink.astype(np.float32) / 255.0
    tex *= 1.0 - alpha
    tex += alpha * grey


@lru_cache(maxsize=8)
def _pixel_rays(width: int, height: int, fx: float, fy: float, cx: float, cy: float,
                distortion: tuple[float, ...]) -> tuple[np.ndarray, np.ndarray]:
    """Undistorted normalised coordinates (x, y) of the pixels ``_MAP_STEP`` (i + 1/2) - 1/2
    (the centres of ``_MAP_STEP``-pixel cells, which is how ``cv2.resize`` maps a coarse grid
    onto the full one), the coarse grid of ``plate_coordinates``."""
    half = (_MAP_STEP - 1) / 2.0
    cells_u, cells_v = -(-width // _MAP_STEP), -(-height // _MAP_STEP)     # ceil
    us = half + _MAP_STEP * np.arange(cells_u, dtype=np.float64)
    vs = half + _MAP_STEP * np.arange(cells_v, dtype=np.float64)
    uu, vv = np.meshgrid(us, vs)
    xd, yd = (uu - cx) / fx, (vv - cy) / fy
    if not any(distortion):
        return xd, yd
    return undistort(xd, yd, distortion)


def undistort(xd: np.ndarray, yd: np.ndarray, distortion, iterations: int = 30
              ) -> tuple[np.ndarray, np.ndarray]:
    """The inverse of the lens model (k1, k2, p1, p2) on normalised coordinates, by fixed-point
    iteration (converges for the moderate distortions of a machine-vision lens)."""
    k1, k2, p1, p2 = distortion
    x, y = xd.copy(), yd.copy()
    for _ in range(iterations):
        r2 = x * x + y * y
        radial = 1.0 + r2 * (k1 + k2 * r2)
        x = (xd - 2.0 * p1 * x * y - p2 * (r2 + 2.0 * x * x)) / radial
        y = (yd - p1 * (r2 + 2.0 * y * y) - 2.0 * p2 * x * y) / radial
    return x, y


def _upsample(coarse: np.ndarray, width: int, height: int) -> np.ndarray:
    """The coarse grid of ``_pixel_rays`` interpolated at every pixel (bilinear)."""
    h, w = coarse.shape[:2]
    if w * _MAP_STEP == width and h * _MAP_STEP == height:
        return cv2.resize(coarse, (width, height), interpolation=cv2.INTER_LINEAR)
    half = (_MAP_STEP - 1) / 2.0
    mx = np.broadcast_to(((np.arange(width) - half) / _MAP_STEP).astype(np.float32)[None, :],
                         (height, width)).copy()
    my = np.broadcast_to(((np.arange(height) - half) / _MAP_STEP).astype(np.float32)[:, None],
                         (height, width)).copy()
    return cv2.remap(coarse, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def plate_coordinates(camera: Any, camera_T_wobj: np.ndarray, plate_z: float
                      ) -> tuple[np.ndarray, np.ndarray]:
    """Work-object (x, y) in mm where each pixel's line of sight meets the plane z = plate_z
    (float32 images, computed on a 1/4 grid and interpolated: the map is smooth); NaN where the
    ray does not meet the plane in front of the camera."""
    width, height, fx, fy, cx, cy, k1 = _intrinsics(camera)
    k2, p1, p2 = _lens(camera)
    x, y = _pixel_rays(width, height, fx, fy, cx, cy, (k1, k2, p1, p2))
    r, t = camera_T_wobj[:3, :3], camera_T_wobj[:3, 3]
    normal = r[:, 2]
    c = float(normal @ (t + normal * plate_z))
    with np.errstate(divide="ignore", invalid="ignore"):
        s = c / (normal[0] * x + normal[1] * y + normal[2])
        s[~(s > 0.0)] = np.nan
    rt = r.T @ t
    wx = s * (r[0, 0] * x + r[1, 0] * y + r[2, 0]) - rt[0]
    wy = s * (r[0, 1] * x + r[1, 1] * y + r[2, 1]) - rt[1]
    both = _upsample(np.dstack([wx, wy]).astype(np.float32), width, height)
    return both[..., 0], both[..., 1]


def defocus_sigma(camera: Any, depth_mm: float) -> float:
    """Blur sigma (px) at ``depth_mm``: ``blur_px`` and the defocus ``blur_per_mm_defocus *
    |depth - focus_mm|`` added in quadrature (no focus distance: ``blur_px``)."""
    base = float(camera.blur_px or 0.0)
    focus = getattr(camera, "focus_mm", None)
    if focus is None or not math.isfinite(depth_mm):
        return base
    return math.hypot(base, float(getattr(camera, "blur_per_mm_defocus", 0.0))
                      * abs(depth_mm - float(focus)))


@dataclass(frozen=True)
class ImageLight:
    """One image's lighting draw: grey = gain * ideal * field + offset, field = gradient ramp
    times vignetting; plus spots at ``spots`` (u, v) px."""

    gain: float = 1.0
    offset: float = 0.0
    gradient: float = 0.0
    gradient_dir: float = 0.0
    spots: tuple[tuple[float, float], ...] = ()


def draw_light(lighting: Any, rng: np.random.Generator) -> ImageLight:
    """The per-image part of ``lighting``: gain, offset and the gradient's size and direction."""
    return ImageLight(gain=float(rng.uniform(*lighting.gain)),
                      offset=float(rng.uniform(*lighting.offset)),
                      gradient=float(rng.uniform(0.0, lighting.gradient)),
                      gradient_dir=float(rng.uniform(-math.pi, math.pi)))


def light_positions(scene: Any) -> np.ndarray:
    """The specular lights of ``scene`` in the work-object frame (count, 3): above the plate,
    within ``LIGHT_SPREAD_MM`` of its origin; a pure function of the seed."""
    n = scene.lighting.specular.count
    rng = np.random.default_rng(np.random.SeedSequence([int(scene.seed), 0x119477]))
    xy = rng.uniform(-LIGHT_SPREAD_MM, LIGHT_SPREAD_MM, size=(n, 2)) + np.array([90.0, 60.0])
    # z is the height above the plate, on whichever side the camera looks from
    return np.column_stack([xy, rng.uniform(*LIGHT_HEIGHT_MM, size=n)])


def specular_spots(camera: Any, camera_T_wobj: np.ndarray, lights_wobj: np.ndarray,
                   plate_z: float) -> tuple[tuple[float, float], ...]:
    """Image positions of the lights' mirror reflections in the plate (a mirror image of each
    light below the plate, seen through the camera): they move with the view. Lights are on the
    camera's side of the plate."""
    if len(lights_wobj) == 0:
        return ()
    camera_in_wobj = geometry.invert(camera_T_wobj)[:3, 3]
    side = 1.0 if camera_in_wobj[2] >= plate_z else -1.0
    mirrored = np.array(lights_wobj, dtype=float)
    mirrored[:, 2] = plate_z - side * mirrored[:, 2]
    uv = project_points(camera, mirrored @ camera_T_wobj[:3, :3].T + camera_T_wobj[:3, 3])
    w, h, *_ = _intrinsics(camera)
    return tuple((float(u), float(v)) for u, v in uv
                 if np.isfinite(u) and -w < u < 2 * w and -h < v < 2 * h)


class SceneRenderer:
    """Renders the views of one scene with every version-2 appearance effect; built once per
    world (the clutter, the plate texture and the lights are fixed for the scene)."""

    def __init__(self, scene: Any):
        self.scene = scene
        wo = scene.work_object
        self.style = wo.feature_style
        self.layout = clutter_layout(scene)
        start_camera = scene.robot.start @ scene.camera.flange_T_camera
        from_below = (geometry.invert(wo.base_T_wobj) @ start_camera)[2, 3] < 0.0
        self.texture = plate_texture(scene, self.layout, bool(from_below))
        z = [float(p[2]) for p in wo.features.values()]
        # a boss stands on the plate; the plate is its height below the features
        self.plate_z = float(np.mean(z)) - max(self.style.height_mm, 0.0)
        self.lights = light_positions(scene)

    @staticmethod
    def needed(scene: Any) -> bool:
        """Whether ``scene`` looks different from version 1 (else ``render_view`` draws it)."""
        cam, wo = scene.camera, scene.work_object
        return bool(any(_lens(cam)) or (cam.focus_mm is not None and cam.blur_per_mm_defocus)
                    or scene.lighting.active or wo.background.texture != "none"
                    or not wo.clutter.empty or wo.feature_style.vertex_radius_mm > 0.0
                    or wo.feature_style.height_mm != 0.0)

    def cusps(self, features: Mapping[str, Any], hidden: Collection[str]) -> list[tuple]:
        """(point, shape name) of every cusp drawn: the features, then the clutter corners."""
        out = [(np.asarray(p, float)[:3], name) for name, p in features.items()
               if name not in hidden]
        return out + list(self.layout.corners)

    def render(self, camera: Any, camera_T_wobj: np.ndarray, features: Mapping[str, Any],
               rng: np.random.Generator, light_rng: np.random.Generator,
               hidden: Collection[str] = ()) -> np.ndarray:
        width, height, *_ = _intrinsics(camera)
        camera_T_wobj = np.asarray(camera_T_wobj, dtype=float)
        noise_index = rng.integers(0, _NOISE_LEVELS, size=(height, width), dtype=np.uint16)
        centre_depth = self._centre_depth(camera, camera_T_wobj)
        grey = self._plate(camera, camera_T_wobj, centre_depth, width, height)
        for box, cov, dark, wall in self._cusp_coverages(camera, camera_T_wobj, features, hidden):
            x0, y0, x1, y1 = box
            patch = grey[y0:y1 + 1, x0:x1 + 1]
            patch *= 1.0 - cov
            patch += CUSP_GREY * dark + WALL_GREY * wall
        light = self.scene.lighting
        if light.active:
            grey = self._light(camera, camera_T_wobj, grey, draw_light(light, light_rng))
        sigma_noise = float(camera.grey_noise or 0.0)
        grey += sigma_noise * _normal_quantiles()[noise_index]
        return np.clip(np.rint(grey), 0, 255).astype(np.uint8)

    def _centre_depth(self, camera: Any, camera_T_wobj: np.ndarray) -> float:
        r, t = camera_T_wobj[:3, :3], camera_T_wobj[:3, 3]
        normal = r[:, 2]
        denom = float(normal[2])
        if abs(denom) < 1e-9:
            return math.inf
        s = float(normal @ (t + normal * self.plate_z)) / denom
        return s if s > 0.0 else math.inf

    def _plate(self, camera, camera_T_wobj, depth, width, height) -> np.ndarray:
        if self.texture is None:
            return np.full((height, width), PLATE_GREY, np.float32)
        tex, origin = self.texture
        wx, wy = plate_coordinates(camera, camera_T_wobj, self.plate_z)
        mx = ((wx - np.float32(origin[0])) / np.float32(TEXEL_MM)).astype(np.float32)
        my = ((wy - np.float32(origin[1])) / np.float32(TEXEL_MM)).astype(np.float32)
        mx[~np.isfinite(mx)] = -1e6
        my[~np.isfinite(my)] = -1e6
        plate = cv2.remap(tex, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                          borderValue=1.0)
        sigma = defocus_sigma(camera, depth)
        if sigma > 0.3:
            plate = cv2.GaussianBlur(plate, (0, 0), sigma)
        return plate * PLATE_GREY

    def _cusp_coverages(self, camera, camera_T_wobj, features, hidden):
        """(box, coverage, dark, wall) per merged group of cusps: ``coverage`` is what hides the
        plate, ``dark`` the cusp face's share and ``wall`` a pocket's visible walls."""
        width, height, *_ = _intrinsics(camera)
        rotation, translation = camera_T_wobj[:3, :3], camera_T_wobj[:3, 3]
        style = self.style
        items = []
        for point, shape in self.cusps(features, hidden):
            local = cusp_outline_mm(shape, style.vertex_radius_mm)
            flat = np.column_stack([local, np.zeros(len(local))])
            top = flat + point
            depth = float((rotation @ point + translation)[2])
            sigma = defocus_sigma(camera, depth)
            layers = [top @ rotation.T + translation]
            if style.height_mm != 0.0:
                # from the face (at the feature) down to the plate (boss) or floor (pocket)
                far = point - np.array([0.0, 0.0, abs(style.height_mm)])
                a = project_points(camera, (point @ rotation.T + translation)[None])[0]
                b = project_points(camera, (far @ rotation.T + translation)[None])[0]
                parallax = float(np.linalg.norm(a - b)) if np.all(np.isfinite([a, b])) else 0.0
                n = 2 if style.height_mm < 0 else \
                    int(min(16, max(2, math.ceil(parallax / 0.3) + 1)))
                for f in np.linspace(0.0, 1.0, n)[1:]:
                    layer = flat + point - np.array([0.0, 0.0, f * abs(style.height_mm)])
                    layers.append(layer @ rotation.T + translation)
            uvs = [project_points(camera, layer) for layer in layers]
            if any(np.isnan(uv).any() for uv in uvs):
                continue
            allp = np.vstack(uvs)
            pad = int(math.ceil(4.0 * sigma)) + 2
            lo, hi = allp.min(axis=0), allp.max(axis=0)
            if hi[0] < -pad or hi[1] < -pad or lo[0] > width + pad or lo[1] > height + pad:
                continue
            items.append((uvs, sigma, pad))
        boxes = []
        for uvs, _, pad in items:
            allp = np.vstack(uvs)
            lo, hi = np.floor(allp.min(axis=0)) - pad, np.ceil(allp.max(axis=0)) + pad
            boxes.append([int(max(lo[0], -pad)), int(max(lo[1], -pad)),
                          int(min(hi[0], width - 1 + pad)), int(min(hi[1], height - 1 + pad))])
        out = []
        for box, members in _merged_boxes(boxes):
            x0, y0, x1, y1 = box
            w, h = x1 - x0 + 1, y1 - y0 + 1
            dark = np.zeros((h, w), np.float32)
            wall = np.zeros((h, w), np.float32)
            for i in members:
                uvs, sigma, _ = items[i]
                covs = [polygon_coverage(uv, x0, y0, w, h) for uv in uvs]
                if style.height_mm < 0.0:       # a pocket: its floor shows through the rim
                    d = np.minimum(covs[0], covs[-1])
                    wl = covs[0] - d
                else:                           # a boss: face and walls, one dark silhouette
                    d = np.maximum.reduce(covs)
                    wl = np.zeros_like(d)
                if sigma > 0.0:
                    d = cv2.GaussianBlur(d, (0, 0), sigma, borderType=cv2.BORDER_CONSTANT)
                    wl = cv2.GaussianBlur(wl, (0, 0), sigma, borderType=cv2.BORDER_CONSTANT)
                dark += d
                wall += wl
            np.minimum(dark, 1.0, out=dark)
            np.minimum(wall, 1.0 - dark, out=wall)
            cx0, cy0 = max(x0, 0), max(y0, 0)
            cx1, cy1 = min(x1, width - 1), min(y1, height - 1)
            if cx1 < cx0 or cy1 < cy0:
                continue
            sl = (slice(cy0 - y0, cy1 - y0 + 1), slice(cx0 - x0, cx1 - x0 + 1))
            d, wl = dark[sl], wall[sl]
            out.append(((cx0, cy0, cx1, cy1), d + wl, d, wl))
        return out

    def _light(self, camera, camera_T_wobj, grey, draw: ImageLight) -> np.ndarray:
        width, height, _, _, cx, cy, _ = _intrinsics(camera)
        light = self.scene.lighting
        field = _light_field(width, height, cx, cy, light.vignetting, draw.gradient,
                             draw.gradient_dir)
        dark = np.clip((PLATE_GREY - grey) / (PLATE_GREY - CUSP_GREY), 0.0, 1.0)
        out = grey * (draw.gain * field) + draw.offset
        spec = light.specular
        if spec.count and spec.level > 0.0:
            spots = specular_spots(camera, camera_T_wobj, self.lights, self.plate_z)
            for u, v in spots:
                _add_spot(out, u, v, spec.radius_px, spec.level, dark)
        return out


@lru_cache(maxsize=32)
def _radial(width: int, height: int, cx: float, cy: float) -> tuple[np.ndarray, np.ndarray,
                                                                    np.ndarray]:
    xs = (np.arange(width, dtype=np.float32) - cx) / (width / 2.0)
    ys = (np.arange(height, dtype=np.float32) - cy) / (height / 2.0)
    r2 = (xs[None, :] ** 2 + ys[:, None] ** 2) / 2.0      # 1 at the corners
    return xs, ys, r2.astype(np.float32)


def _light_field(width, height, cx, cy, vignetting, gradient, direction) -> np.ndarray:
    """Relative illumination: 1 - vignetting r^2 (r = 1 at the corners) times a linear ramp of
    total size ``gradient`` across the image along ``direction``."""
    xs, ys, r2 = _radial(width, height, float(cx), float(cy))
    field = 1.0 - vignetting * r2
    if gradient:
        ramp = (math.cos(direction) * xs[None, :] + math.sin(direction) * ys[:, None]) / 2.0
        field = field * (1.0 + gradient * ramp).astype(np.float32)
    return field


def _add_spot(image: np.ndarray, u: float, v: float, radius: float, level: float,
              dark: np.ndarray) -> None:
    """A reflection: a Gaussian of sigma radius/2 peaking at ``level``, weaker on the matte
    dark cusps."""
    h, w = image.shape
    sigma = radius / 2.0
    x0, x1 = max(0, int(u - 3 * sigma)), min(w, int(u + 3 * sigma) + 1)
    y0, y1 = max(0, int(v - 3 * sigma)), min(h, int(v + 3 * sigma) + 1)
    if x1 <= x0 or y1 <= y0:
        return
    xs = np.arange(x0, x1, dtype=np.float32) - u
    ys = np.arange(y0, y1, dtype=np.float32) - v
    g = np.exp(-(xs[None, :] ** 2 + ys[:, None] ** 2) / (2 * sigma * sigma))
    image[y0:y1, x0:x1] += level * g * (1.0 - 0.8 * dark[y0:y1, x0:x1])
