"""The simulated world: a scene's hidden truth, a robot moving on a simulated clock, a camera.

Calibration code never sees this object: it sees a :class:`~wocfd.plugins.Robot` and a
:class:`~wocfd.plugins.Camera` (the sim plugins, or a real driver talking to one of the protocol
emulators that drive this world). Only :meth:`SimWorld.render` and :attr:`SimWorld.truth` (for
tests and benchmarks) use the robot's *actual* pose; everything a controller would report is the
*commanded* pose.

Motion time. A linear move is a trapezoidal velocity profile (triangular when the move is too
short to reach full speed) for the flange translation (speed ``min(requested, scene speed_mm_s)``,
acceleration ``accel_mm_s2``) and for its rotation (speed ``min(requested, scene speed_rad_s)``,
angular acceleration chosen so that the ramp time at scene speed equals the translation's,
``speed_rad_s * accel_mm_s2 / speed_mm_s``); the move takes the longer of the two, the other
follows the same normalised profile, and every stop adds ``settle_s``.

Repeatability. After every stop the actual flange pose is the commanded one with a translation
N(0, repeatability_mm^2) per base axis and a rotation N(0, repeatability_rad^2) per flange axis
about the flange origin; with ``robot.repeatability_at_start`` (version 2) the start pose too (a
real robot standing at its start got there by some motion; its own child generator, drawn
once; version 1's start is exact). Robot and image noise come from two child
generators of one ``SeedSequence(scene.seed)``, so the number of images taken never changes the
robot's draws.

Version-2 effects (docs/scenes.md), each from its own child generator so that a version-1 scene
draws exactly what it drew before:

- kinematic error: the controller plans and reports with the nominal model; the flange really
  is at the real arm's forward kinematics of the same joints (itri-7a6), or at the commanded
  pose moved by a smooth error field ('free'); repeatability is added on top;
- settle vibration: every stop starts a damped oscillation of the flange along a random
  direction, ``A exp(-t/decay) sin(2 pi f t + phase)``, ``t`` from the stop; an image taken
  ``settle_s`` later sees what is left of it;
- mount drift: :meth:`SimWorld.next_run` moves the camera on its mount by up to
  ``drift_per_run`` (uniform per axis), a random walk over the runs of one world;
- the tool-point error (:meth:`SimWorld.tool_point_report`): where a tool commanded through a
  frame really lands.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from wocfd import geometry
from wocfd.clock import Clock, SimClock
from wocfd.errors import CameraError, DriverOperationError, RobotFaultError
from wocfd.plugins import RobotFault, RobotState
from wocfd.safety import MotionSpeed

from . import kinematics
from .scene import Scene, SceneCamera, default_scene, load_scene, scene_file

#: the child generators of SeedSequence(scene.seed), in this order (version 1 used the first two)
_STREAMS = ("robot", "image", "kinematics", "vibration", "drift", "lighting", "start")

#: path samples of a planned move are at most this far apart (joint-limit and branch checks)
PATH_STEP_MM = 5.0
PATH_STEP_RAD = math.radians(1.0)


# --- motion-time model -----------------------------------------------------------------------

def trapezoid_duration(distance: float, speed: float, accel: float) -> float:
    """Time (s) to cover ``distance`` from rest to rest at most ``speed`` and ``accel``."""
    if distance <= 0.0:
        return 0.0
    if distance >= speed * speed / accel:      # reaches full speed
        return distance / speed + speed / accel
    return 2.0 * math.sqrt(distance / accel)   # triangular


def trapezoid_position(t: float, distance: float, speed: float, accel: float) -> float:
    """Distance covered ``t`` s into that rest-to-rest move."""
    total = trapezoid_duration(distance, speed, accel)
    if distance <= 0.0 or t >= total:
        return max(distance, 0.0)
    if t <= 0.0:
        return 0.0
    v_peak = min(speed, math.sqrt(distance * accel))
    ramp = v_peak / accel
    if t < ramp:
        return 0.5 * accel * t * t
    if t <= total - ramp:
        return 0.5 * accel * ramp * ramp + v_peak * (t - ramp)
    left = total - t
    return distance - 0.5 * accel * left * left


@dataclass(frozen=True, eq=False)
class Motion:
    """A planned linear move: ``pose_at(t)`` is the commanded flange pose ``t`` s into it.

    ``joints`` (N, 6) are the joint vectors at the path ``fractions`` (N,), 0 to 1, for the
    itri-7a6; None for a 'free' robot.
    """

    start: np.ndarray
    target: np.ndarray
    speed: MotionSpeed
    duration_s: float
    settle_s: float
    distance_mm: float
    angle_rad: float
    fractions: np.ndarray
    joints: np.ndarray | None
    _profile: tuple[float, float, float]   # (dominant distance, speed, accel), normalised below

    @property
    def total_s(self) -> float:
        """Duration plus the settle time after the stop."""
        return self.duration_s + self.settle_s

    def fraction_at(self, t: float) -> float:
        """How far along the path (0..1) the commanded pose is ``t`` s into the move."""
        distance, speed, accel = self._profile
        if distance <= 0.0 or self.duration_s <= 0.0:
            return 1.0
        # The shorter axis is slowed to finish with the longer: one normalised profile, in time
        # scaled so that it ends at duration_s.
        own = trapezoid_duration(distance, speed, accel)
        return trapezoid_position(t * own / self.duration_s, distance, speed, accel) / distance

    def pose_at(self, t: float) -> np.ndarray:
        """The commanded ``base_T_flange`` ``t`` s into the move (the start before 0, the target
        from ``duration_s`` on)."""
        f = self.fraction_at(t)
        if f >= 1.0:
            return self.target.copy()
        return geometry.interpolate_pose(self.start, self.target, f)

    def joints_at(self, t: float, arm: kinematics.Itri7A6 | None = None) -> np.ndarray | None:
        """Joint vector ``t`` s into the move (None for a 'free' robot)."""
        if self.joints is None:
            return None
        f = self.fraction_at(t)
        if f >= 1.0:
            return self.joints[-1].copy()
        k = int(np.clip(np.searchsorted(self.fractions, f), 0, len(self.fractions) - 1))
        arm = arm or kinematics.Itri7A6()
        return arm.nearest(self.pose_at(t), self.joints[k])


# --- faults and truth ------------------------------------------------------------------------

@dataclass
class Faults:
    """Fault switches of a world; tests flip them directly (``world.faults.protective_stop =
    True``). Robot faults refuse moves and show in the robot state; ``drop_feedback`` freezes the
    robot state (its stamp stops advancing, so it goes stale); ``camera_lost`` makes every grab
    fail; ``hidden_features`` are not drawn ("feature lost")."""

    protective_stop: bool = False
    emergency_stop: bool = False
    program_stopped: bool = False
    drop_feedback: bool = False
    camera_lost: bool = False
    hidden_features: set[str] = field(default_factory=set)

    def robot_fault(self) -> RobotFault | None:
        if self.emergency_stop:
            return RobotFault.EMERGENCY_STOP
        if self.protective_stop:
            return RobotFault.PROTECTIVE_STOP
        if self.program_stopped:
            return RobotFault.PROGRAM_STOPPED
        return None

    def clear(self) -> None:
        self.protective_stop = self.emergency_stop = self.program_stopped = False
        self.drop_feedback = self.camera_lost = False
        self.hidden_features.clear()


@dataclass(frozen=True, eq=False)
class Truth:
    """The hidden truth at one instant (copies): for tests and benchmarks only."""

    base_T_flange: np.ndarray
    flange_T_camera: np.ndarray
    base_T_wobj: np.ndarray
    camera: SceneCamera

    @property
    def base_T_camera(self) -> np.ndarray:
        return self.base_T_flange @ self.flange_T_camera

    @property
    def camera_T_wobj(self) -> np.ndarray:
        return geometry.invert(self.base_T_camera) @ self.base_T_wobj


# --- the world -------------------------------------------------------------------------------

class SimWorld:
    """One simulated cell built from a :class:`~wocfd.sim.scene.Scene`.

    :param clock: the world's time line; default a new :class:`~wocfd.clock.SimClock`. The sim
        plugins use it as their clock; an emulator that plays motions in wall time may pass a
        :class:`~wocfd.clock.SystemClock`.
    :raises UnreachableError: when the scene's start pose is out of the robot's reach
    """

    def __init__(self, scene: Scene, clock: Clock | None = None):
        self.scene = scene
        self.clock: Clock = clock if clock is not None else SimClock()
        self.faults = Faults()
        self.moves = 0
        self.frames = 0
        self._arm = kinematics.arm_for(scene.robot.model)
        rngs = {name: np.random.default_rng(seq) for name, seq in
                zip(_STREAMS, np.random.SeedSequence(scene.seed).spawn(len(_STREAMS)))}
        self._robot_rng = rngs["robot"]
        self._image_rng = rngs["image"]
        self._vibration_rng = rngs["vibration"]
        self._drift_rng = rngs["drift"]
        self._light_rng = rngs["lighting"]
        self._real_arm, self._error_field = _kinematic_error(scene, rngs["kinematics"])
        self._lock = threading.RLock()
        self._render_lock = threading.Lock()
        self._renderer = None
        self.runs = 1
        self._flange_T_camera = np.array(scene.camera.flange_T_camera, dtype=float)
        start = np.array(scene.robot.start, dtype=float)
        self._commanded = start
        self._joints = None if self._arm is None else self._arm.inverse(start)
        self._start_joints = None if self._joints is None else self._joints.copy()
        self._actual = self._real_pose(start, self._joints)
        if scene.robot.repeatability_at_start:
            self._actual = self._with_stop_error(self._actual, rngs["start"])
        self._stopped_at = self.clock.now()
        self._shake: tuple[np.ndarray, float] | None = None
        self._moving = False
        self._sample = self._fresh_sample()

    @property
    def kinematic_error(self) -> np.ndarray | None:
        """The real arm's DH deltas (6 x 4: da mm, dd mm, dalpha rad, dtheta rad); None when
        the arm is its model or the robot is 'free'. Hidden truth, for tests."""
        return None if self._real_arm is None else self._real_arm.dh_delta.copy()

    def real_flange(self, commanded: np.ndarray, joints: np.ndarray | None = None
                    ) -> np.ndarray:
        """Where the flange really is (without repeatability or vibration) when the controller
        puts it at ``commanded`` (with ``joints``: its joint vector; itri-7a6)."""
        return self._real_pose(np.asarray(commanded, dtype=float), joints)

    def _with_stop_error(self, pose: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """``pose`` moved by one draw of the robot's repeatability (translation, then rotation
        about the flange origin)."""
        rob = self.scene.robot
        dt = rng.normal(0.0, rob.repeatability_mm, 3)
        dr = rng.normal(0.0, rob.repeatability_rad, 3)
        out = np.array(pose, dtype=float)
        out[:3, :3] = out[:3, :3] @ geometry.rotvec_to_matrix(dr)
        out[:3, 3] += dt
        return out

    def _real_pose(self, commanded: np.ndarray, joints: np.ndarray | None) -> np.ndarray:
        if self._real_arm is not None and joints is not None:
            return self._real_arm.forward(joints)
        if self._error_field is not None:
            return self._error_field.real(commanded)
        return commanded.copy()

    # robot as its controller sees it
    def reported_pose(self) -> np.ndarray:
        """The controller's ``base_T_flange`` (= the last commanded stop)."""
        with self._lock:
            return self._commanded.copy()

    def joint_positions(self) -> np.ndarray | None:
        """Joint vector (radians) of the reported pose; None for a 'free' robot."""
        with self._lock:
            return None if self._joints is None else self._joints.copy()

    def robot_state(self) -> RobotState:
        """A state sample stamped with the world clock; frozen while ``drop_feedback`` is on."""
        with self._lock:
            if not self.faults.drop_feedback:
                self._sample = self._fresh_sample()
            return self._sample

    def _fresh_sample(self) -> RobotState:
        fault = self.faults.robot_fault()
        return RobotState(self._commanded.copy(), self.clock.now(), moving=self._moving,
                          fault=fault, detail="simulated fault" if fault else "")

    def _require_no_fault(self) -> None:
        fault = self.faults.robot_fault()
        if fault is not None:
            raise RobotFaultError(f"robot fault: {fault.value}; move refused")

    def plan_move(self, target: np.ndarray, speed: MotionSpeed | None = None) -> Motion:
        """Plan a linear move from the reported pose to ``target``; changes nothing.

        :param speed: requested speed; each part is capped at the scene's speed (None = scene)
        :raises UnreachableError: out of reach, a joint limit, or a flip of the arm configuration
            at some sample of the straight-line path (itri-7a6 only)
        :raises RobotFaultError: while a robot fault switch is on
        """
        target = np.array(target, dtype=float)
        r = target[:3, :3] if target.shape == (4, 4) else None
        if r is None or not np.all(np.isfinite(target)) or \
                np.max(np.abs(r.T @ r - np.eye(3))) > 1e-6 or np.linalg.det(r) < 0.0:
            raise ValueError("the target is not a finite rigid 4x4 transform")
        rob = self.scene.robot
        with self._lock:
            self._require_no_fault()
            start = self._commanded.copy()
            joints0 = None if self._joints is None else self._joints.copy()
        lin = rob.speed_mm_s if speed is None else min(speed.linear_mm_s, rob.speed_mm_s)
        ang = rob.speed_rad_s if speed is None else min(speed.angular_rad_s, rob.speed_rad_s)
        ang_accel = rob.speed_rad_s * rob.accel_mm_s2 / rob.speed_mm_s
        distance, angle = geometry.pose_distance(start, target)
        t_lin = trapezoid_duration(distance, lin, rob.accel_mm_s2)
        t_ang = trapezoid_duration(angle, ang, ang_accel)
        profile = (distance, lin, rob.accel_mm_s2) if t_lin >= t_ang else (angle, ang, ang_accel)
        n = max(1, math.ceil(distance / PATH_STEP_MM), math.ceil(angle / PATH_STEP_RAD))
        fractions = np.linspace(0.0, 1.0, n + 1)
        joints = None
        if self._arm is not None:
            self._arm.inverse_in_configuration(target, joints0)   # the end first: clearer errors
            poses = [geometry.interpolate_pose(start, target, f) for f in fractions[1:-1]]
            poses.append(target)
            joints = np.vstack([joints0, self._arm.follow(poses, joints0)])
        start.setflags(write=False)
        target.setflags(write=False)
        return Motion(start, target, MotionSpeed(lin, ang), max(t_lin, t_ang), rob.settle_s,
                      distance, angle, fractions, joints, profile)

    def execute(self, motion: Motion) -> None:
        """Play ``motion`` in-process: the clock advances by its duration, the robot arrives, the
        clock advances by the settle time.

        :raises RobotFaultError: while a robot fault switch is on
        :raises DriverOperationError: when the robot moved since the motion was planned
        """
        with self._lock:
            self._require_no_fault()
            self._require_start(motion)
            if self._moving:
                raise DriverOperationError("the simulated robot is already moving")
            self._moving = True
        try:
            self.clock.sleep(motion.duration_s)
            self.arrive(motion)
        finally:
            with self._lock:
                self._moving = False
        self.clock.sleep(motion.settle_s)

    def arrive(self, motion: Motion) -> None:
        """The robot has completed ``motion`` (for emulators that play it in wall time)."""
        self._stop_at(motion, motion.target, None if motion.joints is None else motion.joints[-1])

    def halt(self, motion: Motion, t: float) -> None:
        """The robot stopped ``t`` s into ``motion`` (a stop command or a fault mid-move)."""
        if t >= motion.duration_s:
            self.arrive(motion)
            return
        self._stop_at(motion, motion.pose_at(t), motion.joints_at(t, self._arm))

    def _require_start(self, motion: Motion) -> None:
        dist, ang = geometry.pose_distance(motion.start, self._commanded)
        if dist > 1e-9 or ang > 1e-12:
            raise DriverOperationError("the motion was planned from another pose than the "
                                       "robot's; plan it again")

    def _stop_at(self, motion: Motion, commanded: np.ndarray, joints: np.ndarray | None) -> None:
        rob = self.scene.robot
        with self._lock:
            self._require_start(motion)
            self._commanded = np.array(commanded, dtype=float)
            self._joints = None if joints is None else np.array(joints, dtype=float)
            self._actual = self._with_stop_error(self._real_pose(self._commanded, self._joints),
                                                 self._robot_rng)
            self._stopped_at = self.clock.now()
            if rob.settle_vibration is not None:
                direction = self._vibration_rng.normal(size=3)
                self._shake = (direction / np.linalg.norm(direction),
                               float(self._vibration_rng.uniform(0.0, 2.0 * math.pi)))
            self.moves += 1
            if not self.faults.drop_feedback:
                self._sample = self._fresh_sample()

    # camera
    def render(self) -> np.ndarray:
        """The camera's grey uint8 view from the robot's actual pose now.

        :raises CameraError: while ``faults.camera_lost`` is on
        """
        from .render import SceneRenderer, render_view   # imported when used

        with self._lock:
            if self.faults.camera_lost:
                raise CameraError("simulated camera lost")
            truth = self._truth()
            hidden = set(self.faults.hidden_features)
        features = {n: p for n, p in self.scene.work_object.features.items() if n not in hidden}
        with self._render_lock:
            if SceneRenderer.needed(self.scene):
                if self._renderer is None:
                    self._renderer = SceneRenderer(self.scene)
                image = self._renderer.render(self.scene.camera, truth.camera_T_wobj, features,
                                              self._image_rng, self._light_rng)
            else:
                image = render_view(self.scene.camera, truth.camera_T_wobj, features,
                                    self._image_rng)
            self.frames += 1
        return image

    # runs
    def next_run(self) -> None:
        """A new calibration run begins in this world: the camera mount moves by up to
        ``camera.drift_per_run`` (uniform per axis; translation in the flange frame, rotation
        about the camera's own axes). Benchmarks and tests call it between runs."""
        cam = self.scene.camera
        with self._lock:
            self.runs += 1
            if not cam.drifts:
                return
            dt = self._drift_rng.uniform(-1.0, 1.0, 3) * np.array(cam.drift_xyz_mm)
            dr = self._drift_rng.uniform(-1.0, 1.0, 3) * np.array(cam.drift_rpy_rad)
            step = geometry.make_transform(geometry.rpy_to_matrix(*dr))
            moved = self._flange_T_camera @ step
            moved[:3, 3] += dt
            self._flange_T_camera = moved

    def vibration_offset(self, t: float | None = None) -> np.ndarray:
        """The flange's displacement (mm, base frame) by the settle vibration ``t`` s after the
        last stop (default: now)."""
        vib = self.scene.robot.settle_vibration
        with self._lock:
            if vib is None or self._shake is None:
                return np.zeros(3)
            if t is None:
                t = self.clock.now() - self._stopped_at
            direction, phase = self._shake
        if t < 0.0:
            return np.zeros(3)
        return direction * (vib.amplitude_mm * math.exp(-t / vib.decay_s)
                            * math.sin(2.0 * math.pi * vib.frequency_hz * t + phase))

    # scoring a result against the hidden truth
    def score(self, base_T_wobj: np.ndarray, view1_base_R_flange: np.ndarray | None) -> dict:
        """A calibrated frame against the hidden truth: ``truth_error`` (position mm,
        orientation deg) and ``tool_point_error`` (:meth:`tool_point_report`; the approach
        orientation is view 1's, or the start pose's when the run has none), with
        ``excess_max_mm``: the worst designated point's error through the calibrated frame
        minus through the true frame."""
        pos, ang = geometry.frame_error(base_T_wobj, self.scene.work_object.base_T_wobj)
        r = self.scene.robot.start[:3, :3] if view1_base_R_flange is None else view1_base_R_flange
        tool = self.tool_point_report(base_T_wobj, r)
        cal, true = tool["calibrated"]["points_mm"], tool["true_frame"]["points_mm"]
        excess = [cal[k] - true[k] for k in cal if cal[k] is not None and true[k] is not None]
        tool["excess_max_mm"] = max(excess) if excess else None
        return {"truth_error": {"position_mm": pos, "orientation_deg": math.degrees(ang)},
                "tool_point_error": tool}

    # the tool-point error
    def tool_point_report(self, base_T_wobj: np.ndarray, base_R_approach: np.ndarray) -> dict:
        """Where a tool commanded through ``base_T_wobj`` really lands (see
        :func:`tool_point_errors`), and the same through the true frame."""
        return {"calibrated": self.tool_point_errors(base_T_wobj, base_R_approach),
                "true_frame": self.tool_point_errors(self.scene.work_object.base_T_wobj,
                                                     base_R_approach)}

    def tool_point_errors(self, base_T_wobj: np.ndarray, base_R_approach: np.ndarray) -> dict:
        """The tool ``evaluation.flange_T_tool`` (default 150 mm along the flange z) is commanded
        through ``base_T_wobj`` onto each designated point and onto a grid over the part (the
        designated points' bounding box in the work-object XY plane), the flange with
        orientation ``base_R_approach`` (view 1's); the controller solves the joints with its
        nominal model, the real arm moves (no repeatability). The error is the distance from
        where the tool tip really is to where the point really is, mm. Points the arm cannot
        reach are counted, not scored."""
        scene = self.scene
        tool = np.asarray(scene.evaluation.flange_T_tool, dtype=float)
        wobj_true = np.asarray(scene.work_object.base_T_wobj, dtype=float)
        spec = scene.work_object_spec()
        points = {p.name: p.nominal_mm for p in spec.points}
        xy = np.array([p[:2] for p in points.values()])
        n, m = scene.evaluation.grid
        gx = np.linspace(xy[:, 0].min(), xy[:, 0].max(), n)
        gy = np.linspace(xy[:, 1].min(), xy[:, 1].max(), m)
        z = float(np.mean([p[2] for p in points.values()]))
        grid = [np.array([x, y, z]) for y in gy for x in gx]
        r_tool = np.asarray(base_R_approach, dtype=float) @ tool[:3, :3]
        unreachable = 0

        def land(p_wobj: np.ndarray) -> float | None:
            nonlocal unreachable
            target = geometry.make_transform(r_tool, geometry.transform_points(base_T_wobj,
                                                                               p_wobj))
            flange = target @ geometry.invert(tool)
            joints = None
            if self._arm is not None:
                try:
                    joints = self._arm.inverse(flange, self._start_joints)
                except kinematics.UnreachableError:
                    unreachable += 1
                    return None
            tip = (self._real_pose(flange, joints) @ tool)[:3, 3]
            return float(np.linalg.norm(tip - geometry.transform_points(wobj_true, p_wobj)))

        at_points = {name: land(p) for name, p in points.items()}
        at_grid = [e for e in (land(p) for p in grid) if e is not None]
        scored = [e for e in at_points.values() if e is not None]
        return {"points_mm": at_points,
                "points_max_mm": max(scored) if scored else None,
                "grid_mean_mm": float(np.mean(at_grid)) if at_grid else None,
                "grid_max_mm": float(np.max(at_grid)) if at_grid else None,
                "unreachable": unreachable}

    def controller_points(self, base_R_approach: np.ndarray, iterations: int = 8
                          ) -> dict[str, np.ndarray]:
        """The designated points in this controller's coordinates: where its nominal kinematics
        says the tool tip (``evaluation.flange_T_tool``) is while the real arm holds the tip
        physically on each point, the flange physically at ``base_R_approach`` (base, mm).
        Without a kinematic error these are the points themselves; a frame fitted to them is
        the best any frame can do for a tool commanded through this controller (at the points,
        with that orientation). Points the arm cannot reach are left out."""
        scene = self.scene
        tool = np.asarray(scene.evaluation.flange_T_tool, dtype=float)
        wobj_true = np.asarray(scene.work_object.base_T_wobj, dtype=float)
        r_flange = np.asarray(base_R_approach, dtype=float)
        out = {}
        for point in scene.work_object_spec().points:
            tip = geometry.transform_points(wobj_true, point.nominal_mm)
            want = geometry.make_transform(r_flange, tip - r_flange @ tool[:3, 3])
            command = want.copy()
            try:
                for _ in range(iterations):        # the arm's error is smooth: a fixed point
                    joints = None if self._arm is None else \
                        self._arm.inverse(command, self._start_joints)
                    real = self._real_pose(command, joints)
                    command = want @ geometry.invert(real) @ command
            except kinematics.UnreachableError:
                continue
            out[point.name] = (command @ tool)[:3, 3]
        return out

    # hidden truth
    @property
    def truth(self) -> Truth:
        """The hidden truth now (actual flange pose, camera mounting, work-object pose): for
        tests and benchmarks, never for calibration code."""
        with self._lock:
            return self._truth()

    def _truth(self) -> Truth:
        actual = self._actual.copy()
        if self._shake is not None:
            actual[:3, 3] += self.vibration_offset()
        return Truth(actual, self._flange_T_camera.copy(),
                     np.array(self.scene.work_object.base_T_wobj), self.scene.camera)


