"""Universal Robots through ``ur_rtde`` 1.6.5 (plugin ``ur_rtde``).

``RTDEReceiveInterface`` streams the state, ``RTDEControlInterface`` moves the robot. UR units
(metres, rotation vectors, m/s) exist only inside this module. The library's own waits are long
(300 s for a move) and it can block for that long after the controller is lost, so this driver
never makes a blocking library call on stale state, moves asynchronously and polls with its own
deadline, and runs every control call on a helper thread it waits for only a bounded time.
It arms the control script's RTDE watchdog and feeds it from a thread of its own: when this PC
stops talking (a pulled cable, a killed worker, a wedged call), the controller stops the
program, and with it the move, after ``1 / watchdog_hz`` seconds.

Two ways to hold the robot (``docs/ur.md`` has the UR-side setup):

* ``remote_control``: the driver uploads ur_rtde's control script (the robot must be in remote
  control); ``close()`` stops the script and, if ``handback_program`` is set, loads and plays
  that program through the dashboard server.
* ``external_control``: a UR program reaches an External Control URCap node, which fetches
  ur_rtde's script from this PC (``FLAG_USE_EXT_UR_CAP``, port ``ur_cap_port``); ``close()``
  ends the script, and the UR program continues after the node.
"""

from __future__ import annotations

import functools
import logging
import math
import threading
import time
from collections.abc import Callable
from typing import Any, Literal

import dashboard_client  # ur-rtde: imported on plugin load, so a missing one names its extra
import numpy as np
import rtde_control
import rtde_receive

from wocfd import geometry
from wocfd.clock import Clock
from wocfd.errors import (ConnectionLostError, DriverInitializationError, DriverOperationError,
                          DriverTimeoutError, RobotFaultError, UnreachableError)
from wocfd.plugins import Robot, RobotFault, RobotState
from wocfd.safety import MotionSpeed, SafetyLimits
from wocfd.typed import require_positive

log = logging.getLogger(__name__)

#: RTDE variables the driver reads (a small recipe keeps the stream cheap)
RECEIVE_VARIABLES = ["timestamp", "actual_TCP_pose", "actual_TCP_speed", "robot_mode",
                     "safety_mode", "safety_status_bits", "runtime_state", "robot_status_bits"]

RUNTIME_PLAYING = 2
RUNTIME_NAMES = {0: "stopping", 1: "stopped", 2: "playing", 3: "pausing", 4: "paused",
                 5: "resuming"}
ROBOT_MODE_RUNNING = 7
ROBOT_MODE_NAMES = {-1: "no controller", 0: "disconnected", 1: "confirm safety", 2: "booting",
                    3: "power off", 4: "power on", 5: "idle", 6: "backdrive", 7: "running",
                    8: "updating firmware"}
# safety_status_bits
_PROTECTIVE, _SAFEGUARD, _SYS_ESTOP, _ROBOT_ESTOP, _ESTOP, _VIOLATION, _FAULT = 2, 4, 5, 6, 7, 8, 9

_RUNTIME_ERROR_HINT = ("; with no safety stop this is usually a runtime error on the robot "
                       "(a target or path out of reach, a singularity: see the pendant)")

#: how long a refused command waits for the fault behind it to show in the state stream
REFUSAL_SETTLE_S = 0.2

#: the RTDE watchdog's frequency in remote_control (Hz): a silent PC stops the program after
#: 0.5 s; the driver kicks it KICKS_PER_PERIOD times per period. Not faster: ur_rtde's
#: constructors hold the GIL (0.2 s measured), and every thread of the worker waits meanwhile.
DEFAULT_WATCHDOG_HZ = 2.0
MAX_WATCHDOG_HZ = 50.0
KICKS_PER_PERIOD = 5

#: ur_rtde's accepted moveL ranges (m/s, m/s^2)
UR_SPEED_MAX_M_S = 3.0
UR_ACCEL_MAX_M_S2 = 150.0


# --- pure conversions ------------------------------------------------------------------------

