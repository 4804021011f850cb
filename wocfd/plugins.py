"""The Robot and Camera interfaces and their discovery through entry points.

Public methods on the base classes do the contract work (connected? state fresh? target passed
the safety gate? frame exposed after the robot settled?); drivers implement the small private
hooks (``_connect``, ``_read_state``, ``_move_linear``, ``_grab`` ...). Plugins are found through
``importlib.metadata`` entry points in the groups ``wocfd.robots`` and ``wocfd.cameras``; the
config names a plugin and its other keys become typed keyword arguments of the constructor.
"""

from __future__ import annotations

import enum
import inspect
import ipaddress
import logging
import math
import urllib.parse
from abc import ABC, abstractmethod
from dataclasses import dataclass
from importlib import metadata
from typing import Any, ClassVar

import numpy as np

from . import geometry
from .clock import SYSTEM_CLOCK, Clock
from .errors import (CameraError, ConfigError, ConnectionLostError, DriverNotFoundError,
                     DriverOperationError, DriverUnavailableError, RobotFaultError,
                     StaleStateError, WocfdError)
from .safety import MotionGate, MotionSpeed, SafetyLimits
from .typed import require_positive, typed_arguments

log = logging.getLogger(__name__)

ROBOT_GROUP = "wocfd.robots"
CAMERA_GROUP = "wocfd.cameras"

#: Constructor arguments the daemon injects; a config may not set them.
INJECTED_ARGUMENTS = frozenset({"clock", "limits"})

#: vendor module -> (its distribution, the extra of pyproject.toml that installs it)
VENDOR_LIBRARIES = {"rtde_control": ("ur-rtde", "ur"), "rtde_receive": ("ur-rtde", "ur"),
                    "rtde_io": ("ur-rtde", "ur"), "dashboard_client": ("ur-rtde", "ur"),
                    "pymodbus": ("pymodbus", "modbus"), "serial": ("pyserial", "serial"),
                    "asyncua": ("asyncua", "opcua")}


# --- robot -----------------------------------------------------------------------------------

class RobotFault(str, enum.Enum):
    PROTECTIVE_STOP = "protective stop"
    EMERGENCY_STOP = "emergency stop"
    PROGRAM_STOPPED = "program stopped"
    CONNECTION_LOST = "connection lost"
    CONTROLLER_ERROR = "controller error"


@dataclass(frozen=True)
class RobotState:
    """One sample of the robot's state. ``stamp`` is the clock time the sample was taken by the
    controller or received from it (never the time it was asked for), so that age is honest."""

    base_T_flange: np.ndarray
    stamp: float
    moving: bool = False
    fault: RobotFault | None = None
    detail: str = ""


