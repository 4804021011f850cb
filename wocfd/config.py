"""The daemon's YAML configuration (``/etc/wocfd/wocfd.yaml``), loaded and validated.

Every error names the file, the dotted key and the reason (:class:`~wocfd.errors.ConfigError`).
:func:`check_config` collects every error in the file, :func:`load_config` raises the first one.
The field-by-field reference is ``docs/config.md``; a commented example is
``systemd/wocfd.yaml``.
"""

from __future__ import annotations

import dataclasses
import ipaddress
import math
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import yaml

from . import geometry
from .calibration.model import FRAME_ROLES, CalibrationParams, DesignatedPoint, WorkObjectSpec
from .clock import Clock
from .errors import ConfigError, StoreError, WocfdError
from .faces import OpcUaConfig, PlcConfig
from .plugins import (CAMERA_GROUP, INJECTED_ARGUMENTS, ROBOT_GROUP, Camera, Robot,
                      create_plugin, load_plugin)
from .safety import SafetyLimits
from .store import read_regular
from .typed import argument_errors, coerce, dataclass_from_mapping, require_positive

DEFAULT_PATH = "/etc/wocfd/wocfd.yaml"
DEFAULT_STATE_DIR = "/var/lib/wocfd"
DEFAULT_PORT = 5020
DEFAULT_WEB_PORT = 8020

#: reply terminators a listener can be configured with
TERMINATORS = {"CRLF": b"\r\n", "CR": b"\r", "LF": b"\n"}
LOG_LEVELS = ("debug", "info", "warning", "error")


@dataclass(frozen=True)
class ServerConfig:
    """The TCP command port. ``allow`` lists the client networks that may connect."""

    bind: str = "127.0.0.1"
    port: int = DEFAULT_PORT
    allow: tuple[str, ...] = ("127.0.0.0/8", "::1/128")
    terminator: Literal["CRLF", "CR", "LF"] = "CRLF"
    max_clients: int = 16
    max_clients_per_address: int = 12

    def __post_init__(self):
        if not 0 <= self.port <= 65535:
            raise ValueError(f"port must be 0..65535, got {self.port}")
        if self.max_clients < 1:
            raise ValueError("max_clients must be at least 1")
        if self.max_clients_per_address < 1:
            raise ValueError("max_clients_per_address must be at least 1")
        try:
            ipaddress.ip_address(self.bind)
        except ValueError:
            raise ValueError(f"bind must be an IP address, got {self.bind!r}") from None
        if not self.allow:
            raise ValueError("allow must list at least one network (else nobody may connect)")
        for net in self.allow:
            try:
                ipaddress.ip_network(net, strict=False)
            except ValueError:
                raise ValueError(f"allow: {net!r} is not an IP network") from None

    @property
    def networks(self) -> tuple[ipaddress.IPv4Network | ipaddress.IPv6Network, ...]:
        return tuple(ipaddress.ip_network(n, strict=False) for n in self.allow)

    @property
    def terminator_bytes(self) -> bytes:
        return TERMINATORS[self.terminator]


_HOST_NAME = re.compile(r"(?=.{1,253}\Z)[A-Za-z0-9]([A-Za-z0-9-]{0,62}[A-Za-z0-9])?"
                        r"(\.[A-Za-z0-9]([A-Za-z0-9-]{0,62}[A-Za-z0-9])?)*\.?")


