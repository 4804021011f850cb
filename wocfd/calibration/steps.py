"""The calibration's math as pure functions: no robot, no camera, no I/O.

Model (calibration-math.md §1-5). A feature X (base frame) seen from flange pose ``base_T_flange``
appears at ``offset = u - c`` pixels from the target pixel c. Near c the camera is an affine map
fixed in the flange frame (:class:`LocalCamera`)::

    offset = J_F @ (inv(base_T_flange) @ X - I)

with J_F (2x3, px/mm) the measured image Jacobian, I the virtual TCP (flange frame) on the line of
sight (the null direction of J_F), scaled by Z / (Z + h) when X lies h mm deeper than I along the
line (Z: camera-to-I distance). J_F is the measured matrix itself, not the nearest scaled
rotation: away from the principal point the local image is anisotropic (3-4 % at 250 px), and
forcing isotropy biased the virtual TCP by 0.1 mm. Everything below estimates the unknowns of that
model from robot poses and image offsets.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .. import geometry
from .identity import chi2_quantile

_S = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])


# --- step A: camera orientation --------------------------------------------------------------

def central_difference_jacobian(step_mm: float, directions: np.ndarray, u_zero: np.ndarray,
                                u_plus: np.ndarray, u_minus: np.ndarray,
                                min_motion_px: float = 5.0) -> tuple[np.ndarray, np.ndarray]:
    """Pixel motion per mm of flange translation, ``J`` (2x3, base frame), from images at
    -d, 0 and +d along three independent unit ``directions`` (rows).

    Each column gets the exact perspective correction of calibration-math.md §2:
    rho = |u+ - u0| / |u0 - u-|, q = (1 - rho) / (1 + rho), column = (1 - q^2)(u+ - u-) / 2d.
    Returns (J, q); q[k] = -d * (camera z . direction k) / Z, or 0 where the feature hardly
    moved (the correction is second order there and the ratio would be noise)."""
    dirs = np.asarray(directions, dtype=float)
    up, um, u0 = np.asarray(u_plus, float), np.asarray(u_minus, float), np.asarray(u_zero, float)
    columns = np.zeros((2, 3))
    q = np.zeros(3)
    for k in range(3):
        forward, backward = np.linalg.norm(up[k] - u0), np.linalg.norm(u0 - um[k])
        if min(forward, backward) >= min_motion_px:
            rho = forward / backward
            q[k] = (1.0 - rho) / (1.0 + rho)
        columns[:, k] = (1.0 - q[k] ** 2) * (up[k] - um[k]) / (2.0 * step_mm)
    return columns @ np.linalg.inv(dirs.T), q


@dataclass(frozen=True)
class CameraOrientation:
    """Result of step A: camera axes in the base frame (columns), px/mm at the feature's depth."""

    base_R_camera: np.ndarray
    scale_px_per_mm: float
    anisotropy: float          # sigma1/sigma2 - 1 of the Jacobian: a few per mille when healthy
    misfit: float              # relative distance of the Jacobian from a scaled rotation


def orientation_from_jacobian(jacobian: np.ndarray) -> CameraOrientation:
    """Polar decomposition (calibration-math.md §2): the nearest scaled orthonormal rows to
    ``-J``. Always a proper rotation; well conditioned for any camera tilt."""
    a = -np.asarray(jacobian, dtype=float)
    u, sigma, vt = np.linalg.svd(a, full_matrices=False)
    scale = float(sigma.mean())
    rows = u @ vt
    r3 = np.cross(rows[0], rows[1])
    base_R_camera = np.column_stack([rows[0], rows[1], r3])
    misfit = float(np.linalg.norm(a - scale * rows) / (scale * np.sqrt(2.0)))
    return CameraOrientation(geometry.orthonormalize(base_R_camera), scale,
                             float(sigma[0] / sigma[1] - 1.0), misfit)


