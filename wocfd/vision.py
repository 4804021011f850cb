"""Finding cusps (sharp dark corners) in grey images, to a few hundredths of a pixel.

A cusp is the vertex of a dark wedge on a light surface: where its two straight edges meet.
Pixel coordinates follow OpenCV: x right, y down, the centre of the top-left pixel is (0, 0).

Coarse stage, the paper's preprocessing on a copy downscaled to at most ~240k pixels (full
frame: 1/2; a region of interest around a prediction: full size): binarisation (Otsu's
threshold moved to the midpoint of the two class means; below ``MIN_CONTRAST`` between them
there is nothing to find), morphological opening then closing to remove noise, then the
boundary of each dark region (the edge map a Canny detector gives on a binary image). Where
the paper runs a Hough transform for the dominant lines and a distance transform to place the
point, this module approximates each boundary by a polygon: its long, straight sides are the
lines a Hough transform would find, already cut at their ends and ordered along the boundary,
and every convex junction of two of them is a candidate corner. Both paper steps are
pixel-level (0.5-1.5 px, calibration-math.md section 9); the polygon does their job in a
fraction of the time and sees every cusp in view at once.

Fine stage, on the full-resolution image: grey profiles across each leg (bicubic samples)
give the 50 % crossing between the light and dark levels at one-pixel stations; a robust fit
through these edge points is the leg, a straight line unless the leg visibly bends (lens
distortion), then a parabola. A first pass uses the coarse legs, a second follows each fitted
leg to where it ends; the cusp is where the two legs meet. A candidate is kept only if both
legs are long enough and not curved like an arc, and the grey at the vertex matches a sharp
corner of that opening (a rounded corner, or a point on an arc, has light there).

Measured on rendered images (benchmarks/vision_bench.py, docs/benchmarks.md): 0.01 px mean
at blur 1 / noise 2, 0.06 px at blur 2 / noise 5; a few ms with a prediction.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from .errors import VisionError

# --- coarse stage ----------------------------------------------------------------------------
MIN_CONTRAST = 40.0            # grey levels between the plate and a cusp, below: nothing there
MIN_LEG_PX = 24.0              # shortest straight leg (full resolution) a cusp may have
MIN_OPENING_RAD = math.radians(20.0)
MAX_OPENING_RAD = math.radians(168.0)
_MAX_GAP_PX = 20.0             # short sides allowed between two legs (a blunted tip), full res
_POLY_EPS = 1.5                # polygon tolerance, coarse pixels
_MIN_BLOB_PX = 12              # smallest dark region considered, coarse pixels
_COARSE_PIXELS = 240_000       # the downscale factor keeps the coarse image about this size
_MAX_COARSE_BOW = 0.9          # coarse px; a side bowing more is an arc, not a leg
_MAX_SEED_OPENING_RAD = math.radians(160.0)  # wider seeds are mostly two chords of an arc
_KERNEL = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (3, 3))

# --- fine stage ------------------------------------------------------------------------------
_STEP_PX = 0.5                 # sample spacing across the edge
_SEED_STATION_STEP_PX = 2.0    # station spacing along a leg on the first pass (1 px after)
_MAX_STATION_PX = 120.0        # farthest station along a leg
_MIN_STATIONS = 12
_MAX_CURVATURE = 1.0 / 400.0   # 1/px; a leg bending more is an arc (distortion bends far less)
_SHARPNESS_TOL = 0.12          # |dark fraction at the vertex - opening / 2 pi| allowed
_MAX_ROUNDING_PX = 3.0         # a rounded or blunted tip: that darkness within this inside
_MID_WINDOW = 9                # stations averaged for the local edge level
_DUPLICATE_PX = 4.0
#: how far a refined vertex may lie from its coarse seed beyond the seed's own scale
_SEED_SLACK_PX = 8.0
_CURVATURE_ERROR_INFLATION = 2.5
_MIN_SAGITTA_PX = 0.05         # a leg bending less than this is fitted as a straight line
_PASSES = 2                    # seed pass, then one pass following each leg to its end

# --- find_cusp -------------------------------------------------------------------------------
DEFAULT_SEARCH_PX = 60.0       # prediction without a gate: first look this far around it
_ROI_LEG_MARGIN_PX = 60.0      # a region of interest reaches this far past the gate


@dataclass(frozen=True)
class Detection:
    """One cusp. ``u, v``: the vertex, px (OpenCV convention). ``score`` in (0, 1]: evidence
    (leg length, straightness, contrast, sharpness), higher is better. ``opening_rad``: angle
    between the legs. ``bisector_rad``: direction from the vertex into the wedge,
    atan2(dv, du). ``legs_rad`` / ``legs_px``: direction and fitted length of each leg.
    ``residual_px``: RMS distance of the edge points from their lines. ``contrast``: plate
    minus cusp grey. ``edge_sigma_px``: edge blur estimated from the slope. ``truncated``: a
    leg runs into the image border (the vertex itself is in view and measured)."""

    u: float
    v: float
    score: float
    opening_rad: float
    bisector_rad: float
    legs_rad: tuple[float, float] = (0.0, 0.0)
    legs_px: tuple[float, float] = (0.0, 0.0)
    residual_px: float = 0.0
    contrast: float = 0.0
    edge_sigma_px: float = 0.0
    truncated: bool = False

    @property
    def uv(self) -> tuple[float, float]:
        return (self.u, self.v)

    def distance_to(self, point: Sequence[float]) -> float:
        return math.hypot(self.u - float(point[0]), self.v - float(point[1]))


@dataclass(frozen=True)
class _Seed:
    vertex: np.ndarray         # full-resolution px
    dirs: tuple[np.ndarray, np.ndarray]
    lengths: tuple[float, float]
    factor: int                # downscale factor the seed came from


# --- public API ------------------------------------------------------------------------------

def detect_cusps(image: np.ndarray, roi: Sequence[int] | None = None) -> list[Detection]:
    """Every cusp whose vertex lies in ``roi`` (x, y, width, height; default: the whole image),
    best first. Legs are measured in the whole image, so a region of interest needs to hold
    only the vertex and the first ~30 px of each leg."""
    grey = _as_grey(image)
    height, width = grey.shape
    x0, y0, x1, y1 = _clip_roi(roi, width, height)
    if x1 - x0 < 16 or y1 - y0 < 16:
        return []
    # Longest legs first; a seed at a corner already measured is not measured again.
    seeds = sorted(_coarse_seeds(grey, x0, y0, x1, y1), key=lambda s: -min(s.lengths))
    found: list[Detection] = []
    for seed in seeds:
        if any(d.distance_to(seed.vertex) <= 2.0 * seed.factor + 2.0 for d in found):
            continue
        try:
            found.append(_refine(grey, seed))
        except _Rejected:
            continue
    found = [d for d in found if x0 <= d.u < x1 and y0 <= d.v < y1]
    found.sort(key=lambda d: -d.score)
    kept: list[Detection] = []
    for d in found:
        if all(d.distance_to(k.uv) > _DUPLICATE_PX for k in kept):
            kept.append(d)
    return kept


def find_cusp(image: np.ndarray, predicted: Sequence[float] | None = None,
              gate_px: float | None = None) -> Detection:
    """The intended cusp: the one nearest ``predicted`` (u, v) px and within ``gate_px`` of it,
    or without a prediction the one nearest the image centre.

    With a prediction only a region around it is searched first (fast: its seeds are refined
    nearest first, and only until none left can be nearer); the whole image is searched when
    that finds nothing acceptable, to say how far the nearest cusp was.

    :raises VisionError: no cusp in the image, or none within the gate.
    """
    grey = _as_grey(image)
    height, width = grey.shape
    if predicted is None:
        best = _nearest_to_centre(grey)
        if best is None:
            raise VisionError(f"no cusp found in the {width}x{height} image")
        return best

    pu, pv = float(predicted[0]), float(predicted[1])
    if not (math.isfinite(pu) and math.isfinite(pv)):
        raise VisionError(f"predicted position ({pu}, {pv}) is not a finite pixel position")
    if gate_px is not None and not gate_px > 0.0:
        raise VisionError(f"gate_px must be positive, got {gate_px}")
    search = DEFAULT_SEARCH_PX if gate_px is None else float(gate_px)
    half = search + _ROI_LEG_MARGIN_PX
    roi = (int(math.floor(pu - half)), int(math.floor(pv - half)),
           int(2 * half) + 1, int(2 * half) + 1)
    best = _nearest(grey, np.array([pu, pv]), roi)
    if best is not None and best.distance_to((pu, pv)) <= search:
        return best
    everywhere = detect_cusps(grey)
    best = min(everywhere, key=lambda d: d.distance_to((pu, pv)), default=None)
    if best is None:
        raise VisionError(f"no cusp found in the {width}x{height} image "
                          f"(predicted at ({pu:.1f}, {pv:.1f}))")
    distance = best.distance_to((pu, pv))
    if gate_px is not None and distance > gate_px:
        raise VisionError(
            f"no cusp within {gate_px:.1f} px of the prediction ({pu:.1f}, {pv:.1f}); the "
            f"nearest of {len(everywhere)} is at ({best.u:.1f}, {best.v:.1f}), "
            f"{distance:.1f} px away")
    return best


def _nearest_to_centre(grey: np.ndarray) -> Detection | None:
    """The cusp nearest the image centre, as :func:`detect_cusps` would find it."""
    height, width = grey.shape
    return _nearest(grey, np.array([(width - 1) / 2.0, (height - 1) / 2.0]))


def _nearest(grey: np.ndarray, point: np.ndarray,
             roi: Sequence[int] | None = None) -> Detection | None:
    """The cusp nearest ``point`` whose vertex lies in ``roi``, as the nearest of
    :func:`detect_cusps` would be, refining the coarse seeds nearest first and stopping once
    no seed left can be nearer (a refined vertex lies within a few px of its seed: ``_refine``
    rejects a larger shift): one refinement instead of one per cusp in the region."""
    height, width = grey.shape
    x0, y0, x1, y1 = _clip_roi(roi, width, height)
    if x1 - x0 < 16 or y1 - y0 < 16:
        return None
    seeds = sorted(_coarse_seeds(grey, x0, y0, x1, y1),
                   key=lambda seed: float(np.linalg.norm(seed.vertex - point)))
    best: Detection | None = None
    for seed in seeds:
        slack = max(2.0 * seed.factor + _SEED_SLACK_PX, 3.0 * seed.factor + 4.0)
        if best is not None and \
                np.linalg.norm(seed.vertex - point) - slack > best.distance_to(point):
            break
        try:
            d = _refine(grey, seed)
        except _Rejected:
            continue
        if not (x0 <= d.u < x1 and y0 <= d.v < y1):
            continue
        if best is None or d.distance_to(point) < best.distance_to(point):
            best = d
    return best


def draw_detection(image: np.ndarray, detection: Detection | None,
                   target_px: Sequence[float] | None = None,
                   extra_lines: Sequence[str] = ()) -> np.ndarray:
    """A BGR copy of ``image`` with the detected cusp (legs in green, vertex ring in red), the
    target (default: the image centre) as a blue cross, and the numbers (then ``extra_lines``)
    in a text panel at the top left (:func:`draw_text_panel`)."""
    grey = _as_grey(image)
    height, width = grey.shape
    canvas = cv2.cvtColor(grey, cv2.COLOR_GRAY2BGR)
    if target_px is None:
        target_px = ((width - 1) / 2.0, (height - 1) / 2.0)
    shift = 4
    scale = 1 << shift

    def fixed(p: Sequence[float]) -> tuple[int, int]:
        return (int(round(p[0] * scale)), int(round(p[1] * scale)))

    tu, tv = float(target_px[0]), float(target_px[1])
    arm = 12
    cv2.line(canvas, fixed((tu - arm, tv)), fixed((tu + arm, tv)), (255, 128, 0), 1,
             cv2.LINE_AA, shift)
    cv2.line(canvas, fixed((tu, tv - arm)), fixed((tu, tv + arm)), (255, 128, 0), 1,
             cv2.LINE_AA, shift)
    if detection is None:
        lines = ["no cusp"]
    else:
        vertex = (detection.u, detection.v)
        for angle, length in zip(detection.legs_rad, detection.legs_px):
            end = (detection.u + length * math.cos(angle), detection.v + length * math.sin(angle))
            cv2.line(canvas, fixed(vertex), fixed(end), (0, 200, 0), 1, cv2.LINE_AA, shift)
        cv2.circle(canvas, fixed(vertex), 6 * scale, (0, 0, 255), 1, cv2.LINE_AA, shift)
        cv2.line(canvas, fixed(vertex), fixed((tu, tv)), (0, 200, 255), 1, cv2.LINE_AA, shift)
        du, dv = detection.u - tu, detection.v - tv
        lines = [f"cusp ({detection.u:.2f}, {detection.v:.2f}) px, offset ({du:+.2f}, "
                 f"{dv:+.2f}) px",
                 f"opening {math.degrees(detection.opening_rad):.1f} deg, score "
                 f"{detection.score:.2f}" + (", truncated" if detection.truncated else "")]
    draw_text_panel(canvas, [*lines, *extra_lines])
    return canvas


def draw_text_panel(canvas: np.ndarray, lines: Sequence[str]) -> None:
    """Write ``lines`` at the top left of the BGR ``canvas``, in place: light text on a dark
    panel, one pass per line. (An outline drawn as thick text under thin text does not line up:
    Hershey glyphs advance further at greater thickness, so the text looked printed twice.)"""
    if not lines:
        return
    height, width = canvas.shape[:2]
    scale = max(0.4, min(1.0, width / 1600.0))
    thickness = 1 if scale < 0.7 else 2
    font = cv2.FONT_HERSHEY_SIMPLEX
    sizes = [cv2.getTextSize(line, font, scale, thickness) for line in lines]
    line_h = max(h + base for (_, h), base in sizes) + 6
    pad = 6
    panel_w = min(width, max(w for (w, _), _ in sizes) + 2 * pad)
    panel_h = min(height, line_h * len(lines) + pad)
    region = canvas[:panel_h, :panel_w]
    region[:] = (region * 0.25).astype(np.uint8)   # darken: readable on any background
    for i, ((_, h), _base) in enumerate(sizes):
        y = pad + i * line_h + h
        cv2.putText(canvas, lines[i], (pad, y), font, scale, (255, 255, 255), thickness,
                    cv2.LINE_AA)


# --- coarse stage ----------------------------------------------------------------------------

def _as_grey(image: np.ndarray) -> np.ndarray:
    image = np.asarray(image)
    if image.ndim == 3 and image.shape[2] == 3:
        image = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    if image.ndim != 2 or image.dtype != np.uint8:
        raise VisionError(f"expected a grey uint8 image, got {image.dtype} with shape "
                          f"{image.shape}")
    return image


def _clip_roi(roi: Sequence[int] | None, width: int, height: int) -> tuple[int, int, int, int]:
    if roi is None:
        return 0, 0, width, height
    x, y, w, h = (int(round(float(n))) for n in roi)
    return max(x, 0), max(y, 0), min(x + w, width), min(y + h, height)


def _threshold(coarse: np.ndarray) -> float | None:
    """Grey level halfway between the dark and light classes, or None without contrast."""
    hist = cv2.calcHist([coarse], [0], None, [256], [0, 256]).ravel().astype(float)
    cumulative = np.cumsum(hist)
    weighted = np.cumsum(hist * np.arange(256.0))
    # Otsu: the level that maximises the between-class variance ...
    total, total_weighted = cumulative[-1], weighted[-1]
    with np.errstate(divide="ignore", invalid="ignore"):
        between = ((total_weighted * cumulative - total * weighted) ** 2
                   / (cumulative * (total - cumulative)))
    t = int(np.argmax(np.nan_to_num(between[:-1], nan=-1.0, posinf=-1.0)))
    for _ in range(8):            # ... then Ridler-Calvard: to the midpoint of the class means
        n_low, n_high = cumulative[t], cumulative[-1] - cumulative[t]
        if n_low < _MIN_BLOB_PX or n_high < _MIN_BLOB_PX:
            return None
        mean_low = weighted[t] / n_low
        mean_high = (weighted[-1] - weighted[t]) / n_high
        new_t = int(math.floor((mean_low + mean_high) / 2.0))
        if new_t == t:
            break
        t = new_t
    return float(t) if mean_high - mean_low >= MIN_CONTRAST else None


def _coarse_seeds(grey: np.ndarray, x0: int, y0: int, x1: int, y1: int) -> list[_Seed]:
    """Candidate corners from the polygonised boundaries of the dark regions."""
    factor = 1
    while (x1 - x0) * (y1 - y0) / (factor * factor) > _COARSE_PIXELS and factor < 8:
        factor *= 2
    cw, ch = (x1 - x0) // factor, (y1 - y0) // factor
    crop = grey[y0: y0 + ch * factor, x0: x0 + cw * factor]
    coarse = crop if factor == 1 else cv2.resize(crop, (cw, ch), interpolation=cv2.INTER_AREA)
    t = _threshold(coarse)
    if t is None:
        return []
    _, dark = cv2.threshold(coarse, t, 255, cv2.THRESH_BINARY_INV)
    dark = cv2.morphologyEx(dark, cv2.MORPH_OPEN, _KERNEL)
    dark = cv2.morphologyEx(dark, cv2.MORPH_CLOSE, _KERNEL)
    contours, _ = cv2.findContours(dark, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)

    min_side = MIN_LEG_PX / 1.2 / factor
    max_gap = _MAX_GAP_PX / factor
    offset = np.array([x0 + (factor - 1) / 2.0, y0 + (factor - 1) / 2.0])
    seeds = []
    for contour in contours:
        if len(contour) < 4 * min_side:
            continue
        for a0, a1, b0, b1, gap in _leg_pairs(contour.reshape(-1, 2), cw, ch, min_side, max_gap):
            seed = _seed_from_sides(a0, a1, b0, b1, gap)
            if seed is None:
                continue
            vertex, d1, d2, l1, l2 = seed
            seeds.append(_Seed(vertex * factor + offset, (d1, d2),
                               (l1 * factor, l2 * factor), factor))
    return seeds


def _leg_pairs(contour: np.ndarray, width: int, height: int, min_side: float, max_gap: float):
    """Consecutive pairs of long, straight sides of a boundary's polygon that turn convexly
    (for the dark region), separated by at most ``max_gap`` of short sides."""
    approx = cv2.approxPolyDP(contour, _POLY_EPS, True).reshape(-1, 2)
    if len(approx) < 3:
        return
    where = _contour_indices(contour, approx)
    if where is None:
        return
    # Start the polygon at its first contour point, so that side k holds contour points
    # where[k] .. where[k + 1] (the last side wraps round).
    first = int(np.argmin(where))
    approx, where = np.roll(approx, -first, axis=0), np.roll(where, -first)
    poly = approx.astype(float)
    area = cv2.contourArea(approx.astype(np.float32), oriented=True)
    turn_sign = 1.0 if area > 0 else -1.0
    n = len(poly)
    ends = np.roll(poly, -1, axis=0)
    lengths = np.hypot(*(ends - poly).T)
    on_border = _on_crop_border(poly, width, height) & _on_crop_border(ends, width, height)
    # A side that bows is an arc, or a leg and its fillet.
    long = ((lengths >= min_side) & ~on_border
            & (np.abs(_side_bows(contour, where, poly, ends, lengths)) <= _MAX_COARSE_BOW))
    for i in np.flatnonzero(long):
        gap, j = 0.0, (i + 1) % n
        while not long[j] and gap <= max_gap and j != i:
            gap += lengths[j]
            j = (j + 1) % n
        if j == i or gap > max_gap:
            continue
        da, db = ends[i] - poly[i], ends[j] - poly[j]
        if (da[0] * db[1] - da[1] * db[0]) * turn_sign <= 0.0:   # reflex: light into dark
            continue
        yield poly[i], ends[i], poly[j], ends[j], gap


def _contour_indices(contour: np.ndarray, approx: np.ndarray) -> np.ndarray | None:
    """Index of each polygon vertex in the contour (approxPolyDP returns contour points in
    contour order, cyclically); None if they cannot be matched in order."""
    code = contour[:, 0].astype(np.int64) * 65536 + contour[:, 1]
    wanted = approx[:, 0].astype(np.int64) * 65536 + approx[:, 1]
    order = np.argsort(code, kind="stable")
    where = order[np.searchsorted(code[order], wanted)]
    if int(np.sum(np.diff(where) <= 0)) + int(where[0] <= where[-1]) <= 1:
        return where                                  # increasing, once round the contour
    # A contour visits some pixels twice (one-pixel-wide parts): match in order.
    matched = []
    position = int(np.flatnonzero(code == wanted[0])[0])
    for w in wanted:
        hits = np.flatnonzero(code == w)
        later = hits[hits >= position]
        if len(later) == 0:
            return None
        position = int(later[0])
        matched.append(position)
    return np.array(matched)


def _side_bows(contour: np.ndarray, where: np.ndarray, poly: np.ndarray, ends: np.ndarray,
               lengths: np.ndarray) -> np.ndarray:
    """Sagitta (coarse px) of a parabola through the contour points of each polygon side
    (``where`` increasing: side k runs from contour point where[k] to where[k + 1])."""
    n = len(poly)
    side = np.searchsorted(where, np.arange(len(contour)), side="right") - 1
    side[side < 0] = n - 1                            # before the first vertex: the last side
    unit = (ends - poly) / np.maximum(lengths, 1e-9)[:, None]
    rel = contour.astype(float) - poly[side]
    u = unit[side]
    x = 2.0 * (rel[:, 0] * u[:, 0] + rel[:, 1] * u[:, 1]) / np.maximum(lengths[side], 1e-9) - 1.0
    r = rel[:, 0] * u[:, 1] - rel[:, 1] * u[:, 0]
    p2 = 1.5 * x * x - 0.5
    numerator = np.bincount(side, weights=r * p2, minlength=n)
    denominator = np.bincount(side, weights=p2 * p2, minlength=n)
    count = np.bincount(side, minlength=n)
    return np.where(count >= 5, 1.5 * numerator / np.maximum(denominator, 1e-9), 0.0)


def _on_crop_border(points: np.ndarray, width: int, height: int) -> np.ndarray:
    return ((points[:, 0] <= 0.5) | (points[:, 0] >= width - 1.5)
            | (points[:, 1] <= 0.5) | (points[:, 1] >= height - 1.5))


def _seed_from_sides(a0, a1, b0, b1, gap):
    """The corner between side a (a0 -> a1) and the next long side b (b0 -> b1)."""
    da, db = a1 - a0, b1 - b0
    vertex = _intersect(a0, da, b0, db)
    if vertex is None:
        return None
    if np.hypot(*(vertex - a1)) > gap + 2.0 or np.hypot(*(vertex - b0)) > gap + 2.0:
        return None
    d1 = a0 - vertex
    d2 = b1 - vertex
    l1, l2 = float(np.hypot(*d1)), float(np.hypot(*d2))
    if l1 < 1e-6 or l2 < 1e-6:
        return None
    d1, d2 = d1 / l1, d2 / l2
    opening = math.acos(float(np.clip(d1 @ d2, -1.0, 1.0)))
    if not MIN_OPENING_RAD <= opening <= _MAX_SEED_OPENING_RAD:
        return None
    return vertex, d1, d2, l1, l2


def _intersect(p: np.ndarray, dp: np.ndarray, q: np.ndarray, dq: np.ndarray) -> np.ndarray | None:
    """Intersection of the lines p + s dp and q + t dq (None when parallel)."""
    den = dp[0] * dq[1] - dp[1] * dq[0]
    scale = math.hypot(*dp) * math.hypot(*dq)
    if abs(den) < 1e-9 * scale:
        return None
    w = q - p
    s = (w[0] * dq[1] - w[1] * dq[0]) / den
    return p + s * dp


# --- fine stage ------------------------------------------------------------------------------

class _Rejected(Exception):
    """A seed that is not a sharp, straight-legged cusp (internal; the message says why)."""


def _refine(grey: np.ndarray, seed: _Seed) -> Detection:
    """Sub-pixel corner from the seed: a pass over the seed's legs, then a pass that follows
    each fitted leg to its end. Each leg's edge is fitted as a parabola in a frame along the
    leg, so that lens distortion, which bends straight edges, does not bias the vertex; the
    vertex is where the two curves meet.

    :raises _Rejected: not a sharp cusp with two straight legs.
    """
    height, width = grey.shape
    vertex, dirs = seed.vertex, seed.dirs
    half = max(6.0, 3.0 + 2.5 * seed.factor)      # covers the seed's position and angle error
    sigma = 1.5
    reach = tuple(min(0.9 * length - 2.0 * seed.factor, _MAX_STATION_PX)
                  for length in seed.lengths)
    follow = None
    for iteration in range(_PASSES):
        opening = _angle_between(dirs[0], dirs[1])
        start = _first_station(opening, half, sigma)
        # A short coarse side may be part of a longer leg: measure enough of it to tell.
        reach = tuple(max(r, start + _MIN_STATIONS + 2.0) for r in reach)
        fits = _fit_legs(grey, vertex, dirs, start, reach, half, follow)
        limit = _MAX_CURVATURE * (2.0 if iteration == 0 else 1.0)
        for k, fit in enumerate(fits):
            if abs(fit.curvature) > limit:
                raise _Rejected(f"leg {k} is curved (radius {1.0 / abs(fit.curvature):.0f} px): "
                                f"an arc, not a leg")
        meeting = _meet(fits[0], fits[1])
        if meeting is None:
            raise _Rejected("the legs do not meet")
        new_vertex, dirs = meeting
        shift = float(np.hypot(*(new_vertex - vertex)))
        if shift > 3.0 * seed.factor + 4.0:
            raise _Rejected(f"vertex moved {shift:.1f} px from the seed")
        vertex = new_vertex
        sigma = float(np.clip((fits[0].sigma + fits[1].sigma) / 2.0, 0.5, 4.0))
        half = max(5.0, 3.0 * sigma + 3.0)
        # Next pass: stations on these curves, as far as each leg stays on its curve.
        reach = (_MAX_STATION_PX, _MAX_STATION_PX)
        follow = tuple(_Follow(f.far, 0.25 + 3.0 * f.rms, f.c2, 2.0 + 2.0 * sigma)
                       for f in fits)

    if not (2.0 <= vertex[0] <= width - 3.0 and 2.0 <= vertex[1] <= height - 3.0):
        raise _Rejected("vertex on the image border")
    opening = _angle_between(dirs[0], dirs[1])
    if not MIN_OPENING_RAD <= opening <= MAX_OPENING_RAD:
        raise _Rejected(f"opening {math.degrees(opening):.1f} deg out of range")
    short = min(f.far - f.near for f in fits)
    if short < MIN_LEG_PX * 0.6:
        raise _Rejected(f"a leg is only {short:.1f} px long")
    light = (fits[0].light + fits[1].light) / 2.0
    dark = (fits[0].dark + fits[1].dark) / 2.0
    contrast = light - dark
    if contrast < MIN_CONTRAST:
        raise _Rejected(f"contrast {contrast:.0f}")
    dark_fraction = (light - _bilinear(grey, vertex)) / contrast
    expected = opening / (2.0 * math.pi)
    sharpness_error = abs(dark_fraction - expected)
    if dark_fraction < expected - _SHARPNESS_TOL:
        # A real corner is rounded (or blunted): its legs meet just outside the dark region.
        # Accept it when the darkness expected at a sharp vertex is reached within
        # _MAX_ROUNDING_PX inside, along the bisector; the vertex stays where the legs meet.
        inward = (dirs[0] + dirs[1]) / max(float(np.linalg.norm(dirs[0] + dirs[1])), 1e-9)
        for depth in np.arange(0.25, _MAX_ROUNDING_PX + 1e-9, 0.25):
            inside = (light - _bilinear(grey, vertex + depth * inward)) / contrast
            if inside >= expected - _SHARPNESS_TOL:
                sharpness_error = min(_SHARPNESS_TOL, sharpness_error) * (
                    1.0 + depth / _MAX_ROUNDING_PX)
                break
        else:
            raise _Rejected(f"not sharp: dark fraction {dark_fraction:.2f} at the vertex, "
                            f"{expected:.2f} expected (and not within "
                            f"{_MAX_ROUNDING_PX:.0f} px inside)")
    elif sharpness_error > _SHARPNESS_TOL:
        raise _Rejected(f"not sharp: dark fraction {dark_fraction:.2f} at the vertex, "
                        f"{expected:.2f} expected")

    residual = math.sqrt((fits[0].rms ** 2 + fits[1].rms ** 2) / 2.0)
    legs = (fits[0].far, fits[1].far)
    bisector = dirs[0] + dirs[1]
    score = (min(1.0, min(legs) / 60.0) * math.exp(-residual / 0.2)
             * min(1.0, contrast / 100.0) * (1.0 - sharpness_error / (2 * _SHARPNESS_TOL)))
    return Detection(
        u=float(vertex[0]), v=float(vertex[1]), score=float(score), opening_rad=opening,
        bisector_rad=math.atan2(bisector[1], bisector[0]),
        legs_rad=(math.atan2(dirs[0][1], dirs[0][0]), math.atan2(dirs[1][1], dirs[1][0])),
        legs_px=legs, residual_px=residual, contrast=contrast, edge_sigma_px=sigma,
        truncated=fits[0].truncated or fits[1].truncated)


def _angle_between(a: np.ndarray, b: np.ndarray) -> float:
    return math.acos(float(np.clip(a @ b, -1.0, 1.0)))


def _bilinear(grey: np.ndarray, point: np.ndarray) -> float:
    x, y = float(point[0]), float(point[1])
    ix, iy = int(math.floor(x)), int(math.floor(y))
    fx, fy = x - ix, y - iy
    patch = grey[iy: iy + 2, ix: ix + 2].astype(float)
    return float((patch[0, 0] * (1 - fx) + patch[0, 1] * fx) * (1 - fy)
                 + (patch[1, 0] * (1 - fx) + patch[1, 1] * fx) * fy)


def _first_station(opening: float, half: float, sigma: float) -> float:
    """Distance from the vertex where a profile of half-length ``half`` across one leg stays
    clear of the other leg's blurred edge."""
    margin = 3.0 * sigma + 1.5
    if opening >= math.pi / 2:
        return margin + 2.0
    return max(margin + 2.0, (margin + half * math.cos(opening)) / math.sin(opening))


