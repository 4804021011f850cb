"""Scene files, versions 1 and 2: the hidden truth of a simulated cell and what its integrator
knows.

The schema is ``docs/scenes.md`` (the bundled default scene, ``scenes/default.yaml``, is its
version-1 example). Version 2 adds a real cell's imperfections (kinematic error, vibration, lens
terms, defocus, mount drift, lighting, texture, clutter, feature style) and the tool used for the
tool-point error; every one defaults to version-1 behaviour. Every key is checked: an unknown
key, a missing required key, a value of the wrong type or range, a version-2 key in a version-1
file, a newer ``wocfd_scene`` version and designated points that name no feature are each a
:class:`~wocfd.errors.ConfigError` naming the file, the dotted key and the reason. Poses are
``{xyz: [x, y, z], rpy_deg: [roll, pitch, yaw]}`` (mm, degrees) with R = Rz(yaw) Ry(pitch)
Rx(roll). Inside, lengths are mm and angles radians.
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

#: the newest scene-file version this code reads (it reads every version from 1 on)
SCENE_VERSION = 2
#: keys that need ``wocfd_scene: 2`` (dotted, as in the file)
VERSION_2_KEYS = ("camera.k2", "camera.p1", "camera.p2", "camera.focus_mm",
                  "camera.blur_per_mm_defocus", "camera.drift_per_run", "robot.kinematic_error",
                  "robot.settle_vibration", "robot.repeatability_at_start", "lighting",
                  "work_object.background", "work_object.clutter", "work_object.feature_style",
                  "evaluation")
BACKGROUNDS = ("none", "noise", "machined")
ROBOT_MODELS = ("itri-7a6", "free")

#: how far (mm) a frame-defining feature may sit off its axis or plane
_FRAME_TOLERANCE_MM = 1e-6


def _frozen_array(value, shape) -> np.ndarray:
    a = np.array(value, dtype=float).reshape(shape)
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False, kw_only=True)
class SceneCamera:
    """The true camera: pinhole with OpenCV's radial (k1, k2) and tangential (p1, p2) terms,
    mounted at ``flange_T_camera`` (OpenCV axes: x right, y down, z along the view).
    ``cx``/``cy`` None = the image centre. ``focus_mm`` None = no defocus blur;
    ``drift_xyz_mm``/``drift_rpy_rad`` bound the mount's move between two runs."""

    resolution: tuple[int, int]
    fx: float
    fy: float
    cx: float | None = None
    cy: float | None = None
    k1: float = 0.0
    k2: float = 0.0
    p1: float = 0.0
    p2: float = 0.0
    flange_T_camera: np.ndarray
    blur_px: float = 1.0
    grey_noise: float = 2.0
    focus_mm: float | None = None
    blur_per_mm_defocus: float = 0.0
    drift_xyz_mm: tuple[float, float, float] = (0.0, 0.0, 0.0)
    drift_rpy_rad: tuple[float, float, float] = (0.0, 0.0, 0.0)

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

    @property
    def distortion(self) -> tuple[float, float, float, float]:
        """OpenCV's first four distortion coefficients (k1, k2, p1, p2)."""
        return (self.k1, self.k2, self.p1, self.p2)

    @property
    def drifts(self) -> bool:
        return any(self.drift_xyz_mm) or any(self.drift_rpy_rad)

    def project(self, camera_points: np.ndarray) -> np.ndarray:
        """Pixel coordinates (N, 2) of points (N, 3) in the camera frame: normalised coordinates
        x = X/Z, y = Y/Z, distorted by OpenCV's model (k1, k2, p1, p2), then u = cx + fx x_d,
        v = cy + fy y_d."""
        p = np.atleast_2d(np.asarray(camera_points, dtype=float))
        x, y = distort(p[:, 0] / p[:, 2], p[:, 1] / p[:, 2], self.distortion)
        return np.column_stack([self.cx + self.fx * x, self.cy + self.fy * y])


