"""The emulated UR controller without sockets: its state, the dashboard's replies, the ur_rtde
control script's register protocol and the values an RTDE data package carries. The servers in
:mod:`.servers` hold :attr:`UrController.lock` while they call it."""

from __future__ import annotations

import hashlib
import logging
import os
import re
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from types import SimpleNamespace
from typing import Any

import numpy as np

from wocfd import geometry
from wocfd.errors import RobotFaultError, UnreachableError
from wocfd.safety import MotionSpeed

from . import rtde_wire as wire

log = logging.getLogger(__name__)

RTDE_PORT = 30004
DASHBOARD_PORT = 29999
SCRIPT_PORT = 30003
CONTROL_PORT = 30100

# runtime_state
STOPPING, STOPPED, PLAYING, PAUSING, PAUSED, RESUMING = range(6)
RUNTIME_NAMES = {STOPPING: "STOPPING", STOPPED: "STOPPED", PLAYING: "PLAYING",
                 PAUSING: "PAUSING", PAUSED: "PAUSED", RESUMING: "RESUMING"}
# robot_mode
ROBOT_MODE_POWER_OFF, ROBOT_MODE_RUNNING = 3, 7
# safety_mode
SAFETY_NORMAL, SAFETY_PROTECTIVE_STOP, SAFETY_ROBOT_EMERGENCY_STOP = 1, 3, 7
# safety_status_bits
BIT_NORMAL, BIT_PROTECTIVE_STOPPED, BIT_ROBOT_EMERGENCY_STOPPED, BIT_EMERGENCY_STOPPED = 0, 2, 6, 7
# robot_status_bits
BIT_POWER_ON, BIT_PROGRAM_RUNNING = 0, 1

# ur_rtde control-script commands (input_int_register_0)
CMD_MOVEL = 3
CMD_SET_TCP = 29
CMD_STOPL = 33
CMD_STOPJ = 34
CMD_SET_WATCHDOG = 35
CMD_GET_TCP_OFFSET = 40
CMD_IS_POSE_WITHIN_SAFETY_LIMITS = 36
CMD_IS_STEADY = 47
CMD_GET_FLANGE_POSE = 58
CMD_STOP_SCRIPT = 255
#: commands the script processes every cycle, signalling "ready" rather than "done"
REALTIME_COMMANDS = frozenset({6, 9, 10, 11, 24, 25, 26, 27, 38, 58, 66, 67, 68, 69, 70, 71})
SIGNAL_READY, SIGNAL_DONE = 1, 2

#: the control script ur_rtde uploads is recognised by its main-loop banner
_RTDE_SCRIPT_MARK = "RTDE Control Script"
PROGRAM_RE = re.compile(r"^\s*def\s+([A-Za-z_]\w*)\s*\(\s*\)\s*:", re.MULTILINE)

FAULT_NAMES = ("protective_stop", "emergency_stop", "program_stopped", "controller_lost",
               "remote_control_off")


