"""Contract target: the Modbus/TCP driver against the pymodbus-server emulator (in-process
thread, 127.0.0.1, ephemeral port).

``received()`` counts every write request and the command registers: a polling protocol must
read the status to know the state (the safety gate needs a fresh one), so status reads (FC3) are
the one thing a refused move may send; nothing that could command the robot is.
"""

import pytest

from target_base import HOST, InProcessEmulatorTarget, free_port
from wocfd.drivers.modbus import ModbusRobot
from wocfd.sim import modbus_emulator
from wocfd.sim.scene import default_scene
from wocfd.sim.world import SimWorld


class ModbusTarget(InProcessEmulatorTarget):
    name = "modbus"
    repeatability_mm = 1e-3          # float32 poses: ~3e-5 mm per axis at 500 mm
    repeatability_rad = 1e-6
    cell = ("modbus", "127.0.0.34", 1502, 18034)    # the whole-calibration test's cell
    stopped_match = "interrupted"

    def start_emulator(self, port):
        # a restart on the same port comes back with CMD_SEQ at 0
        return modbus_emulator.start(self.world, HOST, port, {"time_scale": 10.0})

    def emulator_moving(self):
        return self.emulator.moving

    def clear_emulator_faults(self):
        f = self.emulator.faults
        f.unresponsive = f.heartbeat_frozen = False
        f.exception_code = None

    def make_robot(self, **options):
        return ModbusRobot(host=HOST, port=self.emulator.port, timeout_s=self.timeout_s,
                           limits=self.limits, **options)

    def unreachable_robot(self):
        return ModbusRobot(host=HOST, port=free_port(), timeout_s=self.timeout_s,
                           limits=self.limits)

    def robot_without_reconnect(self):
        return self.make_robot(auto_reconnect=False)

    def received(self):
        m, image = self.emulator.map, self.emulator.image
        return self.emulator.writes, tuple(v for n in modbus_emulator.COMMAND_FIELDS for v in
                                           image[m.span(n).start:m.span(n).stop])

    def cell_robot(self, host, port):
        return ModbusRobot(host=host, port=port)


@pytest.fixture(scope="module")
def contract_modbus():
    target = ModbusTarget(SimWorld(default_scene()))
    yield target
    target.close()