def distort(x: np.ndarray, y: np.ndarray, coefficients) -> tuple[np.ndarray, np.ndarray]:
    """OpenCV's lens model on normalised coordinates: x_d = x (1 + k1 r^2 + k2 r^4)
    + 2 p1 x y + p2 (r^2 + 2 x^2), y_d = y (1 + k1 r^2 + k2 r^4) + p1 (r^2 + 2 y^2) + 2 p2 x y."""
    k1, k2, p1, p2 = (float(c) for c in coefficients)
    r2 = x * x + y * y
    radial = 1.0 + r2 * (k1 + k2 * r2)
    return (x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x),
            y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y)


@dataclass(frozen=True, eq=False, kw_only=True)
class KinematicError:
    """How the real arm differs from its controller's model: sigmas of the link lengths (a, d)
    and joint angles (alpha, theta offsets) drawn from the scene seed, or explicit DH deltas
    (one row [da_mm, dd_mm, dalpha_rad, dtheta_rad] per joint)."""

    length_sigma_mm: float = 0.0
    angle_sigma_rad: float = 0.0
    dh_delta: np.ndarray | None = None

    def __post_init__(self):
        if self.dh_delta is not None:
            object.__setattr__(self, "dh_delta", _frozen_array(self.dh_delta, (6, 4)))


@dataclass(frozen=True, kw_only=True)
class Vibration:
    """A flange oscillation started by every stop: amplitude (mm, at the stop) decaying with
    time constant ``decay_s``, at ``frequency_hz``."""

    amplitude_mm: float
    frequency_hz: float
    decay_s: float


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
    kinematic_error: KinematicError | None = None
    settle_vibration: Vibration | None = None
    repeatability_at_start: bool = False

    def __post_init__(self):
        object.__setattr__(self, "start", _frozen_array(self.start, (4, 4)))


@dataclass(frozen=True, kw_only=True)
class Specular:
    """Reflections of ``count`` lights on the metal plate: spots ``radius_px`` wide adding up to
    ``level`` grey levels."""

    count: int = 0
    radius_px: float = 20.0
    level: float = 60.0


@dataclass(frozen=True, kw_only=True)
class Lighting:
    """Shop lighting, drawn per image: grey = gain * ideal + offset, times a linear gradient (up
    to ``gradient`` across the image, any direction) and a vignetting (``vignetting`` darker at
    the corners), plus specular spots."""

    gain: tuple[float, float] = (1.0, 1.0)
    offset: tuple[float, float] = (0.0, 0.0)
    gradient: float = 0.0
    vignetting: float = 0.0
    specular: Specular = Specular()

    @property
    def active(self) -> bool:
        return (self.gain != (1.0, 1.0) or self.offset != (0.0, 0.0) or self.gradient > 0.0
                or self.vignetting > 0.0 or self.specular.count > 0)


@dataclass(frozen=True, kw_only=True)
class Background:
    """The plate's surface: ``texture`` none, noise (grain) or machined (milling marks), at
    ``contrast`` (fraction of the plate grey, peak)."""

    texture: str = "none"
    contrast: float = 0.0


@dataclass(frozen=True, kw_only=True)
class Clutter:
    """What else is on the part (drawn from the scene seed): cusps, dark holes, straight dark
    grooves, engraved text; each at least ``min_distance_mm`` from every feature.
    ``lookalikes`` of the clutter corners copy a designated feature's shape."""

    corners: int = 0
    holes: int = 0
    edges: int = 0
    text: int = 0
    min_distance_mm: float = 40.0
    lookalikes: int = 0

    @property
    def empty(self) -> bool:
        return not (self.corners or self.holes or self.edges or self.text)


@dataclass(frozen=True, kw_only=True)
class FeatureStyle:
    """How a cusp is made: its vertex rounded with this radius (mm); its face ``height_mm``
    above (positive: a boss) or below (negative: a pocket) the plate."""

    vertex_radius_mm: float = 0.0
    height_mm: float = 0.0


