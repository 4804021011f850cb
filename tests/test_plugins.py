"""The Robot and Camera base classes (the checks around driver hooks), entry-point discovery and
typed plugin options."""

import sys

import numpy as np
import pytest

from wocfd import geometry
from wocfd.clock import SimClock
from wocfd.errors import (CameraError, ConfigError, DriverNotFoundError, DriverOperationError,
                          DriverUnavailableError, LimitViolation, RobotFaultError, StaleStateError)
from wocfd.plugins import (CAMERA_GROUP, ROBOT_GROUP, Camera, Frame, Robot, RobotFault,
                           RobotState, available, create_plugin, load_plugin)
from wocfd.safety import MotionSpeed, SafetyLimits

HOME = geometry.pose_from_xyz_rpy_deg([450.0, 0.0, 400.0], [180.0, 0.0, 0.0])


class FakeController(Robot):
    """A minimal robot whose hooks record what reached them."""

    def __init__(self, *, clock=None, limits=None, settle_s: float = 0.0):
        super().__init__(clock=clock or SimClock(), limits=limits, settle_s=settle_s)
        self.pose = HOME.copy()
        self.commands: list[np.ndarray] = []
        self.stamp_lag = 0.0
        self.fault = None
        self.stop_after = None          # end a move short of the target by this much (mm)
        self.hooks: list[str] = []

    def _connect(self):
        self.hooks.append("connect")

    def _close(self):
        self.hooks.append("close")

    def _read_state(self):
        return RobotState(self.pose.copy(), self.clock.now() - self.stamp_lag, fault=self.fault)

    def _move_linear(self, target, speed):
        self.commands.append(target)
        self.clock.sleep(0.5)
        self.pose = target.copy()
        if self.stop_after:
            self.pose[:3, 3] -= [self.stop_after, 0, 0]

    def _stop(self):
        self.hooks.append("stop")


def moved(dx=0.0, dz=0.0):
    t = HOME.copy()
    t[:3, 3] += [dx, 0.0, dz]
    return t


def test_connect_and_close_are_idempotent():
    robot = FakeController()
    robot.connect()
    robot.connect()
    robot.close()
    robot.close()
    assert robot.hooks == ["connect", "close"]
    with FakeController() as r:
        assert r.connected
    assert not r.connected


def test_commands_need_a_connection():
    robot = FakeController()
    with pytest.raises(DriverOperationError, match="not connected"):
        robot.move_linear(moved(dx=10))
    with pytest.raises(DriverOperationError, match="not connected"):
        robot.flange_pose()
    robot.stop()              # safe when disconnected
    assert robot.commands == [] and "stop" not in robot.hooks


def test_a_move_returns_the_reached_pose_after_the_settle_time():
    robot = FakeController(settle_s=0.2)
    robot.connect()
    reached = robot.move_linear(moved(dx=10))
    assert np.allclose(reached, moved(dx=10))
    assert robot.clock.now() == pytest.approx(0.7)


def test_the_gate_refuses_before_the_driver_sees_anything():
    robot = FakeController(limits=SafetyLimits(max_step_mm=50.0))
    robot.connect()
    with pytest.raises(LimitViolation, match="step of 60.0 mm exceeds the maximum step 50.0 mm"):
        robot.move_linear(moved(dx=60))
    with pytest.raises(LimitViolation, match="outside the workspace envelope"):
        robot.move_linear(moved(dz=-450))
    with pytest.raises(LimitViolation, match="speed 300.0 mm/s exceeds"):
        robot.move_linear(moved(dx=10), MotionSpeed(300.0, 0.5))
    assert robot.commands == []


def test_stale_state_is_refused():
    robot = FakeController(limits=SafetyLimits(max_state_age_s=0.5))
    robot.connect()
    robot.stamp_lag = 2.0
    with pytest.raises(LimitViolation, match="2.000 s old"):
        robot.move_linear(moved(dx=10))
    with pytest.raises(StaleStateError):
        robot.flange_pose()
    assert robot.commands == []


def test_a_faulted_robot_is_refused():
    robot = FakeController()
    robot.connect()
    robot.fault = RobotFault.PROTECTIVE_STOP
    with pytest.raises(RobotFaultError, match="protective stop"):
        robot.move_linear(moved(dx=10))
    assert robot.commands == []


def test_a_move_that_ends_elsewhere_is_an_error():
    robot = FakeController()
    robot.connect()
    robot.stop_after = 3.0
    with pytest.raises(DriverOperationError, match="stopped 3.000 mm"):
        robot.move_linear(moved(dx=10))


class FakeCamera(Camera):
    def __init__(self, *, clock=None, lag=0.0, image=None):
        super().__init__(clock=clock or SimClock())
        self.lag = lag
        self.image = np.zeros((4, 6), np.uint8) if image is None else image

    def _open_device(self):
        pass

    def _close_device(self):
        pass

    def _grab(self, not_before, timeout_s):
        return Frame(self.image, self.clock.now() - self.lag)


