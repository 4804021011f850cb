"""The sim robot and camera plugins (entry points ``sim``): ordinary plugins over a named
:class:`~wocfd.sim.world.SimWorld`.

``SimRobot(world="cell-0")`` and ``SimCamera(world="cell-0")`` share one world, so the camera sees
the robot's current pose. Both use the world's clock (an injected clock is ignored: the robot
state is stamped with world time, and a stale stamp must read as stale). The world and its hidden
truth are not reachable through these objects' public interface; tests use
:func:`wocfd.sim.world.get_world`.
"""

from __future__ import annotations

import logging

import numpy as np

from wocfd.clock import Clock
from wocfd.errors import CameraError
from wocfd.plugins import Camera, Frame, Robot, RobotState
from wocfd.safety import MotionSpeed, SafetyLimits

from .world import open_world

log = logging.getLogger(__name__)


def _world_clock(world, clock: Clock | None, kind: str) -> Clock:
    if clock is not None and clock is not world.clock:
        log.debug("sim %s: using the world's clock, not the injected %s", kind,
                  type(clock).__name__)
    return world.clock


class SimRobot(Robot):
    """The simulated robot of world ``world``.

    :param world: name of the shared world; created on first use
    :param scene: scene file of the world (None: the world as it exists, or the default scene)
    """

    def __init__(self, *, world: str = "default", scene: str | None = None,
                 clock: Clock | None = None, limits: SafetyLimits | None = None,
                 settle_s: float = 0.0):
        w = open_world(world, scene)
        super().__init__(clock=_world_clock(w, clock, "robot"), limits=limits, settle_s=settle_s)
        self.world_name = world
        self.__world = w

    def _connect(self) -> None:
        pass

    def _close(self) -> None:
        pass

    def _read_state(self) -> RobotState:
        return self.__world.robot_state()

    def _move_linear(self, base_T_flange: np.ndarray, speed: MotionSpeed) -> None:
        world = self.__world
        world.execute(world.plan_move(base_T_flange, speed))

    def _stop(self) -> None:
        pass   # in-process moves complete atomically in world time

    def run_started(self, wobj: int) -> None:
        """Every run after the first in this world starts after the mount moved as the scene
        says (``camera.drift_per_run``, ``camera.bumps``)."""
        self.__world.start_run()


class SimCamera(Camera):
    """The simulated camera of world ``world``: renders the view from the robot's actual pose.

    :param world: name of the shared world; created on first use
    :param scene: scene file of the world (None: the world as it exists, or the default scene)
    """

    def __init__(self, *, world: str = "default", scene: str | None = None,
                 clock: Clock | None = None, grab_timeout_s: float = 2.0):
        w = open_world(world, scene)
        super().__init__(clock=_world_clock(w, clock, "camera"), grab_timeout_s=grab_timeout_s)
        self.world_name = world
        self.__world = w
        self._sequence = 0

    def _open_device(self) -> None:
        pass

    def _close_device(self) -> None:
        pass

    def _grab(self, not_before: float, timeout_s: float) -> Frame:
        wait = not_before - self.clock.now()
        if wait > timeout_s:
            raise CameraError(f"no frame exposed after {not_before:.3f} s within {timeout_s:.3f} s")
        if wait > 0.0:
            self.clock.sleep(wait)
        stamp = self.clock.now()
        image = self.__world.render()
        self._sequence += 1
        return Frame(image, stamp, self._sequence)