@dataclass(frozen=True, eq=False, kw_only=True)
class SceneWorkObject:
    """The true work object: its pose and every cusp drawn on it (work-object frame, mm)."""

    base_T_wobj: np.ndarray
    features: dict[str, np.ndarray]
    background: Background = Background()
    clutter: Clutter = Clutter()
    feature_style: FeatureStyle = FeatureStyle()

    def __post_init__(self):
        object.__setattr__(self, "base_T_wobj", _frozen_array(self.base_T_wobj, (4, 4)))
        object.__setattr__(self, "features",
                           {str(k): _frozen_array(v, (3,)) for k, v in self.features.items()})


@dataclass(frozen=True, eq=False, kw_only=True)
class Evaluation:
    """How the simulator scores a result: the tool (``flange_T_tool``) commanded onto the
    designated points and onto a ``grid`` over the part."""

    flange_T_tool: np.ndarray = dataclasses.field(
        default_factory=lambda: geometry.make_transform(np.eye(3), [0.0, 0.0, 150.0]))
    grid: tuple[int, int] = (5, 5)

    def __post_init__(self):
        object.__setattr__(self, "flange_T_tool", _frozen_array(self.flange_T_tool, (4, 4)))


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
    lighting: Lighting = Lighting()
    evaluation: Evaluation = dataclasses.field(default_factory=Evaluation)
    source: str = "<memory>"
    version: int = 1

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

def bundled_scenes() -> list[str]:
    """The names of the scenes shipped with wocfd (``default``, ``paper-table2``, ...)."""
    folder = resources.files("wocfd.sim") / "scenes"
    return sorted(p.name[:-len(".yaml")] for p in folder.iterdir() if p.name.endswith(".yaml"))


def scene_file(path) -> str:
    """The file a scene argument names: a path as given, or, for a bare name (no path
    separator) that is no file here, the bundled scene of that name: ``paper-table2`` and
    ``paper-table2.yaml`` are ``sim/scenes/paper-table2.yaml`` from any directory."""
    text = str(path)
    if "/" in text or "\\" in text or Path(text).exists():
        return text
    name = text if text.endswith(".yaml") else f"{text}.yaml"
    bundled = resources.files("wocfd.sim") / "scenes" / name
    return str(bundled) if bundled.is_file() else text


def load_scene(path) -> Scene:
    """Read and check a scene file; a bare name is a bundled scene (:func:`scene_file`).

    :raises ConfigError: unreadable file, invalid YAML, or any schema violation
    """
    path = scene_file(path)
    try:
        text = Path(path).read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as err:
        hint = "" if "/" in path else f" (bundled scenes: {', '.join(bundled_scenes())})"
        raise ConfigError(path, "(file)", f"cannot read the scene file: {err}{hint}") from err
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
    version = _check_version(mapping, f)
    if version < 2:
        _refuse_version_2_keys(mapping, f)
    top = _block(mapping, f, "", required=("wocfd_scene", "seed", "camera", "robot",
                                           "work_object", "nominal"),
                 optional=("lighting", "evaluation"))
    seed = coerce(top["seed"], int, file=f, key="seed")
    if seed < 0:
        raise ConfigError(f, "seed", f"must not be negative, got {seed}")
    camera = _camera(top["camera"], f)
    robot = _robot(top["robot"], f)
    work_object = _work_object(top["work_object"], f)
    nominal = _nominal(top["nominal"], f, work_object)
    extra: dict[str, Any] = {}
    if "lighting" in top:
        extra["lighting"] = _lighting(top["lighting"], f)
    if "evaluation" in top:
        extra["evaluation"] = _evaluation(top["evaluation"], f)
    return Scene(seed=seed, camera=camera, robot=robot, work_object=work_object, nominal=nominal,
                 source=source, version=version, **extra)


