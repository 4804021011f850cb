"""Which detected cusp is a designated point, and do the measured points fit the part: pure
functions, no robot, no camera.

Feature identity (docs/calibration.md, "Identity"). A cusp is accepted as a designated point
only when it is the one cusp that fits

- *where it is predicted*: within the prediction radius of the point's predicted position (the
  radius shrinks as points are measured: the nominal pose's error first, then only the yaw
  about the measured points, then only the part's tilt, then only the fit), at the CAD distance
  from every point measured already, and on the rays of the point's own earlier images;
- *what it is predicted to look like*: the same opening and bisector as the point's earlier
  images in the same view (within a view the flange orientation does not change, so neither
  does the cusp's appearance).

Geometric consistency. After all points are measured, each pair's distance must agree with the
CAD distance within what the measurement explains (a chi-square test on the pairwise distance
residuals at a configured significance) or an absolute floor, whichever is larger; the point
that explains most of the misfit is named.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

#: a prediction is never trusted closer than this (mm): the part may differ from its drawing
#: and the measured points have their own error
PREDICTION_MARGIN_MM = 3.0
#: slack (mm) of a single-view candidate's distance to a measured point, plus a fraction of the
#: prediction radius: one view does not measure depth, the prediction supplies it
SINGLE_VIEW_DISTANCE_SLACK_MM = 2.0
SINGLE_VIEW_DISTANCE_FRACTION = 0.05
#: slack (mm) of a candidate's distance once two views have seen it
TWO_VIEW_DISTANCE_SLACK_MM = 1.0
#: plus this many times the per-image noise in mm (a noisy robot measures noisy distances)
DISTANCE_NOISE_FACTOR = 6.0
#: how well a candidate must fit the rays of its point's earlier images: px, plus a multiple of
#: the per-image noise seen so far, plus a fraction of its offset from the target pixel (the
#: local camera model is affine, exact only near it)
RAY_FIT_PX = 3.0
RAY_FIT_NOISE_FACTOR = 5.0
RAY_FIT_FRACTION = 0.03
#: same cusp, same view: opening and bisector agree to within these (measured noise is < 1 deg
#: on sharp cusps; the margin covers short, truncated legs)
OPENING_TOL_RAD = math.radians(8.0)
BISECTOR_TOL_RAD = math.radians(12.0)
#: a detection whose shorter leg is shorter than this (px) has an uncertain opening (a leg cut
#: by the image border or another shape): its appearance decides nothing
APPEARANCE_MIN_LEG_PX = 85.0


@dataclass(frozen=True)
class Appearance:
    """What a cusp looks like in one view: opening and bisector direction (rad, image), and
    the shorter leg's length (px), which says how well they are measured."""

    opening_rad: float
    bisector_rad: float
    min_leg_px: float = math.inf

    @classmethod
    def of(cls, detection) -> Appearance:
        return cls(float(detection.opening_rad), float(detection.bisector_rad),
                   float(min(detection.legs_px)))

    @property
    def reliable(self) -> bool:
        return self.min_leg_px >= APPEARANCE_MIN_LEG_PX

    def misfit(self, other: Appearance) -> tuple[float, float]:
        """(opening difference, bisector difference) in rad, the latter wrapped to 0..pi."""
        d_open = abs(self.opening_rad - other.opening_rad)
        d_bis = abs((self.bisector_rad - other.bisector_rad + math.pi) % (2 * math.pi) - math.pi)
        return d_open, d_bis

    def matches(self, other: Appearance) -> bool:
        """Could be the same cusp; always, when either is not :attr:`reliable`."""
        if not (self.reliable and other.reliable):
            return True
        d_open, d_bis = self.misfit(other)
        return d_open <= OPENING_TOL_RAD and d_bis <= BISECTOR_TOL_RAD


