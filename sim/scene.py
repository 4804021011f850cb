"""Scene files, version 1: the hidden truth of a simulated cell and what its integrator knows.

The schema is ``/work/shared/scenes/README.md`` (a copy of its example is the bundled default
scene, ``scenes/default.yaml``). Every key is checked: an unknown key, a missing required key, a
value of the wrong type or range, a newer ``wocfd_scene`` version and designated points that name
no feature are each a :class:`~wocfd.errors.ConfigError` naming the file, the dotted key and the
reason. Poses are ``{xyz: [x, y, z], rpy_deg: [roll, pitch, yaw]}`` (mm, degrees) with
R = Rz(yaw) Ry(pitch) Rx(roll). Inside, lengths are mm and angles radians.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any, Literal

import numpy as np
import yaml

from wocfd import geometry
from wocfd.calibration.model import FRAME_ROLES, DesignatedPoint, WorkObjectSpec
from wocfd.errors import ConfigError, UnreachableError
from wocfd.typed import coerce

#: the scene-file version this code reads and writes
SCENE_VERSION = 1
ROBOT_MODELS = ("itri-7a6", "free")

#: how far (mm) a frame-defining feature may sit off its axis or plane
_FRAME_TOLERANCE_MM = 1e-6


def _frozen_array(value, shape) -> np.ndarray:
    a = np.array(value, dtype=float).reshape(shape)
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False, kw_only=True)
class SceneCamera:
    """The true camera: pinhole with one radial term, mounted at ``flange_T_camera`` (OpenCV
    axes: x right, y down, z along the view). ``cx``/``cy`` None = the image centre."""

    resolution: tuple[int, int]
    fx: float
    fy: float
    cx: float | None = None
    cy: float | None = None
    k1: float = 0.0
    flange_T_camera: np.ndarray
    blur_px: float = 1.0
    grey_noise: float = 2.0

    def __post_init__(self):
        w, h = self.resolution
        object.__setattr__(self, "resolution", (int(w), int(h)))
        if self.cx is None:
            object.__setattr__(self, "cx", w / 2.0)
        if self.cy is None:
            object.__setattr__(self, "cy", h / 2.0)
        object.__setattr__(self, "flange_T_camera", _frozen_array(self.flange_T_camera, (4, 4)))

    @property
    def matrix(self) -> np.ndarray:
        """The 3x3 intrinsic matrix K."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def project(self, camera_points: np.ndarray) -> np.ndarray:
        """Pixel coordinates (N, 2) of points (N, 3) in the camera frame: normalised coordinates
        x = X/Z, y = Y/Z, distorted by (1 + k1 r^2), then u = cx + fx x, v = cy + fy y."""
        p = np.atleast_2d(np.asarray(camera_points, dtype=float))
        xy = p[:, :2] / p[:, 2:3]
        xy = xy * (1.0 + self.k1 * np.sum(xy * xy, axis=1, keepdims=True))
        return np.column_stack([self.cx + self.fx * xy[:, 0], self.cy + self.fy * xy[:, 1]])


@dataclass(frozen=True, eq=False, kw_only=True)
class SceneRobot:
    """The true robot: kinematic model, power-on pose and the motion-time model."""

    model: Literal["itri-7a6", "free"]
    start: np.ndarray
    repeatability_mm: float = 0.02
    repeatability_rad: float = math.radians(0.001)
    speed_mm_s: float = 250.0
    speed_rad_s: float = math.radians(60.0)
    accel_mm_s2: float = 1200.0
    settle_s: float = 0.2

    def __post_init__(self):
        object.__setattr__(self, "start", _frozen_array(self.start, (4, 4)))


@dataclass(frozen=True, eq=False, kw_only=True)
class SceneWorkObject:
    """The true work object: its pose and every cusp drawn on it (work-object frame, mm)."""

    base_T_wobj: np.ndarray
    features: dict[str, np.ndarray]

    def __post_init__(self):
        object.__setattr__(self, "base_T_wobj", _frozen_array(self.base_T_wobj, (4, 4)))
        object.__setattr__(self, "features",
                           {str(k): _frozen_array(v, (3,)) for k, v in self.features.items()})


@dataclass(frozen=True, eq=False, kw_only=True)
class SceneNominal:
    """What the integrator knows: the nominal pose, and which features are the designated points
    (role -> feature name for origin, x_axis, xy_plane; then extra feature names)."""

    base_T_wobj: np.ndarray
    designated_points: dict[str, str]
    extra_points: tuple[str, ...] = ()

    def __post_init__(self):
        object.__setattr__(self, "base_T_wobj", _frozen_array(self.base_T_wobj, (4, 4)))
        object.__setattr__(self, "designated_points",
                           {role: str(self.designated_points[role]) for role in FRAME_ROLES})
        object.__setattr__(self, "extra_points", tuple(str(n) for n in self.extra_points))


