"""Runs one calibration: moves the robot, grabs images, calls the pure steps, walks the state
machine. The only place where the calibration touches the robot and the camera.

The procedure (improved over the paper; docs/calibration.md has the reasoning and numbers):

A. CAMERA_ORIENTATION: the cusp nearest the image centre is the anchor; its pixel is the target
   pixel c. Central differences of +-d flange translations along base x, y, z give the image
   Jacobian at c with the exact perspective correction; its polar decomposition gives the
   camera orientation and the px/mm scale.
B. VIRTUAL_TCP: a 5 deg turn about the flange origin finds roughly where the line of sight runs;
   a turn about an axis parallel to the line of sight and back again pins it: the virtual TCP
   is the anchor's position in the flange frame, estimated jointly with the anchor by least
   squares over every image of it.
C. SECOND_VIEW: a tilt about the virtual TCP (default 45 deg) fixes the TCP's depth along the
   line of sight and defines view 2.
D. POINTS: each designated point is brought to the virtual TCP in both views, starting from a
   prediction that improves with every measured point; its position is the least-squares
   intersection of all its images (residual correction, so the servo can stop at 1 px).
E. FRAME: the paper's three-point frame, or Kabsch over all points, with residuals and an
   uncertainty estimate.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from .. import geometry
from ..errors import CalibrationError, UnreachableError
from ..plugins import Camera, Robot
from . import identity, steps
from .identity import Appearance
from .machine import CalEvent, CalState
from .model import (CalibrationObserver, CalibrationParams, CalibrationResult, CameraCalibration,
                    DesignatedPoint, WorkObjectSpec)
from .paper import PaperRun
from .run import PROBE_ANGLE_RAD, RunBase, Step, predicted_frame

log = logging.getLogger(__name__)

# --- named numbers (each with why) ----------------------------------------------------------
#: a healthy camera's image Jacobian is a scaled rotation to a few per mille; beyond this the
#: image motion is not a fixed feature seen by a camera
MAX_ANISOTROPY = 0.05
MAX_MISFIT = 0.05
#: causes named when step A's image motion does not fit a camera: another cusp this close to
#: the anchor (px), a depth ratio |q| this large in the +- moves (a 20 mm move at 250 mm gives
#: |q| < 0.08), an anchor this far from the centre (fraction of the shorter image side)
NEAR_CUSP_PX = 120.0
MAX_DEPTH_RATIO_Q = 0.3
FAR_FROM_CENTRE_FRACTION = 0.35
#: the six +-d moves of step A (axis, sign) in an order whose every step but the first is a
#: diagonal of d sqrt 2 instead of a 2d reversal (each + before its -, for the prediction)
JACOBIAN_MOVE_ORDER = ((2, 1.0), (0, 1.0), (1, 1.0), (0, -1.0), (1, -1.0), (2, -1.0))
#: centring the anchor on a configured target pixel: done within this, at most this many
#: moves, never further than this fraction of the image diagonal, and a failure beyond
CENTRE_TOL_PX = 0.5
CENTRE_MAX_MOVES = 4
CENTRE_MAX_FRACTION = 0.6
CENTRE_FAIL_PX = 2.0
#: sigma (mm) of the anchor-depth prior from the nominal part plane (the part is off by up to
#: ~25 mm), and the loose prior once the tilted view measures the depth
DEPTH_PRIOR_SIGMA_MM = 30.0
DEPTH_PRIOR_LOOSE_MM = 1000.0
#: weights of an image in the least squares: its pixel noise, and how much worse the local
#: (affine) model gets per px away from the target pixel
WEIGHT_PIXEL_SIGMA_PX = 0.1
WEIGHT_MODEL_REL = 0.003
#: the servo's search gate never narrower than this (px): a prediction can be a few mm off
MIN_SERVO_GATE_PX = 40.0
#: the first view-2 image may be off by twice a servo gate (the tilt amplifies a depth error)
SECOND_VIEW_GATE_FACTOR = 2.0
#: the anchor is a designated point when it lies this close to that point's nominal position
ANCHOR_IDENTITY_MM = 30.0
#: two detections this close (px) are the same cusp
ANCHOR_SAME_PX = 4.0
#: anchor images closer than this to the target pixel also count as that point's observations
ANCHOR_REUSE_PX = 4.0
#: the servo stops within this many sigma of the per-image noise, when that exceeds the
#: configured tolerance
SERVO_NOISE_FACTOR = 3.0
#: sigma (mm) of a point's prediction while only one view has seen it
POINT_PRIOR_SIGMA_MM = 10.0
#: Monte Carlo samples of the frame's 95 % bound (its own scatter: a few per cent)
UNCERTAINTY_SAMPLES = 400
#: the noise estimate is the limit at this confidence (chi-square quantile 1 - this; 0.5 = the
#: median: with every image's noise treated alike the bound was conservative already)
NOISE_CONFIDENCE = 0.5
#: the detector's own noise floor (px): what the images of a perfectly repeatable robot show
DETECTION_FLOOR_PX = 0.03
#: a cached camera calibration that did not record its virtual TCP's covariance: assume this
#: (mm, 1 sigma per axis; what the benchmark's full runs measure)
CACHED_VTCP_SIGMA_MM = 0.03
#: the camera check: at most this many moves to centre a cusp, then the cusp may move this
#: many sigma of the expected scatter, and never less than this (px)
CAMERA_CHECK_CENTRING_MOVES = 3
#: the check's turn: a moved line shows as 2 sin(turn/2) times its shift; 30 deg is 0.52x at
#: a third of the time of 90 deg (a 0.1 deg / 0.1 mm bump still moves the cusp ~2x the limit)
CAMERA_CHECK_TURN_RAD = math.radians(30.0)
CAMERA_CHECK_SIGMAS = 4.0
CAMERA_CHECK_MIN_PX = 0.4
CAMERA_CHECK_NOISE_SIGMAS = 2.0
#: the gate of a point's later images, relative to the first's
LATER_GATE_SLACK = 1.5
#: each step of a widening search multiplies the gate by this
SEARCH_WIDENING = 1.6
#: a region of interest reaches this far (px) past the identity gate, so that a vertex at its
#: edge still has the first ~30 px of each leg inside it
ROI_LEG_MARGIN_PX = 60.0
#: a flange orientation this far (rad) from view 1 is view 2
VIEW_MATCH_RAD = 1e-3
#: where each step starts on the progress bar
PROGRESS = {CalState.CAMERA_ORIENTATION: 0.02, CalState.VIRTUAL_TCP: 0.2,
            CalState.SECOND_VIEW: 0.35, CalState.POINTS: 0.4}
POINTS_PROGRESS_SPAN = 0.55


def calibrate(robot: Robot, camera: Camera, wobj: WorkObjectSpec,
              params: CalibrationParams = CalibrationParams(), *,  # noqa: B008 (frozen)
              camera_calibration: CameraCalibration | None = None,
              observer: CalibrationObserver | None = None,
              abort: threading.Event | None = None,
              camera_moved: str = "recalibrate") -> CalibrationResult:
    """Calibrate ``wobj``; blocking. With ``camera_calibration`` the camera steps are skipped
    once a check shows the cached model still fits the camera; when it does not,
    ``camera_moved`` says what happens: ``"recalibrate"`` runs the camera steps (the result's
    ``camera_steps_run`` is then True), ``"fail"`` refuses (VERIFY).

    :raises CalibrationError: naming the step that failed and why (the robot is stopped)
    :raises CalibrationAborted: when ``abort`` was set (the robot is stopped)
    """
    if params.method == "paper":
        return PaperRun(robot, camera, wobj, params, None, observer, abort).run()
    run = ImprovedRun(robot, camera, wobj, params, camera_calibration, observer, abort)
    run.camera_moved_action = camera_moved
    return run.run()


# --- what each step gives (frozen) ----------------------------------------------------------

@dataclass(frozen=True, eq=False)
class OrientationResult:
    """Step A: the target pixel, the local camera at it, measured at flange pose ``view1_pose``."""

    target_px: np.ndarray
    scale_px_per_mm: float
    flange_R_camera: np.ndarray
    depth_mm: float | None
    camera: steps.LocalCamera
    view1_pose: np.ndarray
    other_cusps_px: tuple[np.ndarray, ...] = ()


@dataclass(frozen=True, eq=False)
class VirtualTcpResult:
    """Step B: the virtual TCP (flange) and the anchor (base), depth still from the prior."""

    flange_p_vtcp: np.ndarray
    base_p_anchor: np.ndarray
    anchor_rms_px: float
    view1_base_R_flange: np.ndarray
    depth_prior: tuple[float, float]


@dataclass(frozen=True, eq=False)
class SecondViewResult:
    """Step C: the view-2 transform and the virtual TCP and anchor with their depth measured;
    ``anchor_point`` the designated point the anchor is (None: none is near)."""

    flange_T_view2: np.ndarray
    flange_p_vtcp: np.ndarray
    base_p_anchor: np.ndarray
    anchor_point: str | None


@dataclass(frozen=True, eq=False)
class CameraModel:
    """What step D needs of the camera, from steps A-C or from a cached camera calibration."""

    target_px: np.ndarray
    scale_px_per_mm: float
    flange_R_camera: np.ndarray
    camera: steps.LocalCamera
    flange_p_vtcp: np.ndarray
    view1_base_R_flange: np.ndarray
    flange_T_view2: np.ndarray
    depth_mm: float | None

    def view_R(self, view: int) -> np.ndarray:
        return self.view1_base_R_flange if view == 1 else \
            self.view1_base_R_flange @ self.flange_T_view2[:3, :3]

    def pose_for(self, base_point: np.ndarray, view: int) -> np.ndarray:
        """The flange pose that puts the virtual TCP on ``base_point`` in ``view``."""
        r = self.view_R(view)
        return geometry.make_transform(r, base_point - r @ self.flange_p_vtcp)


@dataclass(frozen=True, eq=False)
class CameraCheck:
    """CAMERA_CHECK: how far a centred cusp moved in a turn about the cached line of sight,
    the limit the model's own uncertainty allows, and the line's shift (mm) that the move
    implies beyond the check's own noise."""

    shift_px: float
    limit_px: float
    turn_rad: float
    line_shift_mm: float