@dataclass(frozen=True)
class UrEmulatorOptions:
    """How the emulated controller presents itself.

    :param time_scale: robot seconds per wall second while a motion plays
    :param controller_version: what ``v`` and ``PolyscopeVersion`` report; 3.x is a CB3 (125 Hz)
    :param cycle_hz: controller cycle (script loop and RTDE sampling); default by version
    :param tcp_offset: the TCP the controller starts with, ``flange_T_tcp`` in metres +
        rotation vector (as URScript ``set_tcp``)
    :param movel_rad_per_m: orientation speed URScript derives from movel's tool speed
        (rad/s per m/s); the driver assumes the same
    :param programs: program files on the controller, for ``load``
    :param external_control_programs: those of them that contain an External Control node
    :param urcap_host: where the External Control URCap asks for its script (the PC)
    :param urcap_port: the URCap's port (ur_rtde's ``ur_cap_port``)
    :param urcap_connect_timeout_s: how long the URCap tries to reach the PC after Play
    """

    time_scale: float = 1.0
    controller_version: str = "5.11.1.108318"
    cycle_hz: float | None = None
    tcp_offset: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    movel_rad_per_m: float = 4.0
    serial_number: str = "20205500042"
    robot_model: str = "UR5"
    programs: tuple[str, ...] = ("wocfd_handback.urp", "wocfd_external_control.urp")
    external_control_programs: tuple[str, ...] = ("wocfd_external_control.urp",)
    urcap_host: str = "127.0.0.1"
    urcap_port: int = 50002
    urcap_connect_timeout_s: float = 2.0
    control_port: int = CONTROL_PORT

    def __post_init__(self):
        if not self.time_scale > 0.0:
            raise ValueError("time_scale must be positive")
        if len(self.tcp_offset) != 6:
            raise ValueError("tcp_offset needs six numbers (x, y, z m, rotation vector rad)")
        parts = self.controller_version.split(".")
        if len(parts) != 4 or not all(p.isdigit() for p in parts):
            raise ValueError(f"controller_version must be major.minor.bugfix.build, "
                             f"not {self.controller_version!r}")

    @property
    def version(self) -> tuple[int, int, int, int]:
        a, b, c, d = (int(p) for p in self.controller_version.split("."))
        return a, b, c, d

    @property
    def cycle(self) -> float:
        """The controller cycle in Hz: 500 for e-Series, 125 for CB3, unless set."""
        if self.cycle_hz:
            return float(self.cycle_hz)
        return 500.0 if self.version[0] > 3 else 125.0


@dataclass
class _Motion:
    """A motion playing in wall time."""

    motion: Any
    target: np.ndarray          # base_T_flange, mm
    speed: MotionSpeed
    started_wall: float
    asynchronous: bool
    applied_s: float = 0.0      # robot time already added to the world clock


@dataclass
class _Script:
    """A running ur_rtde control script (its main loop state)."""

    source: str                 # "script port" or "external control"
    int_offset: int
    float_offset: int
    executing: bool = False
    waiting: bool = False       # process_cmd is blocked in a synchronous move
    async_started_due: bool = False


@dataclass
class _Watchdog:
    """URScript ``rtde_set_watchdog(variable, min_frequency, "stop")``: a program that sees no
    RTDE input update of ``variable`` for ``1 / min_frequency`` seconds is stopped."""

    variable: str
    period_s: float
    last_update: float