@dataclass(frozen=True, eq=False, kw_only=True)
class Scene:
    """A whole simulated cell. ``source`` is where it came from (a path, or a description)."""

    seed: int
    camera: SceneCamera
    robot: SceneRobot
    work_object: SceneWorkObject
    nominal: SceneNominal
    source: str = "<memory>"

    @property
    def name(self) -> str:
        """A short name: the file's stem, or ``source`` when it is not a file."""
        return Path(self.source).stem if self.source.endswith((".yaml", ".yml")) else self.source

    def work_object_spec(self, id: int = 1,  # noqa: A002 (the config key and callers say id)
                         name: str | None = None) -> WorkObjectSpec:
        """The work object as the calibration sees it: the nominal pose and the designated points,
        whose CAD coordinates are the features' coordinates (roles origin, x_axis, xy_plane, then
        the extras)."""
        feats = self.work_object.features
        points = [DesignatedPoint(role, fname, feats[fname])
                  for role, fname in self.nominal.designated_points.items()]
        points += [DesignatedPoint("extra", fname, feats[fname])
                   for fname in self.nominal.extra_points]
        return WorkObjectSpec(id=id, name=name or self.name,
                              nominal_base_T_wobj=np.array(self.nominal.base_T_wobj),
                              points=tuple(points))

    def replace(self, **changes) -> Scene:
        """A copy with some top-level fields replaced (``dataclasses.replace``)."""
        return dataclasses.replace(self, **changes)


# --- reading ---------------------------------------------------------------------------------

def load_scene(path) -> Scene:
    """Read and check a scene file.

    :raises ConfigError: unreadable file, invalid YAML, or any schema violation
    """
    path = str(path)
    try:
        text = Path(path).read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as err:
        raise ConfigError(path, "(file)", f"cannot read the scene file: {err}") from err
    try:
        mapping = yaml.safe_load(text)
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        where = f"line {mark.line + 1}" if mark is not None else "(yaml)"
        raise ConfigError(path, where, f"invalid YAML: {getattr(err, 'problem', None) or err}") \
            from err
    return parse_scene(mapping, path)


def default_scene() -> Scene:
    """The bundled default scene (the example of the scene-file README, seed 42)."""
    ref = resources.files("wocfd.sim") / "scenes" / "default.yaml"
    mapping = yaml.safe_load(ref.read_text(encoding="utf-8"))
    return parse_scene(mapping, str(ref))


def parse_scene(mapping: Any, source: str = "<memory>") -> Scene:
    """Check a scene mapping (as ``yaml.safe_load`` returns it) and build the :class:`Scene`.

    :param source: the file it came from, for error messages and :attr:`Scene.source`
    :raises ConfigError: naming ``source``, the dotted key and the reason
    """
    f = source
    if not isinstance(mapping, dict):
        raise ConfigError(f, "(top)", f"a scene must be a YAML mapping, got {_kind(mapping)}")
    _check_version(mapping, f)
    top = _block(mapping, f, "", required=("wocfd_scene", "seed", "camera", "robot",
                                           "work_object", "nominal"))
    seed = coerce(top["seed"], int, file=f, key="seed")
    if seed < 0:
        raise ConfigError(f, "seed", f"must not be negative, got {seed}")
    camera = _camera(top["camera"], f)
    robot = _robot(top["robot"], f)
    work_object = _work_object(top["work_object"], f)
    nominal = _nominal(top["nominal"], f, work_object)
    return Scene(seed=seed, camera=camera, robot=robot, work_object=work_object, nominal=nominal,
                 source=source)


def _check_version(mapping: dict, f: str) -> None:
    if "wocfd_scene" not in mapping:
        raise ConfigError(f, "wocfd_scene", "required key is missing (the scene-file version, "
                          f"{SCENE_VERSION}); is this a wocfd scene file?")
    version = mapping["wocfd_scene"]
    whole = isinstance(version, int) and not isinstance(version, bool)
    if whole and version > SCENE_VERSION:
        raise ConfigError(f, "wocfd_scene", f"scene version {version} is newer than this wocfd "
                          f"reads (version {SCENE_VERSION}); please update wocfd")
    if not whole or version != SCENE_VERSION:
        raise ConfigError(f, "wocfd_scene", f"must be {SCENE_VERSION}, got {version!r}")