@dataclass(frozen=True, eq=False)
class MeasuredPoint:
    """Step D, one point: its images, the view of each, the least-squares position (base)."""

    point: DesignatedPoint
    observations: tuple[steps.Observation, ...]
    views: tuple[int, ...]
    estimate: np.ndarray
    residual_px: float


@dataclass(frozen=True, eq=False)
class PointsResult:
    """Step D: every designated point, in the work object's order."""

    points: tuple[MeasuredPoint, ...]


@dataclass
class _PointTrack:
    """A point while it is being measured (step D's working state)."""

    point: DesignatedPoint
    observations: list[steps.Observation] = field(default_factory=list)
    views: list[int] = field(default_factory=list)
    estimate: np.ndarray | None = None
    residual_px: float = 0.0
    appearance: dict[int, Appearance] = field(default_factory=dict)

    def frozen(self) -> MeasuredPoint:
        return MeasuredPoint(self.point, tuple(self.observations), tuple(self.views),
                             np.array(self.estimate), self.residual_px)


class AmbiguousPoint(CalibrationError):
    """More than one cusp fits a designated point (the run may measure other points first and
    let the part's geometry decide)."""

    def __init__(self, step: str, point: str, rival_mm: float):
        self.point = point
        self.rival_mm = rival_mm
        super().__init__(step, f"{point} ambiguous: a second cusp {rival_mm:.0f} mm away fits too")


class GateRefusal(CalibrationError):
    """A result that missed ``calibration.accept``; ``result`` is what was refused (for the
    benchmark and the log; it is never stored)."""

    def __init__(self, step: str, reason: str, result: CalibrationResult):
        super().__init__(step, reason)
        self.result = result


class _NothingNear(CalibrationError):
    """No cusp within the gate, or every one rejected only for being outside it."""


def offset_weights(offsets) -> np.ndarray:
    """Images far from the target pixel fit the local model less well: weigh them down."""
    return np.array([1.0 / math.hypot(WEIGHT_PIXEL_SIGMA_PX,
                                      WEIGHT_MODEL_REL * float(np.linalg.norm(e)))
                     for e in offsets])


def servo_gate_px(scale_px_per_mm: float, feature_gate_mm: float) -> float:
    return max(MIN_SERVO_GATE_PX, feature_gate_mm * scale_px_per_mm)


