"""What the contract suite needs from a robot plugin and its controller.

One subclass per plugin, in ``plugin_<name>.py`` next to this file, with a module-scoped fixture
``contract_<name>`` yielding an instance (see ``conftest.py``). The suite talks to the plugin only
through :class:`~wocfd.plugins.Robot`; the target gives it the controller's side: fault switches,
the pose the controller holds, and a fingerprint of everything the controller has received.
"""

from __future__ import annotations

import contextlib
import math
import socket
import time

import numpy as np

from wocfd.drivers.stream import StreamCamera
from wocfd.errors import ConnectionLostError
from wocfd.plugins import Robot
from wocfd.safety import MotionSpeed, SafetyLimits
from wocfd.sim.cell import SimCellProcess

#: The motion gate of every contract robot: a box around the default scene's start pose
#: (450, 0, 450) mm, and steps short enough that the refusal tests can stay inside the box.
CONTRACT_LIMITS = SafetyLimits(envelope_min_mm=(250.0, -250.0, 250.0),
                               envelope_max_mm=(650.0, 250.0, 600.0),
                               max_step_mm=200.0, max_step_rad=math.radians(45.0),
                               max_speed_mm_s=250.0, max_speed_rad_s=math.radians(60.0),
                               max_state_age_s=0.5)

#: Faults a target may support (``set_fault`` names). ``connection_lost``: the connections stay
#: open and nothing answers (a pulled cable); ``controller_gone``: every connection is closed
#: and new ones are refused until ``reset()`` (a controller switched off, or restarting).
FAULTS = ("protective_stop", "emergency_stop", "program_stopped", "connection_lost",
          "controller_gone")

#: the default bound on how long a call may take to fail when its controller is lost (s)
LOST_BOUND_S = 10.0


class ContractTarget:
    """A robot plugin under test and the (emulated) controller behind it."""

    #: plugin name (the entry point)
    name = "?"
    #: how far the reported pose may end from a target (the controller's repeatability)
    repeatability_mm = 0.05
    repeatability_rad = math.radians(0.01)
    #: moves take wall time, so they can be stopped or lose their connection halfway
    wall_time_motion = True
    #: the fault switches ``set_fault`` supports (a subset of FAULTS)
    faults: frozenset[str] = frozenset()
    #: a speed at which a 100 mm move lasts well over half a second of wall time
    slow_speed = MotionSpeed(10.0, math.radians(2.0))
    limits = CONTRACT_LIMITS
    #: a move whose controller is lost 0.3 s in fails within this (s)
    lost_bound_s = LOST_BOUND_S
    #: one request to an unresponsive controller fails within this (s)
    request_bound_s = LOST_BOUND_S
    #: connecting to a controller that refuses fails within this (s)
    refused_bound_s = LOST_BOUND_S
    #: after the controller came back, the next call reconnects by itself (``auto_reconnect``)
    reconnects_on_demand = False
    #: what the error of a move interrupted by ``stop()`` says (a regular expression)
    stopped_match = ""
    #: what a call raises once the controller is gone
    lost_errors: tuple[type[Exception], ...] = (ConnectionLostError,)
    #: the state is streamed (a last sample stays readable for a while), not polled
    streams_state = False
    #: a move halted by a fault fails within this (s), the fault switched on 0.3 s in
    fault_bound_s = LOST_BOUND_S
    #: when a fault switch goes off, the robot is usable again without operator action
    resumes_after_faults = False

    def make_robot(self) -> Robot:
        """A new, unconnected robot talking to this controller, with ``self.limits``."""
        raise NotImplementedError

    def unreachable_robot(self) -> Robot | None:
        """A robot whose controller refuses the connection (None: not applicable)."""
        return None

    def robot_without_reconnect(self) -> Robot | None:
        """Like :meth:`make_robot` with ``auto_reconnect`` off (None: the plugin has no such
        option)."""
        return None

    def set_fault(self, name: str, on: bool = True) -> None:
        raise NotImplementedError

    def reset(self) -> None:
        """Every fault off; the controller healthy, idle and accepting connections (a move a
        lost connection left running has ended)."""
        raise NotImplementedError

    def received(self) -> object:
        """A value that changes whenever anything at all reaches the controller."""
        raise NotImplementedError

    def controller_pose(self) -> np.ndarray:
        """``base_T_flange`` (mm) as the controller holds it."""
        raise NotImplementedError

    def elapse(self, seconds: float) -> None:
        """Let ``seconds`` pass on the robot's clock (a wall-clock sleep for real drivers)."""
        raise NotImplementedError

    def calibration_cell(self, scene_path: str):
        """A context manager yielding ``(robot, camera)`` (not connected) of a whole simulated
        cell of ``scene_path`` through this plugin's protocol, the camera reading the cell's
        stream (``wocfd sim-cell``); raise NotImplementedError when there is none."""
        raise NotImplementedError

    def close(self) -> None:
        pass