@dataclass(frozen=True)
class _Follow:
    """What the previous pass learnt about a leg: its length, how far its edge points
    scattered (the tolerance for following it), its curvature coefficient."""

    known: float
    tolerance: float
    c2: float
    trim: float                # stations to drop before the point where the leg is left


@dataclass(frozen=True)
class _LegFit:
    """A leg's edge: r(a) = c0 + c1 a + c2 a^2 in the frame (origin, d, n), where a is the
    distance along d from origin and r the offset along the inward normal n."""

    origin: np.ndarray
    d: np.ndarray
    n: np.ndarray
    c0: float
    c1: float
    c2: float
    near: float                # first and last edge point used, px along d
    far: float
    rms: float
    light: float
    dark: float
    sigma: float
    truncated: bool            # the leg runs into the image border

    @property
    def curvature(self) -> float:
        return 2.0 * self.c2

    def point(self, a: float) -> np.ndarray:
        return self.origin + a * self.d + (self.c0 + a * (self.c1 + a * self.c2)) * self.n

    def tangent(self, a: float) -> np.ndarray:
        return self.d + (self.c1 + 2.0 * self.c2 * a) * self.n


def _meet(f0: _LegFit, f1: _LegFit):
    """Where the two edge curves meet (Newton from the lines' intersection) and the unit
    tangents of the legs there, pointing away from it; None if they do not meet."""
    p = _intersect(f0.origin + f0.c0 * f0.n, f0.d + f0.c1 * f0.n,
                   f1.origin + f1.c0 * f1.n, f1.d + f1.c1 * f1.n)
    if p is None:
        return None
    a0, a1 = float((p - f0.origin) @ f0.d), float((p - f1.origin) @ f1.d)
    for _ in range(4):
        t0, t1 = f0.tangent(a0), f1.tangent(a1)
        gap = f1.point(a1) - f0.point(a0)
        det = t0[1] * t1[0] - t0[0] * t1[1]       # of the matrix [t0, -t1]
        if abs(det) < 1e-9:
            return None
        step0 = (gap[1] * t1[0] - gap[0] * t1[1]) / det
        step1 = (t0[0] * gap[1] - t0[1] * gap[0]) / det
        a0, a1 = a0 + step0, a1 + step1
        if abs(step0) + abs(step1) < 1e-6:
            break
    vertex = (f0.point(a0) + f1.point(a1)) / 2.0
    t0, t1 = f0.tangent(a0), f1.tangent(a1)
    return vertex, (t0 / math.hypot(*t0), t1 / math.hypot(*t1))