def _check_version(mapping: dict, f: str) -> int:
    if "wocfd_scene" not in mapping:
        raise ConfigError(f, "wocfd_scene", "required key is missing (the scene-file version, "
                          f"1 or {SCENE_VERSION}); is this a wocfd scene file?")
    version = mapping["wocfd_scene"]
    whole = isinstance(version, int) and not isinstance(version, bool)
    if whole and version > SCENE_VERSION:
        raise ConfigError(f, "wocfd_scene", f"scene version {version} is newer than this wocfd "
                          f"reads (version {SCENE_VERSION}); please update wocfd")
    if not whole or version < 1:
        raise ConfigError(f, "wocfd_scene", f"must be 1 or {SCENE_VERSION}, got {version!r}")
    return version


def _refuse_version_2_keys(mapping: dict, f: str) -> None:
    for dotted in VERSION_2_KEYS:
        block, _, key = dotted.rpartition(".")
        holder = mapping.get(block) if block else mapping
        if isinstance(holder, dict) and key in holder:
            raise ConfigError(f, dotted, "is a version-2 key; write wocfd_scene: 2 to use it")


def _camera(value: Any, f: str) -> SceneCamera:
    b = _block(value, f, "camera", required=("resolution", "fx", "fy", "flange_T_camera"),
               optional=("cx", "cy", "k1", "k2", "p1", "p2", "blur_px", "grey_noise",
                         "focus_mm", "blur_per_mm_defocus", "drift_per_run"))
    w, h = coerce(b["resolution"], tuple[int, int], file=f, key="camera.resolution")
    if w <= 0 or h <= 0:
        raise ConfigError(f, "camera.resolution", f"must be two positive widths, got {[w, h]}")
    out: dict[str, Any] = {"resolution": (w, h)}
    for key in ("fx", "fy"):
        out[key] = _number(b[key], f, f"camera.{key}", positive=True)
    for key in ("cx", "cy", "k1", "k2", "p1", "p2"):
        if key in b:
            out[key] = _number(b[key], f, f"camera.{key}")
    for key in ("blur_px", "grey_noise", "blur_per_mm_defocus"):
        if key in b:
            out[key] = _number(b[key], f, f"camera.{key}", non_negative=True)
    if "focus_mm" in b:
        out["focus_mm"] = _number(b["focus_mm"], f, "camera.focus_mm", positive=True)
    if "drift_per_run" in b:
        key = "camera.drift_per_run"
        d = _block(b["drift_per_run"], f, key, optional=("xyz_mm", "rpy_deg"))
        out["drift_xyz_mm"] = _triple(d.get("xyz_mm", 0.0), f, f"{key}.xyz_mm")
        out["drift_rpy_rad"] = tuple(math.radians(v) for v in
                                     _triple(d.get("rpy_deg", 0.0), f, f"{key}.rpy_deg"))
    out["flange_T_camera"] = _pose(b["flange_T_camera"], f, "camera.flange_T_camera")
    return SceneCamera(**out)


def _triple(value: Any, f: str, key: str) -> tuple[float, float, float]:
    """A non-negative bound per axis: one number for all three, or [x, y, z]."""
    if isinstance(value, (list, tuple)):
        v = coerce(value, tuple[float, float, float], file=f, key=key)
    else:
        v = (coerce(value, float, file=f, key=key),) * 3
    if min(v) < 0.0:
        raise ConfigError(f, key, f"must not be negative, got {list(v)}")
    return tuple(float(x) for x in v)


def _range(value: Any, f: str, key: str, non_negative: bool = False) -> tuple[float, float]:
    """``[lo, hi]`` with lo <= hi (one number means lo = hi)."""
    if isinstance(value, (list, tuple)):
        lo, hi = coerce(value, tuple[float, float], file=f, key=key)
    else:
        lo = hi = coerce(value, float, file=f, key=key)
    if lo > hi:
        raise ConfigError(f, key, f"must be [lo, hi] with lo <= hi, got {[lo, hi]}")
    if non_negative and lo < 0.0:
        raise ConfigError(f, key, f"must not be negative, got {[lo, hi]}")
    return (float(lo), float(hi))