def depth_from_q(q: np.ndarray, directions: np.ndarray, base_R_camera: np.ndarray,
                 step_mm: float) -> float | None:
    """Distance (mm) from the camera centre to the feature, along its line of sight, from the q
    values of :func:`central_difference_jacobian`.

    q_k = -d (v_k . z) / Z for move directions v_k, optical axis z and optical depth Z, so
    w = z / Z = -inv(V) q / d; the distance along the line of sight r (``base_R_camera``'s z) is
    Z / (r . z) = 1 / (|w| (r . z)). None when the moves hardly changed the depth."""
    if not np.any(q):
        return None
    w = -np.linalg.solve(np.asarray(directions, dtype=float), np.asarray(q, dtype=float)) / step_mm
    norm = float(np.linalg.norm(w))
    cos_ray = float(base_R_camera[:, 2] @ w) / norm if norm > 0 else 0.0
    if norm < 1e-9 or cos_ray < 0.5:
        return None
    return 1.0 / (norm * cos_ray)


def paper_orientation(jacobian: np.ndarray) -> CameraOrientation:
    """The paper's closed form (II-A steps 2-6) as the baseline: complete each column
    (x_k, y_k) of ``-J`` with z_k from the orthogonality equations, pick the branch that gives a
    right-handed camera (the size cue), normalise each column and do NOT orthonormalise.

    :raises ValueError: when the equations have no real root (-a c' / b <= 0)"""
    a_mat = -np.asarray(jacobian, dtype=float)
    (x1, x2, x3), (y1, y2, y3) = a_mat
    a = x1 * x2 + y1 * y2
    b = x2 * x3 + y2 * y3
    c = x1 * x3 + y1 * y3
    if abs(b) < 1e-12 or -a * c / b <= 0.0:
        raise ValueError("the orthogonality equations have no real root")
    z1 = np.sqrt(-a * c / b)
    for sign in (1.0, -1.0):
        zz1 = sign * z1
        cols = np.array([[x1, x2, x3], [y1, y2, y3], [zz1, -a / zz1, -c / zz1]])
        m = cols / np.linalg.norm(cols, axis=0)          # [U/|U| V/|V| W/|W|] = camera_R_base
        if np.linalg.det(m) > 0.0:
            scale = float(np.mean(np.linalg.norm(cols, axis=0)))
            base_R_camera = np.linalg.inv(m)             # the paper inverts, it does not transpose
            return CameraOrientation(base_R_camera, scale, 0.0, 0.0)
    raise ValueError("no right-handed branch")  # pragma: no cover - one branch always is


@dataclass(frozen=True)
class LocalCamera:
    """The camera near the target pixel, in the flange frame: ``offset = jacobian @ (p - I)``
    for a point p (flange frame) at the virtual TCP's depth; ``sight`` the unit line of sight
    (the jacobian's null direction, pointing away from the camera); ``depth_mm`` the camera-to-TCP
    distance when known (for the perspective correction)."""

    jacobian: np.ndarray
    sight: np.ndarray
    depth_mm: float | None = None

    @property
    def scale(self) -> float:
        """Mean px/mm."""
        return float(np.linalg.svd(self.jacobian, compute_uv=False).mean())

    @classmethod
    def from_base_jacobian(cls, base_jacobian: np.ndarray, base_R_flange: np.ndarray,
                           sight_hint: np.ndarray, depth_mm: float | None) -> LocalCamera:
        """From step A's J (pixel motion per mm of flange translation, base frame, measured at
        orientation ``base_R_flange``): a fixed point moves by -delta in the flange frame."""
        j_f = -np.asarray(base_jacobian, dtype=float) @ base_R_flange
        sight = np.linalg.svd(j_f)[2][2]
        if sight @ sight_hint < 0.0:
            sight = -sight
        return cls(j_f, sight, depth_mm)

    @classmethod
    def from_rotation(cls, flange_R_camera: np.ndarray, scale: float,
                      depth_mm: float | None = None) -> LocalCamera:
        """The isotropic model: scale times the camera's x and y axes."""
        return cls(scale * _S @ flange_R_camera.T, flange_R_camera[:, 2].copy(), depth_mm)


# --- steps B and C: the virtual TCP and the second view --------------------------------------

@dataclass(frozen=True)
class Observation:
    """One image of one feature: the flange pose it was taken from and the feature's offset
    from the target pixel (px)."""

    base_T_flange: np.ndarray
    offset_px: np.ndarray