def _fit_legs(grey: np.ndarray, vertex: np.ndarray, dirs, start: float, reach, half: float,
              follow) -> tuple[_LegFit, _LegFit]:
    """Edge points along both legs (one batch of profiles) and the curve through each.

    Stations are 1 px apart from ``start`` to ``reach[k]`` px from the vertex along
    ``dirs[k]`` and stop at the image border; each profile crosses the edge from the light
    side to the dark side. With ``follow[k]`` the stations lie on the previous pass's curve
    and the leg ends where its edge leaves that curve by more than the tolerance (growing by
    1 % of the distance past the known length) for three stations in a row: this finds the
    real length of a leg (a coarse side may be a part of it) and stops before whatever the
    edge turns into.

    :raises _Rejected: too few clean edge points on a leg.
    """
    height, width = grey.shape
    t = np.arange(-half, half + 1e-9, _STEP_PX, dtype=np.float32)
    normals = []
    for k in (0, 1):
        n = np.array([-dirs[k][1], dirs[k][0]])
        normals.append(n if n @ dirs[1 - k] >= 0.0 else -n)   # towards the inside
    s_list, leg_list, bend_list = [], [], []
    for k in (0, 1):
        # The seed pass only has to find the lines roughly: every other station on long legs.
        step = _SEED_STATION_STEP_PX if follow is None and reach[k] - start >= 48.0 else 1.0
        s = np.arange(start, reach[k], step)
        s_list.append(s)
        leg_list.append(np.full(len(s), k))
        bend_list.append(s * s * (0.0 if follow is None else follow[k].c2))
    s, leg, bend = np.concatenate(s_list), np.concatenate(leg_list), np.concatenate(bend_list)
    if len(s) == 0:
        raise _Rejected("legs too short for a station")
    d = np.where(leg[:, None] == 0, dirs[0], dirs[1])
    n = np.where(leg[:, None] == 0, normals[0], normals[1])
    stations = vertex + s[:, None] * d + bend[:, None] * n
    lo, hi = stations - half * n, stations + half * n
    inside = ((np.minimum(lo[:, 0], hi[:, 0]) >= 0.0)
              & (np.maximum(lo[:, 0], hi[:, 0]) <= width - 1)
              & (np.minimum(lo[:, 1], hi[:, 1]) >= 0.0)
              & (np.maximum(lo[:, 1], hi[:, 1]) <= height - 1))
    # Sample a float copy of just the region the profiles cover (no rounding of the grey).
    corners = np.concatenate([lo[inside], hi[inside]]) if inside.any() else stations[:1]
    bx0, by0 = np.maximum(np.floor(corners.min(axis=0)).astype(int), 0)
    bx1, by1 = np.ceil(corners.max(axis=0)).astype(int) + 2
    patch = grey[by0: min(by1, height), bx0: min(bx1, width)].astype(np.float32)
    n32 = n.astype(np.float32)
    px = (stations[:, 0, None] - bx0).astype(np.float32) + t[None, :] * n32[:, 0, None]
    py = (stations[:, 1, None] - by0).astype(np.float32) + t[None, :] * n32[:, 1, None]
    profiles = cv2.remap(patch, px, py, cv2.INTER_CUBIC, borderMode=cv2.BORDER_REPLICATE)

    fits = []
    for k in (0, 1):
        rows = np.flatnonzero(leg == k)
        ok = inside[rows]
        if not ok.any():
            raise _Rejected(f"leg {k} is outside the image")
        first = int(np.argmax(ok))
        # Use the stations up to the first one whose profile leaves the image.
        leaving = np.flatnonzero(~ok[first:])
        end = first + (int(leaving[0]) if len(leaving) else len(rows) - first)
        rows = rows[first:end]
        if len(rows) < _MIN_STATIONS:
            raise _Rejected(f"leg {k}: too few stations (inside the image)")
        fits.append(_fit_one_leg(profiles[rows], t, s[rows], bend[rows], vertex, dirs[k],
                                 normals[k], None if follow is None else follow[k],
                                 len(leaving) > 0, k))
    return fits[0], fits[1]


