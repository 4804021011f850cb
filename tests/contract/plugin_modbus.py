"""Contract target: the Modbus/TCP driver against the pymodbus-server emulator (in-process
thread, 127.0.0.1, ephemeral port).

``received()`` counts every write request and the command registers: a polling protocol must
read the status to know the state (the safety gate needs a fresh one), so status reads (FC3) are
the one thing a refused move may send; nothing that could command the robot is.
"""

import contextlib
import socket
import time

import pytest

from target_base import ContractTarget
from wocfd.drivers.modbus import ModbusRobot
from wocfd.drivers.stream import StreamCamera
from wocfd.sim.cell import SimCellProcess
from wocfd.sim import modbus_emulator
from wocfd.sim.scene import default_scene
from wocfd.sim.world import SimWorld

HOST = "127.0.0.1"
CELL_HOST = "127.0.0.34"    # the sim cell of the whole-calibration test


def free_port() -> int:
    """A port nothing listens on (it was free a moment ago): a refused connection."""
    with socket.socket() as s:
        s.bind((HOST, 0))
        return s.getsockname()[1]


class ModbusTarget(ContractTarget):
    name = "modbus"
    repeatability_mm = 1e-3          # float32 poses: ~3e-5 mm per axis at 500 mm
    repeatability_rad = 1e-6
    faults = frozenset({"protective_stop", "emergency_stop", "program_stopped",
                        "connection_lost"})

    def __init__(self, world, emulator):
        self.world, self.emulator = world, emulator

    def make_robot(self):
        return ModbusRobot(host=HOST, port=self.emulator.port, timeout_s=0.3,
                           limits=self.limits)

    def unreachable_robot(self):
        return ModbusRobot(host=HOST, port=free_port(), timeout_s=0.3, limits=self.limits)

    def set_fault(self, name, on=True):
        if name == "connection_lost":
            # a pulled cable: the socket stays open, nothing answers
            self.emulator.faults.unresponsive = on
        else:
            setattr(self.world.faults, name, on)

    def reset(self):
        self.world.faults.clear()
        f = self.emulator.faults
        f.unresponsive = f.heartbeat_frozen = False
        f.exception_code = None

    def received(self):
        m, image = self.emulator.map, self.emulator.image
        return self.emulator.writes, tuple(v for n in modbus_emulator.COMMAND_FIELDS for v in
                                           image[m.span(n).start:m.span(n).stop])

    def controller_pose(self):
        return self.world.reported_pose()

    def elapse(self, seconds):
        time.sleep(seconds)

    @contextlib.contextmanager
    def calibration_cell(self, scene_path):
        with SimCellProcess("modbus", "--scene", scene_path, "--host", CELL_HOST, "--port",
                            "1502", "--time-scale", "10", "--stream-port", "18034") as cell:
            yield (ModbusRobot(host=CELL_HOST, port=1502),
                   StreamCamera(url=cell.stream_url, latency_s=0.2))


@pytest.fixture(scope="module")
def contract_modbus():
    world = SimWorld(default_scene())
    with modbus_emulator.start(world, HOST, 0, {"time_scale": 10.0}) as emu:
        yield ModbusTarget(world, emu)