@dataclass(frozen=True)
class WebConfig:
    """The web page, HTTP API and metrics (docs/http.md). The actions (CAL, VERIFY, ABORT) need
    ``token``; without one the page is read-only. ``enabled: false`` serves nothing."""

    enabled: bool = True
    bind: str = "127.0.0.1"
    port: int = DEFAULT_WEB_PORT
    token: str = ""
    actions: bool = True
    #: the names (besides localhost and the addresses) the page answers to in the Host header:
    #: the cell's DNS name, a reverse proxy's; any other name is refused (DNS rebinding)
    hosts: tuple[str, ...] = ()

    def __post_init__(self):
        if not 0 <= self.port <= 65535:
            raise ValueError(f"port must be 0..65535, got {self.port}")
        try:
            ipaddress.ip_address(self.bind)
        except ValueError:
            raise ValueError(f"bind must be an IP address, got {self.bind!r}") from None
        for name in self.hosts:
            if not isinstance(name, str) or not _HOST_NAME.fullmatch(name):
                raise ValueError(f"hosts: {name!r} is not a host name (letters, digits, '-' "
                                 "and '.', no port, no scheme)")
        if self.token and (len(self.token) < 12 or not self.token.isprintable()
                           or " " in self.token):
            raise ValueError("token must be at least 12 printable characters without spaces")

    @property
    def loopback(self) -> bool:
        return ipaddress.ip_address(self.bind).is_loopback

    def problem(self) -> str:
        """Why this combination may not run (empty when it may)."""
        if self.enabled and self.actions and not self.token and not self.loopback:
            return (f"required when web.bind ({self.bind}) is not a loopback address and "
                    "web.actions is true: set a token, or web.actions: false for a read-only page")
        return ""


@dataclass(frozen=True)
class VerifyConfig:
    """Tolerances VERIFY checks the re-measured frame against (file keys ``*_deg``)."""

    position_tolerance_mm: float = 0.5
    angle_tolerance_rad: float = math.radians(0.1)
    timeout_s: float = 300.0

    def __post_init__(self):
        require_positive(position_tolerance_mm=self.position_tolerance_mm,
                         angle_tolerance_rad=self.angle_tolerance_rad, timeout_s=self.timeout_s)


@dataclass(frozen=True)
class AuditConfig:
    """Retention of the per-run audit records: the newest ``keep_runs`` are kept, and none older
    than ``keep_days`` (0 = no age limit). ``images: false`` records poses and steps only."""

    keep_runs: int = 200
    keep_days: float = 0.0
    images: bool = True

    def __post_init__(self):
        if self.keep_runs < 1:
            raise ValueError("keep_runs must be at least 1")
        if self.keep_days < 0.0:
            raise ValueError("keep_days must not be negative")


@dataclass(frozen=True)
class Config:
    """A validated configuration. ``robot`` and ``camera`` are the raw plugin blocks (``driver``
    plus options); build the devices with :meth:`build_robot` and :meth:`build_camera`."""

    source: str
    robot: Mapping[str, Any]
    camera: Mapping[str, Any]
    work_objects: Mapping[int, WorkObjectSpec]
    calibration: CalibrationParams = field(default_factory=CalibrationParams)
    safety: SafetyLimits = field(default_factory=SafetyLimits)
    server: ServerConfig = field(default_factory=ServerConfig)
    verify: VerifyConfig = field(default_factory=VerifyConfig)
    audit: AuditConfig = field(default_factory=AuditConfig)
    web: WebConfig = field(default_factory=WebConfig)
    state_dir: Path = Path(DEFAULT_STATE_DIR)
    log_level: str = "info"
    #: the faces beside the command port (wocfd.faces); None = off
    plc: PlcConfig | None = None
    opcua: OpcUaConfig | None = None

    def build_robot(self, clock: Clock | None = None) -> Robot:
        """The configured robot plugin (not connected), with the safety limits injected.

        :raises ConfigError: unknown plugin or options it refuses
        """
        return create_plugin(ROBOT_GROUP, dict(self.robot), file=self.source, key="robot",
                             clock=clock, limits=self.safety)

    def build_camera(self, clock: Clock | None = None) -> Camera:
        """The configured camera plugin (not opened).

        :raises ConfigError: unknown plugin or options it refuses
        """
        return create_plugin(CAMERA_GROUP, dict(self.camera), file=self.source, key="camera",
                             clock=clock)

    def work_object(self, id: int) -> WorkObjectSpec:  # noqa: A002 (the config key is id)
        """:raises ConfigError: no work object with that id is configured"""
        try:
            return self.work_objects[int(id)]
        except (KeyError, ValueError, TypeError):
            known = ", ".join(str(i) for i in sorted(self.work_objects)) or "none"
            raise ConfigError(self.source, "work_objects",
                              f"no work object with id {id!r} (configured: {known})") from None

    def replace(self, **changes: Any) -> Config:
        return dataclasses.replace(self, **changes)