def _fit_one_leg(profiles, t, s, bend, vertex, direction, normal, follow, truncated, k):
    # Grey levels from the part known to be the leg (all of it on the first pass).
    ref = profiles if follow is None else profiles[s <= max(follow.known, s[0] + _MIN_STATIONS)]
    light = float(ref[:, :3].sum()) / (3 * len(ref))
    dark = float(ref[:, -3:].sum()) / (3 * len(ref))
    contrast = light - dark
    if contrast < MIN_CONTRAST:
        raise _Rejected(f"leg {k}: edge contrast {contrast:.0f}")
    offsets, slopes, valid = _crossings(profiles, t, _local_mid(profiles), contrast)
    if follow is not None:
        valid &= (np.abs(offsets)
                  <= follow.tolerance + 0.01 * np.maximum(s - follow.known, 0.0))
        end = _end_of_run(valid)
        if end < len(valid):
            truncated = False                       # the leg ends before the border
            # Where the edge leaves the curve it has been turning for a while (a fillet, blurred):
            # drop the last few stations before that point too.
            end = max(end - int(round(follow.trim)), 0)
        valid[end:] = False
    if valid.sum() < _MIN_STATIONS:
        raise _Rejected(f"leg {k}: too few clean edge points")
    a, r = s[valid], bend[valid] + offsets[valid]
    (c0, c1, c2), used, rms = _robust_parabola(a, r)
    sigma = contrast / (math.sqrt(2.0 * math.pi) * _median(slopes[valid][used]))
    return _LegFit(origin=vertex, d=direction, n=normal, c0=c0, c1=c1, c2=c2,
                   near=float(a[used].min()), far=float(a[used].max()), rms=rms,
                   light=light, dark=dark, sigma=sigma, truncated=truncated)