class Robot(ABC):
    """A robot that can report and linearly move its flange.

    :param clock: time source shared with the camera (injected by the daemon)
    :param limits: safety-gate limits (injected by the daemon)
    :param settle_s: dwell after every stop before ``move_linear`` returns
    """

    #: How far the reported pose may end from the target before a move counts as failed.
    reach_tolerance_mm: ClassVar[float] = 1.0
    reach_tolerance_rad: ClassVar[float] = math.radians(0.2)
    #: Whether the daemon closes and reopens the plugin when its connection is lost. False for a
    #: robot that connects to wocfd (its program dials in): reopening would only drop the
    #: listening socket, and a program's connection waiting in it.
    reconnect_on_loss: ClassVar[bool] = True

    def __init__(self, *, clock: Clock | None = None, limits: SafetyLimits | None = None,
                 settle_s: float = 0.0):
        if settle_s < 0.0:
            raise ValueError("settle_s must not be negative")
        self.clock: Clock = clock or SYSTEM_CLOCK
        self.gate = MotionGate(limits)
        self.settle_s = float(settle_s)
        self._connected = False

    # lifecycle
    @property
    def connected(self) -> bool:
        return self._connected

    def connect(self) -> None:
        """Open the connection; does nothing when already connected."""
        if not self._connected:
            try:
                self._connect()
            except ConnectionLostError as err:
                hint = _sim_cell_hint(self, str(err))
                if hint:
                    raise type(err)(f"{err}{hint}") from err
                raise
            self._connected = True

    def close(self) -> None:
        """Close the connection; safe to call any number of times."""
        if self._connected:
            self._connected = False
            self._close()

    def __enter__(self):
        self.connect()
        return self

    def __exit__(self, *exc):
        self.close()

    # state
    def state(self) -> RobotState:
        """A fresh sample of the robot state.

        :raises DriverOperationError: when not connected
        """
        self._require_connected()
        return self._read_state()

    def flange_pose(self) -> np.ndarray:
        """``base_T_flange`` (mm) from a fresh, fault-free state sample.

        :raises StaleStateError: when the controller's latest sample is too old
        :raises RobotFaultError: when the robot is faulted
        """
        st = self._usable_state()
        return st.base_T_flange.copy()

    def move_linear(self, base_T_flange: np.ndarray,
                    speed: MotionSpeed | None = None) -> np.ndarray:
        """Move the flange in a straight line to ``base_T_flange``; block until the robot has
        stopped and settled. Returns the reported pose after the move.

        :raises LimitViolation: when the safety gate refuses the move (nothing is sent)
        :raises RobotFaultError: on a fault before or during the move
        :raises StaleStateError: when the robot state is too old to plan from
        """
        st = self._usable_state(check_age=False)
        if st.moving:
            raise DriverOperationError("robot is already moving")
        speed = speed or self.gate.limits.default_speed
        self.gate.check(st.base_T_flange, base_T_flange, speed, self.clock.now() - st.stamp)
        self._move_linear(np.array(base_T_flange, dtype=float), speed)
        if self.settle_s:
            self.clock.sleep(self.settle_s)
        reached = self._usable_state().base_T_flange
        dist_mm, dist_rad = geometry.pose_distance(reached, base_T_flange)
        if dist_mm > self.reach_tolerance_mm or dist_rad > self.reach_tolerance_rad:
            raise DriverOperationError(
                f"robot stopped {dist_mm:.3f} mm / {math.degrees(dist_rad):.3f} deg from the "
                "target")
        return reached.copy()

    def stop(self) -> None:
        """Stop any motion at once; safe when idle or disconnected."""
        if self._connected:
            self._stop()

    def run_started(self, wobj: int) -> None:
        """A calibration run (CAL or VERIFY) of work object ``wobj`` begins, before its first
        move. Nothing by default; a simulated cell advances its world here (the mount may
        drift between runs)."""
        return None

    def _require_connected(self) -> None:
        if not self._connected:
            raise DriverOperationError(f"{type(self).__name__} is not connected")

    def _usable_state(self, check_age: bool = True) -> RobotState:
        st = self.state()
        if st.fault is not None:
            raise RobotFaultError(f"robot fault: {st.fault.value}" +
                                  (f" ({st.detail})" if st.detail else ""))
        age = self.clock.now() - st.stamp
        if check_age and age > self.gate.limits.max_state_age_s:
            raise StaleStateError(
                f"robot state is {age:.3f} s old (limit {self.gate.limits.max_state_age_s:.3f} s)")
        return st

    # hooks
    @abstractmethod
    def _connect(self) -> None: ...

    @abstractmethod
    def _close(self) -> None: ...

    @abstractmethod
    def _read_state(self) -> RobotState: ...

    @abstractmethod
    def _move_linear(self, base_T_flange: np.ndarray, speed: MotionSpeed) -> None:
        """Command the move and block until the robot reports it stopped (no settle dwell)."""

    @abstractmethod
    def _stop(self) -> None: ...


# --- camera ----------------------------------------------------------------------------------

@dataclass(frozen=True)
class Frame:
    """A grey image (uint8, H x W) and the clock time its exposure started."""

    image: np.ndarray
    stamp: float
    sequence: int = 0


class Camera(ABC):
    """A camera that hands out frames exposed after a given time.

    :param clock: time source shared with the robot (injected by the daemon)
    :param grab_timeout_s: how long ``grab`` waits for a fresh frame
    """

    def __init__(self, *, clock: Clock | None = None, grab_timeout_s: float = 2.0):
        require_positive(grab_timeout_s=grab_timeout_s)
        self.clock: Clock = clock or SYSTEM_CLOCK
        self.grab_timeout_s = float(grab_timeout_s)
        self._open = False

    @property
    def is_open(self) -> bool:
        return self._open

    def open(self) -> None:
        if not self._open:
            self._open_device()
            self._open = True

    def close(self) -> None:
        if self._open:
            self._open = False
            self._close_device()

    def __enter__(self):
        self.open()
        return self

    def __exit__(self, *exc):
        self.close()

    def problem(self) -> str:
        """Why the open camera cannot deliver frames now ("" when it can): checked while
        idle, so a stalled or lost source shows before a run fails on it. Cheap, no I/O; a
        plugin that cannot tell returns ""."""
        return ""

    def grab(self, not_before: float | None = None, timeout_s: float | None = None) -> Frame:
        """A grey frame whose exposure started at or after ``not_before`` (default: now).

        :raises CameraError: when the camera is closed, times out or delivers a stale frame
        """
        if not self._open:
            raise CameraError(f"{type(self).__name__} is not open")
        not_before = self.clock.now() if not_before is None else float(not_before)
        frame = self._grab(not_before, self.grab_timeout_s if timeout_s is None else timeout_s)
        if frame.stamp < not_before:
            raise CameraError(
                f"camera delivered a frame {not_before - frame.stamp:.3f} s older than asked")
        image = frame.image
        if image.dtype != np.uint8 or image.ndim != 2:
            raise CameraError(f"camera delivered a {image.dtype} image of shape {image.shape}, "
                              "not a grey uint8 image")
        return frame

    @abstractmethod
    def _open_device(self) -> None: ...

    @abstractmethod
    def _close_device(self) -> None: ...

    @abstractmethod
    def _grab(self, not_before: float, timeout_s: float) -> Frame:
        """Return a grey uint8 frame exposed at or after ``not_before`` within ``timeout_s``."""