#: where the in-process emulators listen
HOST = "127.0.0.1"


def free_port() -> int:
    """A port nothing listens on (it was free a moment ago): a refused connection."""
    with socket.socket() as s:
        s.bind((HOST, 0))
        return s.getsockname()[1]


class InProcessEmulatorTarget(ContractTarget):
    """A plugin whose controller is an emulator thread in this process, moving ``world`` on
    127.0.0.1 (ephemeral port). Faults: the world's switches, ``connection_lost`` (the emulator's
    ``faults.unresponsive``) and ``controller_gone`` (the emulator closed, then started again on
    the same port: a controller switched off and on). Subclasses say how to start it and what
    it has received."""

    faults = frozenset({"protective_stop", "emergency_stop", "program_stopped",
                        "connection_lost", "controller_gone"})
    timeout_s = 0.3                   # the driver's reply timeout
    lost_bound_s = 0.3 + 3 * timeout_s + 1.0
    request_bound_s = 2.0
    refused_bound_s = 1.0
    fault_bound_s = 1.5
    reconnects_on_demand = True
    resumes_after_faults = True

    def __init__(self, world):
        self.world = world
        self.emulator = self.start_emulator(0)
        self.gone = False

    def start_emulator(self, port: int):
        raise NotImplementedError

    def emulator_moving(self) -> bool:
        raise NotImplementedError

    def clear_emulator_faults(self) -> None:
        self.emulator.faults.unresponsive = False

    def set_fault(self, name, on=True):
        if name == "connection_lost":
            self.emulator.faults.unresponsive = on   # a pulled cable: nothing answers
        elif name == "controller_gone":
            if on and not self.gone:
                self.gone = True
                self.emulator.close()      # switched off: connections closed, port refused
            elif not on:
                self._come_back()
        else:
            setattr(self.world.faults, name, on)

    def _come_back(self):
        if self.gone:
            self.emulator = self.start_emulator(self.emulator.port)
            self.gone = False

    def reset(self):
        self.world.faults.clear()
        self._come_back()
        self.clear_emulator_faults()
        wait_until(lambda: not self.emulator_moving(), what="the controller idle")

    #: the whole simulated cell of the calibration test: ``wocfd sim-cell`` kind, address,
    #: port and stream port
    cell: tuple[str, str, int, int] = ("", "", 0, 0)

    def cell_robot(self, host: str, port: int) -> Robot:
        raise NotImplementedError

    def controller_pose(self):
        return self.world.reported_pose()

    def elapse(self, seconds):
        time.sleep(seconds)

    @contextlib.contextmanager
    def calibration_cell(self, scene_path):
        kind, host, port, stream_port = self.cell
        with SimCellProcess(kind, "--scene", scene_path, "--host", host, "--port", str(port),
                            "--time-scale", "10", "--stream-port", str(stream_port)) as cell:
            yield self.cell_robot(host, port), StreamCamera(url=cell.stream_url, latency_s=0.2)

    def close(self):
        self.emulator.close()


def wait_until(condition, timeout_s: float = 5.0, what: str = "condition") -> None:
    """Poll ``condition()`` until it is true; fail after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while not condition():
        assert time.monotonic() < deadline, f"{what} not met within {timeout_s} s"
        time.sleep(0.005)