# --- loading ---------------------------------------------------------------------------------

_TOP_KEYS = ("robot", "camera", "work_objects", "calibration", "safety", "server", "verify",
             "audit", "web", "state_dir", "log_level", "plc", "opcua")


def load_config(path: str | Path) -> Config:
    """Read and validate the config at ``path``.

    :raises ConfigError: the first error found (``check_config`` lists them all)
    """
    config, errors = _load(path)
    if errors:
        raise errors[0]
    assert config is not None
    return config


def read_config(path: str | Path) -> tuple[Config | None, list[ConfigError]]:
    """The config at ``path`` and every error in it (the config is None when there are)."""
    return _load(path)


def check_config(path: str | Path) -> list[ConfigError]:
    """Every error in the config at ``path`` (empty when it is valid)."""
    return _load(path)[1]


def parse_config(mapping: Any, source: str) -> Config:
    """Validate an already-parsed YAML mapping; ``source`` names it in errors.

    :raises ConfigError: the first error found
    """
    errors: list[ConfigError] = []
    config = _parse(mapping, source, errors)
    if errors:
        raise errors[0]
    assert config is not None
    return config


#: limits of a config file, far above any real one (a cell's file: a few KB, depth 6)
MAX_CONFIG_BYTES = 1024 * 1024
MAX_CONFIG_DEPTH = 32
MAX_CONFIG_NODES = 20_000  # values after alias expansion
_MAX_REASON = 300


def _load(path: str | Path) -> tuple[Config | None, list[ConfigError]]:
    source = str(path)
    try:
        raw = read_regular(Path(path), MAX_CONFIG_BYTES)
        text = raw.decode("utf-8")
    except FileNotFoundError:
        return None, [ConfigError(source, "(file)", "no such file")]
    except StoreError as err:
        reason = str(err).removeprefix(f"{path}: ")
        if "too large" in reason:
            reason += " for a config file"
        return None, [ConfigError(source, "(file)", reason)]
    except UnicodeDecodeError as err:
        return None, [ConfigError(source, "(file)", f"cannot read: {err}")]
    errors: list[ConfigError] = []
    try:
        mapping = _safe_yaml(text, source, errors)
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        where = f"line {mark.line + 1}, column {mark.column + 1}" if mark else "(file)"
        return None, [ConfigError(source, where, f"not valid YAML: "
                                  f"{getattr(err, 'problem', None) or err}")]
    if errors:
        return None, errors
    config = _parse(mapping, source, errors)
    errors = [e if len(e.reason) <= _MAX_REASON else
              ConfigError(e.file, e.key, e.reason[:_MAX_REASON] + " ...") for e in errors]
    return (None if errors else config), errors