def prediction_radius_mm(cad_point: np.ndarray, measured_cad: Sequence[np.ndarray],
                         nominal_error_mm: float, nominal_error_rad: float,
                         nominal_tilt_rad: float) -> float:
    """How far (mm) the point at ``cad_point`` (work-object frame) may lie from its prediction,
    given the CAD positions of the points measured so far:

    - none: the nominal pose's position error plus its rotation error times the lever from the
      work-object origin;
    - one: only the rotation about that point (the distance is fixed by the CAD);
    - two: only the rotation about the line through them, which for a part lying roughly as
      nominal is its tilt, times the distance from that line;
    - three or more (not on a line): the fitted frame; only the margin.
    """
    q = np.asarray(cad_point, dtype=float)
    done = [np.asarray(p, dtype=float) for p in measured_cad]
    if not done:
        spread = nominal_error_mm + nominal_error_rad * float(np.linalg.norm(q))
    elif len(done) == 1:
        spread = nominal_error_rad * float(np.linalg.norm(q - done[0]))
    else:
        axis = done[1] - done[0]
        if len(done) >= 3 and _spans_a_plane(done):
            spread = 0.0
        else:
            spread = nominal_tilt_rad * _distance_from_line(q, done[0], axis)
    return spread + PREDICTION_MARGIN_MM


def _spans_a_plane(points: Sequence[np.ndarray]) -> bool:
    a = np.asarray(points, dtype=float)
    return np.linalg.matrix_rank(a - a[0], tol=1.0) >= 2


def _distance_from_line(q: np.ndarray, p0: np.ndarray, direction: np.ndarray) -> float:
    n = float(np.linalg.norm(direction))
    if n < 1e-9:
        return float(np.linalg.norm(q - p0))
    return float(np.linalg.norm(np.cross(q - p0, direction / n)))


def distance_misfit_mm(base_point: np.ndarray, cad_point: np.ndarray,
                       measured: Sequence[tuple[str, np.ndarray, np.ndarray]]
                       ) -> tuple[float, str | None]:
    """The largest difference (mm) between a candidate's distance to a measured point and the
    CAD distance of the two, and that point's name; ``measured`` holds (name, CAD, measured
    base position)."""
    worst, which = 0.0, None
    for name, cad, pos in measured:
        d_meas = float(np.linalg.norm(np.asarray(base_point) - pos))
        d_cad = float(np.linalg.norm(np.asarray(cad_point) - cad))
        if abs(d_meas - d_cad) > worst:
            worst, which = abs(d_meas - d_cad), name
    return worst, which


# --- geometric consistency ---------------------------------------------------------------------

@dataclass(frozen=True)
class Consistency:
    """The outcome of :func:`check_consistency`. ``worst_pair`` and ``misfit_mm``: the pair whose
    distance is furthest from the CAD and by how much; ``suspect``: the point that explains the
    misfit (None with three points, where every pair involves two of the three, unless one point
    is in every bad pair); ``statistic`` / ``threshold``: the chi-square test."""

    ok: bool
    statistic: float
    threshold: float
    worst_pair: tuple[str, str] | None
    misfit_mm: float
    suspect: str | None
    raw_statistic: float = 0.0      # the same sum without the floor
    pairs: int = 0


def chi2_quantile(dof: int, significance: float) -> float:
    """The (1 - significance) quantile of chi-square with ``dof`` degrees of freedom
    (Wilson-Hilferty; within 1 % of the exact value for the dof and levels used here)."""
    z = _normal_quantile(1.0 - significance)
    k = float(dof)
    return k * (1.0 - 2.0 / (9.0 * k) + z * math.sqrt(2.0 / (9.0 * k))) ** 3