class UrController:
    """The emulated controller's state and behaviour; every method expects ``self.lock`` held
    unless it says otherwise. Sockets live in :class:`~.servers.UrEmulator`."""

    def __init__(self, world: Any, options: UrEmulatorOptions):
        self.world = world
        self.options = options
        self.lock = threading.RLock()
        self.t0 = time.monotonic()
        self.in_int = [0] * 48
        self.in_double = [0.0] * 48
        self.out_int = [0] * 48
        self.out_double = [0.0] * 48
        self.in_values: dict[str, Any] = {}
        # command-register values not yet seen by a script cycle: a real controller samples its
        # inputs once per cycle, so two packages a few ms apart are two cycles; this process's
        # ticks can be late, and a value overwritten before a tick would be lost (a stopScript's
        # 255 followed at once by ur_rtde's clear)
        self.pending_cmds: deque[int] = deque()
        self.flange_T_tcp = geometry.pose_from_xyz_rotvec(
            np.asarray(options.tcp_offset[:3]) * 1000.0, options.tcp_offset[3:])
        self.runtime = STOPPED
        self.loaded_program: str | None = None
        self.playing_program: str | None = None   # a .urp playing (not our control script)
        self.script: _Script | None = None
        self.watchdog: _Watchdog | None = None     # removed when the program stops
        self.motion: _Motion | None = None
        self.interrupted: _Motion | None = None    # halted by a protective stop, resumed on play
        self.robot_mode = ROBOT_MODE_RUNNING
        self.remote_control = True
        self.lost: str | None = None               # None, "freeze" or "drop"
        self.faults = getattr(world, "faults", None) or SimpleNamespace()
        self._seen = {"protective_stop": False, "emergency_stop": False,
                      "program_stopped": False}
        self.async_wr_count = 0
        self.async_op_id = 0
        self.last_speed = np.zeros(6)
        self._last_tcp = None
        self.events: deque[dict] = deque(maxlen=20000)
        self.event_seq = 0
        self.received = {"rtde": 0, "dashboard": 0, "script": 0}
        self.commands_received = 0
        self.popups: list[str] = []
        self.external_control_pending = False     # play reached an External Control node
        self._write_async(-1)

    # log
    def record(self, **event: Any) -> None:
        self.event_seq += 1
        event["seq"] = self.event_seq
        self.events.append(event)

    def popup(self, text: str) -> None:
        self.popups.append(text)
        self.record(port="controller", event="popup", text=text)
        log.info("popup: %s", text)

    # faults (the world's switches when it has them)
    def fault(self, name: str) -> bool:
        return bool(getattr(self.faults, name, False))

    def set_fault(self, name: str, on: bool, mode: str = "drop") -> None:
        if name == "controller_lost":
            self.lost = (mode if mode in ("freeze", "drop") else "drop") if on else None
        elif name == "remote_control_off":
            self.remote_control = not on
        elif name in ("protective_stop", "emergency_stop", "program_stopped"):
            setattr(self.faults, name, bool(on))
        else:
            raise ValueError(f"unknown fault {name!r} (known: {', '.join(FAULT_NAMES)})")
        self.record(port="control", event="fault", name=name, on=bool(on))

    # time
    def wall(self) -> float:
        return time.monotonic()

    def timestamp(self, now: float) -> float:
        return now - self.t0

    # one controller cycle
    def step(self, now: float) -> None:
        self._apply_faults(now)
        self._check_watchdog(now)
        self._advance_motion(now)
        self._script_cycle(now)

    def _check_watchdog(self, now: float) -> None:
        w = self.watchdog
        if w is None or self.runtime != PLAYING or now - w.last_update <= w.period_s:
            return
        self.record(port="controller", event="watchdog", variable=w.variable,
                    silent_s=round(now - w.last_update, 4))
        self.popup(f"RTDE watchdog: no update of {w.variable} for "
                   f"{now - w.last_update:.2f} s; program stopped")
        self._halt(now)
        self.interrupted = None
        self._end_program("RTDE watchdog")

    def _apply_faults(self, now: float) -> None:
        for name in ("emergency_stop", "protective_stop", "program_stopped"):
            on = self.fault(name)
            if on == self._seen[name]:
                continue
            self._seen[name] = on
            if name == "emergency_stop":
                if on:
                    self._halt(now)
                    self.interrupted = None
                    self._end_program("emergency stop")
                    self.robot_mode = ROBOT_MODE_POWER_OFF
                else:
                    # as if the operator released the button, powered on and released brakes
                    self.robot_mode = ROBOT_MODE_RUNNING
            elif name == "protective_stop":
                if on:
                    halted = self._halt(now)
                    if halted is not None:
                        self.interrupted = halted
                    if self.runtime == PLAYING:
                        self.runtime = PAUSED
            elif on:
                self._halt(now)
                self.interrupted = None
                self._end_program("program stopped")

    # motion
    def tcp_pose_now(self, now: float) -> np.ndarray:
        return self.flange_now(now) @ self.flange_T_tcp

    def flange_now(self, now: float) -> np.ndarray:
        m = self.motion
        if m is None:
            return np.asarray(self.world.reported_pose(), dtype=float)
        t = min(self._robot_time(m, now), m.motion.duration_s)
        return np.asarray(m.motion.pose_at(t), dtype=float)

    def _robot_time(self, m: _Motion, now: float) -> float:
        return (now - m.started_wall) * self.options.time_scale

    def _apply_clock(self, m: _Motion, t: float) -> None:
        # the world's clock runs in robot time; a wall clock (SystemClock) runs by itself
        advance = getattr(self.world.clock, "advance", None)
        if t > m.applied_s and advance is not None:
            advance(t - m.applied_s)
            m.applied_s = t

    def _advance_motion(self, now: float) -> None:
        m = self.motion
        if m is None:
            return
        t = self._robot_time(m, now)
        total = m.motion.duration_s + m.motion.settle_s
        if t < total:
            self._apply_clock(m, t)
            return
        self._apply_clock(m, total)
        self.world.arrive(m.motion)
        self.motion = None
        self.record(port="controller", event="arrived", asynchronous=m.asynchronous)
        self._motion_finished(m)

    def _flush_async_started(self) -> None:
        if self.script is not None and self.script.async_started_due:
            self.script.async_started_due = False
            self._write_async(0)

    def _motion_finished(self, m: _Motion) -> None:
        if m.asynchronous:
            self._flush_async_started()
            self._write_async(-1)
        elif self.script is not None and self.script.waiting:
            self.script.waiting = False
            self._signal(SIGNAL_DONE)

    def _halt(self, now: float) -> _Motion | None:
        """Stop the robot where it is now; returns the motion it was in."""
        m = self.motion
        if m is None:
            return None
        t = self._robot_time(m, now)
        self._apply_clock(m, min(t, m.motion.duration_s + m.motion.settle_s))
        if t >= m.motion.duration_s:
            self.world.arrive(m.motion)
        else:
            self.world.halt(m.motion, t)
        self.motion = None
        self.record(port="controller", event="halted", robot_time_s=round(t, 4))
        return m

    def _start_motion(self, base_T_flange: np.ndarray, speed: MotionSpeed, asynchronous: bool,
                      now: float) -> bool:
        try:
            motion = self.world.plan_move(base_T_flange, speed)
        except UnreachableError as err:
            self.popup(f"movel: {err}")
            self._end_program("runtime error")
            return False
        except RobotFaultError as err:      # a world fault switched on before this cycle saw it
            self.popup(f"movel: {err}")
            return False
        self.motion = _Motion(motion, np.array(base_T_flange, dtype=float), speed, now,
                              asynchronous)
        return True

    def ur_speed(self, v_m_s: float) -> MotionSpeed:
        """The flange speeds URScript movel moves at for tool speed ``v`` (m/s)."""
        v = max(float(v_m_s), 1e-6)
        return MotionSpeed(v * 1000.0, v * self.options.movel_rad_per_m)

    # programs
    def start_script(self, text: str, source: str) -> None:
        """A program arrived (script port or URCap); it replaces whatever runs."""
        now = self.wall()
        name = PROGRAM_RE.search(text)
        digest = hashlib.sha256(text.encode("utf-8", "replace")).hexdigest()
        int_offset = 24 if "# int register offset\n24" in text else 0
        float_offset = 24 if "# float register offset\n24" in text else 0
        self.record(port="script" if source == "script port" else "urcap", event="program",
                    name=name.group(1) if name else None, bytes=len(text.encode()),
                    sha256=digest, int_offset=int_offset, float_offset=float_offset)
        if self.fault("emergency_stop") or self.fault("protective_stop"):
            self.popup("program refused: the robot is stopped by a safety function")
            return
        if self.fault("program_stopped"):
            self.popup("program refused: program stopped")
            return
        self._halt(now)
        self.interrupted = None
        self.script = None
        self.watchdog = None                 # a new program: the old one's watchdogs are gone
        self.playing_program = None
        self.pending_cmds.clear()
        if _RTDE_SCRIPT_MARK in text:
            self.script = _Script(source, int_offset, float_offset)
            self._write_async(-1)            # reset_async_progress()
            self._signal(SIGNAL_READY)
        self.runtime = PLAYING

    def play(self, program: str | None = None) -> str:
        """Pendant or dashboard play: resume after a pause, else start the loaded program."""
        now = self.wall()
        if self.fault("emergency_stop") or self.fault("protective_stop") or \
                self.fault("program_stopped") or self.robot_mode != ROBOT_MODE_RUNNING:
            return "Failed to execute: play"
        if program is not None:
            self.loaded_program = program
        if self.runtime == PAUSED:
            self.runtime = PLAYING
            self._resume(now)
            self.record(port="controller", event="resumed")
            return "Starting program"
        if self.loaded_program is None:
            return "Failed to execute: play"
        self._halt(now)
        self.script = None
        self.record(port="controller", event="play", program=self.loaded_program)
        if self.loaded_program in self.options.external_control_programs:
            # the program runs once the URCap has fetched the control script from the PC
            self.playing_program = None
            self.runtime = STOPPED
            self.external_control_pending = True
        else:
            self.playing_program = self.loaded_program
            self.runtime = PLAYING
        return "Starting program"

    def load(self, program: str) -> str:
        """Dashboard or pendant load: stops what runs, loads the program file."""
        name = os.path.basename(program)
        if name not in self.options.programs:
            return f"File not found: {program}"
        self.stop_program("load")
        self.loaded_program = name
        return f"Loading program: /programs/{name}"

    def _resume(self, now: float) -> None:
        m = self.interrupted
        self.interrupted = None
        if m is None:
            return
        if self._start_motion(m.target, m.speed, m.asynchronous, now):
            return
        if self.script is not None and self.script.waiting:
            self.script.waiting = False

    def stop_program(self, reason: str) -> None:
        self._halt(self.wall())
        self.interrupted = None
        self._end_program(reason)

    def _end_program(self, reason: str) -> None:
        if self.script is not None or self.playing_program is not None or \
                self.runtime != STOPPED:
            self.record(port="controller", event="program_ended", reason=reason)
        self.script = None
        self.watchdog = None
        self.playing_program = None
        self.external_control_pending = False
        self.runtime = STOPPED

    def _script_returned(self) -> None:
        """The control script left its loop (stopScript)."""
        s = self.script
        self.script = None
        self._halt(self.wall())
        if s is not None and s.source == "external control":
            # the UR program continues after the External Control node
            self.playing_program = "after External Control node"
            self.record(port="controller", event="external_control_returned")
        else:
            self._end_program("script finished")

    # the register protocol
    def _signal(self, value: int) -> None:
        off = self.script.int_offset if self.script else 0
        self.out_int[off] = value

    def _write_async(self, value: int) -> None:
        """The script's write_async_progress_register()."""
        self.async_wr_count = 0 if self.async_wr_count >= 127 else self.async_wr_count + 1
        if value == 0:
            self.async_op_id = 0 if self.async_op_id >= 127 else self.async_op_id + 1
        word = self.async_wr_count * 65536 + self.async_op_id * 16777216
        if value >= 0:
            word += min(value, 32767) + 32768
        off = self.script.int_offset if self.script else 0
        self.out_int[off + 2] = word

    def _script_cycle(self, now: float) -> None:
        s = self.script
        if s is None or self.runtime != PLAYING:
            return
        # the move thread reports "started" one cycle after process_cmd started it
        self._flush_async_started()
        if s.waiting:
            return
        if self.pending_cmds:
            self.in_int[s.int_offset] = self.pending_cmds.popleft()
        cmd = self.in_int[s.int_offset]
        if cmd in REALTIME_COMMANDS:
            self._process(cmd, now)
            if self.script is s:
                self._signal(SIGNAL_READY)
        elif cmd == 0:
            s.executing = False
            self._signal(SIGNAL_READY)
        elif not s.executing:
            s.executing = True
            self._process(cmd, now)

    def _pose_registers(self, index: int) -> np.ndarray:
        off = self.script.float_offset
        v = self.in_double[off + index:off + index + 6]
        return geometry.pose_from_xyz_rotvec(np.asarray(v[:3]) * 1000.0, v[3:])

    def _pose_to_registers(self, pose: np.ndarray) -> None:
        off = self.script.float_offset
        self.out_double[off:off + 6] = ur_pose(pose)

    def _process(self, cmd: int, now: float) -> None:
        s = self.script
        ioff, foff = s.int_offset, s.float_offset
        if cmd == CMD_MOVEL:
            base_T_tcp = self._pose_registers(0)
            v, a = self.in_double[foff + 6], self.in_double[foff + 7]
            asynchronous = self.in_int[ioff + 1] == 1
            self.record(port="script", event="movel", pose=ur_pose(base_T_tcp).tolist(),
                        v=v, a=a, asynchronous=asynchronous)
            self._stop_async_move(now)
            target = base_T_tcp @ geometry.invert(self.flange_T_tcp)
            if not self._start_motion(target, self.ur_speed(v), asynchronous, now):
                return
            if asynchronous:
                s.async_started_due = True
            else:
                s.waiting = True
                return
        elif cmd in (CMD_STOPL, CMD_STOPJ):
            asynchronous = self.in_int[ioff + 1] == 1
            self.record(port="script", event="stopl" if cmd == CMD_STOPL else "stopj",
                        a=self.in_double[foff], asynchronous=asynchronous)
            self._stop_async_move(now)
            self._halt(now)
            if asynchronous:
                self._write_async(0)
                self._write_async(-1)
        elif cmd == CMD_SET_WATCHDOG:
            # ur_rtde's script: rtde_set_watchdog("input_int_register_<offset>", f, "stop")
            frequency = self.in_double[foff]
            variable = f"input_int_register_{ioff}"
            self.record(port="script", event="set_watchdog", variable=variable,
                        min_frequency=frequency)
            if frequency <= 0.0:
                self.popup(f"rtde_set_watchdog: min_frequency {frequency} must be positive")
                self._end_program("runtime error")
                return
            self.watchdog = _Watchdog(variable, 1.0 / frequency, now)
        elif cmd == CMD_IS_POSE_WITHIN_SAFETY_LIMITS:
            # "reachable and within the safety limits": the world plans the move to it
            target = self._pose_registers(0) @ geometry.invert(self.flange_T_tcp)
            try:
                self.world.plan_move(target, self.ur_speed(0.25))
                ok = True
            except (UnreachableError, RobotFaultError, ValueError):
                ok = False
            self.out_int[ioff + 1] = 1 if ok else 0
            self.record(port="script", event="is_pose_within_safety_limits", result=ok)
        elif cmd == CMD_IS_STEADY:
            self.out_int[ioff + 1] = 1 if self.motion is None else 0
        elif cmd == CMD_SET_TCP:
            v = self.in_double[foff:foff + 6]
            self.flange_T_tcp = geometry.pose_from_xyz_rotvec(np.asarray(v[:3]) * 1000.0, v[3:])
            self.record(port="script", event="set_tcp", offset=list(v))
        elif cmd == CMD_GET_TCP_OFFSET:
            self._pose_to_registers(self.flange_T_tcp)
        elif cmd == CMD_GET_FLANGE_POSE:
            self._pose_to_registers(self.flange_now(now))
            return
        elif cmd == CMD_STOP_SCRIPT:
            self.record(port="script", event="stop_script")
            self._script_returned()
            return
        else:
            self.record(port="script", event="not emulated", cmd=cmd)
        if cmd not in REALTIME_COMMANDS:
            self._signal(SIGNAL_DONE)

    def _stop_async_move(self, now: float) -> None:
        if self.motion is not None and self.motion.asynchronous:
            self._halt(now)
            self._flush_async_started()
            self._write_async(-1)

    # RTDE values
    def safety_bits(self) -> int:
        if self.fault("emergency_stop"):
            return (1 << BIT_ROBOT_EMERGENCY_STOPPED) | (1 << BIT_EMERGENCY_STOPPED)
        if self.fault("protective_stop"):
            return 1 << BIT_PROTECTIVE_STOPPED
        return 1 << BIT_NORMAL

    def safety_mode(self) -> int:
        if self.fault("emergency_stop"):
            return SAFETY_ROBOT_EMERGENCY_STOP
        if self.fault("protective_stop"):
            return SAFETY_PROTECTIVE_STOP
        return SAFETY_NORMAL

    def robot_status_bits(self) -> int:
        bits = 0
        if self.robot_mode == ROBOT_MODE_RUNNING:
            bits |= 1 << BIT_POWER_ON
        if self.runtime == PLAYING:
            bits |= 1 << BIT_PROGRAM_RUNNING
        return bits

    def sample(self, now: float) -> dict[str, Any]:
        """The values a data package may carry, computed once per cycle."""
        tcp = self.tcp_pose_now(now)
        pose = ur_pose(tcp)
        speed = np.zeros(6)
        m = self.motion
        if m is not None:
            t = self._robot_time(m, now)
            if t < m.motion.duration_s:
                dt = 1e-3
                ahead = np.asarray(m.motion.pose_at(min(t + dt, m.motion.duration_s))) \
                    @ self.flange_T_tcp
                speed[:3] = (ahead[:3, 3] - tcp[:3, 3]) / 1000.0 / dt
                speed[3:] = tcp[:3, :3] @ geometry.matrix_to_rotvec(
                    tcp[:3, :3].T @ ahead[:3, :3]) / dt
        joints = self.world.joint_positions()     # None for a free-flying flange
        q = [0.0] * 6 if joints is None else [float(x) for x in list(joints)[:6]]
        return {
            "timestamp": self.timestamp(now),
            "actual_TCP_pose": pose.tolist(), "target_TCP_pose": pose.tolist(),
            "actual_TCP_speed": speed.tolist(), "target_TCP_speed": speed.tolist(),
            "actual_q": q, "target_q": q,
            "robot_mode": self.robot_mode,
            "joint_mode": [253] * 6,
            "safety_mode": self.safety_mode(), "safety_status": self.safety_mode(),
            "safety_status_bits": self.safety_bits(),
            "robot_status_bits": self.robot_status_bits(),
            "runtime_state": self.runtime,
            "speed_scaling": 1.0, "target_speed_fraction": 1.0,
            "actual_main_voltage": 48.0, "actual_robot_voltage": 48.0,
            "actual_tool_accelerometer": [0.0, 0.0, -9.81],
        }

    def getter(self, name: str, kind: str) -> Callable[[dict[str, Any]], Any]:
        """A function of the cycle's sample giving variable ``name`` (built once per recipe)."""
        for prefix, bank in (("output_int_register_", self.out_int),
                             ("output_double_register_", self.out_double),
                             ("input_int_register_", self.in_int),
                             ("input_double_register_", self.in_double)):
            if name.startswith(prefix):
                index = int(name[len(prefix):])
                return lambda sample: bank[index]
        zero = wire.zero_value(kind)
        return lambda sample: sample.get(name, zero)

    def write_inputs(self, names: list[str], values: list[Any]) -> None:
        if self.watchdog is not None and self.watchdog.variable in names:
            self.watchdog.last_update = self.wall()
        command = (f"input_int_register_{self.script.int_offset}"
                   if self.script is not None else None)
        for name, value in zip(names, values):
            if name == command:
                last = self.pending_cmds[-1] if self.pending_cmds else \
                    self.in_int[self.script.int_offset]
                if int(value) != last:
                    self.pending_cmds.append(int(value))
            elif name.startswith("input_int_register_"):
                self.in_int[int(name.rsplit("_", 1)[1])] = int(value)
            elif name.startswith("input_double_register_"):
                self.in_double[int(name.rsplit("_", 1)[1])] = float(value)
            else:
                self.in_values[name] = value

    # dashboard
    def dashboard(self, line: str) -> str:
        """The dashboard server's reply to one command line."""
        cmd = line.strip()
        low = cmd.lower()
        v = self.options.controller_version
        if low == "polyscopeversion":
            return f"URSoftware {v} (emulated)"
        if low == "get serial number":
            return self.options.serial_number
        if low == "get robot model":
            return self.options.robot_model
        if low == "is in remote control":
            return "true" if self.remote_control else "false"
        if low == "programstate":
            name = self.loaded_program or "<unnamed>"
            return f"{RUNTIME_NAMES.get(self.runtime, 'STOPPED')} {name}"
        if low == "running":
            return f"Program running: {'true' if self.runtime == PLAYING else 'false'}"
        if low == "get loaded program":
            return (f"Loaded program: /programs/{self.loaded_program}" if self.loaded_program
                    else "No program loaded")
        if low == "robotmode":
            return "Robotmode: " + ("RUNNING" if self.robot_mode == ROBOT_MODE_RUNNING
                                    else "POWER_OFF")
        if low in ("safetystatus", "safetymode"):
            word = {SAFETY_NORMAL: "NORMAL", SAFETY_PROTECTIVE_STOP: "PROTECTIVE_STOP",
                    SAFETY_ROBOT_EMERGENCY_STOP: "ROBOT_EMERGENCY_STOP"}[self.safety_mode()]
            return ("Safetystatus: " if low == "safetystatus" else "Safetymode: ") + word
        if low == "quit":
            return "Disconnected"
        controlling = low in ("play", "stop", "pause", "unlock protective stop", "power on",
                              "power off", "brake release") or low.startswith("load ")
        if controlling and not self.remote_control:
            return f"Failed to execute: {cmd} (the robot is in local control)"
        if low == "play":
            return self.play()
        if low == "stop":
            self.stop_program("dashboard stop")
            return "Stopped"
        if low == "pause":
            if self.runtime != PLAYING:
                return "Failed to execute: pause"
            self.interrupted = self._halt(self.wall())
            self.runtime = PAUSED
            return "Pausing program"
        if low.startswith("load "):
            return self.load(cmd[5:].strip())
        if low == "unlock protective stop":
            if not self.fault("protective_stop"):
                return "Cannot unlock protective stop until 5s after occurrence. Always " \
                       "inspect cause of protective stop before unlocking"
            self.faults.protective_stop = False
            return "Protective stop releasing"
        if low == "close safety popup":
            return "closing safety popup"
        if low == "close popup":
            return "closing popup"
        if low == "power on":
            return "Powering on"
        if low == "power off":
            return "Powering off"
        if low == "brake release":
            return "Brake releasing"
        return f"could not understand: '{cmd}'"

    def status(self) -> dict[str, Any]:
        now = self.wall()
        return {
            "timestamp": self.timestamp(now),      # RTDE's: a sample this new is after now
            "flange_mm": geometry.translation(self.flange_now(now)).tolist(),
            "base_T_flange": self.flange_now(now).tolist(),
            "tcp_pose": ur_pose(self.tcp_pose_now(now)).tolist(),
            "runtime_state": RUNTIME_NAMES[self.runtime],
            "moving": self.motion is not None,
            "script_running": self.script is not None,
            "script_source": self.script.source if self.script else None,
            "playing_program": self.playing_program,
            "loaded_program": self.loaded_program,
            "faults": {"protective_stop": self.fault("protective_stop"),
                       "emergency_stop": self.fault("emergency_stop"),
                       "program_stopped": self.fault("program_stopped"),
                       "controller_lost": self.lost,
                       "remote_control_off": not self.remote_control},
            "received": dict(self.received),
            "commands_received": self.commands_received,
            "world_time_s": self.world.clock.now(),
            "popups": list(self.popups),
        }


def ur_pose(base_T_x: np.ndarray) -> np.ndarray:
    """A 4x4 pose (mm) as UR writes it: metres and a rotation vector."""
    return np.concatenate([np.asarray(base_T_x)[:3, 3] / 1000.0,
                           geometry.matrix_to_rotvec(np.asarray(base_T_x)[:3, :3])])

