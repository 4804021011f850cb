"""The paper's procedure as written (Huang et al. 2020, section II), the baseline the improved
procedure is measured against (calibration-math.md §7, variant V0).

A. one-sided moves of d along base x, y, z from wherever the feature is; the closed-form
   orthogonality solution, branch by the size cue (a right-handed camera), columns normalised.
B. rotations by 0, +60, -60 deg about the estimated camera axis through the TCP estimate B; the
   circumcircle of the three feature positions; B <- B + (1/s)(centre -> image centre); repeated
   until the centre is at the image centre. The TCP keeps B's depth.
C. view 2: 180 deg about an axis parallel to the flange z axis through the TCP.
D. each designated point: move along the image error direction until it reaches the centre in
   view 1, then in view 2, switching until both are within 0.5 px; the point is the TCP.
E. the three-point frame.

The TCP estimate B starts from the same 5 deg probe turn the improved procedure uses (the paper
takes it from CAD or an on-site measurement).
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np

from .. import geometry
from . import steps
from .machine import CalEvent, CalState
from .model import CalibrationResult, CameraCalibration
from .run import PROBE_ANGLE_RAD, RunBase, Step, predicted_frame


class PaperRun(RunBase):
    STEP_MM = 20.0                       # the paper's one-sided camera-orientation move
    CIRCLE_ANGLE = math.radians(60.0)    # its circle: 0, +60, -60 deg
    CENTRE_TOL_PX = 1.0
    MAX_ROUNDS = 10
    SERVO_TOL_PX = 0.5
    MAX_SWITCHES = 60
    MAX_MOVES_PER_VIEW = 6
    CIRCLE_GATE_PX = 200.0               # the feature at the circle's start, then on its arc
    ARC_GATE_PX = 400.0
    SERVO_GATE_PX = 120.0

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.scale = math.nan
        self.base_R_camera: np.ndarray | None = None
        self.flange_R_camera: np.ndarray | None = None
        self.p0: np.ndarray | None = None
        self.u0: np.ndarray | None = None
        self.target: np.ndarray | None = None
        self.vtcp: np.ndarray | None = None
        self.flange_T_view2: np.ndarray | None = None
        self.points: dict[str, np.ndarray] = {}

    def _start(self) -> tuple[CalEvent, str]:
        return (CalEvent.START,
                f"work object {self.wobj.id} ({self.wobj.name}), the paper's procedure")

    def _steps(self) -> Mapping[CalState, Step]:
        return {CalState.CAMERA_ORIENTATION: self._step_orientation,
                CalState.VIRTUAL_TCP: self._step_virtual_tcp,
                CalState.SECOND_VIEW: self._step_second_view,
                CalState.POINTS: self._step_points,
                CalState.FRAME: self._step_frame}

    def _step_orientation(self) -> str:
        self.camera_orientation()
        return f"scale {self.scale:.3f} px/mm"

    def _step_virtual_tcp(self) -> str:
        self.virtual_tcp()
        return f"virtual TCP {np.round(self.vtcp, 2).tolist()} mm"

    def _step_second_view(self) -> str:
        self.flange_T_view2 = geometry.rotation_about_point(self.vtcp, [0.0, 0.0, 1.0], math.pi)
        return "view 2: 180 deg about the flange z axis"

    def _step_points(self) -> str:
        self.points = self.measure_points()
        return "3 points measured"

    def _step_frame(self) -> str:
        points = self.points
        nominal = np.array([p.nominal_mm for p in self.wobj.points[:3]])
        measured = np.array([points[p.name] for p in self.wobj.points[:3]])
        frame, residuals = steps.fit_work_object_frame(nominal, measured, True)
        cal = CameraCalibration(self.flange_R_camera, self.scale, self.vtcp, self.flange_T_view2,
                                (float(self.target[0]), float(self.target[1])),
                                tuple(int(v) for v in self.image_size))
        self.result = CalibrationResult(
            work_object=self.wobj.name, base_T_wobj=frame, points_mm=points,
            residuals_mm=dict.fromkeys(points, 0.0), residual_mm=0.0, uncertainty_mm=float("nan"),
            uncertainty_rad=float("nan"), stats=self.stats, camera_calibration=cal)
        return "three-point frame"

    # A
    def camera_orientation(self) -> None:
        if self.wobj.search_pose is not None:
            self.move_to(self.wobj.search_pose, "the search pose")
        else:
            self.current_pose()
        p0 = self.pose.copy()
        u0 = self.look("the feature")
        self.target = self.image_centre()
        shifts = []
        for k in range(3):
            t = p0.copy()
            t[:3, 3] += self.STEP_MM * np.eye(3)[k]
            self.move_to(t, "a camera-orientation move")
            shifts.append(self.look("the feature", predicted=u0, gate_px=self.probe_gate())
                          - u0)
        self.move_to(p0, "back to the start")
        jac = np.column_stack(shifts) / self.STEP_MM
        try:
            orient = steps.paper_orientation(jac)
        except ValueError as err:
            raise self.fail(f"the paper's closed form failed: {err}") from err
        self.scale = orient.scale_px_per_mm
        self.base_R_camera = orient.base_R_camera            # not orthonormal: as the paper
        self.flange_R_camera = p0[:3, :3].T @ orient.base_R_camera
        self.p0 = p0
        self.u0 = u0

    # B
    def virtual_tcp(self) -> None:
        axis = self.flange_R_camera[:, 2] / np.linalg.norm(self.flange_R_camera[:, 2])
        # The rough start value of B, as the improved procedure finds it.
        probe = self.p0 @ geometry.rotation_about_point(np.zeros(3), axis, PROBE_ANGLE_RAD)
        self.move_to(probe, "the TCP estimate probe")
        e = self.look("the feature", predicted=self.u0, gate_px=self.probe_gate())
        lateral = steps.vtcp_lateral_from_rotation(np.zeros(2), (e - self.u0), PROBE_ANGLE_RAD,
                                                   self.scale)
        # the feature sits at u0, not at the centre: its lateral position relative to the ray of
        # the centre is (u0 - c) / s
        lateral = lateral - (self.u0 - self.target) / self.scale
        nominal = self.wobj.nominal_base_T_wobj
        depth = steps.depth_on_plane(self.p0, self.flange_R_camera, lateral, nominal[:3, 3],
                                     nominal[:3, 2])
        if depth is None:
            raise self.fail("the line of sight is nearly parallel to the nominal part plane")
        b = self.flange_R_camera[:, :2] @ lateral + axis * depth
        self.move_to(self.p0, "back to the start")
        for _ in range(self.MAX_ROUNDS):
            positions = [self.look("the feature", predicted=self.u0, gate_px=self.CIRCLE_GATE_PX)]
            for angle in (self.CIRCLE_ANGLE, -self.CIRCLE_ANGLE):
                self.move_to(self.p0 @ geometry.rotation_about_point(b, axis, angle),
                             "a virtual-TCP rotation")
                positions.append(self.look("the feature", predicted=positions[0],
                                           gate_px=self.ARC_GATE_PX))
                self.move_to(self.p0, "back to the start")
            try:
                centre = steps.circumcentre(*positions)
            except ValueError as err:
                raise self.fail(f"circle fit failed: {err}") from err
            offset = self.target - centre
            b = b + self.flange_R_camera[:, :2] @ offset / self.scale   # L = 1/s
            if np.linalg.norm(offset) < self.CENTRE_TOL_PX:
                break
        else:
            raise self.fail(f"the circle centre did not reach the image centre in "
                            f"{self.MAX_ROUNDS} rounds")
        self.vtcp = b

    # D
    def measure_points(self) -> dict[str, np.ndarray]:
        measured: dict[str, np.ndarray] = {}
        done_cad, done_meas = [], []
        view = 1
        for point in self.wobj.points[:3]:
            frame = predicted_frame(self.wobj.nominal_base_T_wobj, done_cad, done_meas)
            target_point = geometry.transform_points(frame, point.nominal_mm)
            r = self.pose[:3, :3]          # start the next point in the view we are in
            pose = geometry.make_transform(r, target_point - r @ self.vtcp)
            self.move_to(pose, f"point {point.name}")
            for _ in range(self.MAX_SWITCHES):
                still = self._servo_view(point.name)
                if still:
                    # converged in this view without moving; check the other one
                    other = self._switch(view)
                    view = 3 - view
                    if other:
                        break
            else:
                raise self.fail(f"point {point.name} did not converge in {self.MAX_SWITCHES} "
                                "view switches")
            measured[point.name] = geometry.transform_points(self.pose, self.vtcp)
            done_cad.append(point.nominal_mm)
            done_meas.append(measured[point.name])
        return measured

    def _switch(self, view: int) -> bool:
        """Switch to the other view (180 deg in two 90 deg moves: the safety gate's step limit,
        and a half turn has no unique linear path); True when the point is centred there
        without moving."""
        half = geometry.rotation_about_point(self.vtcp, [0.0, 0.0, 1.0],
                                             math.pi / 2 if view == 1 else -math.pi / 2)
        self.move_to(self.pose @ half, "a view switch (half way)")
        self.move_to(self.pose @ half, "a view switch")
        return self._servo_view("the point")

    def _servo_view(self, name: str) -> bool:
        """Move along the image error until the point is centred in this view; True when it
        was centred already."""
        first = True
        for _ in range(self.MAX_MOVES_PER_VIEW):
            e = self.look(f"point {name}", predicted=self.target,
                          gate_px=self.SERVO_GATE_PX) - self.target
            if np.linalg.norm(e) < self.SERVO_TOL_PX:
                return first
            first = False
            # S_R = base_T_flange flange_T_CCD S_c: the move that shifts the point by e
            r = self.pose[:3, :3] @ self.flange_R_camera
            step = r[:, :2] @ (e / self.scale)
            t = self.pose.copy()
            t[:3, 3] += step
            self.move_to(t, f"servo on {name}")
            self.stats.servo_iterations += 1
        return False
