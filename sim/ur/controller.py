"""A loopback emulator of a Universal Robots controller, good enough that unmodified ``ur_rtde``
1.6.5 cannot tell it from a robot, moving the simulated robot of a world.

What it serves, on one 127.0.0.N (ur_rtde's ports are fixed, so one emulator per address):

* RTDE (30004, protocol 2): output recipes streamed at the requested rate (capped at the
  controller cycle), input recipes numbered from 1 per connection, ``IN_USE`` for a register
  another connection already writes, ``NOT_FOUND`` for an unknown name.
* the dashboard server (29999): the commands ur_rtde and an integrator use (``load``, ``play``,
  ``stop``, ``is in remote control``, ``unlock protective stop``, ...).
* the script port (30003): a ``def name():`` ... ``end`` upload starts that program. If it is
  ur_rtde's control script, the emulator runs its register protocol: the main loop on
  ``input_int_register_0`` / ``output_int_register_0`` once per controller cycle, and the
  commands the wocfd driver needs (moveL sync and async with the async-progress word, stopL,
  isSteady, setTcp, getTCPOffset, getActualToolFlangePose, stopScript). Other commands are
  acknowledged and logged as ``not emulated``.
* the External Control URCap: playing a program listed in ``external_control_programs`` makes the
  emulated URCap ask ``urcap_host:urcap_port`` for its script (``request_program``, as the
  URCap does with ur_rtde's ``FLAG_USE_EXT_UR_CAP``) and run it; when that script ends the
  program continues after the node ("control handed back").
* a control channel (``control_port``, default 30100) for tests and the sim cell: JSON lines,
  one request and one reply per line, see :class:`UrEmulatorControl` and ``docs/ur.md``.

Motions play in wall time divided by ``time_scale`` while the world's clock advances by the full
robot time; ``actual_TCP_pose`` streams the interpolated pose during a move.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import logging
import math
import os
import re
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from types import SimpleNamespace
from typing import Any, Callable

import numpy as np

from wocfd import geometry
from wocfd.errors import ConfigError, RobotFaultError, UnreachableError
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
_PROGRAM_RE = re.compile(r"^\s*def\s+([A-Za-z_]\w*)\s*\(\s*\)\s*:", re.MULTILINE)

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


# --- the controller (no sockets) -------------------------------------------------------------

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


class UrController:
    """The emulated controller's state and behaviour; every method expects ``self.lock`` held
    unless it says otherwise. Sockets live in :class:`UrEmulator`."""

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
        self.flange_T_tcp = geometry.pose_from_xyz_rotvec(
            np.asarray(options.tcp_offset[:3]) * 1000.0, options.tcp_offset[3:])
        self.runtime = STOPPED
        self.loaded_program: str | None = None
        self.playing_program: str | None = None   # a .urp playing (not our control script)
        self.script: _Script | None = None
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
        self._advance_motion(now)
        self._script_cycle(now)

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
        name = _PROGRAM_RE.search(text)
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
        self.playing_program = None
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
        for name, value in zip(names, values):
            if name.startswith("input_int_register_"):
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
            wanted = cmd[5:].strip()
            name = os.path.basename(wanted)
            if name not in self.options.programs:
                return f"File not found: {wanted}"
            self.stop_program("load")
            self.loaded_program = name
            return f"Loading program: /programs/{name}"
        if low == "unlock protective stop":
            if not self.fault("protective_stop"):
                return "Cannot unlock protective stop until 5s after occurrence. Always " \
                       "inspect cause of protective stop before unlocking"
            setattr(self.faults, "protective_stop", False)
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


# --- sockets ---------------------------------------------------------------------------------

class _Listener:
    """A listening socket with an accept thread; ``stop`` closes it (new connections refused)."""

    def __init__(self, host: str, port: int, on_connection: Callable[[socket.socket], None],
                 name: str):
        self.host, self.port, self.name = host, port, name
        self.on_connection = on_connection
        self.sock: socket.socket | None = None
        self.thread: threading.Thread | None = None

    def start(self) -> None:
        if self.sock is not None:
            return
        s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.bind((self.host, self.port))
        s.listen(8)
        s.settimeout(0.1)
        self.sock = s
        self.thread = threading.Thread(target=self._accept, args=(s,), daemon=True,
                                       name=f"ur-emu-{self.name}-accept")
        self.thread.start()

    def _accept(self, s: socket.socket) -> None:
        while self.sock is s:
            try:
                conn, _ = s.accept()
            except socket.timeout:
                continue
            except OSError:
                return
            conn.settimeout(None)
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self.on_connection(conn)

    def stop(self) -> None:
        s, self.sock = self.sock, None
        if s is not None:
            s.close()
        if self.thread is not None:
            self.thread.join(timeout=1.0)
            self.thread = None


def _close_socket(sock: socket.socket) -> None:
    try:
        sock.shutdown(socket.SHUT_RDWR)
    except OSError:
        pass
    sock.close()


@dataclass
class _RtdeSession:
    sock: socket.socket
    number: int
    out_names: list[str] = field(default_factory=list)
    out_types: list[str] = field(default_factory=list)
    getters: list[Callable[[dict[str, Any]], Any]] = field(default_factory=list)
    period_s: float = 0.0
    next_send: float = 0.0
    started: bool = False
    inputs: list[tuple[list[str], list[str]]] = field(default_factory=list)
    closed: bool = False
    send_lock: threading.Lock = field(default_factory=threading.Lock)


class UrEmulator:
    """The emulated controller on its sockets. ``close()`` stops everything it started."""

    def __init__(self, world: Any, host: str, options: UrEmulatorOptions | None = None):
        self.options = options or UrEmulatorOptions()
        self.host = host
        self.controller = UrController(world, self.options)
        self._sessions: list[_RtdeSession] = []
        self._peers: list[socket.socket] = []     # dashboard and script connections
        self._register_owner: dict[str, _RtdeSession] = {}
        self._conn_numbers = {"rtde": 0, "dashboard": 0, "script": 0}
        self._closing = threading.Event()
        self._threads: list[threading.Thread] = []
        self._ur_listeners = [
            _Listener(host, RTDE_PORT, self._serve_rtde, "rtde"),
            _Listener(host, DASHBOARD_PORT, self._serve_dashboard, "dashboard"),
            _Listener(host, SCRIPT_PORT, self._serve_script, "script"),
        ]
        self._control_listener = _Listener(host, self.options.control_port,
                                           self._serve_control, "control")
        self._dropped = False
        self._lost_sync_lock = threading.Lock()

    @property
    def endpoints(self) -> dict[str, str]:
        h = self.host
        return {"rtde": f"{h}:{RTDE_PORT}", "dashboard": f"{h}:{DASHBOARD_PORT}",
                "script": f"{h}:{SCRIPT_PORT}", "control": f"{h}:{self.options.control_port}"}

    def describe(self) -> str:
        e = self.endpoints
        return (f"UR controller emulator (software {self.options.controller_version}, for "
                f"ur_rtde 1.6.5) on {self.host}: RTDE {RTDE_PORT}, dashboard {DASHBOARD_PORT}, "
                f"script {SCRIPT_PORT}, control {e['control']}")

    def start(self) -> "UrEmulator":
        try:
            self._control_listener.start()
            for listener in self._ur_listeners:
                listener.start()
        except OSError:
            self.close()
            raise
        self._spawn(self._tick_loop, "tick")
        return self

    def _spawn(self, target, name, *args) -> threading.Thread:
        t = threading.Thread(target=target, args=args, daemon=True, name=f"ur-emu-{name}")
        t.start()
        self._threads = [x for x in self._threads if x.is_alive()] + [t]
        return t

    def close(self) -> None:
        if self._closing.is_set():
            return
        self._closing.set()
        self._control_listener.stop()
        for listener in self._ur_listeners:
            listener.stop()
        self._drop_connections()
        for t in self._threads:
            t.join(timeout=2.0)

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.close()

    # the controller cycle
    def _tick_loop(self) -> None:
        period = 1.0 / self.options.cycle
        c = self.controller
        next_tick = time.monotonic()
        while not self._closing.is_set():
            now = time.monotonic()
            out: list[tuple[_RtdeSession, bytes]] = []
            self._sync_lost_state()
            with c.lock:
                c.step(now)
                if self.controller.external_control_pending:
                    self.controller.external_control_pending = False
                    self._spawn(self._urcap_request, "urcap")
                if c.lost is None:
                    due = [s for s in self._sessions if s.started and now >= s.next_send]
                    if due:
                        sample = c.sample(now)
                        for s in due:
                            s.next_send = max(s.next_send + s.period_s, now)
                            values = [g(sample) for g in s.getters]
                            out.append((s, wire.frame(wire.DATA_PACKAGE, wire.pack_values(
                                1, s.out_types, values))))
            for s, data in out:
                self._send(s, data)
            next_tick += period
            delay = next_tick - time.monotonic()
            if delay < -0.1:
                next_tick = time.monotonic()   # fell behind (a loaded machine): do not race
            elif delay > 0:
                time.sleep(delay)

    def _sync_lost_state(self) -> None:
        """Open or close the UR ports when the controller_lost switch changes (called without
        the controller lock: the accept threads take it)."""
        with self._lost_sync_lock:
            self._sync_lost_state_locked()

    def _sync_lost_state_locked(self) -> None:
        lost = self.controller.lost
        if lost is not None and not self._dropped:
            self._dropped = True
            for listener in self._ur_listeners:
                listener.stop()
            if lost == "drop":
                self._drop_connections()
        elif lost is None and self._dropped:
            self._dropped = False
            for listener in self._ur_listeners:
                listener.start()

    def _drop_connections(self) -> None:
        with self.controller.lock:
            sessions, self._sessions = self._sessions, []
            peers, self._peers = self._peers, []
            self._register_owner.clear()
        for s in sessions:
            s.closed = True
            _close_socket(s.sock)
        for p in peers:
            _close_socket(p)

    def _send(self, s: _RtdeSession, data: bytes) -> None:
        if s.closed:
            return
        try:
            with s.send_lock:
                s.sock.sendall(data)
        except OSError:
            self._end_session(s)

    def _end_session(self, s: _RtdeSession) -> None:
        with self.controller.lock:
            if s in self._sessions:
                self._sessions.remove(s)
            for name in [n for n, owner in self._register_owner.items() if owner is s]:
                del self._register_owner[name]
            s.closed = True
        _close_socket(s.sock)

    def _next_number(self, port: str) -> int:
        with self.controller.lock:
            self._conn_numbers[port] += 1
            return self._conn_numbers[port]

    # RTDE
    def _serve_rtde(self, sock: socket.socket) -> None:
        s = _RtdeSession(sock, self._next_number("rtde"))
        with self.controller.lock:
            self._sessions.append(s)
            self.controller.record(port="rtde", conn=s.number, event="connect")
        self._spawn(self._rtde_reader, f"rtde-{s.number}", s)

    def _rtde_reader(self, s: _RtdeSession) -> None:
        c = self.controller
        buf = bytearray()
        try:
            while not s.closed:
                data = s.sock.recv(65536)
                if not data:
                    break
                with c.lock:
                    c.received["rtde"] += len(data)   # counted even when lost: nothing may
                    if c.lost is not None:            # be sent on stale state either
                        continue                      # a lost controller hears nothing
                buf += data
                for kind, payload in wire.split_messages(buf):
                    reply = self._rtde_message(s, kind, payload)
                    if reply is not None:
                        self._send(s, reply)
        except (OSError, wire.WireError) as err:
            log.debug("RTDE connection %d: %s", s.number, err)
        with c.lock:
            c.record(port="rtde", conn=s.number, event="disconnect")
        self._end_session(s)

    def _rtde_message(self, s: _RtdeSession, kind: int, payload: bytes) -> bytes | None:
        c = self.controller
        name = wire.MESSAGE_NAMES.get(kind, f"0x{kind:02x}")
        with c.lock:
            if kind == wire.REQUEST_PROTOCOL_VERSION:
                (version,) = struct.unpack(">H", payload[:2])
                c.record(port="rtde", conn=s.number, msg=name, protocol=version)
                return wire.frame(kind, struct.pack(">B", 1 if version in (1, 2) else 0))
            if kind == wire.GET_URCONTROL_VERSION:
                c.record(port="rtde", conn=s.number, msg=name)
                return wire.frame(kind, struct.pack(">IIII", *self.options.version))
            if kind == wire.SETUP_OUTPUTS:
                (freq,) = struct.unpack(">d", payload[:8])
                names = wire.parse_names(payload[8:])
                types = [wire.OUTPUT_TYPES.get(n, "NOT_FOUND") for n in names]
                c.record(port="rtde", conn=s.number, msg=name, frequency=freq, names=names)
                if "NOT_FOUND" not in types:
                    s.out_names, s.out_types = names, types
                    s.getters = [c.getter(n, t) for n, t in zip(names, types)]
                    rate = min(freq, self.options.cycle) if freq > 0 else self.options.cycle
                    s.period_s = 1.0 / rate
                return wire.frame(kind, struct.pack(">B", 1) + ",".join(types).encode())
            if kind == wire.SETUP_INPUTS:
                names = wire.parse_names(payload)
                types = []
                for n in names:
                    owner = self._register_owner.get(n)
                    if n not in wire.INPUT_TYPES:
                        types.append("NOT_FOUND")
                    elif owner is not None and owner is not s and not owner.closed:
                        types.append("IN_USE")
                    else:
                        types.append(wire.INPUT_TYPES[n])
                ok = not any(t in ("NOT_FOUND", "IN_USE") for t in types)
                recipe_id = 0
                if ok:
                    s.inputs.append((names, types))
                    recipe_id = len(s.inputs)
                    for n in names:
                        self._register_owner[n] = s
                c.record(port="rtde", conn=s.number, msg=name, recipe=recipe_id, names=names,
                         refused=[n for n, t in zip(names, types) if t in ("IN_USE",
                                                                           "NOT_FOUND")])
                return wire.frame(kind, struct.pack(">B", recipe_id) + ",".join(types).encode())
            if kind == wire.START:
                ok = bool(s.out_names)
                s.started = ok
                s.next_send = time.monotonic()
                c.record(port="rtde", conn=s.number, msg=name, ok=ok)
                return wire.frame(kind, struct.pack(">B", 1 if ok else 0))
            if kind == wire.PAUSE:
                s.started = False
                c.record(port="rtde", conn=s.number, msg=name)
                return wire.frame(kind, struct.pack(">B", 1))
            if kind == wire.DATA_PACKAGE:
                recipe_id = payload[0]
                if not 1 <= recipe_id <= len(s.inputs):
                    c.record(port="rtde", conn=s.number, msg=name, recipe=recipe_id,
                             error="unknown recipe")
                    return None
                names, types = s.inputs[recipe_id - 1]
                values = wire.unpack_values(types, payload[1:])
                c.write_inputs(names, values)
                cmd = values[0] if names and names[0].startswith("input_int_register_") else None
                if cmd:
                    c.commands_received += 1
                c.record(port="rtde", conn=s.number, msg=name, recipe=recipe_id,
                         values={n: v for n, v in zip(names, values)})
                return None
            c.record(port="rtde", conn=s.number, msg=name, error="unexpected message")
            return None

    # dashboard
    def _serve_dashboard(self, sock: socket.socket) -> None:
        number = self._next_number("dashboard")
        with self.controller.lock:
            self._peers.append(sock)
            self.controller.record(port="dashboard", conn=number, event="connect")
        self._spawn(self._dashboard_reader, f"dashboard-{number}", sock, number)

    def _dashboard_reader(self, sock: socket.socket, number: int) -> None:
        c = self.controller
        try:
            sock.sendall(b"Connected: Universal Robots Dashboard Server\n")
            buf = b""
            while True:
                data = sock.recv(4096)
                if not data:
                    break
                buf += data
                while b"\n" in buf:
                    raw, buf = buf.split(b"\n", 1)
                    line = raw.decode("utf-8", "replace").strip("\r")
                    with c.lock:
                        c.received["dashboard"] += len(raw) + 1
                        if c.lost is not None:
                            continue
                        reply = c.dashboard(line)
                        c.record(port="dashboard", conn=number, command=line, reply=reply)
                    sock.sendall(reply.encode() + b"\n")
                    if reply == "Disconnected":
                        raise ConnectionAbortedError
        except OSError:
            pass
        self._forget_peer(sock)

    def _forget_peer(self, sock: socket.socket) -> None:
        with self.controller.lock:
            if sock in self._peers:
                self._peers.remove(sock)
        _close_socket(sock)

    # script port
    def _serve_script(self, sock: socket.socket) -> None:
        number = self._next_number("script")
        with self.controller.lock:
            self._peers.append(sock)
            self.controller.record(port="script", conn=number, event="connect")
        self._spawn(self._script_reader, f"script-{number}", sock, number)

    def _script_reader(self, sock: socket.socket, number: int) -> None:
        c = self.controller
        try:
            for text in _read_programs(sock, lambda: self._closing.is_set()):
                with c.lock:
                    c.received["script"] += len(text.encode())
                    if c.lost is not None:
                        continue
                    if not c.remote_control:
                        c.record(port="script", conn=number, event="ignored",
                                 reason="local control", bytes=len(text.encode()))
                        continue
                    c.start_script(text, "script port")
        except OSError:
            pass
        self._forget_peer(sock)

    # the External Control URCap
    def _urcap_request(self) -> None:
        """Play reached an External Control node: fetch the script from the PC and run it."""
        c = self.controller
        o = self.options
        deadline = time.monotonic() + o.urcap_connect_timeout_s
        sock = None
        while not self._closing.is_set() and time.monotonic() < deadline:
            try:
                sock = socket.create_connection((o.urcap_host, o.urcap_port), timeout=1.0)
                break
            except OSError:
                time.sleep(0.05)
        if sock is None:
            with c.lock:
                c.popup(f"External Control: could not connect to {o.urcap_host}:{o.urcap_port}")
                c.stop_program("external control failed")
            return
        try:
            sock.sendall(b"request_program\n")
            programs = _read_programs(sock, lambda: self._closing.is_set(), idle_s=0.3,
                                      wrapped=False)
            text = next(iter(programs), None)
        except OSError:
            text = None
        finally:
            sock.close()
        with c.lock:
            if text is None:
                c.popup("External Control: no program received")
                c.stop_program("external control failed")
                return
            c.start_script("def external_control():\n" + text + "end\n", "external control")

    # control channel
    def _serve_control(self, sock: socket.socket) -> None:
        self._spawn(self._control_reader, "control", sock)

    def _control_reader(self, sock: socket.socket) -> None:
        f = sock.makefile("rwb")
        try:
            for raw in f:
                try:
                    request = json.loads(raw)
                    reply = {"ok": True, **self._control(request)}
                except Exception as err:  # report every bad request back to the caller
                    reply = {"ok": False, "error": f"{type(err).__name__}: {err}"}
                f.write(json.dumps(reply).encode() + b"\n")
                f.flush()
                if reply.get("shutdown"):
                    break
        except OSError:
            pass
        finally:
            f.close()
            sock.close()

    def _control(self, r: dict[str, Any]) -> dict[str, Any]:
        try:
            return self._control_locked(r)
        finally:
            self._sync_lost_state()   # a fault switch takes effect before the reply

    def _control_locked(self, r: dict[str, Any]) -> dict[str, Any]:
        c = self.controller
        cmd = r.get("cmd")
        with c.lock:
            if cmd == "status":
                return c.status()
            if cmd == "fault":
                c.set_fault(str(r["name"]), bool(r.get("on", True)), str(r.get("mode", "drop")))
                return {}
            if cmd == "reset":
                for name in ("protective_stop", "emergency_stop", "program_stopped"):
                    setattr(c.faults, name, False)
                c.lost = None
                c.remote_control = True
                c.popups.clear()
                return {}
            if cmd == "events":
                since = int(r.get("since", 0))
                return {"events": [e for e in c.events if e["seq"] > since],
                        "last": c.event_seq}
            if cmd == "pendant":
                action = r.get("action")
                if action == "load":
                    return {"reply": self._pendant_load(str(r["program"]))}
                if action == "play":
                    if r.get("program"):
                        self._pendant_load(str(r["program"]))
                    return {"reply": c.play()}
                if action == "stop":
                    c.stop_program("pendant stop")
                    return {"reply": "Stopped"}
                raise ValueError(f"unknown pendant action {action!r}")
            if cmd == "ping":
                return {"endpoints": self.endpoints}
            if cmd == "tcp_offset":
                # an operator changing the TCP on the pendant (metres, rotation vector)
                v = [float(x) for x in r["value"]]
                if len(v) != 6:
                    raise ValueError("tcp_offset needs six numbers")
                c.flange_T_tcp = geometry.pose_from_xyz_rotvec(np.asarray(v[:3]) * 1000.0, v[3:])
                return {}
            if cmd == "time_scale":
                scale = float(r["value"])
                if not scale > 0.0:
                    raise ValueError("time_scale must be positive")
                if c.motion is not None:
                    raise ValueError("cannot change the time scale during a motion")
                self.options = c.options = dataclasses.replace(c.options, time_scale=scale)
                return {}
        raise ValueError(f"unknown control command {cmd!r}")

    def _pendant_load(self, program: str) -> str:
        """Load on the teach pendant (allowed in local control)."""
        c = self.controller
        name = os.path.basename(program)
        if name not in self.options.programs:
            return f"File not found: {program}"
        c.stop_program("load")
        c.loaded_program = name
        return f"Loading program: /programs/{name}"


def _read_programs(sock: socket.socket, closing: Callable[[], bool], idle_s: float = 0.05,
                   wrapped: bool = True):
    """Yield each script program arriving on ``sock`` once nothing more arrived for ``idle_s``
    (a 42 kB upload comes in several segments). A ``wrapped`` program (the script port) is a
    ``def name():`` ... ``end`` block; an unwrapped one (what ur_rtde hands the URCap) is the
    bare body."""
    buf = b""
    sock.settimeout(idle_s)
    while not closing():
        try:
            data = sock.recv(65536)
        except socket.timeout:
            if not buf.strip():
                continue
            if wrapped and not buf.rstrip().endswith(b"end"):
                continue                      # an upload still on its way
            text = buf.decode("utf-8", "replace")
            buf = b""
            if wrapped and not _PROGRAM_RE.search(text):
                continue
            yield text
            continue
        if not data:
            return
        buf += data


# --- control client and process helpers ------------------------------------------------------

class UrEmulatorControl:
    """Client of the emulator's control channel (JSON lines over TCP on loopback).

    :raises RuntimeError: when the emulator reports the request as bad
    """

    def __init__(self, host: str, port: int = CONTROL_PORT, timeout_s: float = 5.0):
        self.sock = socket.create_connection((host, port), timeout=timeout_s)
        self.file = self.sock.makefile("rwb")

    def request(self, cmd: str, **args: Any) -> dict[str, Any]:
        self.file.write(json.dumps({"cmd": cmd, **args}).encode() + b"\n")
        self.file.flush()
        line = self.file.readline()
        if not line:
            raise ConnectionError("the UR emulator closed its control channel")
        reply = json.loads(line)
        if not reply.pop("ok", False):
            raise RuntimeError(f"UR emulator: {reply.get('error')}")
        return reply

    def status(self) -> dict[str, Any]:
        return self.request("status")

    def fault(self, name: str, on: bool = True, mode: str = "drop") -> None:
        self.request("fault", name=name, on=on, mode=mode)

    def reset(self) -> None:
        self.request("reset")

    def events(self, since: int = 0) -> list[dict[str, Any]]:
        return self.request("events", since=since)["events"]

    def last_event(self) -> int:
        return self.request("events", since=1 << 62)["last"]

    def tcp_offset(self, value: list[float]) -> None:
        self.request("tcp_offset", value=list(value))

    def time_scale(self, value: float) -> None:
        self.request("time_scale", value=value)

    def pendant(self, action: str, program: str | None = None) -> str:
        return self.request("pendant", action=action, program=program)["reply"]

    def close(self) -> None:
        try:
            self.file.close()
        finally:
            self.sock.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class UrEmulatorProcess:
    """``python -m wocfd.sim.ur.controller`` in its own process (ur_rtde's constructors hold the
    GIL, so the emulator must never share an interpreter with a client)."""

    def __init__(self, host: str, scene: str | None = None, *, time_scale: float = 1.0,
                 extra_args: tuple[str, ...] = (), start_timeout_s: float = 15.0):
        self.host = host
        args = [sys.executable, "-m", "wocfd.sim.ur.controller", "--host", host,
                "--time-scale", str(time_scale), *extra_args]
        if scene:
            args += ["--scene", scene]
        self.proc = subprocess.Popen(args, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                                     stderr=subprocess.PIPE, text=True)
        self.control_port = CONTROL_PORT
        for i, a in enumerate(extra_args):
            if a == "--control-port":
                self.control_port = int(extra_args[i + 1])
        deadline = time.monotonic() + start_timeout_s
        while True:
            if self.proc.poll() is not None:
                err = self.proc.stderr.read()
                raise RuntimeError(f"UR emulator exited with {self.proc.returncode}: {err}")
            try:
                self.control = UrEmulatorControl(host, self.control_port, timeout_s=5.0)
                self.control.request("ping")
                return
            except OSError:
                if time.monotonic() > deadline:
                    self.close()
                    raise RuntimeError(f"UR emulator on {host} did not start in "
                                       f"{start_timeout_s:.0f} s")
                time.sleep(0.05)

    def close(self) -> None:
        ctl = getattr(self, "control", None)
        if ctl is not None:
            ctl.close()
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=5.0)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=5.0)
        for stream in (self.proc.stdout, self.proc.stderr):
            if stream:
                stream.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


# --- entry points ----------------------------------------------------------------------------

def load_world(scene_path: str | None) -> Any:
    """The world the emulator moves: a :class:`~wocfd.sim.world.SimWorld` of the scene file
    (None: the bundled default scene)."""
    from ..scene import default_scene, load_scene
    from ..world import SimWorld

    return SimWorld(load_scene(scene_path) if scene_path else default_scene())


def start(world: Any, host: str, port: int | None = None,
          options: dict[str, Any] | None = None) -> UrEmulator:
    """The sim cell's start function: serve ``world`` as a UR controller on ``host``.

    :param port: ur_rtde's ports are fixed; ``None`` or 30004 only
    :param options: :class:`UrEmulatorOptions` fields
    """
    if port not in (None, RTDE_PORT):
        raise ConfigError("<ur emulator options>", "port",
                          f"the UR ports are fixed by ur_rtde (RTDE {RTDE_PORT}); choose the "
                          "emulator's address with --host 127.0.0.N instead")
    known = {f.name for f in dataclasses.fields(UrEmulatorOptions)}
    opts = {}
    for key, value in (options or {}).items():
        if key not in known:
            raise ConfigError("<ur emulator options>", key, "unknown option (accepted: "
                              f"{', '.join(sorted(known))})")
        opts[key] = tuple(value) if isinstance(value, list) else value
    try:
        settings = UrEmulatorOptions(**opts)
    except (TypeError, ValueError) as err:
        raise ConfigError("<ur emulator options>", "options", str(err)) from err
    return UrEmulator(world, host, settings).start()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m wocfd.sim.ur.controller",
                                description="UR controller emulator on loopback")
    p.add_argument("--host", default="127.0.0.2", help="loopback address (default 127.0.0.2)")
    p.add_argument("--scene", help="scene file (default: the bundled default scene)")
    p.add_argument("--time-scale", type=float, default=1.0)
    p.add_argument("--controller-version", default=UrEmulatorOptions.controller_version)
    p.add_argument("--cycle-hz", type=float)
    p.add_argument("--tcp-offset", help="x,y,z,rx,ry,rz (m, rad): the controller's TCP")
    p.add_argument("--urcap-host", default=UrEmulatorOptions.urcap_host)
    p.add_argument("--urcap-port", type=int, default=UrEmulatorOptions.urcap_port)
    p.add_argument("--control-port", type=int, default=CONTROL_PORT)
    p.add_argument("--log-level", default="warning")
    p.add_argument("--ctl", nargs="+", metavar="WORD",
                   help="instead of serving, send one request to a running emulator's control "
                        "channel: status | reset | fault NAME on|off [freeze|drop] | "
                        "pendant load|play|stop [PROGRAM]")
    a = p.parse_args(argv)
    if a.ctl:
        return _ctl(a.host, a.control_port, a.ctl)
    logging.basicConfig(level=a.log_level.upper(), stream=sys.stderr,
                        format="%(levelname)s %(name)s: %(message)s")
    opts: dict[str, Any] = {"time_scale": a.time_scale,
                            "controller_version": a.controller_version,
                            "cycle_hz": a.cycle_hz, "urcap_host": a.urcap_host,
                            "urcap_port": a.urcap_port, "control_port": a.control_port}
    if a.tcp_offset:
        opts["tcp_offset"] = tuple(float(x) for x in a.tcp_offset.split(","))
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    emulator = start(load_world(a.scene), a.host, None, opts)
    print(emulator.describe(), flush=True)
    try:
        stop.wait()
    finally:
        emulator.close()
    return 0


def _ctl(host: str, port: int, words: list[str]) -> int:
    """``--ctl``: one control-channel request from the command line; prints the reply."""
    verb, rest = words[0], words[1:]
    if verb == "fault" and rest:
        request = {"name": rest[0], "on": (rest[1] if len(rest) > 1 else "on") == "on",
                   "mode": rest[2] if len(rest) > 2 else "drop"}
    elif verb == "pendant" and rest:
        request = {"action": rest[0], "program": rest[1] if len(rest) > 1 else None}
    elif verb in ("status", "reset", "ping") and not rest:
        request = {}
    else:
        print(f"unknown control request: {' '.join(words)}", file=sys.stderr)
        return 2
    try:
        with UrEmulatorControl(host, port) as ctl:
            reply = ctl.request(verb, **request)
    except (OSError, RuntimeError) as err:
        print(f"UR emulator at {host}:{port}: {err}", file=sys.stderr)
        return 1
    print(json.dumps(reply, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