def _camera(value: Any, f: str) -> SceneCamera:
    b = _block(value, f, "camera", required=("resolution", "fx", "fy", "flange_T_camera"),
               optional=("cx", "cy", "k1", "blur_px", "grey_noise"))
    w, h = coerce(b["resolution"], tuple[int, int], file=f, key="camera.resolution")
    if w <= 0 or h <= 0:
        raise ConfigError(f, "camera.resolution", f"must be two positive widths, got {[w, h]}")
    out: dict[str, Any] = {"resolution": (w, h)}
    for key in ("fx", "fy"):
        out[key] = _number(b[key], f, f"camera.{key}", positive=True)
    for key in ("cx", "cy", "k1"):
        if key in b:
            out[key] = _number(b[key], f, f"camera.{key}")
    for key in ("blur_px", "grey_noise"):
        if key in b:
            out[key] = _number(b[key], f, f"camera.{key}", non_negative=True)
    out["flange_T_camera"] = _pose(b["flange_T_camera"], f, "camera.flange_T_camera")
    return SceneCamera(**out)


_ROBOT_NUMBERS = {  # file key -> (field, positive (else non-negative), degrees in the file)
    "repeatability_mm": ("repeatability_mm", False, False),
    "repeatability_deg": ("repeatability_rad", False, True),
    "speed_mm_s": ("speed_mm_s", True, False),
    "speed_deg_s": ("speed_rad_s", True, True),
    "accel_mm_s2": ("accel_mm_s2", True, False),
    "settle_s": ("settle_s", False, False),
}


def _robot(value: Any, f: str) -> SceneRobot:
    b = _block(value, f, "robot", required=("model", "start"), optional=tuple(_ROBOT_NUMBERS))
    model = coerce(b["model"], Literal["itri-7a6", "free"], file=f, key="robot.model")
    out: dict[str, Any] = {"model": model, "start": _pose(b["start"], f, "robot.start")}
    for key, (name, positive, degrees) in _ROBOT_NUMBERS.items():
        if key in b:
            v = _number(b[key], f, f"robot.{key}", positive=positive, non_negative=not positive)
            out[name] = math.radians(v) if degrees else v
    if model == "itri-7a6":
        from .kinematics import Itri7A6
        try:
            Itri7A6().inverse(out["start"])
        except UnreachableError as err:
            raise ConfigError(f, "robot.start", f"the itri-7a6 cannot reach it: {err}") from err
    return SceneRobot(**out)


def _work_object(value: Any, f: str) -> SceneWorkObject:
    b = _block(value, f, "work_object", required=("base_T_wobj", "features"))
    pose = _pose(b["base_T_wobj"], f, "work_object.base_T_wobj")
    raw = b["features"]
    if not isinstance(raw, dict) or not raw:
        raise ConfigError(f, "work_object.features", "must be a mapping of feature names to "
                          f"[x, y, z] (mm), got {_kind(raw)}")
    features = {}
    for name, xyz in raw.items():
        if not isinstance(name, str) or not name:
            raise ConfigError(f, f"work_object.features.{name}", "feature names must be "
                              f"non-empty strings, got {name!r}")
        key = f"work_object.features.{name}"
        features[name] = np.array(coerce(xyz, tuple[float, float, float], file=f, key=key))
    return SceneWorkObject(base_T_wobj=pose, features=features)


def _nominal(value: Any, f: str, work_object: SceneWorkObject) -> SceneNominal:
    b = _block(value, f, "nominal", required=("base_T_wobj", "designated_points"),
               optional=("extra_points",))
    pose = _pose(b["base_T_wobj"], f, "nominal.base_T_wobj")
    roles = _block(b["designated_points"], f, "nominal.designated_points",
                   required=FRAME_ROLES)
    feats = work_object.features
    known = ", ".join(feats)
    designated: dict[str, str] = {}
    for role in FRAME_ROLES:
        key = f"nominal.designated_points.{role}"
        name = coerce(roles[role], str, file=f, key=key)
        if name not in feats:
            raise ConfigError(f, key, f"names no feature {name!r} (work_object.features has: "
                              f"{known})")
        if name in designated.values():
            raise ConfigError(f, key, f"feature {name!r} is already designated as another role")
        designated[role] = name
    extras = coerce(b.get("extra_points", []), list[str], file=f, key="nominal.extra_points")
    for i, name in enumerate(extras):
        key = f"nominal.extra_points[{i}]"
        if name not in feats:
            raise ConfigError(f, key, f"names no feature {name!r} (work_object.features has: "
                              f"{known})")
        if name in designated.values() or name in extras[:i]:
            raise ConfigError(f, key, f"feature {name!r} is already a designated point")
    _check_frame_features(f, designated, feats)
    return SceneNominal(base_T_wobj=pose, designated_points=designated, extra_points=tuple(extras))