def _sim_cell_hint(robot: Robot, message: str) -> str:
    """For a refused connection to a controller on loopback (127.0.0.N): that is where
    ``wocfd sim-cell`` serves its emulators, so say how to start one."""
    host = getattr(robot, "host", None) or urllib.parse.urlsplit(
        str(getattr(robot, "url", ""))).hostname
    try:
        loopback = host is not None and ipaddress.ip_address(host).is_loopback
    except ValueError:
        loopback = False
    if not loopback or "sim-cell" in message:
        return ""
    kind = getattr(robot, "sim_cell_kind", "KIND")
    return (f"; on loopback this is usually a simulated cell: is `wocfd sim-cell {kind} "
            f"--host {host}` running?")


# --- discovery -------------------------------------------------------------------------------

_KINDS = {ROBOT_GROUP: ("robot", Robot), CAMERA_GROUP: ("camera", Camera)}


def available(group: str) -> list[str]:
    """Names of the installed plugins in ``group``."""
    return sorted({ep.name for ep in metadata.entry_points(group=group)})


def load_plugin(group: str, name: str) -> type:
    """The plugin class registered as ``name`` in ``group``.

    :raises DriverNotFoundError: no plugin of that name is installed
    :raises DriverUnavailableError: the plugin is installed but failed to import
    """
    kind, base = _KINDS[group]
    matches = [ep for ep in metadata.entry_points(group=group) if ep.name == name]
    if not matches:
        names = ", ".join(available(group)) or "none"
        raise DriverNotFoundError(f"no {kind} plugin named {name!r} is installed "
                                  f"(installed: {names})")
    ep = matches[0]
    try:
        cls = ep.load()
    except ModuleNotFoundError as err:
        raise DriverUnavailableError(
            f"{kind} plugin {name!r} ({ep.value}) needs {missing_module_hint(err)}") from err
    except Exception as err:  # any import-time failure of third-party code
        raise DriverUnavailableError(
            f"{kind} plugin {name!r} ({ep.value}) failed to import: "
            f"{type(err).__name__}: {err}") from err
    if not (isinstance(cls, type) and issubclass(cls, base)):
        raise DriverUnavailableError(f"{kind} plugin {name!r} ({ep.value}) is not a "
                                     f"{base.__name__} subclass")
    return cls


def missing_module_hint(err: ModuleNotFoundError) -> str:
    """What to install for a missing module: the extra when it is a vendor library."""
    module = (err.name or "").partition(".")[0]
    if module not in VENDOR_LIBRARIES:
        return f"the Python module {module or err}, which is not installed"
    library, extra = VENDOR_LIBRARIES[module]
    return (f"{library} (module {module}), which is not installed: "
            f"pip install 'wocfd[{extra}]' (or 'wocfd[all]')")


def create_plugin(group: str, options: dict[str, Any], *, file: str, key: str,
                  **injected: Any) -> Robot | Camera:
    """Build the plugin named by ``options["driver"]``; the other keys become typed keyword
    arguments, checked against the constructor's annotations.

    :param file: the config file the options came from (for error messages)
    :param key: the dotted key of the options block (``robot`` or ``camera``)
    :param injected: daemon-provided arguments such as ``clock`` and ``limits``
    :raises ConfigError: unknown, missing or mistyped option
    """
    options = dict(options)
    name = options.pop("driver", None)
    if not isinstance(name, str) or not name:
        raise ConfigError(file, f"{key}.driver", "missing: name the plugin "
                          f"(installed: {', '.join(available(group)) or 'none'})")
    try:
        cls = load_plugin(group, name)
    except WocfdError as err:
        raise ConfigError(file, f"{key}.driver", str(err)) from err
    kwargs = typed_arguments(cls, options, file=file, key=key, reserved=INJECTED_ARGUMENTS)
    accepted = inspect.signature(cls.__init__).parameters
    kwargs.update({k: v for k, v in injected.items() if k in accepted and v is not None})
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as err:
        raise ConfigError(file, key, f"{name}: {err}") from err
