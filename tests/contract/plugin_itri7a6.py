"""Contract target: the ITRI 7A6 (RAS dialect) driver against the RAS emulator over pyserial's
``socket://`` (in-process thread, 127.0.0.1, ephemeral port).

``received()`` counts every request line that is not a state query (``NETS_GET*``): a polling
protocol must ask for the state before the safety gate can judge a move, so queries are the one
thing a refused move may send; no command (MOVL, SETLINESPEED, STOP, ...) is.
"""

import pytest

from target_base import HOST, InProcessEmulatorTarget, free_port
from wocfd.drivers.itri7a6 import Itri7a6Robot
from wocfd.sim import itri_emulator
from wocfd.sim.scene import default_scene
from wocfd.sim.world import SimWorld


class ItriTarget(InProcessEmulatorTarget):
    name = "itri7a6"
    repeatability_mm = 2e-3          # poses go over the wire as %.3f mm and deg
    repeatability_rad = 3e-5
    cell = ("itri7a6", "127.0.0.35", 4000, 18035)    # the whole-calibration test's cell
    stopped_match = "from the target"

    def start_emulator(self, port):
        return itri_emulator.start(self.world, HOST, port, {"time_scale": 10.0})

    def emulator_moving(self):
        return self.emulator.controller.moving

    def make_robot(self, **options):
        return Itri7a6Robot(url=self.emulator.url, timeout_s=self.timeout_s,
                            line_speed_mm_s=250.0, limits=self.limits, **options)

    def unreachable_robot(self):
        return Itri7a6Robot(url=f"socket://{HOST}:{free_port()}", timeout_s=self.timeout_s,
                            limits=self.limits)

    def robot_without_reconnect(self):
        return self.make_robot(auto_reconnect=False)

    def received(self):
        return self.emulator.controller.commands

    def cell_robot(self, host, port):
        return Itri7a6Robot(url=f"socket://{host}:{port}", line_speed_mm_s=250.0)


@pytest.fixture(scope="module")
def contract_itri7a6():
    target = ItriTarget(SimWorld(default_scene()))
    yield target
    target.close()