def scaled_offset(obs: Observation, camera: LocalCamera, flange_p_vtcp: np.ndarray,
                  base_p_feature: np.ndarray) -> np.ndarray:
    """The offset corrected for perspective: times (Z + h) / Z where h is how much deeper than
    the virtual TCP the feature lies along the line of sight (no correction without Z)."""
    if camera.depth_mm is None:
        return np.asarray(obs.offset_px, dtype=float)
    q = geometry.transform_points(geometry.invert(obs.base_T_flange), base_p_feature)
    h = float(camera.sight @ (q - flange_p_vtcp))
    return np.asarray(obs.offset_px, dtype=float) * (camera.depth_mm + h) / camera.depth_mm


def observation_rows(obs: Observation, camera: LocalCamera):
    """The model's two linear equations of one observation in the unknowns (X, I):
    ``M_X @ X + M_I @ I = rhs`` (px)."""
    r_bf = obs.base_T_flange[:3, :3]
    t_bf = obs.base_T_flange[:3, 3]
    m_x = camera.jacobian @ r_bf.T
    m_i = -camera.jacobian
    rhs = m_x @ t_bf
    return m_x, m_i, rhs


def solve_feature_and_vtcp(observations: list[Observation], camera: LocalCamera,
                           vtcp_depth_prior: tuple[float, float],
                           weights: np.ndarray | None = None,
                           iterations: int = 3) -> tuple[np.ndarray, np.ndarray, float]:
    """Least squares for one fixed feature X (base) and the virtual TCP I (flange) from images
    of that feature at several flange orientations (step B's rotations, step C's tilt).

    I is defined as the feature's position in the flange frame of the first observation, so
    the first row pins I's depth to the feature's (depth-match). Rotations about the line of
    sight leave that depth free; the prior ``(zeta, sigma_mm)`` on ``sight . I`` holds it until
    a tilted view is in. Returns (X, I, rms residual px)."""
    n = len(observations)
    w = np.ones(n) if weights is None else np.asarray(weights, dtype=float)
    zeta, sigma = vtcp_depth_prior
    axis = camera.sight
    first = observations[0].base_T_flange
    x = None
    vtcp = axis * zeta
    rms = 0.0
    for _ in range(iterations if camera.depth_mm is not None else 1):
        rows, rhs = [], []
        for obs, wk in zip(observations, w):
            m_x, m_i, b = observation_rows(obs, camera)
            e = np.asarray(obs.offset_px, dtype=float) if x is None else \
                scaled_offset(obs, camera, vtcp, x)
            rows.append(wk * np.hstack([m_x, m_i]))
            rhs.append(wk * (e + b))
        depth_row = np.hstack([axis @ first[:3, :3].T, -axis])   # axis . (first^-1 X - I) = 0
        rows.append(depth_row[None, :] * 1e3)
        rhs.append(np.array([1e3 * float(axis @ first[:3, :3].T @ first[:3, 3])]))
        rows.append(np.hstack([np.zeros(3), axis])[None, :] / sigma)
        rhs.append(np.array([zeta / sigma]))
        a = np.vstack(rows)
        y = np.concatenate(rhs)
        sol, *_ = np.linalg.lstsq(a, y, rcond=None)
        x, vtcp = sol[:3], sol[3:]
        pix = (a[:-2] @ sol - y[:-2]) / np.repeat(w, 2)
        rms = float(np.sqrt(np.mean(pix ** 2)))
    return x, vtcp, rms


def vtcp_lateral_from_rotation(offset_before: np.ndarray, offset_after: np.ndarray,
                               angle: float, scale: float) -> np.ndarray:
    """Paper II-B in closed form for one rotation by ``angle`` about an axis parallel to the
    line of sight: the feature's lateral position relative to the axis (camera x, y, mm).
    The feature turns by -angle about the axis in camera coordinates."""
    c, s = np.cos(-angle), np.sin(-angle)
    rot = np.array([[c, -s], [s, c]])
    shift = (np.asarray(offset_after, float) - np.asarray(offset_before, float)) / scale
    # after = R p, before = p  (relative to the axis): shift = (R - I) p
    return np.linalg.solve(rot - np.eye(2), shift)


