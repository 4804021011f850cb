"""What a calibration takes and gives: work-object specification, parameters, the cached camera
calibration, the result and the observer that sees every step. Plain data, no I/O."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Literal, Protocol

import numpy as np

#: Roles of the three points that define a frame (paper II-E), in this order.
FRAME_ROLES = ("origin", "x_axis", "xy_plane")


@dataclass(frozen=True)
class DesignatedPoint:
    """A feature on the part: ``role`` is origin, x_axis, xy_plane or extra; ``nominal_mm`` its
    CAD coordinates in the work-object frame."""

    role: str
    name: str
    nominal_mm: np.ndarray

    def __post_init__(self):
        object.__setattr__(self, "nominal_mm", np.asarray(self.nominal_mm, dtype=float).reshape(3))


@dataclass(frozen=True)
class WorkObjectSpec:
    """A work object as the integrator knows it.

    :param nominal_base_T_wobj: where the part nominally is (mm); the calibration starts here
    :param points: the designated points, the three frame roles first, then any extras
    :param search_pose: a ``base_T_flange`` from which the first point is in view; ``None`` means
        the robot's pose when the calibration starts
    :param standoff_mm: with no search pose and no cusp in view at the start, the flange moves
        this far above the nominal origin along its own axis and looks again
    """

    id: int
    name: str
    nominal_base_T_wobj: np.ndarray
    points: tuple[DesignatedPoint, ...]
    search_pose: np.ndarray | None = None
    standoff_mm: float = 250.0

    def __post_init__(self):
        roles = [p.role for p in self.points[:3]]
        if roles != list(FRAME_ROLES):
            raise ValueError(f"the first three points must be {', '.join(FRAME_ROLES)}, "
                             f"got {roles}")
        if any(p.role != "extra" for p in self.points[3:]):
            raise ValueError("points after the first three must have the role 'extra'")
        names = [p.name for p in self.points]
        if len(set(names)) != len(names):
            raise ValueError(f"designated point names repeat: {names}")

    def point(self, role: str) -> DesignatedPoint:
        return next(p for p in self.points if p.role == role)


@dataclass(frozen=True)
class AcceptanceGates:
    """What a result must meet to replace the stored one (defaults: what a machining cell
    accepts for a fixture frame). Angles in radians (``max_uncertainty_deg`` in a config)."""

    #: the 95 % bound of the frame's position
    max_uncertainty_mm: float = 0.3
    #: the 95 % bound of the frame's orientation
    max_uncertainty_rad: float = math.radians(0.15)
    #: the rms residual of the points against the fitted frame (four or more points)
    max_residual_mm: float = 0.3

    def __post_init__(self):
        for name in ("max_uncertainty_mm", "max_uncertainty_rad", "max_residual_mm"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")


@dataclass(frozen=True)
class CalibrationParams:
    """Tuning of the calibration. Defaults are what the benchmark in docs/benchmarks.md measured.

    Lengths in mm, angles in radians (a config writes ``*_deg`` keys)."""

    method: Literal["improved", "paper"] = "improved"
    #: the image pixel whose line of sight carries the virtual TCP; None = wherever the anchor
    #: cusp is in the first image (saves centring moves; any pixel works)
    target_px: tuple[float, float] | None = None
    #: translation of each camera-orientation move (step A), +- along base x, y and z (15 mm:
    #: the same accuracy as 20 on the benchmark, 0.25 s less robot time)
    orientation_step_mm: float = 15.0
    #: rotation about the line of sight used to find the virtual TCP (step B); 60 deg measures
    #: the line 1.4x less precisely than 90 deg and saves about 1 s (docs/benchmarks.md)
    vtcp_rotation_rad: float = math.radians(60.0)
    #: tilt between the two views (step C); 40 deg: 12 % less depth precision than 45, 0.3 s
    #: less robot time, within the accuracy targets (docs/benchmarks.md)
    second_view_tilt_rad: float = math.radians(40.0)
    #: view 2 must see the part plane within this angle of its normal
    max_view_angle_rad: float = math.radians(55.0)
    #: a view counts as centred when the feature is this close to the target pixel
    servo_tolerance_px: float = 1.0
    #: servo moves allowed per view of one point before the step fails
    max_servo_moves: int = 8
    #: a correction computed from an image never moves the flange further than this
    max_correction_mm: float = 25.0
    #: speeds of calibration moves; None = the safety limit
    speed_mm_s: float | None = None
    speed_rad_s: float | None = None
    #: how far (mm at the part) a detection may lie from its prediction and still be the
    #: intended feature, at least
    feature_gate_mm: float = 20.0
    #: how far the nominal pose may be from the real one (position, rotation) and how far the
    #: part may be tilted out of its nominal plane: the identity gates follow from these
    nominal_error_mm: float = 25.0
    nominal_error_rad: float = math.radians(8.0)
    nominal_tilt_rad: float = math.radians(3.0)
    #: where nothing is found within those, the search widens up to this capture range
    capture_mm: float = 50.0
    capture_rad: float = math.radians(15.0)
    #: geometric consistency: significance of the test on the points' distances, and a misfit
    #: (mm) always accepted (a part may differ from its drawing by that much)
    consistency_significance: float = 0.001
    consistency_floor_mm: float = 0.2
    #: the robot's repeatability (mm, 1 sigma per axis): the uncertainty uses this or what the
    #: run's own images show, whichever is larger
    robot_repeatability_mm: float = 0.02
    #: how far (mm, 1 sigma per axis) the arm's own error differs between two flange
    #: orientations of one run (view 1, view 2, the virtual-TCP turn): what its absolute
    #: accuracy varies by over 40-60 deg of reorientation. The run's residuals cannot show it
    #: (it moves every point of a view alike); 0 = an arm without it
    arm_accuracy_mm: float = 0.0
    #: a result is accepted only within these (``accept:`` in the config)
    accept: AcceptanceGates = field(default_factory=lambda: AcceptanceGates())

    def __post_init__(self):
        if not 0.0 < self.consistency_significance < 0.5:
            raise ValueError("consistency_significance must be between 0 and 0.5, got "
                             f"{self.consistency_significance}")
        for name in ("nominal_error_mm", "consistency_floor_mm", "robot_repeatability_mm",
                     "arm_accuracy_mm"):
            if getattr(self, name) < 0.0:
                raise ValueError(f"{name} must not be negative, got {getattr(self, name)}")


@dataclass
class CameraCalibration:
    """Result of steps A-C, cached per robot and camera mounting and reused until recalibrated.

    :param flange_R_camera: camera orientation in the flange frame (ray of the target pixel = z)
    :param scale_px_per_mm: image scale at the virtual TCP's depth
    :param flange_p_vtcp: the virtual TCP I in the flange frame (mm), on the line of sight
    :param flange_T_view2: flange motion from view 1 to view 2 (fixes I)
    :param target_px: the image pixel the line of sight belongs to
    :param jacobian_px_per_mm: the measured local image map (2x3, flange frame) at the target
        pixel; None = scale times the camera's x and y axes
    :param view1_base_R_flange: the flange orientation of view 1 when this was measured, reused
        by later runs so that every run sees the part the same way
    """

    flange_R_camera: np.ndarray
    scale_px_per_mm: float
    flange_p_vtcp: np.ndarray
    flange_T_view2: np.ndarray
    target_px: tuple[float, float]
    image_size: tuple[int, int]
    quality: dict[str, float] = field(default_factory=dict)
    jacobian_px_per_mm: np.ndarray | None = None
    view1_base_R_flange: np.ndarray | None = None

    def to_dict(self) -> dict[str, Any]:
        return {
            "jacobian_px_per_mm": None if self.jacobian_px_per_mm is None else
            np.asarray(self.jacobian_px_per_mm).tolist(),
            "view1_base_R_flange": None if self.view1_base_R_flange is None else
            np.asarray(self.view1_base_R_flange).tolist(),
            "flange_R_camera": np.asarray(self.flange_R_camera).tolist(),
            "scale_px_per_mm": float(self.scale_px_per_mm),
            "flange_p_vtcp": np.asarray(self.flange_p_vtcp).tolist(),
            "flange_T_view2": np.asarray(self.flange_T_view2).tolist(),
            "target_px": list(self.target_px),
            "image_size": list(self.image_size),
            "quality": dict(self.quality),
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> CameraCalibration:
        """:raises KeyError, ValueError: when ``data`` is not a camera calibration"""
        r = np.asarray(data["flange_R_camera"], dtype=float)
        p = np.asarray(data["flange_p_vtcp"], dtype=float)
        g = np.asarray(data["flange_T_view2"], dtype=float)
        j = data.get("jacobian_px_per_mm")
        j = None if j is None else np.asarray(j, dtype=float)
        v = data.get("view1_base_R_flange")
        v = None if v is None else np.asarray(v, dtype=float)
        if r.shape != (3, 3) or p.shape != (3,) or g.shape != (4, 4) or \
                (j is not None and j.shape != (2, 3)) or (v is not None and v.shape != (3, 3)):
            raise ValueError("camera calibration arrays have the wrong shape")
        return cls(r, float(data["scale_px_per_mm"]), p, g,
                   tuple(float(v) for v in data["target_px"]),
                   tuple(int(v) for v in data["image_size"]),
                   {str(k): float(v) for k, v in data.get("quality", {}).items()}, j, v)


@dataclass
class CalibrationStats:
    moves: int = 0
    images: int = 0
    servo_iterations: int = 0
    robot_time_s: float = 0.0
    compute_time_s: float = 0.0
    vision_time_s: float = 0.0

    def to_dict(self) -> dict[str, Any]:
        return {"moves": self.moves, "images": self.images,
                "servo_iterations": self.servo_iterations,
                "robot_time_s": round(self.robot_time_s, 6),
                "compute_time_s": round(self.compute_time_s, 6),
                "vision_time_s": round(self.vision_time_s, 6)}


@dataclass
class CalibrationResult:
    """A finished calibration. ``points_mm`` are the measured designated points (base frame);
    ``residuals_mm`` their distance from the fitted frame; ``base_T_wobj`` in mm."""

    work_object: str
    base_T_wobj: np.ndarray
    points_mm: dict[str, np.ndarray]
    residuals_mm: dict[str, float]
    residual_mm: float
    uncertainty_mm: float
    uncertainty_rad: float
    stats: CalibrationStats
    camera_calibration: CameraCalibration
    transitions: list[tuple[str, str, str]] = field(default_factory=list)
    #: the evidence behind the uncertainty (noise seen, virtual-TCP sigma, consistency test)
    evidence: dict[str, float] = field(default_factory=dict)
    #: the camera steps ran in this run (no cache, or the cached model failed its check)
    camera_steps_run: bool = True

    def to_dict(self) -> dict[str, Any]:
        return {
            "work_object": self.work_object,
            "base_T_wobj": np.asarray(self.base_T_wobj).tolist(),
            "points_mm": {k: np.asarray(v).tolist() for k, v in self.points_mm.items()},
            "residuals_mm": dict(self.residuals_mm),
            "residual_mm": float(self.residual_mm),
            "uncertainty_mm": float(self.uncertainty_mm),
            "uncertainty_deg": math.degrees(self.uncertainty_rad),
            "evidence": {k: float(v) for k, v in self.evidence.items()},
            "camera_steps_run": bool(self.camera_steps_run),
            "stats": self.stats.to_dict(),
            "camera_calibration": self.camera_calibration.to_dict(),
            "transitions": [list(t) for t in self.transitions],
        }


class CalibrationObserver(Protocol):
    """Sees every step of a run, for progress reports and the audit record. All optional."""

    def on_transition(self, old: str, new: str, reason: str) -> None: ...

    def on_move(self, commanded: np.ndarray, reached: np.ndarray, duration_s: float) -> None: ...

    def on_image(self, image: np.ndarray, stamp: float, detection: Any, purpose: str) -> None: ...

    def on_progress(self, fraction: float, message: str) -> None: ...