def test_grab_refuses_stale_frames_and_non_grey_images():
    with pytest.raises(CameraError, match="not open"):
        FakeCamera().grab()
    cam = FakeCamera(lag=0.3)
    cam.open()
    with pytest.raises(CameraError, match="0.300 s older than asked"):
        cam.grab()
    cam = FakeCamera(image=np.zeros((4, 6, 3), np.uint8))
    cam.open()
    with pytest.raises(CameraError, match="not a grey uint8 image"):
        cam.grab()
    cam = FakeCamera()
    cam.open()
    assert cam.grab().image.shape == (4, 6)


def test_builtin_plugins_are_found_by_entry_point():
    assert "sim" in available(ROBOT_GROUP) and "sim" in available(CAMERA_GROUP)
    from wocfd.sim.plugins import SimRobot
    assert load_plugin(ROBOT_GROUP, "sim") is SimRobot


def test_an_unknown_plugin_and_a_broken_plugin_are_different_errors(tmp_path, monkeypatch):
    with pytest.raises(DriverNotFoundError, match="no robot plugin named 'nope'.*installed: .*sim"):
        load_plugin(ROBOT_GROUP, "nope")
    # A third-party distribution whose entry point names a module that fails to import.
    dist = tmp_path / "brokenbot-1.0.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: brokenbot\nVersion: 1.0\n")
    (dist / "entry_points.txt").write_text("[wocfd.robots]\nbroken = brokenbot_driver:Robot\n")
    (tmp_path / "brokenbot_driver.py").write_text("raise ImportError('needs libfoo.so')\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    with pytest.raises(DriverUnavailableError, match="'broken' .* failed to import: "
                                                     "ImportError: needs libfoo.so"):
        load_plugin(ROBOT_GROUP, "broken")


@pytest.mark.parametrize("name, module, vendor, library, extra", [
    ("ur_rtde", "wocfd.drivers.ur", "rtde_control", "ur-rtde", "ur"),
    ("modbus", "wocfd.drivers.modbus", "pymodbus", "pymodbus", "modbus"),
    ("itri7a6", "wocfd.drivers.itri7a6", "serial", "pyserial", "serial"),
])
def test_a_missing_vendor_library_names_the_extra_to_install(monkeypatch, name, module, vendor,
                                                             library, extra):
    # as if the library were not installed: None in sys.modules makes its import fail
    for loaded in [m for m in sys.modules if m == vendor or m.startswith(vendor + ".")]:
        monkeypatch.delitem(sys.modules, loaded)
    monkeypatch.setitem(sys.modules, vendor, None)
    monkeypatch.delitem(sys.modules, module, raising=False)
    with pytest.raises(DriverUnavailableError) as err:
        load_plugin(ROBOT_GROUP, name)
    assert f"needs {library} (module {vendor}), which is not installed: " \
           f"pip install 'wocfd[{extra}]'" in str(err.value)


def test_a_face_without_its_library_names_the_extra_to_install(monkeypatch):
    from wocfd.faces import load_face
    for loaded in [m for m in sys.modules if m == "asyncua" or m.startswith("asyncua.")]:
        monkeypatch.delitem(sys.modules, loaded)
    monkeypatch.setitem(sys.modules, "asyncua", None)
    monkeypatch.delitem(sys.modules, "wocfd.drivers.opcua_face", raising=False)
    with pytest.raises(DriverUnavailableError) as err:
        load_face("opcua")
    assert "needs asyncua (module asyncua), which is not installed: pip install 'wocfd[opcua]'" \
        in str(err.value)


def test_plugin_options_are_typed_and_named_in_errors():
    options = {"driver": "sim", "world": "w", "settle_s": 1}
    robot = create_plugin(ROBOT_GROUP, options, file="cell.yaml", key="robot")
    assert robot.settle_s == 1.0
    with pytest.raises(ConfigError, match=r"cell.yaml: robot.speed: unknown option \(accepted: "):
        create_plugin(ROBOT_GROUP, {"driver": "sim", "speed": 3}, file="cell.yaml", key="robot")
    with pytest.raises(ConfigError, match="cell.yaml: robot.settle_s: must be a number, got 'no'"):
        create_plugin(ROBOT_GROUP, {"driver": "sim", "settle_s": "no"}, file="cell.yaml",
                      key="robot")
    with pytest.raises(ConfigError, match="cell.yaml: robot.driver: missing"):
        create_plugin(ROBOT_GROUP, {"world": "w"}, file="cell.yaml", key="robot")
    with pytest.raises(ConfigError, match="robot.driver: no robot plugin named 'ur5'"):
        create_plugin(ROBOT_GROUP, {"driver": "ur5"}, file="cell.yaml", key="robot")
    with pytest.raises(ConfigError, match="robot.clock: unknown option"):
        create_plugin(ROBOT_GROUP, {"driver": "sim", "clock": 1}, file="cell.yaml", key="robot")