_ROBOT_NUMBERS = {  # file key -> (field, positive (else non-negative), degrees in the file)
    "repeatability_mm": ("repeatability_mm", False, False),
    "repeatability_deg": ("repeatability_rad", False, True),
    "speed_mm_s": ("speed_mm_s", True, False),
    "speed_deg_s": ("speed_rad_s", True, True),
    "accel_mm_s2": ("accel_mm_s2", True, False),
    "settle_s": ("settle_s", False, False),
}


def _robot(value: Any, f: str) -> SceneRobot:
    b = _block(value, f, "robot", required=("model", "start"),
               optional=tuple(_ROBOT_NUMBERS) + ("kinematic_error", "settle_vibration",
                                                 "repeatability_at_start"))
    model = coerce(b["model"], Literal["itri-7a6", "free"], file=f, key="robot.model")
    out: dict[str, Any] = {"model": model, "start": _pose(b["start"], f, "robot.start")}
    for key, (name, positive, degrees) in _ROBOT_NUMBERS.items():
        if key in b:
            v = _number(b[key], f, f"robot.{key}", positive=positive, non_negative=not positive)
            out[name] = math.radians(v) if degrees else v
    if "kinematic_error" in b:
        out["kinematic_error"] = _kinematic_error(b["kinematic_error"], f)
    if "repeatability_at_start" in b:
        out["repeatability_at_start"] = coerce(b["repeatability_at_start"], bool, file=f,
                                               key="robot.repeatability_at_start")
    if "settle_vibration" in b:
        key = "robot.settle_vibration"
        v = _block(b["settle_vibration"], f, key,
                   required=("amplitude_mm", "frequency_hz", "decay_s"))
        out["settle_vibration"] = Vibration(
            amplitude_mm=_number(v["amplitude_mm"], f, f"{key}.amplitude_mm", non_negative=True),
            frequency_hz=_number(v["frequency_hz"], f, f"{key}.frequency_hz", positive=True),
            decay_s=_number(v["decay_s"], f, f"{key}.decay_s", positive=True))
    if model == "itri-7a6":
        from .kinematics import Itri7A6
        try:
            Itri7A6().inverse(out["start"])
        except UnreachableError as err:
            raise ConfigError(f, "robot.start", f"the itri-7a6 cannot reach it: {err}") from err
    return SceneRobot(**out)


def _kinematic_error(value: Any, f: str) -> KinematicError:
    key = "robot.kinematic_error"
    b = _block(value, f, key, optional=("length_sigma_mm", "angle_sigma_deg", "dh_delta"))
    if "dh_delta" in b:
        if "length_sigma_mm" in b or "angle_sigma_deg" in b:
            raise ConfigError(f, f"{key}.dh_delta", "give either dh_delta or the sigmas, not both")
        rows = coerce(b["dh_delta"], list[tuple[float, float, float, float]], file=f,
                      key=f"{key}.dh_delta")
        if len(rows) != 6:
            raise ConfigError(f, f"{key}.dh_delta", "needs one row [da_mm, dd_mm, dalpha_deg, "
                              f"dtheta_deg] per joint (6), got {len(rows)}")
        delta = np.array(rows, dtype=float)
        delta[:, 2:] = np.radians(delta[:, 2:])
        return KinematicError(dh_delta=delta)
    return KinematicError(
        length_sigma_mm=_number(b.get("length_sigma_mm", 0.0), f, f"{key}.length_sigma_mm",
                                non_negative=True),
        angle_sigma_rad=math.radians(_number(b.get("angle_sigma_deg", 0.0), f,
                                             f"{key}.angle_sigma_deg", non_negative=True)))


