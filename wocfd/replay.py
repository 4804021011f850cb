"""Recording what a run needs to be recomputed, and recomputing it (``wocfd replay RUN_DIR``).

A run's inputs are what the robot and the camera told the calibration: the flange poses it read,
the pose each move reached or the error it raised (and how long it took) and every image as
taken. The audit record keeps them (:class:`RecordingRobot` writes ``robot_calls``; the worker
stores raw images and, under
``"replay"``, the work object, the parameters and any cached camera calibration). A replay hands
them back in order to the same engine through a :class:`ReplayRobot` and a
:class:`ReplayCamera`, so the same code gives the same frame bit for bit, and changed detection
or math code shows as differences: other pixels, other commanded moves, another frame. Nothing
moves: the replay robot only reads the record. In the style of gpsd's recorded logs.
"""

from __future__ import annotations

import dataclasses
import math
import typing
from pathlib import Path
from typing import Any

import numpy as np

from . import errors, geometry
from .calibration.model import (
    CalibrationParams,
    CameraCalibration,
    DesignatedPoint,
    WorkObjectSpec,
)
from .clock import SimClock
from .errors import StoreError, WocfdError
from .plugins import Frame
from .safety import MotionGate, SafetyLimits
from .store import read_json

# --- recording -------------------------------------------------------------------------------

class RecordingRobot:
    """The robot as the engine sees it during a recorded run: every pose read and every move,
    with what it reached or the error it raised, is also written to the audit record;
    everything else goes straight to the robot."""

    def __init__(self, robot, audit):
        self._robot = robot
        self._audit = audit

    def __getattr__(self, name: str) -> Any:
        return getattr(self._robot, name)

    def flange_pose(self) -> np.ndarray:
        pose = self._robot.flange_pose()
        self._audit.robot_call({"call": "flange_pose", "pose": pose})
        return pose

    def move_linear(self, base_T_flange: np.ndarray, speed=None) -> np.ndarray:
        entry: dict[str, Any] = {"call": "move_linear", "target": np.asarray(base_T_flange)}
        t0 = self._robot.clock.now()
        try:
            reached = self._robot.move_linear(base_T_flange, speed)
        except WocfdError as err:
            entry["error"] = {"type": type(err).__name__, "message": str(err)}
            raise
        else:
            entry["reached"] = reached
            return reached
        finally:
            entry["duration_s"] = self._robot.clock.now() - t0
            self._audit.robot_call(entry)


def spec_to_dict(spec: WorkObjectSpec) -> dict[str, Any]:
    return {"id": spec.id, "name": spec.name,
            "nominal_base_T_wobj": np.asarray(spec.nominal_base_T_wobj, float).tolist(),
            "points": [{"role": p.role, "name": p.name, "nominal_mm": p.nominal_mm.tolist()}
                       for p in spec.points],
            "search_pose": None if spec.search_pose is None else
            np.asarray(spec.search_pose, float).tolist(),
            "standoff_mm": spec.standoff_mm}


def spec_from_dict(doc: dict[str, Any]) -> WorkObjectSpec:
    return WorkObjectSpec(
        id=int(doc["id"]), name=str(doc["name"]),
        nominal_base_T_wobj=np.asarray(doc["nominal_base_T_wobj"], float),
        points=tuple(DesignatedPoint(p["role"], p["name"], np.asarray(p["nominal_mm"], float))
                     for p in doc["points"]),
        search_pose=None if doc.get("search_pose") is None else
        np.asarray(doc["search_pose"], float),
        standoff_mm=float(doc.get("standoff_mm", 250.0)))


def params_to_dict(params: CalibrationParams) -> dict[str, Any]:
    return dataclasses.asdict(params)


def params_from_dict(doc: dict[str, Any]) -> CalibrationParams:
    return _dataclass_from_dict(CalibrationParams, doc)


def _dataclass_from_dict(cls: type, doc: dict[str, Any]):
    """The inverse of ``dataclasses.asdict`` for the parameter types (nested dataclasses and
    tuples; JSON gave lists)."""
    hints = typing.get_type_hints(cls)
    values = {}
    for f in dataclasses.fields(cls):
        if f.name not in doc:
            continue  # recorded by an older wocfd: the default
        value, hint = doc[f.name], hints[f.name]
        if dataclasses.is_dataclass(hint) and isinstance(value, dict):
            value = _dataclass_from_dict(hint, value)
        elif isinstance(value, list):
            value = tuple(value)
        values[f.name] = value
    return cls(**values)


def replay_inputs(spec: WorkObjectSpec, params: CalibrationParams,
                  camera_calibration: CameraCalibration | None,
                  camera_moved: str = "recalibrate") -> dict[str, Any]:
    """What the audit record keeps under ``"replay"`` besides the images, moves and poses:
    the arguments the engine was called with."""
    return {"work_object": spec_to_dict(spec), "calibration": params_to_dict(params),
            "camera_calibration": None if camera_calibration is None else
            camera_calibration.to_dict(), "camera_moved": camera_moved}