def _check_frame_features(f: str, designated: dict[str, str], feats: dict) -> None:
    """The first three designated features must be the frame's origin, a point on its +X axis
    and a point in its XY plane on the +Y side, else the frame they define is not base_T_wobj."""
    o, x, xy = (feats[designated[r]] for r in FRAME_ROLES)
    tol = _FRAME_TOLERANCE_MM
    key = "nominal.designated_points"
    if np.max(np.abs(o)) > tol:
        raise ConfigError(f, f"{key}.origin", f"feature {designated['origin']!r} is at "
                          f"{o.tolist()}, not at the work-object origin [0, 0, 0]")
    if abs(x[1]) > tol or abs(x[2]) > tol or not x[0] > tol:
        raise ConfigError(f, f"{key}.x_axis", f"feature {designated['x_axis']!r} at "
                          f"{x.tolist()} is not on the work object's +X axis")
    if abs(xy[2]) > tol or not xy[1] > tol:
        raise ConfigError(f, f"{key}.xy_plane", f"feature {designated['xy_plane']!r} at "
                          f"{xy.tolist()} is not in the work object's XY plane on the +Y side")


# --- small checked readers -------------------------------------------------------------------

def _kind(value: Any) -> str:
    return "nothing" if value is None else f"{type(value).__name__} {value!r}"


def _block(value: Any, f: str, key: str, required: tuple[str, ...] = (),
           optional: tuple[str, ...] = ()) -> dict[str, Any]:
    """``value`` checked as a mapping with exactly these keys (required ones present)."""
    where = key or "(top)"
    if not isinstance(value, dict):
        raise ConfigError(f, where, f"must be a mapping, got {_kind(value)}")
    accepted = required + optional
    for name in value:
        if name not in accepted:
            raise ConfigError(f, f"{key}.{name}" if key else str(name),
                              f"unknown key (accepted: {', '.join(accepted)})")
    for name in required:
        if name not in value:
            raise ConfigError(f, f"{key}.{name}" if key else name, "required key is missing")
    return value


def _number(value: Any, f: str, key: str, positive: bool = False,
            non_negative: bool = False) -> float:
    v = coerce(value, float, file=f, key=key)
    if positive and not v > 0.0:
        raise ConfigError(f, key, f"must be positive, got {v!r}")
    if non_negative and not v >= 0.0:
        raise ConfigError(f, key, f"must not be negative, got {v!r}")
    return v


def _pose(value: Any, f: str, key: str) -> np.ndarray:
    b = _block(value, f, key, required=("xyz", "rpy_deg"))
    xyz = coerce(b["xyz"], tuple[float, float, float], file=f, key=f"{key}.xyz")
    rpy = coerce(b["rpy_deg"], tuple[float, float, float], file=f, key=f"{key}.rpy_deg")
    return geometry.pose_from_xyz_rpy_deg(xyz, rpy)


# --- writing ---------------------------------------------------------------------------------

def _pose_mapping(transform: np.ndarray) -> dict[str, list[float]]:
    xyz, rpy = geometry.pose_to_xyz_rpy_deg(np.asarray(transform))
    return {"xyz": [float(v) for v in xyz], "rpy_deg": [float(v) for v in rpy]}


def scene_to_mapping(scene: Scene) -> dict[str, Any]:
    """The scene as a version-1 mapping, every key written (``parse_scene`` reads it back)."""
    cam, rob, wo, nom = scene.camera, scene.robot, scene.work_object, scene.nominal
    return {
        "wocfd_scene": SCENE_VERSION,
        "seed": int(scene.seed),
        "camera": {
            "resolution": [int(cam.resolution[0]), int(cam.resolution[1])],
            "fx": float(cam.fx), "fy": float(cam.fy),
            "cx": float(cam.cx), "cy": float(cam.cy), "k1": float(cam.k1),
            "flange_T_camera": _pose_mapping(cam.flange_T_camera),
            "blur_px": float(cam.blur_px), "grey_noise": float(cam.grey_noise),
        },
        "robot": {
            "model": rob.model,
            "start": _pose_mapping(rob.start),
            "repeatability_mm": float(rob.repeatability_mm),
            "repeatability_deg": math.degrees(rob.repeatability_rad),
            "speed_mm_s": float(rob.speed_mm_s),
            "speed_deg_s": math.degrees(rob.speed_rad_s),
            "accel_mm_s2": float(rob.accel_mm_s2),
            "settle_s": float(rob.settle_s),
        },
        "work_object": {
            "base_T_wobj": _pose_mapping(wo.base_T_wobj),
            "features": {name: [float(v) for v in xyz] for name, xyz in wo.features.items()},
        },
        "nominal": {
            "base_T_wobj": _pose_mapping(nom.base_T_wobj),
            "designated_points": dict(nom.designated_points),
            "extra_points": list(nom.extra_points),
        },
    }