def pose_to_ur(base_T_x: np.ndarray) -> list[float]:
    """A 4x4 pose in mm as UR's ``p[x, y, z, rx, ry, rz]``: metres and a rotation vector."""
    t = np.asarray(base_T_x, dtype=float)
    return [*(t[:3, 3] / 1000.0), *geometry.matrix_to_rotvec(t[:3, :3])]


def pose_from_ur(pose: list[float]) -> np.ndarray:
    """UR's ``p[x, y, z, rx, ry, rz]`` (m, rotation vector) as a 4x4 pose in mm."""
    v = np.asarray(pose, dtype=float)
    if v.shape != (6,) or not np.all(np.isfinite(v)):
        raise DriverOperationError(f"controller sent a malformed pose {pose!r}")
    return geometry.pose_from_xyz_rotvec(v[:3] * 1000.0, v[3:])


def movel_speed(step_mm: float, step_rad: float, speed: MotionSpeed,
                rad_per_m: float) -> float:
    """movel's tool speed (m/s) keeping both flange limits of ``speed``.

    URScript derives movel's orientation speed from its tool speed (``rad_per_m`` rad/s per
    m/s) and times the move by whichever part takes longer, so the angular speed is at most
    ``rad_per_m * v`` and, when translation dominates, ``step_rad * v / step_m``."""
    v = speed.linear_mm_s / 1000.0
    if step_rad > 1e-12:
        step_m = step_mm / 1000.0
        v = min(v, max(speed.angular_rad_s / rad_per_m, speed.angular_rad_s * step_m / step_rad))
    return float(min(max(v, 1e-4), UR_SPEED_MAX_M_S))


def movel_duration(step_mm: float, step_rad: float, v_m_s: float, a_m_s2: float,
                   rad_per_m: float) -> float:
    """A generous estimate of how long movel takes (trapezoid, both parts)."""
    linear = step_mm / 1000.0 / v_m_s + v_m_s / a_m_s2
    angular = step_rad / (rad_per_m * v_m_s) + v_m_s / a_m_s2
    return max(linear, angular)


def fault_from_status(safety_bits: int, robot_mode: int,
                      runtime_state: int) -> tuple[RobotFault | None, str]:
    """The fault a UR state reports, and a detail for the operator."""
    if safety_bits & ((1 << _ESTOP) | (1 << _ROBOT_ESTOP) | (1 << _SYS_ESTOP)):
        return RobotFault.EMERGENCY_STOP, "release the emergency stop, then power on the arm"
    if safety_bits & (1 << _PROTECTIVE):
        return RobotFault.PROTECTIVE_STOP, "inspect the cause, then unlock the protective stop"
    if safety_bits & (1 << _SAFEGUARD):
        return RobotFault.PROTECTIVE_STOP, "safeguard stop (a safety input is open)"
    if safety_bits & ((1 << _VIOLATION) | (1 << _FAULT)):
        return RobotFault.CONTROLLER_ERROR, f"safety system fault (status bits {safety_bits:#x})"
    if robot_mode != ROBOT_MODE_RUNNING:
        return RobotFault.CONTROLLER_ERROR, \
            f"robot mode is {ROBOT_MODE_NAMES.get(robot_mode, robot_mode)}, not running"
    if runtime_state != RUNTIME_PLAYING:
        return RobotFault.PROGRAM_STOPPED, \
            f"the control program is {RUNTIME_NAMES.get(runtime_state, runtime_state)}"
    return None, ""


class ControllerClock:
    """Maps the controller's RTDE ``timestamp`` (its seconds since boot) to local clock time.

    The offset is the smallest ``local - controller`` seen (the fastest delivery), allowed to
    creep up by ``drift`` seconds per second for clock drift. A sample's local stamp is then close
    to when it arrived, however late it is looked at, and a stream that stops ages honestly."""

    def __init__(self, drift: float = 1e-3):
        self.drift = drift
        self.offset: float | None = None
        self._last_local = 0.0
        self._last_ts = -math.inf

    def stamp(self, controller_ts: float, local_now: float) -> float:
        observed = local_now - controller_ts
        if self.offset is None or controller_ts < self._last_ts:
            self.offset = observed            # first sample, or the controller restarted
        else:
            self.offset = min(observed, self.offset + self.drift * (local_now - self._last_local))
        self._last_local = local_now
        self._last_ts = controller_ts
        return controller_ts + self.offset