def _lighting(value: Any, f: str) -> Lighting:
    b = _block(value, f, "lighting",
               optional=("gain", "offset", "gradient", "vignetting", "specular"))
    out: dict[str, Any] = {}
    if "gain" in b:
        out["gain"] = _range(b["gain"], f, "lighting.gain", non_negative=True)
    if "offset" in b:
        out["offset"] = _range(b["offset"], f, "lighting.offset")
    for key in ("gradient", "vignetting"):
        if key in b:
            out[key] = _number(b[key], f, f"lighting.{key}", non_negative=True)
            if out[key] >= 1.0:
                raise ConfigError(f, f"lighting.{key}", f"must be below 1, got {out[key]}")
    if "specular" in b:
        key = "lighting.specular"
        sp = _block(b["specular"], f, key, optional=("count", "radius_px", "level"))
        count = coerce(sp.get("count", 0), int, file=f, key=f"{key}.count")
        if count < 0:
            raise ConfigError(f, f"{key}.count", f"must not be negative, got {count}")
        out["specular"] = Specular(
            count=count,
            radius_px=_number(sp.get("radius_px", 20.0), f, f"{key}.radius_px", positive=True),
            level=_number(sp.get("level", 60.0), f, f"{key}.level", non_negative=True))
    return Lighting(**out)


def _evaluation(value: Any, f: str) -> Evaluation:
    b = _block(value, f, "evaluation", optional=("flange_T_tool", "grid"))
    out: dict[str, Any] = {}
    if "flange_T_tool" in b:
        out["flange_T_tool"] = _pose(b["flange_T_tool"], f, "evaluation.flange_T_tool")
    if "grid" in b:
        n, m = coerce(b["grid"], tuple[int, int], file=f, key="evaluation.grid")
        if n < 2 or m < 2:
            raise ConfigError(f, "evaluation.grid", f"needs at least 2 x 2 points, got {[n, m]}")
        out["grid"] = (n, m)
    return Evaluation(**out)


def _work_object_v2(b: dict, f: str) -> dict[str, Any]:
    out: dict[str, Any] = {}
    if "background" in b:
        key = "work_object.background"
        bg = _block(b["background"], f, key, optional=("texture", "contrast"))
        texture = coerce(bg.get("texture", "none"), Literal["none", "noise", "machined"], file=f,
                         key=f"{key}.texture")
        contrast = _number(bg.get("contrast", 0.1 if texture != "none" else 0.0), f,
                           f"{key}.contrast", non_negative=True)
        if contrast >= 1.0:
            raise ConfigError(f, f"{key}.contrast", f"must be below 1, got {contrast}")
        out["background"] = Background(texture=texture, contrast=contrast)
    if "clutter" in b:
        key = "work_object.clutter"
        c = _block(b["clutter"], f, key, optional=("corners", "holes", "edges", "text",
                                                   "min_distance_mm", "lookalikes"))
        counts = {}
        for name in ("corners", "holes", "edges", "text", "lookalikes"):
            counts[name] = coerce(c.get(name, 0), int, file=f, key=f"{key}.{name}")
            if counts[name] < 0:
                raise ConfigError(f, f"{key}.{name}", f"must not be negative, got {counts[name]}")
        if counts["lookalikes"] > counts["corners"]:
            raise ConfigError(f, f"{key}.lookalikes", "cannot exceed the number of corners "
                              f"({counts['corners']})")
        out["clutter"] = Clutter(**counts, min_distance_mm=_number(
            c.get("min_distance_mm", 40.0), f, f"{key}.min_distance_mm", non_negative=True))
    if "feature_style" in b:
        key = "work_object.feature_style"
        st = _block(b["feature_style"], f, key, optional=("vertex_radius_mm", "height_mm"))
        out["feature_style"] = FeatureStyle(
            vertex_radius_mm=_number(st.get("vertex_radius_mm", 0.0), f,
                                     f"{key}.vertex_radius_mm", non_negative=True),
            height_mm=_number(st.get("height_mm", 0.0), f, f"{key}.height_mm"))
        if abs(out["feature_style"].height_mm) > 20.0:
            raise ConfigError(f, f"{key}.height_mm", "must be within +-20 mm")
        if out["feature_style"].vertex_radius_mm > 5.0:
            raise ConfigError(f, f"{key}.vertex_radius_mm", "must be at most 5 mm")
    return out