def depth_on_plane(base_T_flange: np.ndarray, flange_R_camera: np.ndarray,
                   lateral_mm: np.ndarray, plane_point: np.ndarray,
                   plane_normal: np.ndarray) -> float | None:
    """Where along the line of sight (flange frame, from the point at camera-x/y ``lateral_mm``
    in the plane through the flange origin) the line meets a plane given in the base frame;
    None when the line runs nearly parallel to it."""
    start = geometry.transform_points(base_T_flange, flange_R_camera[:, :2] @ lateral_mm)
    direction = base_T_flange[:3, :3] @ flange_R_camera[:, 2]
    denom = float(np.asarray(plane_normal) @ direction) / np.linalg.norm(direction)
    if abs(denom) < 0.2:
        return None
    return float(np.asarray(plane_normal) @ (np.asarray(plane_point) - start)) / \
        float(np.asarray(plane_normal) @ direction)


def second_view_transform(flange_p_vtcp: np.ndarray, flange_R_camera: np.ndarray,
                          tilt: float, azimuth: float = 0.0) -> np.ndarray:
    """``flange_T_view2``: a tilt by ``tilt`` about an axis through the virtual TCP and
    perpendicular to the line of sight (so the two lines of sight meet at the TCP at angle
    ``tilt``). ``azimuth`` 0 turns the line of sight through the flange z axis, so that view 2
    looks from the other side; other azimuths turn that tilt axis about the line of sight."""
    sight = flange_R_camera[:, 2]
    axis = np.cross(sight, [0.0, 0.0, 1.0])
    if np.linalg.norm(axis) < 1e-6:  # camera looks straight along the flange axis
        axis = flange_R_camera[:, 0]
    axis = geometry.axis_angle_to_matrix(sight, azimuth) @ (axis / np.linalg.norm(axis))
    return geometry.rotation_about_point(flange_p_vtcp, axis, tilt)


def second_view_candidates(flange_p_vtcp: np.ndarray, flange_R_camera: np.ndarray,
                           base_R_flange: np.ndarray, part_normal: np.ndarray, tilt: float,
                           max_view_angle: float) -> list[np.ndarray]:
    """View-2 transforms in order of preference: the full tilt towards the flange axis, then
    sideways, then two thirds of it; any whose line of sight would meet the part plane at more
    than ``max_view_angle`` from its normal is left out (cusps seen edge-on are lost)."""
    options = [(tilt, 0.0), (tilt, math.pi / 2), (tilt, -math.pi / 2),
               (2 * tilt / 3, 0.0), (2 * tilt / 3, math.pi / 2), (2 * tilt / 3, -math.pi / 2),
               (tilt, math.pi)]
    normal = np.asarray(part_normal, dtype=float) / np.linalg.norm(part_normal)
    out = []
    for angle, azimuth in options:
        g = second_view_transform(flange_p_vtcp, flange_R_camera, angle, azimuth)
        sight = base_R_flange @ g[:3, :3] @ flange_R_camera[:, 2]
        if math.acos(min(1.0, abs(float(sight @ normal)))) <= max_view_angle:
            out.append(g)
    return out


def rotation_about_new_point(transform: np.ndarray, point: np.ndarray) -> np.ndarray:
    """The same rotation as ``transform``, about ``point`` instead (``point`` stays fixed)."""
    r = transform[:3, :3]
    p = np.asarray(point, dtype=float)
    return geometry.make_transform(r, p - r @ p)


def circumcentre(p1: np.ndarray, p2: np.ndarray, p3: np.ndarray) -> np.ndarray:
    """The paper's circle centre through three image points (II-B step 2).

    :raises ValueError: when the points are (nearly) collinear"""
    a, b, c = (np.asarray(p, dtype=float) for p in (p1, p2, p3))
    d = 2.0 * (a[0] * (b[1] - c[1]) + b[0] * (c[1] - a[1]) + c[0] * (a[1] - b[1]))
    if abs(d) < 1e-9:
        raise ValueError("the three points are collinear")
    sa, sb, sc = a @ a, b @ b, c @ c
    ux = (sa * (b[1] - c[1]) + sb * (c[1] - a[1]) + sc * (a[1] - b[1])) / d
    uy = (sa * (c[0] - b[0]) + sb * (a[0] - c[0]) + sc * (b[0] - a[0])) / d
    return np.array([ux, uy])