def _kinematic_error(scene: Scene, rng: np.random.Generator):
    """(real 7A6 or None, error field or None) of the scene's ``robot.kinematic_error``."""
    ke = scene.robot.kinematic_error
    if ke is None:
        return None, None
    if scene.robot.model == "itri-7a6":
        delta = ke.dh_delta if ke.dh_delta is not None else \
            kinematics.draw_dh_delta(rng, ke.length_sigma_mm, ke.angle_sigma_rad)
        return kinematics.RealItri7A6(delta), None
    if ke.dh_delta is not None:   # a 'free' robot: the rows' rms as the sigmas
        d = np.asarray(ke.dh_delta)
        lengths = float(np.sqrt(np.mean(d[:, :2] ** 2)))
        angles = float(np.sqrt(np.mean(d[:, 2:] ** 2)))
    else:
        lengths, angles = ke.length_sigma_mm, ke.angle_sigma_rad
    return None, kinematics.SmoothErrorField(rng, lengths, angles)


# --- the registry of named worlds ------------------------------------------------------------

_worlds: dict[str, SimWorld] = {}
_worlds_lock = threading.RLock()


def get_world(name: str) -> SimWorld:
    """The world registered as ``name``.

    :raises LookupError: when there is none
    """
    with _worlds_lock:
        try:
            return _worlds[name]
        except KeyError:
            raise LookupError(f"no simulated world named {name!r} (worlds: "
                              f"{', '.join(sorted(_worlds)) or 'none'})") from None