def _robust_parabola(a: np.ndarray, r: np.ndarray):
    """Least-squares r = c0 + c1 a + c2 a^2 with iterative rejection of outliers (3.5 robust
    sigmas). The frame is within a few degrees of the leg, so offsets along the normal are
    (to second order) distances: this is the total least-squares fit.

    The curvature term costs precision at the vertex (it is extrapolated there), so it is
    kept only when the leg visibly bends: sagitta over the leg at least ``_MIN_SAGITTA_PX``
    and three standard errors. Otherwise c2 = 0 and the leg is a straight line.
    """
    mid, scale = (a.max() + a.min()) / 2.0, max((a.max() - a.min()) / 2.0, 1.0)
    x = (a - mid) / scale                             # -1 .. 1, for a well-conditioned solve
    basis = np.column_stack([np.ones_like(x), x, x * x])
    used = np.ones(len(a), bool)
    for _ in range(4):
        if used.sum() < _MIN_STATIONS:
            raise _Rejected("too few edge points on a curve")
        b = basis[used]
        normal_matrix = b.T @ b
        coef = np.linalg.solve(normal_matrix, b.T @ r[used])
        distance = np.abs(r - basis @ coef)
        spread = 1.4826 * _median(distance[used])
        new_used = distance <= max(3.5 * spread, 0.02)
        if (new_used == used).all():
            break
        used = new_used
    residual = (r - basis @ coef)[used]
    rms = math.sqrt(float(residual @ residual) / max(len(residual) - 3, 1))
    # The naive standard error is too small: neighbouring stations share pixels and the
    # leg's extent moves with the noise. Measured on rendered legs (blur 2, noise 5): the
    # curvature term scatters 2.4 times more than the naive error says.
    k2_error = (_CURVATURE_ERROR_INFLATION * rms
                * math.sqrt(float(np.linalg.inv(normal_matrix)[2, 2])))
    if abs(coef[2]) < max(_MIN_SAGITTA_PX, 3.0 * k2_error):
        b = basis[used, :2]
        coef = np.append(np.linalg.solve(b.T @ b, b.T @ r[used]), 0.0)
        distance = np.abs(r - basis @ coef)
        rms = math.sqrt(float(distance[used] @ distance[used]) / max(int(used.sum()) - 2, 1))
    k0, k1, k2 = (float(c) for c in coef)
    c2 = k2 / scale ** 2
    c1 = k1 / scale - 2.0 * k2 * mid / scale ** 2
    c0 = k0 - k1 * mid / scale + k2 * mid ** 2 / scale ** 2
    return (c0, c1, c2), used, rms