# --- replaying -------------------------------------------------------------------------------

class ReplayError(WocfdError):
    """The record cannot be replayed (no raw images, older format, or the run diverged so far
    that the record has no answer for what the code asks)."""


@dataclasses.dataclass
class Difference:
    """One place where the replay did not do what the record says."""

    where: str
    recorded: Any
    replayed: Any
    size: float = math.inf

    def __str__(self) -> str:
        return f"{self.where}: recorded {self.recorded}, replayed {self.replayed}"


class ReplayRobot:
    """Answers the engine's robot calls from the record, in order; moves nothing."""

    def __init__(self, record: dict[str, Any], differences: list[Difference]):
        self.clock = SimClock()
        self.gate = MotionGate(SafetyLimits())
        self.calls = record.get("robot_calls", [])
        self._differences = differences
        self.used = 0

    def _next(self, call: str) -> dict[str, Any]:
        if self.used >= len(self.calls):
            raise ReplayError(f"robot call {self.used + 1} ({call}) is beyond the record's "
                              f"{len(self.calls)} calls")
        entry = self.calls[self.used]
        self.used += 1
        if entry["call"] != call:
            raise ReplayError(f"robot call {self.used} is {call}; the record has "
                              f"{entry['call']} there")
        return entry

    def flange_pose(self) -> np.ndarray:
        return np.asarray(self._next("flange_pose")["pose"], float)

    def move_linear(self, base_T_flange: np.ndarray, speed=None) -> np.ndarray:
        entry = self._next("move_linear")
        commanded = np.asarray(entry["target"], float)
        target = np.asarray(base_T_flange, float)
        if not np.array_equal(commanded, target):
            mm, rad = geometry.pose_distance(commanded, target)
            self._differences.append(Difference(
                f"robot call {self.used} move commanded", _pose_text(commanded),
                _pose_text(target), mm + math.degrees(rad)))
        self.clock.advance(float(entry.get("duration_s", 0.0)))
        error = entry.get("error")
        if error:
            raise _robot_error(str(error.get("type")), str(error.get("message", "")))
        return np.asarray(entry["reached"], float)

    def stop(self) -> None:
        pass


class ReplayCamera:
    """Hands back the recorded raw images, in order."""

    def __init__(self, run_dir: Path, record: dict[str, Any], clock: SimClock):
        self.run_dir = run_dir
        self.images = record.get("images", [])
        self.clock = clock
        self.grabs = 0

    def grab(self, not_before: float | None = None, timeout_s: float | None = None) -> Frame:
        import cv2

        if self.grabs >= len(self.images):
            raise ReplayError(f"the code took image {self.grabs + 1}; the record has "
                              f"{len(self.images)}")
        entry = self.images[self.grabs]
        self.grabs += 1
        name = entry.get("raw_file")
        if not name:
            raise ReplayError("the record keeps no raw images (audit.images was off, or it was "
                              "written by a wocfd before raw images were kept)")
        if not (self.run_dir / name).is_file():
            raise ReplayError(f"{self.run_dir / name}: the raw image is missing")
        image = cv2.imread(str(self.run_dir / name), cv2.IMREAD_UNCHANGED)
        if image is None or image.ndim != 2:
            raise ReplayError(f"{self.run_dir / name}: not a readable grey PNG")
        return Frame(image, self.clock.now(), self.grabs)


class _Comparer:
    """The engine's observer during a replay: compares each detection with the record."""

    def __init__(self, record: dict[str, Any], differences: list[Difference]):
        self.images = record.get("images", [])
        self.differences = differences
        self.seen = 0
        self.transitions: list[tuple[str, str, str]] = []

    def on_image(self, image, stamp, detection, purpose) -> None:
        self.seen += 1
        if self.seen > len(self.images):
            return
        recorded = self.images[self.seen - 1]
        if recorded.get("purpose") != purpose:
            self.differences.append(Difference(f"image {self.seen} purpose",
                                               recorded.get("purpose"), purpose))
        before = _uv(recorded.get("detection"))
        now = None if detection is None else (float(detection.u), float(detection.v))
        if before != now:
            size = math.inf if before is None or now is None else math.dist(before, now)
            self.differences.append(Difference(f"image {self.seen} ({purpose}) cusp px",
                                               _uv_text(before), _uv_text(now), size))

    def on_transition(self, old, new, reason) -> None:
        self.transitions.append((str(old), str(new), reason))