def _safe_yaml(text: str, source: str, errors: list[ConfigError]) -> Any:
    """``yaml.safe_load`` with limits: the events are checked first (no recursion, nothing
    built), so an alias bomb, deep nesting or a duplicate key is an error, not a blow-up."""
    depth, nodes = 0, 0
    stack: list[list] = []  # [anchor, expanded size] of each open collection
    sizes: dict[str, int] = {}
    for event in yaml.parse(text, Loader=yaml.SafeLoader):
        if isinstance(event, (yaml.MappingStartEvent, yaml.SequenceStartEvent)):
            depth += 1
            if depth > MAX_CONFIG_DEPTH:
                errors.append(ConfigError(source, "(file)", f"nested more than "
                                          f"{MAX_CONFIG_DEPTH} levels deep"))
                return None
            stack.append([event.anchor, 1])
            continue
        if isinstance(event, (yaml.MappingEndEvent, yaml.SequenceEndEvent)):
            depth -= 1
            anchor, size = stack.pop()
            if anchor:
                sizes[anchor] = size
        elif isinstance(event, yaml.AliasEvent):
            size = sizes.get(event.anchor, 1)
        elif isinstance(event, yaml.ScalarEvent):
            size = 1
            if event.anchor:
                sizes[event.anchor] = 1
        else:
            continue
        if stack:
            stack[-1][1] += size
        nodes += size
        if nodes > MAX_CONFIG_NODES:
            errors.append(ConfigError(source, "(file)", f"aliases expand to more than "
                                      f"{MAX_CONFIG_NODES} values (an alias bomb?)"))
            return None
    loader = yaml.SafeLoader(text)
    try:
        node = loader.get_single_node()
        if node is None:
            return None
        _duplicate_keys(node, "", source, errors)
        return loader.construct_document(node)
    finally:
        loader.dispose()


def _duplicate_keys(node: yaml.Node, path: str, source: str,
                    errors: list[ConfigError]) -> None:
    """A key given twice in one mapping (YAML keeps the last one silently)."""
    if isinstance(node, yaml.MappingNode):
        seen: set = set()
        for key_node, value_node in node.value:
            key = key_node.value if isinstance(key_node, yaml.ScalarNode) else None
            name = f"{path}.{key}" if path else str(key)
            if key is not None and key in seen:
                errors.append(ConfigError(source, name, f"given twice (again on line "
                                          f"{key_node.start_mark.line + 1}); keep one"))
            seen.add(key)
            _duplicate_keys(value_node, name, source, errors)
    elif isinstance(node, yaml.SequenceNode):
        for i, item in enumerate(node.value):
            _duplicate_keys(item, f"{path}[{i}]", source, errors)


def _parse(mapping: Any, source: str, errors: list[ConfigError]) -> Config | None:
    if not isinstance(mapping, Mapping):
        errors.append(ConfigError(source, "(top level)",
                                  f"must be a mapping of sections, got {type(mapping).__name__}"))
        return None
    for key in mapping:
        if key not in _TOP_KEYS:
            errors.append(ConfigError(source, str(key),
                                      f"unknown section (accepted: {', '.join(_TOP_KEYS)})"))

    robot = _plugin_block(mapping, "robot", ROBOT_GROUP, source, errors)
    camera = _plugin_block(mapping, "camera", CAMERA_GROUP, source, errors)
    work_objects = _work_objects(mapping.get("work_objects"), source, errors)
    sections = {}
    for key, cls in (("calibration", CalibrationParams), ("safety", SafetyLimits),
                     ("server", ServerConfig), ("verify", VerifyConfig), ("audit", AuditConfig),
                     ("web", WebConfig)):
        sections[key] = _dataclass(cls, mapping.get(key), source, key, errors)
    if sections["web"] is not None and sections["web"].problem():
        errors.append(ConfigError(source, "web.token", sections["web"].problem()))
    for key, cls in (("plc", PlcConfig), ("opcua", OpcUaConfig)):  # off unless present
        if mapping.get(key) is not None:
            sections[key] = _dataclass(cls, mapping[key], source, key, errors)
    state_dir = _checked(mapping.get("state_dir", DEFAULT_STATE_DIR), str, source, "state_dir",
                         errors)
    if isinstance(state_dir, str) and "\0" in state_dir:
        errors.append(ConfigError(source, "state_dir", "must not contain a NUL character"))
    elif isinstance(state_dir, str) and not Path(state_dir).is_absolute():
        errors.append(ConfigError(source, "state_dir", f"must be an absolute path, got "
                                  f"{state_dir!r}"))
    log_level = mapping.get("log_level", "info")
    if log_level not in LOG_LEVELS:
        errors.append(ConfigError(source, "log_level",
                                  f"must be one of {', '.join(LOG_LEVELS)}, got {log_level!r}"))
    if errors:
        return None
    return Config(source=source, robot=robot, camera=camera, work_objects=work_objects,
                  state_dir=Path(state_dir), log_level=log_level, **sections)


