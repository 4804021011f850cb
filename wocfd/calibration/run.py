"""What every calibration procedure shares: guarded moves and looks, statistics, the state
machine that says which step runs next, and the observer. ``engine.ImprovedRun`` and
``paper.PaperRun`` are built on :class:`RunBase`; neither imports the other's module.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable, Mapping

import numpy as np

from .. import geometry
from ..errors import (CalibrationAborted, CalibrationError, ErrorCode, LimitViolation, VisionError,
                      WocfdError)
from ..plugins import Camera, Robot
from ..safety import MotionSpeed
from .machine import CalEvent, CalibrationMachine, CalState
from .model import (CalibrationObserver, CalibrationParams, CalibrationResult, CalibrationStats,
                    CameraCalibration, WorkObjectSpec)

log = logging.getLogger(__name__)

#: the rough virtual-TCP probe turn about the flange origin: small, so that the anchor moves
#: a few tens of px and cannot be confused with another cusp
PROBE_ANGLE_RAD = math.radians(5.0)
#: with no prediction of where a moved feature is, it may be anywhere within this fraction of
#: the image's shorter side (the image is the only bound before the camera is known)
PROBE_GATE_FRACTION = 0.45


def locate_feature(image: np.ndarray, predicted: np.ndarray | None, gate_px: float | None):
    """The vision seam: where the intended cusp is in ``image`` (see wocfd.vision.find_cusp)."""
    from .. import vision
    return vision.find_cusp(image, predicted=None if predicted is None else tuple(predicted),
                            gate_px=gate_px)


def detect_features(image: np.ndarray, roi: tuple[int, int, int, int] | None):
    """The vision seam for identity: every cusp whose vertex is in ``roi`` (x, y, w, h)."""
    from .. import vision
    return vision.detect_cusps(image, roi)


#: a step: runs one working state and returns the reason logged with its STEP_DONE
Step = Callable[[], str]


class RunBase:
    """What every procedure needs: guarded moves and looks, statistics, the state machine and
    the observer. A subclass names its first event (:meth:`_start`) and maps each working state
    to its step (:meth:`_steps`); :data:`~.machine.TRANSITIONS` decides what runs next."""

    def __init__(self, robot: Robot, camera: Camera, wobj: WorkObjectSpec,
                 params: CalibrationParams, camera_calibration: CameraCalibration | None,
                 observer: CalibrationObserver | None, abort: threading.Event | None):
        self.robot = robot
        self.camera = camera
        self.wobj = wobj
        self.params = params
        self.cached = camera_calibration
        self.observer = observer
        self.abort = abort or threading.Event()
        self.clock = robot.clock
        self.stats = CalibrationStats()
        self.machine = CalibrationMachine(listener=self._on_transition)
        limits = robot.gate.limits
        self.speed = MotionSpeed(params.speed_mm_s or limits.max_speed_mm_s,
                                 params.speed_rad_s or limits.max_speed_rad_s)
        self.pose: np.ndarray | None = None
        self.image_size: tuple[int, int] | None = None
        self.result: CalibrationResult | None = None
        self._io_wall = 0.0
        self.locate = locate_feature
        self.detect = detect_features

    # --- running --------------------------------------------------------------------------
    def run(self) -> CalibrationResult:
        wall0 = time.perf_counter()
        try:
            self._walk()
        except CalibrationAborted as err:
            self._safe_stop()
            self.machine.fire(CalEvent.ABORT, str(err))
            raise
        except CalibrationError as err:
            self._safe_stop()
            self.machine.fire(CalEvent.FAIL, str(err))
            raise
        except WocfdError as err:
            self._safe_stop()
            step = self.machine.state.value
            failure = CalibrationError(step, f"{type(err).__name__}: {err}")
            failure.code = err.code if err.code is not ErrorCode.INTERNAL else failure.code
            self.machine.fire(CalEvent.FAIL, str(failure))
            raise failure from err
        except BaseException:
            self._safe_stop()    # whatever went wrong (a library's own error, a bug): stop first
            raise
        finally:
            self.stats.compute_time_s = max(0.0, time.perf_counter() - wall0 - self._io_wall)
        result = self.result
        result.stats = self.stats
        result.transitions = list(self.machine.history)
        return result

    def _walk(self) -> None:
        """Fire the first event, then run the step of each state the table leads to until a
        final state. A step returns its STEP_DONE reason, or raises to fail the run; a step
        may also fire another event itself (its return value is then ``None``)."""
        event, reason = self._start()
        self.machine.fire(event, reason)
        steps = self._steps()
        while not self.machine.finished:
            state = self.machine.state
            if state not in steps:
                raise CalibrationError(state.value, "this procedure has no step for the state")
            reason = steps[state]()
            if reason is not None:
                self.machine.fire(CalEvent.STEP_DONE, reason)

    def _start(self) -> tuple[CalEvent, str]:  # pragma: no cover - overridden
        raise NotImplementedError

    def _steps(self) -> Mapping[CalState, Step]:  # pragma: no cover - overridden
        raise NotImplementedError

    def _safe_stop(self) -> None:
        try:
            self.robot.stop()
        except Exception as err:  # noqa: BLE001 (the run's own failure is the one to report)
            log.warning("could not stop the robot: %s", err)

    def _on_transition(self, old: CalState, new: CalState, event: CalEvent, reason: str) -> None:
        log.info("calibration %s: %s -> %s %s", self.wobj.name, old.value, new.value, reason)
        self._notify("on_transition", old.value, new.value, reason)

    def _notify(self, method: str, *args) -> None:
        fn = getattr(self.observer, method, None)
        if fn is not None:
            fn(*args)

    def progress(self, fraction: float, message: str) -> None:
        self._notify("on_progress", float(min(max(fraction, 0.0), 1.0)), message)

    def fail(self, reason: str) -> CalibrationError:
        return CalibrationError(self.machine.state.value, reason)

    def check_abort(self) -> None:
        if self.abort.is_set():
            raise CalibrationAborted(self.machine.state.value, "aborted by request")

    # --- guarded I/O ----------------------------------------------------------------------
    def move_to(self, target: np.ndarray, purpose: str) -> np.ndarray:
        """One commanded motion (through the robot's safety gate); returns the reached pose."""
        self.check_abort()
        t0, w0 = self.clock.now(), time.perf_counter()
        try:
            reached = self.robot.move_linear(target, self.speed)
        except LimitViolation as err:
            raise self.fail(f"safety gate refused the move for {purpose}: {err}") from err
        finally:
            self._io_wall += time.perf_counter() - w0
        duration = self.clock.now() - t0
        self.stats.robot_time_s += duration
        self.stats.moves += 1
        self.pose = reached
        self._notify("on_move", np.array(target), np.array(reached), duration)
        return reached

    def current_pose(self) -> np.ndarray:
        self.pose = self.robot.flange_pose()
        return self.pose

    def grab(self) -> np.ndarray:
        """A grey frame exposed after the robot settled."""
        self.check_abort()
        w0 = time.perf_counter()
        frame = self.camera.grab(not_before=self.clock.now())
        self._io_wall += time.perf_counter() - w0
        h, w = frame.image.shape
        self.image_size = (w, h)
        return frame

    def look(self, purpose: str, predicted: np.ndarray | None = None,
             gate_px: float | None = None) -> np.ndarray:
        """Grab a frame exposed after the robot settled and locate the intended cusp (px)."""
        return self.look_detection(purpose, predicted, gate_px)[0]

    def look_detection(self, purpose: str, predicted: np.ndarray | None = None,
                       gate_px: float | None = None):
        """:meth:`look`, returning (pixel, the detection, the image)."""
        frame = self.grab()
        w1 = time.perf_counter()
        detection = None
        try:
            detection = self.locate(frame.image, predicted, gate_px)
        except VisionError as err:
            raise self.fail(f"feature lost while looking for {purpose}: {err}") from err
        finally:
            self.stats.vision_time_s += time.perf_counter() - w1
            self.stats.images += 1
            self._notify("on_image", frame.image, frame.stamp, detection, purpose)
        return np.array([detection.u, detection.v], dtype=float), detection, frame.image

    def image_centre(self) -> np.ndarray:
        w, h = self.image_size
        return np.array([(w - 1) / 2.0, (h - 1) / 2.0])

    def probe_gate(self) -> float:
        return PROBE_GATE_FRACTION * min(self.image_size)


def predicted_frame(nominal: np.ndarray, cad_points: list[np.ndarray],
                    measured: list[np.ndarray]) -> np.ndarray:
    """Best guess of ``base_T_wobj`` from the nominal frame and the points measured so far:
    shifted after one point, turned onto the measured direction after two, fitted after three."""
    if not measured:
        return nominal
    q = np.asarray(cad_points, dtype=float)
    p = np.asarray(measured, dtype=float)
    if len(p) >= 3:
        try:
            return geometry.fit_frame(q, p)[0]
        except ValueError:
            pass
    frame = nominal.copy()
    if len(p) >= 2:
        v_nom = nominal[:3, :3] @ (q[1] - q[0])
        v_meas = p[1] - p[0]
        axis = np.cross(v_nom, v_meas)
        s, c = np.linalg.norm(axis), float(v_nom @ v_meas)
        if s > 1e-9:
            turn = geometry.axis_angle_to_matrix(axis / s, math.atan2(s, c))
            frame[:3, :3] = turn @ frame[:3, :3]
    frame[:3, 3] += p[0] - geometry.transform_points(frame, q[0])
    return frame