@dataclasses.dataclass
class ReplayReport:
    run_id: str
    verb: str
    recorded_outcome: str
    replayed_outcome: str
    recorded_base_T_wobj: np.ndarray | None
    replayed_base_T_wobj: np.ndarray | None
    message: str
    differences: list[Difference]

    @property
    def identical(self) -> bool:
        return not self.differences

    def to_dict(self) -> dict[str, Any]:
        def frame(m):
            if m is None:
                return None
            xyz, rpy = geometry.pose_to_xyz_rpy_deg(m)
            return {"xyz_mm": [float(v) for v in xyz], "rpy_deg": [float(v) for v in rpy],
                    "base_T_wobj": np.asarray(m).tolist()}
        return {"run_id": self.run_id, "verb": self.verb,
                "recorded_outcome": self.recorded_outcome,
                "replayed_outcome": self.replayed_outcome,
                "recorded": frame(self.recorded_base_T_wobj),
                "replayed": frame(self.replayed_base_T_wobj), "message": self.message,
                "identical": self.identical,
                "differences": [{"where": d.where, "recorded": str(d.recorded),
                                 "replayed": str(d.replayed)} for d in self.differences]}


def replay_run(run_dir: str | Path) -> ReplayReport:
    """Re-run the detections and the math of the run recorded in ``run_dir``, with the engine
    as ``wocfd.calibration.engine.calibrate`` builds it.

    :raises ReplayError: the record lacks what a replay needs
    :raises StoreError: the record is unreadable
    """
    from .calibration import engine

    run_dir = Path(run_dir)
    try:
        record = read_json(run_dir / "record.json", "audit")
    except FileNotFoundError:
        raise StoreError(f"{run_dir}: no record.json (not an audit record directory)") from None
    inputs = record.get("replay")
    if not inputs:
        raise ReplayError(f"{run_dir}: the record has no replay inputs (written by a wocfd "
                          "that did not keep them, or the run failed before it started)")
    spec = spec_from_dict(inputs["work_object"])
    params = params_from_dict(inputs["calibration"])
    cached = (None if inputs.get("camera_calibration") is None else
              CameraCalibration.from_dict(inputs["camera_calibration"]))
    differences: list[Difference] = []
    robot = ReplayRobot(record, differences)
    camera = ReplayCamera(run_dir, record, robot.clock)
    comparer = _Comparer(record, differences)
    run_cls = engine.ImprovedRun
    if params.method == "paper":
        from .calibration.paper import PaperRun
        run_cls = PaperRun
    run = run_cls(robot, camera, spec, params, None if params.method == "paper" else cached,
                  comparer, None)
    run.camera_moved_action = inputs.get("camera_moved", "recalibrate")
    replayed, message, outcome = None, "", "DONE"
    try:
        replayed = run.run().base_T_wobj
    except ReplayError as err:
        outcome, message = "DIVERGED", str(err)
    except WocfdError as err:
        if isinstance(err.__cause__, ReplayError):  # the engine names the step it was in
            outcome, message = "DIVERGED", str(err.__cause__)
        else:
            outcome, message = "FAILED", str(err)
    recorded_result = (record.get("result") or {}).get("calibration") or {}
    recorded = (np.asarray(recorded_result["base_T_wobj"], float)
                if "base_T_wobj" in recorded_result else None)
    recorded_outcome = str(record.get("outcome"))
    if outcome != recorded_outcome:
        differences.append(Difference("outcome", recorded_outcome, outcome))
    elif outcome == "FAILED" and message != record.get("message"):
        differences.append(Difference("failure", record.get("message"), message))
    if outcome == "DONE" and recorded is not None and not np.array_equal(recorded, replayed):
        mm, rad = geometry.frame_error(replayed, recorded)
        differences.append(Difference("frame", _pose_text(recorded), _pose_text(replayed),
                                      mm + math.degrees(rad)))
    for what, used, kept in (("images", camera.grabs, len(camera.images)),
                             ("robot calls", robot.used, len(robot.calls))):
        if outcome != "DIVERGED" and used != kept:
            differences.append(Difference(f"number of {what}", kept, used))
    return ReplayReport(str(record.get("run_id")), str(record.get("verb")), recorded_outcome,
                        outcome, recorded, replayed, message, differences)


def _robot_error(name: str, message: str) -> WocfdError:
    """The error a recorded robot call raised, as the same class where wocfd has it."""
    cls = getattr(errors, name, None)
    if isinstance(cls, type) and issubclass(cls, (errors.DriverOperationError,
                                                  errors.LimitViolation)):
        try:
            return cls(message)
        except TypeError:
            pass
    return errors.DriverOperationError(f"{name}: {message}")


def _uv(detection: Any) -> tuple[float, float] | None:
    if not isinstance(detection, dict) or "u" not in detection:
        return None
    return float(detection["u"]), float(detection["v"])


def _uv_text(uv) -> str:
    return "no cusp" if uv is None else f"({uv[0]:.4f}, {uv[1]:.4f})"


def _pose_text(m: np.ndarray) -> str:
    xyz, rpy = geometry.pose_to_xyz_rpy_deg(m)
    return ("xyz (" + ", ".join(f"{v:.4f}" for v in xyz) + ") mm rpy (" +
            ", ".join(f"{v:.5f}" for v in rpy) + ") deg")