# --- step D: designated points ---------------------------------------------------------------

def point_jacobian(base_R_flange: np.ndarray, camera: LocalCamera) -> np.ndarray:
    """J (2x3): offset = J @ (X - base_T_flange @ I) near the target pixel."""
    return camera.jacobian @ np.asarray(base_R_flange).T


def triangulate(observations: list[Observation], flange_p_vtcp: np.ndarray,
                camera: LocalCamera, weights: np.ndarray | None = None,
                prior: tuple[np.ndarray, float] | None = None,
                iterations: int = 3) -> tuple[np.ndarray, float]:
    """The feature X (base) that best explains its images (the 4x3 least squares of
    calibration-math.md §5, any number of views). ``prior`` = (X0, sigma_mm) makes a single
    view well posed. Returns (X, rms residual px)."""
    n = len(observations)
    w = np.ones(n) if weights is None else np.asarray(weights, dtype=float)
    x = None if prior is None else np.asarray(prior[0], dtype=float)
    rms = 0.0
    for _ in range(iterations if camera.depth_mm is not None else 1):
        rows, rhs = [], []
        for obs, wk in zip(observations, w):
            j = point_jacobian(obs.base_T_flange[:3, :3], camera)
            i_b = geometry.transform_points(obs.base_T_flange, flange_p_vtcp)
            e = np.asarray(obs.offset_px, dtype=float) if x is None else \
                scaled_offset(obs, camera, flange_p_vtcp, x)
            rows.append(wk * j)
            rhs.append(wk * (e + j @ i_b))
        if prior is not None:
            rows.append(np.eye(3) / prior[1])
            rhs.append(np.asarray(prior[0], dtype=float) / prior[1])
        a = np.vstack(rows)
        y = np.concatenate(rhs)
        x, *_ = np.linalg.lstsq(a, y, rcond=None)
        pix = (a[: 2 * n] @ x - y[: 2 * n]) / np.repeat(w, 2)
        rms = float(np.sqrt(np.mean(pix ** 2)))
    return x, rms


def point_covariance(observations: list[Observation], camera: LocalCamera,
                     pixel_sigma: float, robot_sigma_mm: float) -> np.ndarray:
    """Covariance (mm^2) of :func:`triangulate`'s point from pixel noise and robot repeatability
    (each stop's flange error seen as pixel noise of robot_sigma * scale)."""
    sigma = np.hypot(pixel_sigma, robot_sigma_mm * camera.scale)
    a = np.vstack([point_jacobian(o.base_T_flange[:3, :3], camera) for o in observations])
    return sigma ** 2 * np.linalg.inv(a.T @ a)


def observation_residuals(observations: list[Observation], flange_p_vtcp: np.ndarray,
                          camera: LocalCamera, base_point: np.ndarray) -> np.ndarray:
    """(N, 2) px: what each image shows minus what the model predicts for ``base_point``."""
    out = []
    for obs in observations:
        j = point_jacobian(obs.base_T_flange[:3, :3], camera)
        i_b = geometry.transform_points(obs.base_T_flange, flange_p_vtcp)
        out.append(j @ (np.asarray(base_point) - i_b) -
                   scaled_offset(obs, camera, flange_p_vtcp, base_point))
    return np.array(out).reshape(-1, 2)