def _stop_program(dash: Any) -> None:
    dash.stop()


def _disconnect_and_release(ifaces: list, timeout_s: float) -> None:
    """Disconnect the ur_rtde interfaces in ``ifaces`` at once, then drop them here.

    ``disconnect()`` sleeps 0.5 s (without the GIL), so they run side by side, each on a thread
    of its own and bounded (a wedged one is left behind). A destructor then sleeps another 0.5 s
    *holding the GIL*, which stops every thread of the process; run at a random later moment,
    from the garbage collector or a thread's end, it would starve the next connection's
    watchdog kicker. Here it runs on those threads as they end (a thread drops its arguments
    then), before this returns, while nothing is armed."""
    threads = [threading.Thread(target=_quiet_disconnect, args=(iface,), daemon=True,
                                name="ur-disconnect") for iface in ifaces]
    ifaces.clear()
    for t in threads:
        t.start()
    deadline = time.monotonic() + timeout_s
    for t in threads:
        t.join(max(0.0, deadline - time.monotonic()))
        if t.is_alive():
            log.warning("UR: a disconnect did not return within %.1f s", timeout_s)


def _quiet_disconnect(iface: Any) -> None:
    try:
        iface.disconnect()
    except Exception as err:  # noqa: BLE001 (nothing more to do with a dead interface)
        log.warning("UR: disconnect: %s", err)


# --- bounded calls ---------------------------------------------------------------------------

class _BoundedCaller:
    """Runs library calls on helper threads and waits for each a bounded time. A call that
    does not return in time (ur_rtde waiting 300 s on a lost controller) is abandoned and
    leaves the caller wedged: further calls fail at once instead of piling up behind it."""

    def __init__(self, what: str):
        self.what = what
        self._abandoned: list[threading.Thread] = []

    @property
    def wedged(self) -> bool:
        self._abandoned = [t for t in self._abandoned if t.is_alive()]
        return bool(self._abandoned)

    def call(self, timeout_s: float, fn: Callable[..., Any], *args: Any) -> Any:
        if self.wedged:
            raise ConnectionLostError(f"{self.what}: an earlier call has not returned; the "
                                      "controller is not answering (reconnect)")
        box: dict[str, Any] = {}
        done = threading.Event()

        def run():
            try:
                box["value"] = fn(*args)
            except BaseException as err:  # noqa: BLE001 (handed to the waiting caller)
                box["error"] = err
            finally:
                done.set()

        t = threading.Thread(target=run, daemon=True, name=f"ur-call-{fn.__name__}")
        t.start()
        if not done.wait(timeout_s):
            self._abandoned.append(t)
            raise DriverTimeoutError(f"{self.what}: {fn.__name__} did not return within "
                                     f"{timeout_s:.1f} s")
        if "error" in box:
            raise box["error"]
        return box.get("value")


# --- the plugin ------------------------------------------------------------------------------