def _checked(value: Any, hint: Any, source: str, key: str, errors: list[ConfigError]) -> Any:
    try:
        return coerce(value, hint, file=source, key=key)
    except ConfigError as err:
        errors.append(err)
        return None


def _dataclass(cls: type, raw: Any, source: str, key: str, errors: list[ConfigError]) -> Any:
    """``cls`` built from ``raw``; each bad key is reported, not only the first."""
    if raw is None:
        raw = {}
    if not isinstance(raw, Mapping):
        errors.append(ConfigError(source, key, f"must be a mapping, got {raw!r}"))
        return None
    found = []
    for name, value in raw.items():
        try:
            dataclass_from_mapping(cls, {name: value}, file=source, key=key)
        except ConfigError as err:
            # a range check in __post_init__ names the section; this key alone caused it
            found.append(ConfigError(source, f"{key}.{name}", err.reason)
                         if err.key == key else err)
    if found:
        errors.extend(found)
        return None
    try:
        return dataclass_from_mapping(cls, raw, file=source, key=key)
    except ConfigError as err:
        errors.append(err)
        return None


def _plugin_block(mapping: Mapping, key: str, group: str, source: str,
                  errors: list[ConfigError]) -> dict[str, Any]:
    """The raw plugin block, with every option checked against the plugin's constructor."""
    raw = mapping.get(key)
    if raw is None:
        errors.append(ConfigError(source, key, "required section is missing"))
        return {}
    if not isinstance(raw, Mapping):
        errors.append(ConfigError(source, key, f"must be a mapping with 'driver', got {raw!r}"))
        return {}
    block = {str(k): v for k, v in raw.items()}
    errors.extend(plugin_option_errors(group, block, file=source, key=key))
    return block


def plugin_option_errors(group: str, block: Mapping[str, Any], *, file: str,
                         key: str) -> list[ConfigError]:
    """Every problem with a plugin block (``driver`` plus options), without building it."""
    name = block.get("driver")
    if not isinstance(name, str) or not name:
        return [ConfigError(file, f"{key}.driver", "missing: name the plugin")]
    try:
        cls = load_plugin(group, name)
    except WocfdError as err:
        return [ConfigError(file, f"{key}.driver", str(err))]
    options = {k: v for k, v in block.items() if k != "driver"}
    return argument_errors(cls, options, file=file, key=key, reserved=INJECTED_ARGUMENTS,
                           owner=name)[1]


# --- work objects ----------------------------------------------------------------------------

_WOBJ_KEYS = ("id", "name", "nominal", "points", "extra_points", "search_pose", "standoff_mm")


def _work_objects(raw: Any, source: str, errors: list[ConfigError]) -> dict[int, WorkObjectSpec]:
    if raw is None:
        errors.append(ConfigError(source, "work_objects",
                                  "required section is missing (list at least one work object)"))
        return {}
    if not isinstance(raw, list) or not raw:
        errors.append(ConfigError(source, "work_objects",
                                  f"must be a non-empty list of work objects, got {raw!r}"))
        return {}
    out: dict[int, WorkObjectSpec] = {}
    for i, entry in enumerate(raw):
        spec = _work_object(entry, source, f"work_objects[{i}]", errors)
        if spec is None:
            continue
        if spec.id in out:
            errors.append(ConfigError(source, f"work_objects[{i}].id",
                                      f"id {spec.id} is used twice"))
            continue
        out[spec.id] = spec
    return out