def point_information(observations: list[Observation], camera: LocalCamera,
                      weights: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For :func:`triangulate`'s point with per-image weights w (its rows are scaled by w):
    its covariance per unit pixel variance when every image has the same noise (the weights
    only say how well the affine model fits, not how noisy an image is), the sandwich
    ``N (A^T W^4 A) N`` with ``N = (A^T W^2 A)^-1``; and its gain on the virtual TCP,
    ``dX/dI`` (3x3): how a virtual-TCP error moves the point."""
    rows, rows2, gain_rows = [], [], []
    for obs, wk in zip(observations, weights):
        j = point_jacobian(obs.base_T_flange[:3, :3], camera)
        rows.append(wk * j)
        rows2.append(wk * wk * j)
        gain_rows.append(wk * camera.jacobian)        # d(rhs)/dI of the image's equation
    a, a2 = np.vstack(rows), np.vstack(rows2)
    n = np.linalg.inv(a.T @ a)
    return n @ (a2.T @ a2) @ n, n @ a.T @ np.vstack(gain_rows)


def vtcp_covariance(observations: list[Observation], camera: LocalCamera,
                    depth_prior_sigma_mm: float, weights: np.ndarray,
                    pixel_sigma: float) -> np.ndarray:
    """Covariance (mm^2, flange frame) of :func:`solve_feature_and_vtcp`'s virtual TCP when every
    image's offset has noise ``pixel_sigma`` px and the least squares weighs its rows by
    ``weights`` (a sandwich, as :func:`point_information`; the depth-match row is exact, the
    depth prior is information)."""
    axis = camera.sight
    first = observations[0].base_T_flange
    rows, rows2 = [], []
    for obs, wk in zip(observations, weights):
        m_x, m_i, _ = observation_rows(obs, camera)
        rows.append(wk * np.hstack([m_x, m_i]))
        rows2.append(wk * wk * pixel_sigma * np.hstack([m_x, m_i]))
    exact = 1e6 * np.hstack([axis @ first[:3, :3].T, -axis])[None, :]
    prior = np.hstack([np.zeros(3), axis])[None, :] / depth_prior_sigma_mm   # as the solver
    a = np.vstack(rows + [exact, prior])
    n = np.linalg.inv(a.T @ a)
    noise = np.vstack(rows2 + [np.zeros_like(exact), prior])      # each row times its noise
    return (n @ (noise.T @ noise) @ n)[3:, 3:]


def arm_error_gains(anchor_obs: list[Observation], anchor_weights: np.ndarray,
                    points_obs: list[list[Observation]], points_weights: list[np.ndarray],
                    camera: LocalCamera,
                    reference_R: np.ndarray, depth_prior_sigma_mm: float,
                    same_rad: float = math.radians(1.0)
                    ) -> tuple[list[np.ndarray], np.ndarray, float]:
    """How an arm whose error depends on its pose moves the run's points: every flange
    orientation of the run other than ``reference_R`` (view 1's) is a group whose images all
    see the flange off by one b_g (base frame, 3 per group); the anchor's least squares carries
    them into the virtual TCP, each point's into the point. Returns one 3 x 3G gain per point
    (through its own images and through the virtual TCP), the virtual TCP's (3 x 3G), and the
    weighted chi2 (px^2) that this error adds to the residuals per mm^2 of its variance (the
    residuals show a part of it; the rest, a group's common b moving every point alike, they
    cannot show, so its size is a configured prior, ``arm_accuracy_mm``)."""
    groups: list[np.ndarray] = []

    def group(r: np.ndarray) -> int:
        if geometry.rotation_angle(r.T @ reference_R) < same_rad:
            return -1
        for k, rg in enumerate(groups):
            if geometry.rotation_angle(r.T @ rg) < same_rad:
                return k
        groups.append(r)
        return len(groups) - 1

    a_groups = [group(o.base_T_flange[:3, :3]) for o in anchor_obs]
    p_groups = [[group(o.base_T_flange[:3, :3]) for o in obs] for obs in points_obs]
    m = 3 * len(groups)

    def rhs(obs, weights, gs):
        # an image taken with the flange really at t + b sees the point at X - b
        out = np.zeros((2 * len(obs), m))
        for i, (o, wk, g) in enumerate(zip(obs, weights, gs)):
            if g >= 0:
                out[2 * i:2 * i + 2, 3 * g:3 * g + 3] = -wk * point_jacobian(
                    o.base_T_flange[:3, :3], camera)
        return out

    vtcp = np.zeros((3, m))
    if anchor_obs:
        axis = camera.sight
        first = anchor_obs[0].base_T_flange
        rows = [wk * np.hstack(observation_rows(o, camera)[:2])
                for o, wk in zip(anchor_obs, anchor_weights)]
        rows.append(1e3 * np.hstack([axis @ first[:3, :3].T, -axis])[None, :])
        rows.append(np.hstack([np.zeros(3), axis])[None, :] / depth_prior_sigma_mm)
        a = np.vstack(rows)
        d = np.vstack([rhs(anchor_obs, anchor_weights, a_groups), np.zeros((2, m))])
        sol = np.linalg.lstsq(a, d, rcond=None)[0]
        vtcp = sol[3:]
        n = 2 * len(anchor_obs)
        response = float(np.sum((a[:n] @ sol - d[:n]) ** 2))
    else:
        response = 0.0
    gains = []
    for obs, weights, gs in zip(points_obs, points_weights, p_groups):
        a = np.vstack([wk * point_jacobian(o.base_T_flange[:3, :3], camera)
                       for o, wk in zip(obs, weights)])
        # the images' equations with the virtual TCP moved by vtcp @ b: rhs + w J_F (vtcp @ b)
        d = rhs(obs, weights, gs) + np.vstack([wk * camera.jacobian @ vtcp for wk in weights])
        x = np.linalg.lstsq(a, d, rcond=None)[0]
        response += float(np.sum((a @ x - d) ** 2))
        gains.append(x)
    return gains, vtcp, response


# --- step E: the frame -----------------------------------------------------------------------

def pooled_noise(chi2: float, dof: int, prior_px: float, confidence: float) -> float:
    """The per-image noise (px) that residuals summing to ``chi2`` (px^2, at unit weight) over
    ``dof`` degrees of freedom show, at ``confidence`` (``chi2`` over the chi-square quantile
    1 - confidence; 0.5: the median), or ``prior_px`` when that is larger."""
    seen = math.sqrt(chi2 / chi2_quantile(dof, confidence)) if dof > 0 else 0.0
    return max(seen, prior_px)


def frame_uncertainty(nominal_points: np.ndarray, measured_points: np.ndarray,
                      covariances: list[np.ndarray], use_three_points: bool,
                      samples: int = 200, seed: int = 0,
                      shared: list[np.ndarray] | None = None,
                      shared_covariance: np.ndarray | None = None) -> tuple[float, float]:
    """95th percentile of the frame's position (mm) and orientation (rad) error when the
    points scatter with their covariances (Monte Carlo through the same frame fit). With
    ``shared`` (one 3xm gain per point) and ``shared_covariance`` (m x m), one common error d ~
    N(0, shared_covariance) per sample also moves point k by ``shared[k] @ d`` (the virtual
    TCP's error, which every point carries; a view's common error)."""
    rng = np.random.default_rng(seed)
    p = np.asarray(measured_points, dtype=float)
    base = fit_work_object_frame(nominal_points, p, use_three_points)[0]
    chol = [np.linalg.cholesky(c + 1e-12 * np.eye(3)) for c in covariances]
    common = None if shared_covariance is None else \
        np.linalg.cholesky(np.asarray(shared_covariance) +
                           1e-12 * np.eye(len(shared_covariance)))
    pos, ang = [], []
    for _ in range(samples):
        noisy = np.array([pi + li @ rng.standard_normal(3) for pi, li in zip(p, chol)])
        if common is not None:
            d = common @ rng.standard_normal(len(common))
            noisy = noisy + np.array([g @ d for g in shared])
        frame = fit_work_object_frame(nominal_points, noisy, use_three_points)[0]
        d_pos, d_ang = geometry.pose_distance(frame, base)
        pos.append(d_pos)
        ang.append(d_ang)
    return float(np.percentile(pos, 95)), float(np.percentile(ang, 95))


def fit_work_object_frame(nominal_points: np.ndarray, measured_points: np.ndarray,
                          use_three_points: bool) -> tuple[np.ndarray, np.ndarray]:
    """``base_T_wobj`` and residuals (N, 3) from measured designated points (origin, x-axis,
    xy-plane first). Three points, or ``use_three_points``: the paper's II-E construction, with
    the origin placed at the nominal origin's CAD position (the origin point need not be the
    frame origin). More points: Kabsch against the CAD coordinates."""
    q = np.asarray(nominal_points, dtype=float)
    p = np.asarray(measured_points, dtype=float)
    if use_three_points or len(p) == 3:
        # Frame of the measured triangle, and the same construction on the CAD triangle.
        measured = geometry.frame_from_three_points(p[0], p[1], p[2])
        cad = geometry.frame_from_three_points(q[0], q[1], q[2])
        frame = measured @ geometry.invert(cad)
    else:
        frame, _ = geometry.fit_frame(q, p)
    return frame, geometry.transform_points(frame, q) - p