def _normal_quantile(p: float) -> float:
    """Inverse of the standard normal distribution (Acklam's rational approximation)."""
    a = (-3.969683028665376e+01, 2.209460984245205e+02, -2.759285104469687e+02,
         1.383577518672690e+02, -3.066479806614716e+01, 2.506628277459239e+00)
    b = (-5.447609879822406e+01, 1.615858368580409e+02, -1.556989798598866e+02,
         6.680131188771972e+01, -1.328068155288572e+01)
    c = (-7.784894002430293e-03, -3.223964580411365e-01, -2.400758277161838e+00,
         -2.549732539343734e+00, 4.374664141464968e+00, 2.938163982698783e+00)
    d = (7.784695709041462e-03, 3.224671290700398e-01, 2.445134137142996e+00,
         3.754408661907416e+00)
    if p < 0.02425:
        q = math.sqrt(-2 * math.log(p))
        return (((((c[0] * q + c[1]) * q + c[2]) * q + c[3]) * q + c[4]) * q + c[5]) / \
            ((((d[0] * q + d[1]) * q + d[2]) * q + d[3]) * q + 1)
    if p > 1 - 0.02425:
        return -_normal_quantile(1 - p)
    q = p - 0.5
    r = q * q
    return (((((a[0] * r + a[1]) * r + a[2]) * r + a[3]) * r + a[4]) * r + a[5]) * q / \
        (((((b[0] * r + b[1]) * r + b[2]) * r + b[3]) * r + b[4]) * r + 1)


def check_consistency(names: Sequence[str], cad: np.ndarray, measured: np.ndarray,
                      covariances: Sequence[np.ndarray], significance: float,
                      floor_mm: float) -> Consistency:
    """Do the measured points' pairwise distances agree with the CAD's?

    Each pair's distance residual r = |p_i - p_j| - |q_i - q_j| has variance u^T (C_i + C_j) u
    (u the unit direction between them; a common error of every point, such as the virtual
    TCP's, cancels in a distance). The sum of r^2 / var over the pairs is compared with the
    chi-square quantile at ``significance``; a pair whose |r| is within ``floor_mm`` counts as
    fitting whatever its variance (a part may differ from its drawing by that much). The
    suspect is the point whose removal leaves the rest consistent (four or more points), or
    the one point every failing pair shares."""
    q = np.asarray(cad, dtype=float)
    p = np.asarray(measured, dtype=float)
    n = len(p)
    terms: dict[tuple[int, int], float] = {}
    misfits: dict[tuple[int, int], float] = {}
    raw = 0.0
    for i in range(n):
        for j in range(i + 1, n):
            d = p[i] - p[j]
            length = float(np.linalg.norm(d))
            u = d / length if length > 1e-9 else np.zeros(3)
            r = length - float(np.linalg.norm(q[i] - q[j]))
            var = float(u @ (covariances[i] + covariances[j]) @ u) + 1e-12
            misfits[(i, j)] = r
            raw += r * r / var
            terms[(i, j)] = 0.0 if abs(r) <= floor_mm else r * r / var
    statistic = float(sum(terms.values()))
    threshold = chi2_quantile(max(1, len(terms)), significance)
    worst = max(misfits, key=lambda k: abs(misfits[k]), default=None)
    ok = statistic <= threshold
    suspect = None
    if not ok:
        suspect = _suspect(terms, n, significance)
    return Consistency(ok, statistic, threshold,
                       None if worst is None else (names[worst[0]], names[worst[1]]),
                       0.0 if worst is None else abs(misfits[worst]),
                       None if suspect is None else names[suspect], raw, len(terms))


def _suspect(terms: dict[tuple[int, int], float], n: int, significance: float) -> int | None:
    if n >= 4:
        fits = []
        for k in range(n):
            rest = [t for (i, j), t in terms.items() if k not in (i, j)]
            if sum(rest) <= chi2_quantile(max(1, len(rest)), significance):
                fits.append(k)
        if len(fits) == 1:
            return fits[0]
    bad = [pair for pair, t in terms.items() if t > chi2_quantile(1, significance)]
    if bad:
        shared = set(bad[0]).intersection(*map(set, bad[1:]))
        if len(shared) == 1 and len(bad) >= 2:
            return shared.pop()
    return None