def _work_object(entry: Any, source: str, key: str,
                 errors: list[ConfigError]) -> WorkObjectSpec | None:
    if not isinstance(entry, Mapping):
        errors.append(ConfigError(source, key, f"must be a mapping, got {entry!r}"))
        return None
    n_before = len(errors)
    for k in entry:
        if k not in _WOBJ_KEYS:
            errors.append(ConfigError(source, f"{key}.{k}",
                                      f"unknown key (accepted: {', '.join(_WOBJ_KEYS)})"))
    wobj_id = entry.get("id")
    if wobj_id is None:
        errors.append(ConfigError(source, f"{key}.id", "required key is missing"))
    elif _checked(wobj_id, int, source, f"{key}.id", errors) is not None and \
            not 1 <= wobj_id <= 9999:
        errors.append(ConfigError(source, f"{key}.id", f"must be 1..9999, got {wobj_id}"))
    name = entry.get("name", f"wobj{wobj_id}")
    _checked(name, str, source, f"{key}.name", errors)
    if "nominal" not in entry:
        errors.append(ConfigError(source, f"{key}.nominal", "required key is missing"))
        nominal = None
    else:
        nominal = parse_pose(entry["nominal"], source, f"{key}.nominal", errors)
    search_pose = None
    if entry.get("search_pose") is not None:
        search_pose = parse_pose(entry["search_pose"], source, f"{key}.search_pose", errors)
    standoff = _checked(entry.get("standoff_mm", 250.0), float, source, f"{key}.standoff_mm",
                        errors)
    if standoff is not None and not standoff > 0.0:
        errors.append(ConfigError(source, f"{key}.standoff_mm", "must be positive"))
    points = _points(entry.get("points"), entry.get("extra_points"), source, key, errors)
    if len(errors) == n_before:
        _frame_geometry(points, source, key, errors)
    if len(errors) > n_before:
        return None
    try:
        return WorkObjectSpec(id=wobj_id, name=name, nominal_base_T_wobj=nominal,
                              points=tuple(points), search_pose=search_pose,
                              standoff_mm=standoff)
    except (TypeError, ValueError) as err:
        errors.append(ConfigError(source, key, str(err)))
        return None


def _points(raw: Any, extra: Any, source: str, key: str,
            errors: list[ConfigError]) -> list[DesignatedPoint]:
    points: list[DesignatedPoint] = []
    if not isinstance(raw, Mapping):
        errors.append(ConfigError(source, f"{key}.points",
                                  "required: a mapping with origin, x_axis and xy_plane"
                                  if raw is None else f"must be a mapping, got {raw!r}"))
        raw = {}
    for k in raw:
        if k not in FRAME_ROLES:
            errors.append(ConfigError(source, f"{key}.points.{k}",
                                      f"unknown role (accepted: {', '.join(FRAME_ROLES)}; "
                                      "put more points under extra_points)"))
    for role in FRAME_ROLES:
        if role not in raw:
            if isinstance(raw, Mapping) and raw:
                errors.append(ConfigError(source, f"{key}.points.{role}",
                                          "required point is missing"))
            continue
        point = _point(role, role, raw[role], source, f"{key}.points.{role}", errors)
        if point is not None:
            points.append(point)
    if extra is None:
        extra = {}
    if not isinstance(extra, Mapping):
        errors.append(ConfigError(source, f"{key}.extra_points",
                                  f"must be a mapping of name: [x, y, z], got {extra!r}"))
        extra = {}
    for name, value in extra.items():
        point = _point("extra", str(name), value, source, f"{key}.extra_points.{name}", errors)
        if point is not None:
            points.append(point)
    names = [p.name for p in points]
    for name in sorted({n for n in names if names.count(n) > 1}):
        errors.append(ConfigError(source, f"{key}.extra_points.{name}",
                                  "point name used twice"))
    return points