def _work_object(value: Any, f: str) -> SceneWorkObject:
    b = _block(value, f, "work_object", required=("base_T_wobj", "features"),
               optional=("background", "clutter", "feature_style"))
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
    return SceneWorkObject(base_T_wobj=pose, features=features, **_work_object_v2(b, f))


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


def version_2_mapping(scene: Scene) -> dict[str, dict[str, Any]]:
    """The version-2 keys of ``scene`` that differ from their defaults, by block ("" = top)."""
    cam, rob, wo = scene.camera, scene.robot, scene.work_object
    out: dict[str, dict[str, Any]] = {"camera": {}, "robot": {}, "work_object": {}, "": {}}
    for key in ("k2", "p1", "p2"):
        if getattr(cam, key):
            out["camera"][key] = float(getattr(cam, key))
    if cam.focus_mm is not None:
        out["camera"]["focus_mm"] = float(cam.focus_mm)
    if cam.blur_per_mm_defocus:
        out["camera"]["blur_per_mm_defocus"] = float(cam.blur_per_mm_defocus)
    if cam.drifts:
        out["camera"]["drift_per_run"] = {
            "xyz_mm": [float(v) for v in cam.drift_xyz_mm],
            "rpy_deg": [math.degrees(v) for v in cam.drift_rpy_rad]}
    ke = rob.kinematic_error
    if ke is not None:
        if ke.dh_delta is not None:
            rows = np.array(ke.dh_delta)
            rows[:, 2:] = np.degrees(rows[:, 2:])
            out["robot"]["kinematic_error"] = {"dh_delta": rows.tolist()}
        else:
            out["robot"]["kinematic_error"] = {
                "length_sigma_mm": float(ke.length_sigma_mm),
                "angle_sigma_deg": math.degrees(ke.angle_sigma_rad)}
    if rob.settle_vibration is not None:
        out["robot"]["settle_vibration"] = dataclasses.asdict(rob.settle_vibration)
    if rob.repeatability_at_start:
        out["robot"]["repeatability_at_start"] = True
    if wo.background != Background():
        out["work_object"]["background"] = dataclasses.asdict(wo.background)
    if wo.clutter != Clutter():
        out["work_object"]["clutter"] = dataclasses.asdict(wo.clutter)
    if wo.feature_style != FeatureStyle():
        out["work_object"]["feature_style"] = dataclasses.asdict(wo.feature_style)
    light = scene.lighting
    if light != Lighting():
        out[""]["lighting"] = {"gain": list(light.gain), "offset": list(light.offset),
                               "gradient": light.gradient, "vignetting": light.vignetting,
                               "specular": dataclasses.asdict(light.specular)}
    ev = scene.evaluation
    if not np.allclose(ev.flange_T_tool, Evaluation().flange_T_tool) or ev.grid != (5, 5):
        out[""]["evaluation"] = {"flange_T_tool": _pose_mapping(ev.flange_T_tool),
                                 "grid": list(ev.grid)}
    return {k: v for k, v in out.items() if v}


def scene_to_mapping(scene: Scene) -> dict[str, Any]:
    """The scene as a mapping, every key written (``parse_scene`` reads it back): version 1
    when it uses nothing of version 2, else version 2."""
    cam, rob, wo, nom = scene.camera, scene.robot, scene.work_object, scene.nominal
    v2 = version_2_mapping(scene)
    out = {
        "wocfd_scene": 2 if v2 else 1,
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
    for block, keys in v2.items():
        (out[block] if block else out).update(keys)
    return out