def _end_of_run(ok: np.ndarray, misses: int = 3) -> int:
    """Index after the last good station before ``misses`` bad ones in a row (counted from
    the first good one)."""
    good = np.flatnonzero(ok)
    if len(good) == 0:
        return 0
    bad = ~ok[good[0]:]
    if len(bad) < misses:
        return len(ok)
    run = bad[: len(bad) - misses + 1].copy()
    for shift in range(1, misses):
        run &= bad[shift: len(bad) - misses + 1 + shift]
    hits = np.flatnonzero(run)
    return len(ok) if len(hits) == 0 else int(good[0] + hits[0])


def _local_mid(profiles: np.ndarray) -> np.ndarray:
    """Per profile, the grey level halfway between its own light and dark ends, averaged over
    ``_MID_WINDOW`` neighbouring stations: under uneven light (a gradient, vignetting, a
    reflection next to the leg) the edge is where the local levels cross, not a global one."""
    ends = (profiles[:, :3].mean(axis=1) + profiles[:, -3:].mean(axis=1)) / 2.0
    n = min(_MID_WINDOW, len(ends))
    if n < 2:
        return ends.astype(np.float32)
    kernel = np.ones(n) / n
    padded = np.concatenate((np.repeat(ends[:1], n // 2), ends,       # np.pad(mode="edge"),
                             np.repeat(ends[-1:], n - 1 - n // 2)))   # without its overhead
    return np.convolve(padded, kernel, mode="valid").astype(np.float32)


def _crossings(profiles: np.ndarray, t: np.ndarray, mid, contrast: float):
    """Per profile: offset of the downward crossing of ``mid`` (one level, or one per
    profile) nearest the profile's centre (linear between samples), the slope there, and
    whether the profile is a clean edge."""
    mid = np.broadcast_to(np.asarray(mid, dtype=np.float32), (len(profiles),))
    above = profiles >= mid[:, None]
    down = above[:, :-1] & ~above[:, 1:]
    # Among several crossings (only possible inside the blurred step) take the central one.
    centrality = np.where(down, -np.abs(t[:-1]), -np.inf)
    pick = np.argmax(centrality, axis=1)
    rows = np.arange(len(profiles))
    p0, p1 = profiles[rows, pick], profiles[rows, pick + 1]
    drop = p0 - p1
    with np.errstate(divide="ignore", invalid="ignore"):
        offsets = t[pick] + (p0 - mid) / drop * _STEP_PX
    ends = profiles[:, :3].sum(axis=1) - profiles[:, -3:].sum(axis=1)
    valid = (down[rows, pick] & (ends > 1.8 * contrast) & (drop > 0)
             & (np.abs(offsets) < t[-1] - 1.0))
    return offsets, drop / _STEP_PX, valid


def _median(x: np.ndarray) -> float:
    k = len(x) // 2
    return float(np.partition(x, k)[k])