#: the frame points must be this far apart (and the xy point this far off the x axis):
#: closer, the frame's axes are noise (the robot would run a whole calibration for nothing)
MIN_FRAME_SPAN_MM = 1.0


def _frame_geometry(points: list[DesignatedPoint], source: str, key: str,
                    errors: list[ConfigError]) -> None:
    by_role = {p.role: p.nominal_mm for p in points if p.role in FRAME_ROLES}
    if len(by_role) < 3:
        return
    origin, x_point, xy_point = (by_role[r] for r in FRAME_ROLES)
    x_axis = x_point - origin
    length = float(np.linalg.norm(x_axis))
    if length < MIN_FRAME_SPAN_MM:
        errors.append(ConfigError(source, f"{key}.points.{FRAME_ROLES[1]}",
                                  f"is {length:.3g} mm from the origin; at least "
                                  f"{MIN_FRAME_SPAN_MM:g} mm needed to define the x axis"))
        return
    off_axis = float(np.linalg.norm(np.cross(x_axis, xy_point - origin))) / length
    if off_axis < MIN_FRAME_SPAN_MM:
        errors.append(ConfigError(source, f"{key}.points.{FRAME_ROLES[2]}",
                                  f"is {off_axis:.3g} mm off the x axis; at least "
                                  f"{MIN_FRAME_SPAN_MM:g} mm needed to define the xy plane"))


def _point(role: str, name: str, value: Any, source: str, key: str,
           errors: list[ConfigError]) -> DesignatedPoint | None:
    """A point is ``[x, y, z]`` (mm, work-object frame) or ``{name: ..., xyz: [x, y, z]}``."""
    if isinstance(value, Mapping):
        unknown = [k for k in value if k not in ("name", "xyz")]
        if unknown:
            errors.append(ConfigError(source, f"{key}.{unknown[0]}",
                                      "unknown key (accepted: name, xyz)"))
            return None
        name = _checked(value.get("name", name), str, source, f"{key}.name", errors)
        value = value.get("xyz")
        key = f"{key}.xyz"
    xyz = _checked(value, tuple[float, float, float], source, key, errors)
    if xyz is None or name is None:
        return None
    return DesignatedPoint(role=role, name=name, nominal_mm=np.array(xyz))


def parse_pose(raw: Any, source: str, key: str, errors: list[ConfigError]) -> np.ndarray | None:
    """``{xyz: [mm x3], rpy_deg: [roll, pitch, yaw]}`` (R = Rz(yaw) Ry(pitch) Rx(roll)) as 4x4."""
    if not isinstance(raw, Mapping):
        errors.append(ConfigError(source, key,
                                  f"must be {{xyz: [x, y, z], rpy_deg: [r, p, y]}}, got {raw!r}"))
        return None
    ok = True
    for k in raw:
        if k not in ("xyz", "rpy_deg"):
            errors.append(ConfigError(source, f"{key}.{k}", "unknown key (accepted: xyz, rpy_deg)"))
            ok = False
    for k in ("xyz", "rpy_deg"):
        if k not in raw:
            errors.append(ConfigError(source, f"{key}.{k}", "required key is missing"))
            ok = False
    if not ok:
        return None
    xyz = _checked(raw["xyz"], tuple[float, float, float], source, f"{key}.xyz", errors)
    rpy = _checked(raw["rpy_deg"], tuple[float, float, float], source, f"{key}.rpy_deg", errors)
    if xyz is None or rpy is None:
        return None
    return geometry.pose_from_xyz_rpy_deg(xyz, rpy)


def pose_to_mapping(transform: np.ndarray) -> dict[str, list[float]]:
    """The inverse of :func:`parse_pose`, rounded to 1 um / 1e-6 deg."""
    xyz, rpy = geometry.pose_to_xyz_rpy_deg(transform)
    return {"xyz": [round(float(v), 6) for v in xyz], "rpy_deg": [round(float(v), 6) for v in rpy]}