class UrRobot(Robot):
    """A Universal Robots arm (CB3 or e-Series) through ur_rtde 1.6.5.

    :param host: the controller's address
    :param mode: ``remote_control`` (the driver uploads the control script) or
        ``external_control`` (a UR program hands over at an External Control node)
    :param handback_program: remote_control only: program loaded and played through the
        dashboard when the driver lets go of the robot (``close``); empty = leave it stopped
    :param ur_cap_port: external_control only: the port the URCap fetches the script from
    :param upper_range_registers: use RTDE registers 24..47 (leave 0..23 to a PLC/fieldbus)
    :param rtde_frequency_hz: RTDE rate; 0 = the controller's (500 Hz e-Series, 125 Hz CB3)
    :param acceleration_mm_s2: movel acceleration
    :param deceleration_mm_s2: stopl deceleration
    :param movel_rad_per_m: orientation speed movel derives from its tool speed (rad/s per
        m/s; see ``docs/ur.md``)
    :param lost_after_s: no new RTDE sample for this long during a move = connection lost
    :param command_timeout_s: the longest a single library call may take
    :param move_timeout_margin_s: added to twice the estimated move time for the move deadline
    :param poll_interval_s: how often a move polls the state
    :param steady_speed_mm_s: the flange counts as stopped below this TCP speed
    :param external_control_wait_s: external_control only: how long ``connect`` waits for the
        UR program to reach its External Control node
    :param check_reach: ask the controller (``isPoseWithinSafetyLimits``) before every move and
        raise :class:`~wocfd.errors.UnreachableError` for a target it cannot reach, so that the
        calibration can choose another view instead of the robot halting its program
    :param watchdog_hz: the control script's RTDE watchdog (``setWatchdog``): the controller
        stops the program when it hears nothing from this PC for 1 / watchdog_hz s; the driver
        feeds it 5 times as often. 0 = off. Default: 2 in remote_control; off in
        external_control, where the UR program goes on after the node and a watchdog left armed
        could stop it (``docs/ur.md``)
    """

    sim_cell_kind = "ur"   # the `wocfd sim-cell` kind that emulates this controller

    def __init__(self, *, host: str,
                 mode: Literal["remote_control", "external_control"] = "remote_control",
                 handback_program: str = "", ur_cap_port: int = 50002,
                 upper_range_registers: bool = False, rtde_frequency_hz: float = 0.0,
                 acceleration_mm_s2: float = 500.0, deceleration_mm_s2: float = 2000.0,
                 movel_rad_per_m: float = 4.0, lost_after_s: float = 1.0,
                 command_timeout_s: float = 5.0, move_timeout_margin_s: float = 5.0,
                 poll_interval_s: float = 0.004, steady_speed_mm_s: float = 0.5,
                 external_control_wait_s: float = 60.0, check_reach: bool = True,
                 watchdog_hz: float | None = None, clock: Clock | None = None,
                 limits: SafetyLimits | None = None, settle_s: float = 0.0):
        super().__init__(clock=clock, limits=limits, settle_s=settle_s)
        if not host:
            raise ValueError("host must name the UR controller")
        if handback_program and mode != "remote_control":
            raise ValueError("handback_program works in remote_control mode only (in "
                             "external_control the UR program continues by itself)")
        require_positive(acceleration_mm_s2=acceleration_mm_s2,
                         deceleration_mm_s2=deceleration_mm_s2, movel_rad_per_m=movel_rad_per_m,
                         lost_after_s=lost_after_s, command_timeout_s=command_timeout_s,
                         poll_interval_s=poll_interval_s, steady_speed_mm_s=steady_speed_mm_s,
                         external_control_wait_s=external_control_wait_s)
        if move_timeout_margin_s < 0.0 or rtde_frequency_hz < 0.0:
            raise ValueError("move_timeout_margin_s and rtde_frequency_hz must not be negative")
        if not 0 < ur_cap_port < 65536:
            raise ValueError("ur_cap_port must be a TCP port")
        if watchdog_hz is None:
            watchdog_hz = DEFAULT_WATCHDOG_HZ if mode == "remote_control" else 0.0
        if not 0.0 <= watchdog_hz <= MAX_WATCHDOG_HZ:
            raise ValueError(f"watchdog_hz must be 0 (off) to {MAX_WATCHDOG_HZ:g}")
        self.host = host
        self.mode = mode
        self.handback_program = handback_program
        self.ur_cap_port = ur_cap_port
        self.upper_range_registers = upper_range_registers
        self.rtde_frequency_hz = rtde_frequency_hz
        self.acceleration_m_s2 = min(acceleration_mm_s2 / 1000.0, UR_ACCEL_MAX_M_S2)
        self.deceleration_m_s2 = min(deceleration_mm_s2 / 1000.0, UR_ACCEL_MAX_M_S2)
        self.movel_rad_per_m = movel_rad_per_m
        self.lost_after_s = lost_after_s
        self.command_timeout_s = command_timeout_s
        self.move_timeout_margin_s = move_timeout_margin_s
        self.poll_interval_s = poll_interval_s
        self.steady_speed_m_s = steady_speed_mm_s / 1000.0
        self.external_control_wait_s = external_control_wait_s
        self.check_reach = check_reach
        self.watchdog_hz = float(watchdog_hz)
        self._kicker_stop = threading.Event()
        self._kicker: threading.Thread | None = None
        # one command at a time on the control interface: a watchdog kick writes
        # input_int_register_0 = 0, which in the middle of a command's handshake would cancel it
        self._command_lock = threading.Lock()
        self._receive: Any = None
        self._control: Any = None
        self._caller = _BoundedCaller(f"UR {host}")
        self._clock_map = ControllerClock()
        self._flange_T_tcp = np.eye(4)
        self._last_state: RobotState | None = None

    # lifecycle
    def _connect(self) -> None:
        freq = self.rtde_frequency_hz or -1.0
        self._clock_map = ControllerClock()
        try:
            self._receive = rtde_receive.RTDEReceiveInterface(
                self.host, freq, RECEIVE_VARIABLES, False, self.upper_range_registers)
        except RuntimeError as err:
            raise ConnectionLostError(f"cannot connect to the UR controller at {self.host}: "
                                      f"{err}") from err
        try:
            if not self._receive.isConnected():
                raise ConnectionLostError(f"the UR controller at {self.host} sends no RTDE data")
            # refuse before ur_rtde would wait seconds for a program that cannot start
            st = self._read_state()
            if st.fault in (RobotFault.EMERGENCY_STOP, RobotFault.PROTECTIVE_STOP,
                            RobotFault.CONTROLLER_ERROR):
                raise RobotFaultError(f"UR {self.host}: {st.fault.value} ({st.detail})")
            self._prepare_program()
            self._control = self._open_control(rtde_control.RTDEControlInterface, freq)
            offset = self._command(self._control.getTCPOffset)
            if len(offset) != 6:
                raise DriverOperationError(f"UR {self.host}: the control script does not "
                                           "answer (is another program using its registers?)")
            self._flange_T_tcp = pose_from_ur(offset)
            self._arm_watchdog()
            st = self._read_state()
            if st.fault is not None:
                raise RobotFaultError(f"UR {self.host}: {st.fault.value} ({st.detail})")
        except BaseException:
            self._disconnect_interfaces()
            raise
        log.info("UR %s connected (%s), TCP offset %s", self.host, self.mode,
                 np.round(pose_to_ur(self._flange_T_tcp), 6).tolist())

    def _command(self, fn: Callable[..., Any], *args: Any) -> Any:
        """A control-interface call, bounded in time and never at once with a watchdog kick."""
        lock = self._command_lock

        @functools.wraps(fn)
        def locked(*a: Any) -> Any:
            with lock:
                return fn(*a)
        return self._caller.call(self.command_timeout_s, locked, *args)

    def _arm_watchdog(self) -> None:
        """``setWatchdog`` in the control script, then a thread that kicks it while connected.
        A kick skipped because a command holds the interface is no loss: the command's own
        packages update the same register."""
        if self.watchdog_hz <= 0.0:
            return
        control = self._control
        if not self._command(control.setWatchdog, self.watchdog_hz):
            self._raise_refusal("setWatchdog")
            raise DriverOperationError(f"UR {self.host}: the controller refused setWatchdog")
        stop = self._kicker_stop = threading.Event()
        lock = self._command_lock
        period = 1.0 / (self.watchdog_hz * KICKS_PER_PERIOD)

        def kick() -> None:
            while not stop.wait(period):
                if not lock.acquire(blocking=False):
                    continue
                try:
                    control.kickWatchdog()
                except Exception as err:  # noqa: BLE001 (a dead link: the watchdog stops the robot)
                    log.debug("UR %s: watchdog kick: %s", self.host, err)
                finally:
                    lock.release()

        self._kicker = threading.Thread(target=kick, name=f"ur-watchdog-{self.host}", daemon=True)
        self._kicker.start()
        log.info("UR %s: RTDE watchdog armed at %g Hz", self.host, self.watchdog_hz)

    def _prepare_program(self) -> None:
        """Deal with a program already playing before ur_rtde sees it.

        ur_rtde would try to stop a playing program through its own register protocol first:
        3 s lost when the program is not its script, and up to 300 s with the GIL held when a
        previous script left ``output_int_register_0`` at "ready". So in remote_control the
        driver stops it through the dashboard; in external_control a playing program means the
        External Control node cannot be reached, so that is refused."""
        if int(self._receive.getRuntimeState()) != RUNTIME_PLAYING:
            return
        if self.mode == "external_control":
            raise DriverOperationError(
                f"UR {self.host}: a program is already playing; in external_control mode "
                "start the UR program with the External Control node after wocfd connects")
        log.info("UR %s: stopping the program that is playing to take control", self.host)
        self._caller.call(3 * self.command_timeout_s, self._dashboard, _stop_program)
        deadline = self.clock.now() + self.command_timeout_s
        while int(self._receive.getRuntimeState()) == RUNTIME_PLAYING:
            if self.clock.now() > deadline:
                raise DriverOperationError(f"UR {self.host}: the playing program did not stop")
            self.clock.sleep(self.poll_interval_s)

    def _dashboard(self, action: Callable[[Any], Any]) -> Any:
        """Run ``action(dashboard_client)`` on a fresh dashboard connection."""
        dash = dashboard_client.DashboardClient(self.host)
        dash.connect()
        try:
            if not dash.isInRemoteControl():
                raise DriverInitializationError(
                    f"UR {self.host} is in local control: switch the teach pendant to remote "
                    "control")
            return action(dash)
        finally:
            dash.disconnect()

    def _open_control(self, cls: Any, freq: float) -> Any:
        flags = cls.FLAG_UPLOAD_SCRIPT
        if self.mode == "external_control":
            # NO_WAIT: ur_rtde's constructor holds the GIL, and would wait up to 60 s in it for
            # the UR program; the driver waits itself, with the daemon still responsive
            flags = cls.FLAG_USE_EXT_UR_CAP | cls.FLAG_NO_WAIT
        if self.upper_range_registers:
            flags |= cls.FLAG_UPPER_RANGE_REGISTERS
        try:
            control = cls(self.host, freq, flags, self.ur_cap_port)
        except RuntimeError as err:
            text = str(err)
            if "remote control" in text.lower():
                raise DriverInitializationError(
                    f"UR {self.host} is in local control: switch the teach pendant to remote "
                    "control, or use mode: external_control") from err
            if "bind" in text.lower():
                raise DriverInitializationError(
                    f"UR {self.host}: cannot listen for the External Control URCap on port "
                    f"{self.ur_cap_port}: {text}") from err
            raise ConnectionLostError(f"UR {self.host}: cannot take control: {text}") from err
        try:
            if self.mode == "external_control":
                self._await_external_control(control)
            elif not control.isProgramRunning():
                raise RobotFaultError(f"UR {self.host}: the control script did not start")
        except BaseException:
            ifaces, control = [control], None
            _disconnect_and_release(ifaces, 2.0)
            raise
        return control

    def _await_external_control(self, control: Any) -> None:
        """Wait for the UR program to reach its External Control node, which fetches the
        control script from this PC (someone presses Play once wocfd is listening)."""
        log.info("UR %s: waiting up to %.0f s for the UR program to reach its External Control "
                 "node (URCap host: this PC, port %d)", self.host, self.external_control_wait_s,
                 self.ur_cap_port)
        deadline = self.clock.now() + self.external_control_wait_s
        while not control.isProgramRunning():
            st = self._read_state()
            if st.fault in (RobotFault.EMERGENCY_STOP, RobotFault.PROTECTIVE_STOP,
                            RobotFault.CONTROLLER_ERROR, RobotFault.CONNECTION_LOST):
                raise RobotFaultError(f"UR {self.host}: {st.fault.value} ({st.detail}) while "
                                      "waiting for the External Control node")
            if self.clock.now() > deadline:
                raise DriverTimeoutError(
                    f"UR {self.host}: the UR program did not reach its External Control node "
                    f"within {self.external_control_wait_s:.0f} s (was it started, and does "
                    f"the URCap point at this PC, port {self.ur_cap_port}?)")
            self.clock.sleep(0.01)

    def _close(self) -> None:
        try:
            if self._live():
                self._release()
            else:
                log.warning("UR %s: not live at close: the control script is left as it is",
                            self.host)
        except Exception as err:  # noqa: BLE001 (letting go must not keep the connection open)
            log.warning("UR %s: handing the robot back failed: %s", self.host, err)
        finally:
            self._disconnect_interfaces()

    def _release(self) -> None:
        """End the control script; in remote_control, play the hand-back program."""
        self._command(self._control.stopScript)     # ur_rtde returns nothing to check
        if self.mode == "remote_control" and self.handback_program:
            program = self.handback_program

            def load_and_play(dash):
                dash.loadURP(program)
                dash.play()

            self._caller.call(3 * self.command_timeout_s, self._dashboard, load_and_play)
            log.info("UR %s: handed back to %s", self.host, self.handback_program)

    def _disconnect_interfaces(self) -> None:
        self._kicker_stop.set()
        if self._kicker is not None:
            self._kicker.join(1.0)      # it holds the control interface until it ends
            self._kicker = None
        ifaces = [i for i in (self._control, self._receive) if i is not None]
        self._control = self._receive = None
        _disconnect_and_release(ifaces, 2.0)
        self._caller = _BoundedCaller(f"UR {self.host}")
        self._command_lock = threading.Lock()   # an abandoned call may still hold the old one

    # state
    def _read_state(self) -> RobotState:
        return self._sample()[0]

    def _sample(self) -> tuple[RobotState, float]:
        """The state and the controller's timestamp of the package it came from."""
        r = self._receive
        now = self.clock.now()
        if r is None or not r.isConnected() or \
                (self._control is not None and not self._control.isConnected()):
            return self._lost_state("the RTDE connection is closed"), math.nan
        # Each getter reads the newest package: read until one package gave every value.
        for _ in range(5):
            ts = r.getTimestamp()
            pose = r.getActualTCPPose()
            speed = np.asarray(r.getActualTCPSpeed(), dtype=float)
            status = (int(r.getSafetyStatusBits()), int(r.getRobotMode()),
                      int(r.getRuntimeState()))
            if r.getTimestamp() == ts:
                break
        stamp = self._clock_map.stamp(ts, now)
        base_T_tcp = pose_from_ur(pose)
        fault, detail = fault_from_status(*status)
        moving = bool(np.linalg.norm(speed[:3]) > self.steady_speed_m_s or
                      np.linalg.norm(speed[3:]) > self.steady_speed_m_s * self.movel_rad_per_m)
        st = RobotState(base_T_tcp @ geometry.invert(self._flange_T_tcp), stamp, moving,
                        fault, detail)
        self._last_state = st
        return st, ts

    def _lost_state(self, detail: str) -> RobotState:
        last = self._last_state
        pose = last.base_T_flange if last is not None else np.eye(4)
        stamp = last.stamp if last is not None else -math.inf
        return RobotState(pose, stamp, False, RobotFault.CONNECTION_LOST, detail)

    def _live(self) -> bool:
        """Connected, with a sample younger than ``lost_after_s``."""
        if self._receive is None or self._control is None or self._caller.wedged:
            return False
        st = self._read_state()
        return st.fault != RobotFault.CONNECTION_LOST and \
            self.clock.now() - st.stamp <= self.lost_after_s

    def _require_live(self, max_age_s: float) -> RobotState:
        """The state, if it is safe to command on: connected, fresh and fault-free."""
        return self._require_live_sample(max_age_s)[0]

    def _require_live_sample(self, max_age_s: float) -> tuple[RobotState, float]:
        if self._caller.wedged:
            raise ConnectionLostError(f"UR {self.host}: an earlier command has not returned")
        st, ts = self._sample()
        if st.fault == RobotFault.CONNECTION_LOST:
            raise ConnectionLostError(f"UR {self.host}: {st.detail}")
        age = self.clock.now() - st.stamp
        if age > max_age_s:
            raise ConnectionLostError(f"UR {self.host}: no RTDE data for {age:.2f} s")
        if st.fault is not None:
            raise RobotFaultError(f"UR {self.host}: {st.fault.value} ({st.detail})")
        return st, ts

    # motion
    def _move_linear(self, base_T_flange: np.ndarray, speed: MotionSpeed) -> None:
        st = self._require_live(min(self.lost_after_s, self.gate.limits.max_state_age_s))
        step_mm, step_rad = geometry.pose_distance(st.base_T_flange, base_T_flange)
        v = movel_speed(step_mm, step_rad, speed, self.movel_rad_per_m)
        a = self.acceleration_m_s2
        target = pose_to_ur(base_T_flange @ self._flange_T_tcp)
        control = self._control
        if self.check_reach and not self._command(control.isPoseWithinSafetyLimits, target):
            self._raise_refusal("isPoseWithinSafetyLimits")     # a fault, if there is one
            raise UnreachableError(f"UR {self.host}: the controller reports the target "
                                   f"{np.round(base_T_flange[:3, 3], 1).tolist()} mm out of "
                                   "reach or outside its safety limits")
        before = control.getAsyncOperationProgressEx().operationId()
        accepted = self._command(control.moveL, target, v, a, True)
        if not accepted:
            self._raise_refusal("moveL")
            raise DriverOperationError(f"UR {self.host}: the controller refused moveL")
        expected = movel_duration(step_mm, step_rad, v, a, self.movel_rad_per_m)
        deadline = self.clock.now() + 2.0 * expected + self.move_timeout_margin_s
        started = False
        still: set[float] = set()     # controller stamps of samples at rest after the move
        while True:
            self.clock.sleep(self.poll_interval_s)
            try:
                st, ts = self._require_live_sample(self.lost_after_s)
            except ConnectionLostError as err:
                after = (f"the controller's RTDE watchdog stops it within "
                         f"{1.0 / self.watchdog_hz:.1f} s" if self.watchdog_hz > 0 else
                         "the robot may still be moving")
                raise ConnectionLostError(f"{err} during a move; {after}") from None
            except RobotFaultError as err:
                hint = ""
                if self._last_state is not None and \
                        self._last_state.fault == RobotFault.PROGRAM_STOPPED:
                    hint = _RUNTIME_ERROR_HINT
                raise RobotFaultError(f"{err} during a move{hint}") from None
            progress = control.getAsyncOperationProgressEx()
            running = progress.isAsyncOperationRunning()
            started = started or running or progress.operationId() != before
            if started and not running and not st.moving:
                # the control and receive streams are separate connections: trust "at rest"
                # only from two samples of the receive stream
                still.add(ts)
                if len(still) >= 2:
                    return
            else:
                still.clear()
            if self.clock.now() > deadline:
                self._stop()
                raise DriverTimeoutError(
                    f"UR {self.host}: the move did not finish within "
                    f"{2.0 * expected + self.move_timeout_margin_s:.1f} s; stopped")

    def _raise_refusal(self, what: str) -> None:
        """Raise the fault behind a command the library reported as failed; returns when the
        robot shows none within :data:`REFUSAL_SETTLE_S` (the command's own answer was no)."""
        # The refusal arrives on the command channel; the stop behind it (a halted program)
        # reaches the 500 Hz state stream a few samples later.
        deadline = time.monotonic() + REFUSAL_SETTLE_S
        st = self._read_state()
        while st.fault is None and time.monotonic() < deadline:
            time.sleep(0.01)
            st = self._read_state()
        if st.fault == RobotFault.CONNECTION_LOST:
            raise ConnectionLostError(f"UR {self.host}: {what}: {st.detail}")
        if st.fault is not None:
            hint = _RUNTIME_ERROR_HINT if st.fault == RobotFault.PROGRAM_STOPPED else ""
            raise RobotFaultError(f"UR {self.host}: {what} refused: {st.fault.value} "
                                  f"({st.detail}){hint}")

    def _stop(self) -> None:
        if not self._live():
            log.warning("UR %s: cannot send stop: the controller is not answering", self.host)
            return
        try:
            self._command(self._control.stopL, self.deceleration_m_s2, False)
        except DriverOperationError as err:
            log.warning("UR %s: stop: %s", self.host, err)