class ImprovedRun(RunBase):
    """The improved procedure (module docstring). The run's state is the sequence of its
    steps' results: ``orientation`` (A), ``tcp`` (B), ``second`` (C), ``model`` (what D uses,
    from A-C or the cache), ``points`` (D), and ``result`` (E)."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.orientation: OrientationResult | None = None
        self.tcp: VirtualTcpResult | None = None
        self.second: SecondViewResult | None = None
        self.model: CameraModel | None = None
        self.points: PointsResult | None = None
        # working state of the steps
        self.anchor_obs: list[tuple[steps.Observation, int]] = []   # (image, view) of the anchor
        self.view2_options: list[np.ndarray] = []     # view-2 transforms not yet found unreachable
        self.view = 1                                 # the view the robot is in
        self.first_image: np.ndarray | None = None    # the anchor's first image
        self.camera_moved_action = "recalibrate"      # or "fail" (VERIFY)
        self.camera_check: CameraCheck | None = None  # the cached model's check
        self.start_pose: np.ndarray | None = None     # where a cached run started

    def _start(self) -> tuple[CalEvent, str]:
        if self.cached is None:
            return CalEvent.START, f"work object {self.wobj.id} ({self.wobj.name})"
        return CalEvent.START_WITH_CAMERA, "cached camera calibration"

    def _steps(self) -> Mapping[CalState, Step]:
        return {CalState.CAMERA_ORIENTATION: self._step_orientation,
                CalState.VIRTUAL_TCP: self._step_virtual_tcp,
                CalState.SECOND_VIEW: self._step_second_view,
                CalState.CAMERA_CHECK: self._step_camera_check,
                CalState.POINTS: self._step_points,
                CalState.FRAME: self._step_frame}

    def _step_orientation(self) -> str:
        self.orientation = self.camera_orientation()
        return self._orientation_summary(self.orientation)

    def _step_virtual_tcp(self) -> str:
        self.tcp = self.virtual_tcp(self.orientation)
        return f"virtual TCP {np.round(self.tcp.flange_p_vtcp, 2).tolist()} mm"

    def _step_second_view(self) -> str:
        self.second = self.second_view(self.orientation, self.tcp)
        tilt = math.degrees(geometry.rotation_angle(self.second.flange_T_view2[:3, :3]))
        return f"view 2 tilted {tilt:.0f} deg"

    def _step_camera_check(self) -> str | None:
        c = self.camera_check = self.check_camera()
        summary = (f"cached camera model: the centred cusp moved {c.shift_px:.2f} px in a "
                   f"{math.degrees(c.turn_rad):.0f} deg turn about the line of sight (limit "
                   f"{c.limit_px:.2f} px)")
        if c.shift_px <= c.limit_px:
            return summary
        if self.camera_moved_action == "fail":
            raise self.fail("camera moved since its calibration; run CAL,n,FULL (" + summary + ")")
        log.warning("camera moved since its calibration (%s): running the camera steps", summary)
        # from where the run started (the search pose): the camera steps' moves are planned
        # for a cusp in view there, not for wherever the last point left the robot
        self._move_in_steps(self.start_pose, "back to the start for the camera steps")
        self.model = None
        self.points = None
        self.machine.fire(CalEvent.CAMERA_MOVED, summary)
        return None

    def _step_points(self) -> str | None:
        if self.model is None:                   # a cached camera calibration, not checked yet
            self.model = self.use_cached_camera()
        self.points = self.measure_points()
        summary = f"{len(self.points.points)} points measured"
        if self.second is None and self.camera_check is None:
            self.machine.fire(CalEvent.CHECK_CAMERA, summary)
            return None
        return summary

    def _step_frame(self) -> str:
        self.result = self.fit_frame()
        n = len(self.result.points_mm)
        self.progress(1.0, "done")
        return ("three-point frame" if n == 3 else
                f"least squares over {n} points, residual {self.result.residual_mm:.3f} mm")

    # --- A --------------------------------------------------------------------------------
    def camera_orientation(self) -> OrientationResult:
        p = self.params
        self.progress(PROGRESS[CalState.CAMERA_ORIENTATION], "camera orientation")
        u0 = self._find_anchor()
        p0 = self.pose.copy()
        jac, q = self._jacobian_at(p0, u0)
        if p.target_px is None:
            target = u0                 # the anchor's own pixel: no centring moves
        else:
            target = np.asarray(p.target_px, dtype=float)
            p0, u0 = self._centre_anchor(p0, u0, jac, target)
            jac, q = self._jacobian_at(p0, u0)      # the image Jacobian differs off-centre
        orient = steps.orientation_from_jacobian(jac)
        others = self._other_cusps(u0)
        if orient.anisotropy > MAX_ANISOTROPY or orient.misfit > MAX_MISFIT:
            raise self.fail(f"the image motion does not fit a camera (anisotropy "
                            f"{orient.anisotropy:.3f}, misfit {orient.misfit:.3f}): "
                            + self._anisotropy_causes(u0, others, q))
        flange_R_camera = p0[:3, :3].T @ orient.base_R_camera
        depth_mm = steps.depth_from_q(q, np.eye(3), orient.base_R_camera, p.orientation_step_mm)
        cam = steps.LocalCamera.from_base_jacobian(jac, p0[:3, :3], flange_R_camera[:, 2],
                                                   depth_mm)
        self.anchor_obs.append((steps.Observation(p0, u0 - target), 1))
        return OrientationResult(target, orient.scale_px_per_mm, flange_R_camera, depth_mm, cam,
                                 p0, others)

    def _anisotropy_causes(self, u0: np.ndarray, others, q: np.ndarray) -> str:
        """The likely causes, most specific first, from what this run saw."""
        causes = []
        near = [float(np.linalg.norm(o - u0)) for o in others]
        if near and min(near) < NEAR_CUSP_PX:
            causes.append(f"a second cusp {min(near):.0f} px from the anchor (the detector may "
                          "have taken one for the other, or their shapes overlap)")
        if np.any(np.abs(q) > MAX_DEPTH_RATIO_Q):
            causes.append("the anchor's image moved unevenly in the +- moves (another cusp "
                          "taken for it, or cusps that overlap)")
        off = float(np.linalg.norm(u0 - self.image_centre()))
        if off > FAR_FROM_CENTRE_FRACTION * min(self.image_size):
            causes.append(f"the anchor is {off:.0f} px from the image centre, where lens "
                          "distortion and perspective bend the motion (teach a search_pose that "
                          "shows a cusp near the centre, or set target_px)")
        causes.append("very noisy images or a robot that repeats worse than about 0.2 mm "
                      f"(the {self.params.orientation_step_mm:.0f} mm moves are then too short)")
        causes.append("strong lens distortion (k1 of 0.15 or more)")
        causes.append("a feature that moves, or a mirrored image")
        return "; ".join(causes)

    def _other_cusps(self, anchor_px: np.ndarray) -> tuple[np.ndarray, ...]:
        """Every cusp in the first image but the anchor (px): rivals for its identity."""
        found = self.detect(self.first_image, None)
        return tuple(np.array([d.u, d.v]) for d in found
                     if math.hypot(d.u - anchor_px[0], d.v - anchor_px[1]) > ANCHOR_SAME_PX)

    def _find_anchor(self) -> np.ndarray:
        """The first image of a cusp: from the search pose, else from where the robot is; with
        no search pose and nothing in view, from the flange ``standoff_mm`` above the nominal
        origin along the flange axis (a fall-back that works when the camera looks roughly
        along the flange axis; a taught search pose is better)."""
        if self.wobj.search_pose is not None:
            self.move_to(self.wobj.search_pose, "the search pose")
            return self._look_first()
        start = self.current_pose().copy()
        try:
            return self._look_first()
        except CalibrationError as err:
            origin = geometry.transform_points(self.wobj.nominal_base_T_wobj,
                                               self.wobj.points[0].nominal_mm)
            above = geometry.make_transform(start[:3, :3],
                                            origin - start[:3, 2] * self.wobj.standoff_mm)
            log.info("%s; trying %.0f mm above the nominal origin", err.reason,
                     self.wobj.standoff_mm)
            self.move_to(above, "the stand-off pose above the nominal origin")
            try:
                return self._look_first()
            except CalibrationError as again:
                raise self.fail("no cusp in view from the start pose nor "
                                f"{self.wobj.standoff_mm:.0f} mm above the nominal origin; "
                                "teach a search_pose for this work object") from again

    def _look_first(self) -> np.ndarray:
        pixel, _, self.first_image = self.look_detection("the anchor feature")
        return pixel

    def _jacobian_at(self, p0: np.ndarray, u0: np.ndarray):
        """Central differences of +-d flange translations along base x, y, z around ``p0``."""
        d = self.params.orientation_step_mm
        u_plus, u_minus = np.zeros((3, 2)), np.zeros((3, 2))
        for k, sign in JACOBIAN_MOVE_ORDER:
            store = u_plus if sign > 0 else u_minus
            target = p0.copy()
            target[:3, 3] += sign * d * np.eye(3)[k]
            self.move_to(target, "a camera-orientation move")
            # +d: the shift is unknown yet; -d: the mirror image of +d.
            predicted = u0 if sign > 0 else 2.0 * u0 - u_plus[k]
            store[k] = self.look("the anchor feature", predicted=predicted,
                                 gate_px=self.probe_gate())
        return steps.central_difference_jacobian(d, np.eye(3), u0, u_plus, u_minus)

    def _centre_anchor(self, p0: np.ndarray, u0: np.ndarray, jac: np.ndarray,
                       target: np.ndarray):
        """Translate until the anchor sits on the configured target pixel."""
        pose, u = p0, u0
        scale = float(np.linalg.svd(jac, compute_uv=False).mean())
        limit = CENTRE_MAX_FRACTION * math.hypot(*self.image_size) / scale
        for _ in range(CENTRE_MAX_MOVES):
            error = target - u
            if np.linalg.norm(error) < CENTRE_TOL_PX:
                return pose, u
            step = np.linalg.pinv(jac) @ error          # the lateral move that shifts u so
            if np.linalg.norm(step) > limit:
                raise self.fail(f"centring the anchor would move {np.linalg.norm(step):.0f} mm, "
                                "more than across the field of view")
            pose = pose.copy()
            pose[:3, 3] += step
            self.move_to(pose, "centring the anchor on the target pixel")
            u = self.look("the anchor feature", predicted=target, gate_px=self.probe_gate())
        if np.linalg.norm(target - u) > CENTRE_FAIL_PX:
            raise self.fail("the anchor did not reach the target pixel "
                            f"({np.linalg.norm(target - u):.1f} px off)")
        return pose, u

    @staticmethod
    def _orientation_summary(o: OrientationResult) -> str:
        tilt = math.degrees(math.acos(np.clip(o.flange_R_camera[2, 2], -1, 1)))
        z = f", depth {o.depth_mm:.0f} mm" if o.depth_mm else ""
        return f"scale {o.scale_px_per_mm:.3f} px/mm, camera tilt {tilt:.1f} deg{z}"

    # --- B --------------------------------------------------------------------------------
    def virtual_tcp(self, o: OrientationResult) -> VirtualTcpResult:
        p = self.params
        axis = o.flange_R_camera[:, 2]
        self.progress(PROGRESS[CalState.VIRTUAL_TCP], "virtual TCP")
        # Rough: turn a little about the flange origin; where the anchor goes tells where the
        # line of sight runs (laterally), the nominal part plane tells how deep the anchor is.
        probe = o.view1_pose @ geometry.rotation_about_point(np.zeros(3), axis, PROBE_ANGLE_RAD)
        self.move_to(probe, "the virtual-TCP probe turn")
        e = self.look("the anchor feature", predicted=o.target_px,
                      gate_px=self.probe_gate()) - o.target_px
        lateral = steps.vtcp_lateral_from_rotation(self.anchor_obs[0][0].offset_px, e,
                                                   PROBE_ANGLE_RAD, o.scale_px_per_mm)
        self._add_anchor(probe, e, view=1)
        prior = (self._depth_on_nominal_plane(o, lateral), DEPTH_PRIOR_SIGMA_MM)
        anchor, vtcp, _ = self._solve_anchor(o.camera, prior)
        # Turn about the line of sight, then back to view 1; each pose is where the current
        # estimate puts the anchor on the target pixel, so every image measures the estimate's
        # error (small offsets, where the local model is exact).
        view1_R = o.view1_pose[:3, :3].copy()
        gate = servo_gate_px(o.scale_px_per_mm, p.feature_gate_mm)
        # (Not back to view 1 afterwards: step C goes to view 2 from the turned pose, which
        # saves a 90 deg move; the first image already is the anchor at view 1.)
        for angle in (p.vtcp_rotation_rad,):
            r = view1_R @ geometry.axis_angle_to_matrix(axis, angle)
            target = geometry.make_transform(r, anchor - r @ vtcp)
            self.move_to(target, "a virtual-TCP turn")
            predicted = o.target_px + self._model_offset(o.camera, target, vtcp, anchor)
            e = self.look("the anchor feature", predicted=predicted, gate_px=gate) - o.target_px
            self._add_anchor(target, e, view=1)
            anchor, vtcp, rms = self._solve_anchor(o.camera, prior)
        return VirtualTcpResult(vtcp, anchor, rms, view1_R, prior)

    def _depth_on_nominal_plane(self, o: OrientationResult, lateral: np.ndarray) -> float:
        """The anchor's depth along the line of sight if it lies in the nominal part plane: a
        prior until the tilted view measures it."""
        nominal = self.wobj.nominal_base_T_wobj
        depth = steps.depth_on_plane(o.view1_pose, o.flange_R_camera, lateral,
                                     nominal[:3, 3], nominal[:3, 2])
        if depth is None:
            raise self.fail("the line of sight is nearly parallel to the nominal part plane")
        return depth

    def _add_anchor(self, pose: np.ndarray, offset: np.ndarray, view: int) -> None:
        self.anchor_obs.append((steps.Observation(pose.copy(), np.asarray(offset, dtype=float)),
                                view))

    def _solve_anchor(self, cam: steps.LocalCamera, prior: tuple[float, float]):
        """(anchor base position, virtual TCP, rms px) from every image of the anchor."""
        obs = [o for o, _ in self.anchor_obs]
        return steps.solve_feature_and_vtcp(obs, cam, prior,
                                            weights=offset_weights([o.offset_px for o in obs]))

    @staticmethod
    def _model_offset(cam: steps.LocalCamera, pose: np.ndarray, vtcp: np.ndarray,
                      base_point: np.ndarray) -> np.ndarray:
        j = steps.point_jacobian(pose[:3, :3], cam)
        return j @ (base_point - geometry.transform_points(pose, vtcp))

    # --- C --------------------------------------------------------------------------------
    def second_view(self, o: OrientationResult, b: VirtualTcpResult) -> SecondViewResult:
        p = self.params
        self.progress(PROGRESS[CalState.SECOND_VIEW], "second view")
        self.model = CameraModel(o.target_px, o.scale_px_per_mm, o.flange_R_camera, o.camera,
                                 b.flange_p_vtcp, b.view1_base_R_flange, np.eye(4), o.depth_mm)
        self._choose_second_view()
        try:
            target = self.model.pose_for(b.base_p_anchor, 2)
            self.move_to(target, "the second view")
        except UnreachableError as err:
            log.info("view 2 out of reach from the turned pose (%s); going through view 1", err)
            self.move_to(self.model.pose_for(b.base_p_anchor, 1), "back to view 1")
            target = self._move_in_view(lambda: self.model.pose_for(b.base_p_anchor, 2), 2,
                                        "the second view")
        gate = SECOND_VIEW_GATE_FACTOR * servo_gate_px(o.scale_px_per_mm, p.feature_gate_mm)
        predicted = o.target_px + self._model_offset(o.camera, target, b.flange_p_vtcp,
                                                     b.base_p_anchor)
        e = self.look("the anchor feature", predicted=predicted, gate_px=gate) - o.target_px
        self._add_anchor(target, e, view=2)
        anchor, vtcp, _ = self._solve_anchor(o.camera, (b.depth_prior[0], DEPTH_PRIOR_LOOSE_MM))
        # The same view geometry about the better TCP.
        self.view2_options = [steps.rotation_about_new_point(g, vtcp) for g in self.view2_options]
        self.model = dataclasses.replace(self.model, flange_p_vtcp=vtcp,
                                         flange_T_view2=self.view2_options[0])
        self.view = 2
        return SecondViewResult(self.model.flange_T_view2, vtcp, anchor,
                                self._identify_anchor(o, anchor))

    def _choose_second_view(self) -> None:
        p, m = self.params, self.model
        self.view2_options = steps.second_view_candidates(
            m.flange_p_vtcp, m.flange_R_camera, m.view1_base_R_flange,
            self.wobj.nominal_base_T_wobj[:3, 2], p.second_view_tilt_rad, p.max_view_angle_rad)
        if not self.view2_options:
            raise self.fail("no second view sees the part plane within max_view_angle")
        self.model = dataclasses.replace(m, flange_T_view2=self.view2_options[0])

    def _move_in_view(self, make_target, view: int, purpose: str) -> np.ndarray:
        """Move to ``make_target()``; when a view-2 pose is out of reach, take the next view-2
        candidate (observations taken so far stay valid: any orientation is), going through
        view 1 so that no single move swings through two tilts."""
        while True:
            target = make_target()
            try:
                self.move_to(target, purpose)
                return target
            except UnreachableError as err:
                if view != 2 or len(self.view2_options) < 2:
                    raise self.fail(f"{purpose} is out of the robot's reach: {err}") from err
                log.info("view 2 out of reach (%s); trying the next second view", err)
                self.view2_options.pop(0)
                view1 = self._view1_twin(target)
                self.model = dataclasses.replace(self.model,
                                                 flange_T_view2=self.view2_options[0])
            if self._is_view2(self.pose):
                try:
                    self.move_to(view1, f"{purpose} (via view 1)")
                except UnreachableError as err:
                    raise self.fail(f"{purpose} is out of the robot's reach: {err}") from err

    def _is_view2(self, pose: np.ndarray) -> bool:
        return geometry.rotation_between(
            pose, geometry.make_transform(self.model.view1_base_R_flange)) > VIEW_MATCH_RAD

    def _view1_twin(self, view2_pose: np.ndarray) -> np.ndarray:
        """The view-1 pose with the virtual TCP where ``view2_pose`` has it."""
        return self.model.pose_for(
            geometry.transform_points(view2_pose, self.model.flange_p_vtcp), 1)

    def _identify_anchor(self, o: OrientationResult, anchor: np.ndarray) -> str | None:
        """Which designated point the anchor is: the one whose nominal position it is within
        the prediction radius of, provided no other cusp of the first image is too (a rival's
        position from its image offset, at the anchor's depth). None: measure every point."""
        p, nominal = self.params, self.wobj.nominal_base_T_wobj
        base_R_camera = o.view1_pose[:3, :3] @ o.flange_R_camera
        rivals = [anchor + base_R_camera[:, :2] @ ((px - o.target_px) / o.scale_px_per_mm)
                  for px in o.other_cusps_px]
        fits = []
        for point in self.wobj.points:
            where = geometry.transform_points(nominal, point.nominal_mm)
            radius = min(ANCHOR_IDENTITY_MM, identity.prediction_radius_mm(
                point.nominal_mm, [], p.nominal_error_mm, p.nominal_error_rad, p.nominal_tilt_rad))
            if np.linalg.norm(anchor - where) <= radius:
                close = [float(np.linalg.norm(r - anchor)) for r in rivals
                         if np.linalg.norm(r - where) <= radius]
                if close:
                    log.info("the anchor may be %s, but a second cusp %.0f mm away may be too: "
                             "measuring every point", point.name, min(close))
                    return None
                fits.append(point.name)
        return fits[0] if len(fits) == 1 else None

    def use_cached_camera(self) -> CameraModel:
        """Steps A-C from a cached camera calibration. View 1 takes the search pose's orientation,
        else the one the calibration was measured in (any orientation works, the TCP is in the
        flange; the same one makes runs comparable)."""
        cal = self.cached
        flange_R_camera = np.asarray(cal.flange_R_camera, dtype=float)
        scale = float(cal.scale_px_per_mm)
        depth_mm = cal.quality.get("depth_mm") or None
        self.image_size = tuple(cal.image_size)
        cam = (steps.LocalCamera.from_rotation(flange_R_camera, scale, depth_mm)
               if cal.jacobian_px_per_mm is None else
               steps.LocalCamera(np.asarray(cal.jacobian_px_per_mm, dtype=float),
                                 flange_R_camera[:, 2].copy(), depth_mm))
        if self.wobj.search_pose is not None:
            self.move_to(self.wobj.search_pose, "the search pose")
            view1_R = self.pose[:3, :3].copy()
        else:
            self.current_pose()
            view1_R = (self.pose[:3, :3].copy() if cal.view1_base_R_flange is None else
                       np.asarray(cal.view1_base_R_flange, dtype=float))
        self.start_pose = self.pose.copy()
        self.model = CameraModel(np.asarray(cal.target_px, dtype=float), scale, flange_R_camera,
                                 cam, np.asarray(cal.flange_p_vtcp, dtype=float), view1_R,
                                 np.eye(4), depth_mm)
        self._choose_second_view()
        here = geometry.make_transform(self.pose[:3, :3])
        self.view = min((1, 2), key=lambda v: geometry.rotation_between(
            here, geometry.make_transform(self.model.view_R(v))))     # start in the nearer view
        return self.model

    def _move_in_steps(self, target: np.ndarray, purpose: str) -> None:
        """A straight move cut into pieces the safety gate's maximum step allows."""
        limits = self.robot.gate.limits
        start = self.pose.copy()
        dist, ang = geometry.pose_distance(start, target)
        n = max(1, math.ceil(max(dist / (0.9 * limits.max_step_mm),
                                 ang / (0.9 * limits.max_step_rad))))
        turn = geometry.matrix_to_rotvec(start[:3, :3].T @ target[:3, :3])
        for k in range(1, n + 1):
            t = k / n
            r = start[:3, :3] @ geometry.rotvec_to_matrix(t * turn)
            self.move_to(geometry.make_transform(r, start[:3, 3] + t * (target[:3, 3] -
                                                                        start[:3, 3])), purpose)

    def check_camera(self) -> CameraCheck:
        """Does the cached model still predict what the camera sees? With the last point (or
        any cusp) centred on the target pixel, turn about the line of sight through the virtual
        TCP: a point on the line of sight stays on it at any depth, so the cusp stays on the
        target pixel unless the line has moved in the flange (a bumped camera; a roll about the
        line itself, or a shift along it, moves nothing that matters). Done after the points,
        where the robot already is: one move."""
        m, p = self.model, self.params
        e = self.look("a cusp for the camera check", predicted=m.target_px,
                      gate_px=servo_gate_px(m.scale_px_per_mm, p.feature_gate_mm)) - m.target_px
        for _ in range(CAMERA_CHECK_CENTRING_MOVES):
            if np.linalg.norm(e) < p.servo_tolerance_px:
                break
            target = self.pose.copy()
            target[:3, 3] += self.pose[:3, :3] @ np.linalg.pinv(m.camera.jacobian) @ e
            self.move_to(target, "centring a cusp for the camera check")
            e = self.look("a cusp for the camera check", predicted=m.target_px,
                          gate_px=servo_gate_px(m.scale_px_per_mm, p.feature_gate_mm)) - m.target_px
        start, turn = self.pose.copy(), CAMERA_CHECK_TURN_RAD
        for angle in (turn, -turn):
            target = start @ geometry.rotation_about_point(m.flange_p_vtcp, m.camera.sight, angle)
            try:
                self.move_to(target, "the camera-check turn")
                turn = angle
                break
            except UnreachableError as err:
                log.info("camera-check turn out of reach (%s); trying the other way", err)
        else:
            raise self.fail("the camera-check turn about the line of sight is out of reach both "
                            "ways; run CAL,n,FULL")
        after = self.look("the cusp after the camera-check turn", predicted=m.target_px,
                          gate_px=servo_gate_px(m.scale_px_per_mm, p.feature_gate_mm)) - m.target_px
        # A cusp at lateral offset q from the cached line L, which is d from the true line:
        # e = s (q - d) before, e' = s (R q - d) after, so e' - R e = s (R - 1) d: zero for any
        # q when d = 0 (R turns image offsets by -turn, as in step B).
        c, si = math.cos(-turn), math.sin(-turn)
        shift = float(np.linalg.norm(after - np.array([[c, -si], [si, c]]) @ e))
        lever = 2.0 * math.sin(abs(turn) / 2.0) * m.scale_px_per_mm     # px per mm of line shift
        sigma_px = math.hypot(DETECTION_FLOOR_PX, p.robot_repeatability_mm * m.scale_px_per_mm)
        vtcp_cov = _vtcp_cov_from(self.cached.quality)
        lateral = 0.0 if vtcp_cov is None else float(math.sqrt(max(0.0, np.trace(
            vtcp_cov) - m.camera.sight @ vtcp_cov @ m.camera.sight) / 2.0))
        limit = max(CAMERA_CHECK_MIN_PX, CAMERA_CHECK_SIGMAS * math.hypot(
            math.sqrt(2.0) * sigma_px, lever * lateral))
        here = geometry.make_transform(self.pose[:3, :3])
        self.view = min((1, 2), key=lambda v: geometry.rotation_between(
            here, geometry.make_transform(self.model.view_R(v))))
        noise = math.hypot(math.sqrt(2.0) * sigma_px, lever * lateral)
        # what two sigma of noise do not explain counts as a real shift of the line
        beyond = math.sqrt(max(0.0, shift ** 2 - (CAMERA_CHECK_NOISE_SIGMAS * noise) ** 2))
        return CameraCheck(shift, limit, abs(turn), beyond / lever)

    # --- D --------------------------------------------------------------------------------
    def _tracks(self) -> list[_PointTrack]:
        """One track per designated point; the anchor's first, with its images near the
        target pixel already in."""
        tracks = [_PointTrack(p) for p in self.wobj.points]
        name = None if self.second is None else self.second.anchor_point
        anchor = next((t for t in tracks if t.point.name == name), None)
        if anchor is not None:
            for obs, view in self.anchor_obs:
                if np.linalg.norm(obs.offset_px) < ANCHOR_REUSE_PX:
                    anchor.observations.append(obs)
                    anchor.views.append(view)
            anchor.estimate = self.second.base_p_anchor.copy()
            tracks.remove(anchor)
            tracks.insert(0, anchor)
        return tracks

    def measure_points(self) -> PointsResult:
        """Each point in turn, nearest first. A point that more than one cusp fits waits until
        the others are measured (their geometry narrows where it can be); when no point can be
        measured unambiguously the run fails naming the first."""
        remaining = self._tracks()
        done: list[_PointTrack] = []
        total = len(remaining)
        waiting: list[tuple[_PointTrack, AmbiguousPoint]] = []
        while remaining:
            track = self._next_track(remaining, done)
            remaining.remove(track)
            self.progress(PROGRESS[CalState.POINTS] + POINTS_PROGRESS_SPAN * len(done) / total,
                          f"point {track.point.name}")
            try:
                self._servo_point(track, done)
            except AmbiguousPoint as err:
                log.info("%s; measuring the other points first", err.reason)
                waiting.append((_PointTrack(track.point), err))
                if not remaining:
                    raise waiting[0][1]  # noqa: B904 (the first failure is the one to report)
                continue
            done.append(track)
            remaining += [t for t, _ in waiting]        # more geometry known: try them again
            waiting = []
        order = {p.name: i for i, p in enumerate(self.wobj.points)}
        done.sort(key=lambda t: order[t.point.name])
        return PointsResult(tuple(t.frozen() for t in done))

    def _next_track(self, remaining: list[_PointTrack], done: list[_PointTrack]) -> _PointTrack:
        if not done and remaining[0].estimate is not None:
            return remaining[0]   # the anchor first: it is almost measured already
        here = geometry.transform_points(self.pose, self.model.flange_p_vtcp)
        return min(remaining, key=lambda t: np.linalg.norm(self._predict_point(t, done) - here))

    def _predict_point(self, track: _PointTrack, done: list[_PointTrack]) -> np.ndarray:
        if track.estimate is not None:
            return track.estimate
        frame = predicted_frame(self.wobj.nominal_base_T_wobj,
                                [t.point.nominal_mm for t in done],
                                [t.estimate for t in done])
        return geometry.transform_points(frame, track.point.nominal_mm)

    def _servo_point(self, track: _PointTrack, done: list[_PointTrack]) -> None:
        p, m = self.params, self.model
        estimate = self._predict_point(track, done)
        predicted = estimate.copy()
        done_cad = [t.point.nominal_mm for t in done]
        radius = identity.prediction_radius_mm(track.point.nominal_mm, done_cad,
                                               p.nominal_error_mm, p.nominal_error_rad,
                                               p.nominal_tilt_rad)
        # when nothing is within the gate, the search widens to the capture range
        capture = max(radius, identity.prediction_radius_mm(track.point.nominal_mm, done_cad,
                                                            p.capture_mm, p.capture_rad,
                                                            p.nominal_tilt_rad))
        good = {1: False, 2: False}
        # A robot that repeats worse than the tolerance could never meet it: stop at a few
        # sigma of what the images show (the least squares, not the stop, gives the point).
        tolerance = max(p.servo_tolerance_px, SERVO_NOISE_FACTOR * self._noise_so_far(done))
        for obs, view in zip(track.observations, track.views):
            if np.linalg.norm(obs.offset_px) < tolerance:
                good[view] = True
        gate = servo_gate_px(m.scale_px_per_mm, p.feature_gate_mm)
        if not track.observations and not done and self.second is None:
            # A cached camera's first point is often in view where the robot starts (the
            # search pose): look before moving, which saves the first move.
            estimate, radius = self._look_from_here(track, estimate, predicted, radius, capture,
                                                    gate, good, tolerance)
        moves = 0
        while not (good[1] and good[2]):
            view = self.view if not good[self.view] else 3 - self.view
            target = self.model.pose_for(estimate, view)
            if moves >= 2 * p.max_servo_moves:
                raise self.fail(f"point {track.point.name} did not converge in {moves} moves")
            # a cusp found by widening the search passed the identity checks: its correction
            # may be as large as the search was wide
            limit = max(p.max_correction_mm, radius)
            if moves and np.linalg.norm(target[:3, 3] - self.pose[:3, 3]) > limit \
                    and view == self.view:
                correction_mm = np.linalg.norm(target[:3, 3] - self.pose[:3, 3])
                raise self.fail(f"a correction of {correction_mm:.1f} "
                                f"mm for point {track.point.name} exceeds max_correction_mm")
            self._move_in_view(lambda: self.model.pose_for(estimate, view),  # noqa: B023 (called now)
                               view, f"point {track.point.name}")
            moves += 1
            self.view = view
            self.stats.servo_iterations += 1
            e, radius = self._look_point(track, done, view, estimate, predicted,
                                         max(radius, gate / m.scale_px_per_mm),
                                         capture if not track.observations else None)
            track.observations.append(steps.Observation(self.pose.copy(), e))
            track.views.append(view)
            if np.linalg.norm(e) < tolerance:
                good[view] = True
            prior = None if (1 in track.views and 2 in track.views) else \
                (estimate, POINT_PRIOR_SIGMA_MM)
            estimate, track.residual_px = steps.triangulate(
                track.observations, m.flange_p_vtcp, m.camera,
                weights=offset_weights([o.offset_px for o in track.observations]), prior=prior)
        track.estimate = estimate

    def _look_from_here(self, track, estimate, predicted, radius, capture, gate, good,
                        tolerance):
        m = self.model
        view = next((v for v in (1, 2) if geometry.rotation_between(
            self.pose, geometry.make_transform(m.view_R(v))) < VIEW_MATCH_RAD), 0)
        try:
            e, radius = self._look_point(track, [], view, estimate, predicted,
                                         max(radius, gate / m.scale_px_per_mm), capture)
        except CalibrationError as err:
            log.info("point %s not measured from the start pose (%s)", track.point.name,
                     err.reason)
            return estimate, radius
        # It steers the first move only: far from the target pixel the affine model is too
        # rough for the point's least squares (and for the noise estimate).
        estimate, _ = steps.triangulate([steps.Observation(self.pose.copy(), e)],
                                        m.flange_p_vtcp, m.camera,
                                        prior=(estimate, POINT_PRIOR_SIGMA_MM))
        return estimate, radius

    def _look_point(self, track: _PointTrack, done: list[_PointTrack], view: int,
                    estimate: np.ndarray, predicted: np.ndarray, radius_mm: float,
                    capture_mm: float | None):
        """Grab a frame, detect every cusp that could be the point, keep the one that is (see
        wocfd.calibration.identity); its offset from the target pixel (px) and the gate (mm)
        it was found in. With ``capture_mm``, a frame with nothing within the gate is searched
        again, in widening steps up to the capture range (the identity checks still apply).

        :raises AmbiguousPoint: when more than one cusp fits
        :raises CalibrationError: when none does, naming why the nearest does not"""
        m = self.model
        frame = self.grab()
        w1 = time.perf_counter()
        chosen = None
        try:
            while True:
                half = radius_mm * m.scale_px_per_mm + ROI_LEG_MARGIN_PX
                u, v = m.target_px
                roi = (int(math.floor(u - half)), int(math.floor(v - half)),
                       int(2 * half) + 1, int(2 * half) + 1)
                found = self.detect(frame.image, roi)
                try:
                    chosen, offset = self._choose(track, done, view, found, estimate, predicted,
                                                  radius_mm)
                    break
                except _NothingNear:
                    if capture_mm is None or radius_mm >= capture_mm:
                        raise
                    radius_mm = min(capture_mm, SEARCH_WIDENING * radius_mm)
                    log.info("nothing fits point %s near its prediction; searching %.0f mm "
                             "around it", track.point.name, radius_mm)
        finally:
            self.stats.vision_time_s += time.perf_counter() - w1
            self.stats.images += 1
            self._notify("on_image", frame.image, frame.stamp, chosen,
                         f"point {track.point.name}")
        seen, ref = Appearance.of(chosen), track.appearance.get(view)
        if ref is None or seen.min_leg_px > ref.min_leg_px:      # keep the best-measured look
            track.appearance[view] = seen
        return offset, radius_mm

    def _choose(self, track: _PointTrack, done: list[_PointTrack], view: int, found,
                estimate: np.ndarray, predicted: np.ndarray, radius_mm: float):
        m, name = self.model, track.point.name
        measured = [(t.point.name, t.point.nominal_mm, t.estimate) for t in done]
        noise = self._noise_so_far(done)
        fits, rejected = [], []
        for det in found:
            e = np.array([det.u, det.v]) - m.target_px
            obs = track.observations + [steps.Observation(self.pose.copy(), e)]
            both = {1, 2} <= set(track.views) | {view}
            x, _ = steps.triangulate(obs, m.flange_p_vtcp, m.camera,
                                     weights=offset_weights([o.offset_px for o in obs]),
                                     prior=None if both else (estimate, POINT_PRIOR_SIGMA_MM))
            why = []
            d_pred = float(np.linalg.norm(x - predicted))
            # once a cusp was taken, its rays decide; the gate only keeps far cusps out (a
            # single view's depth is the prediction's, so its distance may still grow a little)
            gate = radius_mm * (LATER_GATE_SLACK if track.observations else 1.0)
            if d_pred > gate:
                why.append(f"{d_pred:.1f} mm from where {name} is predicted (gate "
                           f"{gate:.1f} mm)")
            if track.observations:
                j = steps.point_jacobian(self.pose[:3, :3], m.camera)
                ray = float(np.linalg.norm(
                    j @ (x - geometry.transform_points(self.pose, m.flange_p_vtcp)) - e))
                limit = identity.RAY_FIT_PX + identity.RAY_FIT_NOISE_FACTOR * noise + \
                    identity.RAY_FIT_FRACTION * float(np.linalg.norm(e))
                if ray > limit:
                    why.append(f"off the rays of {name}'s earlier images by {ray:.1f} px")
            slack = (identity.TWO_VIEW_DISTANCE_SLACK_MM if both else
                     identity.SINGLE_VIEW_DISTANCE_SLACK_MM +
                     identity.SINGLE_VIEW_DISTANCE_FRACTION * radius_mm) + \
                identity.DISTANCE_NOISE_FACTOR * noise / m.scale_px_per_mm
            misfit, other = identity.distance_misfit_mm(x, track.point.nominal_mm, measured)
            if misfit > slack:
                why.append(f"its distance to {other} is {misfit:.1f} mm off the part's (either "
                           f"that is not {name} or the cusp measured as {other} is not {other})")
            ref = track.appearance.get(view)
            if ref is not None and not ref.matches(Appearance.of(det)):
                d_open, d_bis = ref.misfit(Appearance.of(det))
                why.append(f"it looks different (opening {math.degrees(d_open):.0f} deg, "
                           f"bisector {math.degrees(d_bis):.0f} deg off)")
            (rejected if why else fits).append((det, e, x, why))
        if len(fits) > 1:
            fits.sort(key=lambda c: float(np.linalg.norm(c[2] - predicted)))
            raise AmbiguousPoint(self.machine.state.value, name,
                                 float(np.linalg.norm(fits[1][2] - fits[0][2])))
        if not fits:
            if not rejected:
                raise _NothingNear(self.machine.state.value,
                                   f"feature lost while looking for point {name} in view {view}: "
                                   f"no cusp within {radius_mm:.0f} mm of where it is predicted")
            det, e, x, why = min(rejected, key=lambda c: float(np.linalg.norm(c[2] - predicted)))
            message = f"no cusp fits point {name}: the nearest of {len(found)} is " + "; ".join(why)
            if all(len(ws) == 1 and ws[0].endswith(" mm)") and "(gate " in ws[0]
                   for _, _, _, ws in rejected):
                raise _NothingNear(self.machine.state.value, message)
            raise self.fail(message)
        det, e, _, _ = fits[0]
        return det, e

    # --- E --------------------------------------------------------------------------------
    def fit_frame(self) -> CalibrationResult:
        """The frame, its consistency with the part, its 95 % bound from this run's evidence,
        and the acceptance gates.

        :raises CalibrationError: the points do not fit the part's geometry, or the result
            misses a gate (the numbers are in the message)"""
        p, m = self.params, self.model
        points = self.points.points
        names = [t.point.name for t in points]
        nominal = np.array([t.point.nominal_mm for t in points])
        measured = np.array([t.estimate for t in points])
        three = len(points) == 3
        frame, residuals = steps.fit_work_object_frame(nominal, measured, three)
        res = np.linalg.norm(residuals, axis=1)
        noise = self._pixel_noise(points)
        bound = frame_bound(names, nominal, measured, [list(t.observations) for t in points],
                            m.camera, noise, self._vtcp_covariance, p,
                            anchor_observations=[o for o, _ in self.anchor_obs]
                            if self.second is not None else (),
                            reference_R=m.view1_base_R_flange)
        consistency, vtcp_cov, sigma = bound.consistency, bound.vtcp_covariance, bound.sigma_px
        if not consistency.ok:
            raise self.fail(self._inconsistency_message(consistency))
        unc_mm, unc_rad, inflation = bound.uncertainty_mm, bound.uncertainty_rad, bound.inflation
        residual_mm = float(np.sqrt(np.mean(res ** 2))) if not three else 0.0
        cal = CameraCalibration(
            flange_R_camera=m.flange_R_camera, scale_px_per_mm=m.scale_px_per_mm,
            flange_p_vtcp=m.flange_p_vtcp, flange_T_view2=m.flange_T_view2,
            jacobian_px_per_mm=m.camera.jacobian, view1_base_R_flange=m.view1_base_R_flange,
            target_px=(float(m.target_px[0]), float(m.target_px[1])),
            image_size=tuple(int(v) for v in self.image_size),
            quality={"depth_mm": float(m.depth_mm or 0.0), **_vtcp_cov_keys(vtcp_cov)})
        evidence = {"pixel_sigma_px": noise["sigma_px"], "pixel_sigma_seen_px": noise["seen_px"],
                   "pixel_sigma_prior_px": noise["prior_px"], "residual_dof": noise["dof"],
                   "pixel_sigma_frame_px": sigma,
                   "vtcp_sigma_mm": float(math.sqrt(max(0.0, np.trace(vtcp_cov)))),
                   "consistency_statistic": consistency.statistic,
                   "consistency_threshold": consistency.threshold,
                   "distance_misfit_mm": consistency.misfit_mm, "inflation": inflation}
        result = CalibrationResult(
            work_object=self.wobj.name, base_T_wobj=frame,
            points_mm={t.point.name: t.estimate for t in points},
            residuals_mm={t.point.name: float(r) for t, r in zip(points, res)},
            residual_mm=residual_mm, uncertainty_mm=unc_mm, uncertainty_rad=unc_rad,
            stats=self.stats, camera_calibration=cal, evidence=evidence,
            camera_steps_run=self.second is not None)
        self._check_gates(result)
        return result

    def _noise_so_far(self, done: list[_PointTrack]) -> float:
        """The per-image noise (px) the images so far show, at least the configured prior."""
        measured = [t.frozen() for t in done if len(t.observations) >= 2]
        return self._pixel_noise(measured)["sigma_px"]

    def _pixel_noise(self, points) -> dict[str, float]:
        """:func:`pixel_noise` of this run's points and (after the camera steps) its anchor."""
        m = self.model
        anchor = None if self.second is None else \
            ([o for o, _ in self.anchor_obs], self.second.base_p_anchor)
        return pixel_noise([(list(t.observations), t.estimate) for t in points], anchor,
                           m.camera, m.flange_p_vtcp,
                           self.params.robot_repeatability_mm * m.scale_px_per_mm)

    def _vtcp_covariance(self, sigma_px: float) -> np.ndarray:
        """The virtual TCP's covariance (flange, mm^2): from this run's anchor images, or the
        one the cached camera calibration recorded (scaled to this run's noise)."""
        m = self.model
        if self.second is not None:
            obs = [o for o, _ in self.anchor_obs]
            return steps.vtcp_covariance(obs, m.camera, DEPTH_PRIOR_LOOSE_MM, unit_weights(obs),
                                         sigma_px)
        cached = _vtcp_cov_from(self.cached.quality if self.cached is not None else {})
        if cached is None:
            cached = (CACHED_VTCP_SIGMA_MM ** 2) * np.eye(3)
        if self.camera_check is not None:       # what the check saw the line move, sideways
            # the shift measured is a length in the plane across the line of sight: half its
            # square per lateral axis (the whole square on each doubled it, and a check whose
            # two images happened to disagree by chance refused a good run at 0.31 mm)
            sight = m.camera.sight
            cached = cached + 0.5 * self.camera_check.line_shift_mm ** 2 * (
                np.eye(3) - np.outer(sight, sight))
        return cached

    def _inconsistency_message(self, c: identity.Consistency) -> str:
        a, b = c.worst_pair
        who = (f"point {c.suspect} does not fit the others" if c.suspect is not None else
               "one of them is not the designated point, or the part differs from its drawing")
        return (f"the measured points do not fit the part: the distance {a}-{b} is "
                f"{c.misfit_mm:.2f} mm off the CAD distance (test {c.statistic:.1f} > "
                f"{c.threshold:.1f} at significance {self.params.consistency_significance:g}, "
                f"floor {self.params.consistency_floor_mm:.2f} mm); {who}")

    def _check_gates(self, result: CalibrationResult) -> None:
        gates = self.params.accept
        unc_mm, unc_rad, residual_mm = result.uncertainty_mm, result.uncertainty_rad, \
            result.residual_mm
        n = len(result.points_mm)
        missed = []
        if unc_mm > gates.max_uncertainty_mm:
            missed.append(f"uncertainty {unc_mm:.3f} mm > {gates.max_uncertainty_mm:.3f} mm "
                          "(accept.max_uncertainty_mm)")
        if unc_rad > gates.max_uncertainty_rad:
            missed.append(f"uncertainty {math.degrees(unc_rad):.4f} deg > "
                          f"{math.degrees(gates.max_uncertainty_rad):.4f} deg "
                          "(accept.max_uncertainty_deg)")
        if n > 3 and residual_mm > gates.max_residual_mm:
            missed.append(f"residual {residual_mm:.3f} mm > {gates.max_residual_mm:.3f} mm "
                          "(accept.max_residual_mm)")
        if missed:
            raise GateRefusal(self.machine.state.value,
                              "the result misses the acceptance gates: " + "; ".join(missed) +
                              "; the stored result is kept", result)


def pixel_noise(points, anchor, camera: steps.LocalCamera, flange_p_vtcp: np.ndarray,
                robot_px: float) -> dict[str, float]:
    """The per-image noise (px at unit weight) a run's images show: the pooled least-squares
    residuals of every point (``points``: (observations, estimate) each) and of the anchor
    (``anchor``: (observations, estimate) or None), or the configured robot repeatability seen
    in the image (``robot_px``) plus the detector's floor, whichever is larger. ``chi2`` and
    ``dof`` are the pooled sum and its degrees of freedom."""
    chi2, dof = 0.0, 0
    for obs, estimate in points:
        r = steps.observation_residuals(obs, flange_p_vtcp, camera, estimate)
        # weighted: far from the target pixel a residual is mostly the affine model's error
        chi2 += float(np.sum((unit_weights(obs)[:, None] * r) ** 2))
        dof += 2 * len(obs) - 3
    if anchor is not None:
        obs, estimate = anchor
        r = steps.observation_residuals(obs, flange_p_vtcp, camera, estimate)
        chi2 += float(np.sum((unit_weights(obs)[:, None] * r) ** 2))
        dof += 2 * len(obs) - 5           # X and I, less the exact depth-match row
    seen = steps.pooled_noise(chi2, dof, 0.0, NOISE_CONFIDENCE)
    prior = math.hypot(DETECTION_FLOOR_PX, robot_px)
    return {"sigma_px": max(seen, prior), "seen_px": seen, "prior_px": prior,
            "dof": float(dof), "chi2": chi2}


@dataclass(frozen=True, eq=False)
class FrameBound:
    """:func:`frame_bound`'s outcome: the 95 % bound, the consistency test, the per-image
    noise the bound used (px) and its ratio squared to the images' own estimate
    (``inflation``), and the virtual TCP's covariance at that noise."""

    uncertainty_mm: float
    uncertainty_rad: float
    consistency: identity.Consistency
    sigma_px: float
    inflation: float
    vtcp_covariance: np.ndarray


def frame_bound(names, nominal: np.ndarray, measured: np.ndarray, observations,
                camera: steps.LocalCamera, noise: dict[str, float], vtcp_covariance,
                params: CalibrationParams, samples: int = UNCERTAINTY_SAMPLES,
                seed: int = 0, anchor_observations=(),
                reference_R: np.ndarray | None = None) -> FrameBound:
    """The geometric consistency test and the frame's 95 % bound from a run's evidence:
    ``observations`` (each point's images), ``noise`` (:func:`pixel_noise`) and
    ``vtcp_covariance(sigma_px)`` (the virtual TCP's covariance at a per-image noise). The bound
    is computed even when the test fails (the caller refuses). With ``arm_accuracy_mm`` and
    ``reference_R`` (view 1's orientation), an arm error per flange orientation
    (:func:`steps.arm_error_gains`, through ``anchor_observations`` too) joins the common
    errors; the returned virtual-TCP covariance includes its part (a cached run inherits it)."""
    three = len(measured) == 3
    _, residuals = steps.fit_work_object_frame(nominal, measured, three)
    infos = [steps.point_information(obs, camera, unit_weights(obs)) for obs in observations]
    covs = [noise["sigma_px"] ** 2 * cov for cov, _ in infos]
    consistency = identity.check_consistency(names, nominal, measured, covs,
                                             params.consistency_significance,
                                             params.consistency_floor_mm)
    # The frame's residuals (the distances' misfits; with four points or more the Kabsch
    # residuals, which contain them) are more samples of the same per-image noise: pooled with
    # the images' residuals, not a factor max(1, chi2 / dof) on top (from 3 degrees of freedom
    # that factor is above 1 in half the runs by chance alone: it widened the bounds it touched)
    if three:
        misfit, misfit_dof = consistency.raw_statistic, consistency.pairs
    else:
        misfit = sum(float(r @ np.linalg.solve(c, r)) for r, c in zip(residuals, covs))
        misfit_dof = 3 * len(measured) - 6
    shared = [g for _, g in infos]
    arm, arm_chi2 = params.arm_accuracy_mm, 0.0
    if arm > 0.0 and reference_R is not None:
        anchor = list(anchor_observations)
        arm_gains, vtcp_gain, response = steps.arm_error_gains(
            anchor, unit_weights(anchor) if anchor else np.zeros(0), list(observations),
            [unit_weights(obs) for obs in observations], camera, reference_R,
            DEPTH_PRIOR_LOOSE_MM)
        arm_chi2 = arm ** 2 * response      # what the arm's error adds to the residuals
    sigma = steps.pooled_noise(max(0.0, noise["chi2"] - arm_chi2) +
                               misfit * noise["sigma_px"] ** 2,
                               int(noise["dof"]) + misfit_dof, noise["prior_px"],
                               NOISE_CONFIDENCE)
    inflation = (sigma / noise["sigma_px"]) ** 2
    vtcp_cov = shared_cov = vtcp_covariance(sigma)
    if arm > 0.0 and reference_R is not None:
        m = vtcp_gain.shape[1]
        shared = [np.hstack([g, a]) for g, a in zip(shared, arm_gains)]
        shared_cov = np.zeros((3 + m, 3 + m))
        shared_cov[:3, :3] = vtcp_cov
        shared_cov[3:, 3:] = arm ** 2 * np.eye(m)
        vtcp_cov = vtcp_cov + arm ** 2 * vtcp_gain @ vtcp_gain.T
    unc_mm, unc_rad = steps.frame_uncertainty(
        nominal, measured, [inflation * c for c in covs], three, samples=samples, seed=seed,
        shared=shared, shared_covariance=shared_cov)
    return FrameBound(unc_mm, unc_rad, consistency, sigma, inflation, vtcp_cov)


def unit_weights(observations) -> np.ndarray:
    """:func:`offset_weights` scaled to 1 for an image at the target pixel."""
    return offset_weights([o.offset_px for o in observations]) * WEIGHT_PIXEL_SIGMA_PX


def _vtcp_cov_keys(cov: np.ndarray) -> dict[str, float]:
    return {f"vtcp_cov_{i}{j}": float(cov[i, j]) for i in range(3) for j in range(3)}


def _vtcp_cov_from(quality) -> np.ndarray | None:
    try:
        return np.array([[float(quality[f"vtcp_cov_{i}{j}"]) for j in range(3)]
                         for i in range(3)])
    except KeyError:
        return None
