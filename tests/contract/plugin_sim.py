"""Contract target: the in-process sim plugin (no wire; the world is the controller)."""

import contextlib

import pytest

from target_base import ContractTarget
from wocfd.sim.plugins import SimCamera, SimRobot
from wocfd.sim.scene import load_scene
from wocfd.sim.world import create_world, drop_world


class SimTarget(ContractTarget):
    name = "sim"
    repeatability_mm = 1e-9          # the reported pose is the commanded one
    repeatability_rad = 1e-12
    wall_time_motion = False         # in-process moves complete at once in world time
    resumes_after_faults = True
    faults = frozenset({"protective_stop", "emergency_stop", "program_stopped",
                        "connection_lost"})

    def __init__(self):
        self.world = None

    def make_robot(self):
        # the suite's autouse fixture empties the world registry around every test, so each
        # robot gets a world of its own, created here and kept by the target
        drop_world("contract")
        self.world = create_world("contract")
        return SimRobot(world="contract", limits=self.limits)

    def set_fault(self, name, on=True):
        attr = "drop_feedback" if name == "connection_lost" else name
        setattr(self.world.faults, attr, on)

    def reset(self):
        if self.world is not None:
            self.world.faults.clear()

    def received(self):
        return (self.world.moves, self.world.clock.now(), self.world.reported_pose().tobytes())

    def controller_pose(self):
        return self.world.reported_pose()

    def elapse(self, seconds):
        self.world.clock.advance(seconds)

    @contextlib.contextmanager
    def calibration_cell(self, scene_path):
        # the in-process reference: the world itself, no wire and no stream
        drop_world("contract-cell")
        create_world("contract-cell", load_scene(scene_path))
        yield SimRobot(world="contract-cell"), SimCamera(world="contract-cell")


@pytest.fixture(scope="module")
def contract_sim():
    yield SimTarget()