def create_world(name: str, scene: Scene | None = None, clock: Clock | None = None) -> SimWorld:
    """Create and register a world (``scene`` None = the default scene).

    :raises ValueError: when a world of that name exists (drop it first)
    """
    with _worlds_lock:
        if name in _worlds:
            raise ValueError(f"a simulated world named {name!r} exists already")
        world = SimWorld(scene if scene is not None else default_scene(), clock)
        _worlds[name] = world
        return world


def open_world(name: str, scene_path: str | None = None) -> SimWorld:
    """The world ``name``, created from ``scene_path`` (None: the default scene) if it does not
    exist yet. Used by the sim plugins, so a robot and a camera naming one world share it.

    :raises ValueError: when the world exists with a different scene file
    :raises ConfigError: when the scene file is invalid
    """
    with _worlds_lock:
        world = _worlds.get(name)
        if world is None:
            scene = load_scene(scene_path) if scene_path is not None else None
            return create_world(name, scene)
        if scene_path is not None:
            have = world.scene.source
            wanted = Path(scene_file(scene_path))
            if not Path(have).exists() or Path(have).resolve() != wanted.resolve():
                raise ValueError(f"simulated world {name!r} already runs scene {have}, not "
                                 f"{scene_path}; name another world")
        return world


def drop_world(name: str) -> None:
    """Forget the world ``name`` (nothing happens when there is none)."""
    with _worlds_lock:
        _worlds.pop(name, None)


def clear_worlds() -> None:
    """Forget every world (tests do this after each test)."""
    with _worlds_lock:
        _worlds.clear()


def world_names() -> list[str]:
    with _worlds_lock:
        return sorted(_worlds)
