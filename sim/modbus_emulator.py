"""A Modbus/TCP robot controller on pymodbus's TCP server, moving the robot of a SimWorld by
the register map of docs/modbus.md.

It behaves like a PLC program: every scan (a few ms, or at once after a write to CMD_SEQ) it
advances the heartbeat, acts on a changed CMD_SEQ, plays the current motion in wall time scaled
by ``time_scale`` and publishes status and actual pose. The registers live in the emulator's
own image; pymodbus's SimDevice action copies the image into every read reply and the written
values into the image, so a read always sees the latest scan. Status registers are read-only
(a write gets Modbus exception 2), addresses past the map are undefined (exception 2).

Fault switches: the world's (``world.faults``: protective_stop, emergency_stop,
program_stopped; drop_feedback freezes the whole status block, heartbeat included) and the
emulator's own (:class:`EmulatorFaults`: heartbeat_frozen, unresponsive, exception_code), plus
:meth:`ModbusEmulator.drop_connections` (a controller reboot as the client sees it) and
``close()`` followed by :func:`start` on the same port (a restart).
"""

from __future__ import annotations

import asyncio
import logging
import math
import threading
import time
from collections import Counter
from collections.abc import Mapping
from dataclasses import dataclass, fields
from typing import Any

from pymodbus.constants import ExcCodes
from pymodbus.server import ModbusTcpServer
from pymodbus.simulator import DataType, SimData, SimDevice

from wocfd.drivers.modbus import (COMMAND_FIELDS, STATUS_FIELDS, Command, ControllerError,
                                  ModbusMap, StatusBit)
from wocfd.errors import RobotFaultError, UnreachableError
from wocfd.safety import MotionSpeed
from wocfd.typed import dataclass_from_mapping

log = logging.getLogger(__name__)

#: Function codes the emulator serves: read holding/input, write single/multiple.
SUPPORTED_FUNCTIONS = frozenset({3, 4, 6, 16})


@dataclass(frozen=True)
class EmulatorSettings:
    """Emulator options besides the register map (``ModbusMap`` fields are accepted too).

    :param time_scale: simulated seconds per wall second when playing a motion
    :param heartbeat_period_s: wall time between heartbeat increments
    :param scan_period_s: wall time between scans when nothing is written
    """

    time_scale: float = 1.0
    heartbeat_period_s: float = 0.05
    scan_period_s: float = 0.005

    def __post_init__(self):
        for f in fields(self):
            if not getattr(self, f.name) > 0.0:
                raise ValueError(f"{f.name} must be positive")


@dataclass
class EmulatorFaults:
    """Switches a test flips from its own thread; the emulator reads them every scan/request."""

    heartbeat_frozen: bool = False     # the controller program hangs: heartbeat stops
    unresponsive: bool = False         # no replies at all (a cable pulled, no RST)
    exception_code: int | None = None  # answer every request with this Modbus exception


class ModbusEmulator:
    """A running emulator; use :func:`start`. ``close()`` stops it (idempotent)."""

    def __init__(self, world, host: str, port: int, register_map: ModbusMap,
                 settings: EmulatorSettings):
        self.world = world
        self.map = register_map
        self.settings = settings
        self.faults = EmulatorFaults()
        self.requests: Counter[int] = Counter()   # requests received, by function code
        self.host = host
        self.port = port
        self._size = 1 + max(self.map.span(n).stop - 1 for n in COMMAND_FIELDS + STATUS_FIELDS)
        self.image = [0] * self._size
        self._last_seq = 0
        self._motion = None           # (seq, Motion, wall start)
        self._next_beat = 0.0
        self._loop = asyncio.new_event_loop()
        self._started = threading.Event()
        self._start_error: BaseException | None = None
        self._closed = False
        self._thread = threading.Thread(target=self._run, name=f"modbus-emulator:{port}",
                                        daemon=True)

    @property
    def writes(self) -> int:
        """Write requests (FC6, FC16) received so far."""
        return self.requests[6] + self.requests[16]

    def describe(self) -> str:
        return (f"Modbus/TCP controller emulator on {self.host}:{self.port} "
                f"({self.map.encoding}, any unit id; register map: docs/modbus.md)")

    # lifecycle
    def _start(self, timeout_s: float = 5.0) -> None:
        self._thread.start()
        if not self._started.wait(timeout_s):
            raise RuntimeError(f"Modbus emulator did not start within {timeout_s} s")
        if self._start_error is not None:
            self._thread.join(timeout_s)
            raise self._start_error

    def close(self) -> None:
        """Stop serving, drop every connection, join the thread."""
        if self._closed:
            return
        self._closed = True
        if self._thread.is_alive():
            self._loop.call_soon_threadsafe(self._stop_event.set)
            self._thread.join(5.0)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def drop_connections(self) -> None:
        """Close every client connection (the listener stays): a controller reboot as the
        client sees it, without losing the port."""
        def drop():
            for conn in list(self._server.active_connections.values()):
                conn.close()
        self._loop.call_soon_threadsafe(drop)

    def _run(self) -> None:
        asyncio.set_event_loop(self._loop)
        try:
            self._loop.run_until_complete(self._main())
        finally:
            self._loop.close()

    async def _main(self) -> None:
        self._stop_event = asyncio.Event()
        self._wake = asyncio.Event()
        try:
            self._server = ModbusTcpServer(self._device(), address=(self.host, self.port))
            await self._server.serve_forever(background=True)
            self.port = self._server.transport.sockets[0].getsockname()[1]
        except BaseException as err:  # noqa: BLE001 (report any start failure to the starting thread)
            self._start_error = err
            self._started.set()
            return
        self._started.set()
        try:
            while not self._stop_event.is_set():
                try:
                    self._scan(time.monotonic())
                except Exception:  # a bug in a scan must not silently kill the controller
                    log.exception("Modbus emulator: scan failed")
                self._wake.clear()
                try:
                    await asyncio.wait_for(self._wake.wait(), self.settings.scan_period_s)
                except asyncio.TimeoutError:
                    pass
        finally:
            await self._server.shutdown()
            await asyncio.sleep(0)

    def _device(self) -> SimDevice:
        readonly = set()
        for name in STATUS_FIELDS:
            readonly.update(self.map.span(name))
        blocks, start = [], 0
        for address in range(1, self._size + 1):   # runs of equal writability
            if address == self._size or (address in readonly) != (start in readonly):
                blocks.append(SimData(start, count=address - start, values=0,
                                      datatype=DataType.REGISTERS, readonly=start in readonly))
                start = address
        # One shared block: holding and input registers are the same memory.
        return SimDevice(id=0, simdata=blocks, action=self._action)

    async def _action(self, function_code, start_address, address, count, registers,
                      set_values):
        """Called by pymodbus for every request, before it answers or applies a write."""
        self.requests[function_code] += 1
        faults = self.faults
        while faults.unresponsive:
            if self._stop_event.is_set():
                return ExcCodes.DEVICE_FAILURE
            await asyncio.sleep(self.settings.scan_period_s)
        if faults.exception_code is not None:
            return ExcCodes(faults.exception_code)
        if function_code not in SUPPORTED_FUNCTIONS:
            return ExcCodes.ILLEGAL_FUNCTION
        offset = address - start_address
        if set_values is None:
            registers[offset:offset + count] = self.image[address:address + count]
        else:
            self.image[address:address + len(set_values)] = [int(v) for v in set_values]
            if address <= self.map.address("cmd_seq") < address + len(set_values):
                self._wake.set()
        return None

    # the controller program
    def _world_flag(self, name: str) -> bool:
        return bool(getattr(getattr(self.world, "faults", None), name, False))

    def _scan(self, now: float) -> None:
        frozen = self._world_flag("drop_feedback")
        if now >= self._next_beat and not (self.faults.heartbeat_frozen or frozen):
            address = self.map.address("heartbeat")
            self.image[address] = (self.image[address] + 1) & 0xFFFF
            self._next_beat = now + self.settings.heartbeat_period_s
        seq = self.image[self.map.address("cmd_seq")]
        if seq != self._last_seq:
            self._last_seq = seq
            try:
                command = Command(self.image[self.map.address("cmd_code")])
            except ValueError:
                command = None
            self._execute(seq, command)
        self._play(now)
        if not frozen:
            self._publish()

    def _fault_code(self) -> ControllerError | None:
        if self._world_flag("emergency_stop"):
            return ControllerError.EMERGENCY_STOP
        if self._world_flag("protective_stop"):
            return ControllerError.PROTECTIVE_STOP
        if self._world_flag("program_stopped"):
            return ControllerError.NOT_READY
        return None

    def _execute(self, seq: int, command: Command | None) -> None:
        self._set("ack_seq", seq)
        if command is None:
            return self._finish(seq, ControllerError.UNKNOWN_COMMAND)
        if command is Command.STOP:
            self._halt(ControllerError.STOPPED)
            return self._finish(seq, ControllerError.NONE)
        if command is Command.RESET:
            return self._finish(seq, ControllerError.NONE)
        if command is Command.NONE:
            return self._finish(seq, ControllerError.NONE)
        # MOVE_LINEAR
        fault = self._fault_code()
        if fault is not None or self._motion is not None:
            return self._finish(seq, fault or ControllerError.NOT_READY)
        try:
            target = self.map.pose_from_registers(self._get("target"))
            linear, angular = self.map.speed_from_registers(self._get("speed"))
            if not (math.isfinite(linear) and math.isfinite(angular)
                    and linear > 0.0 and angular > 0.0):
                raise ValueError(f"bad speed {linear} mm/s, {angular} rad/s")
            motion = self.world.plan_move(target, MotionSpeed(linear, angular))
        except UnreachableError as err:
            log.info("Modbus emulator: move seq %d refused: %s", seq, err)
            return self._finish(seq, ControllerError.UNREACHABLE)
        except RobotFaultError:   # a fault switched on since _fault_code looked
            return self._finish(seq, self._fault_code() or ControllerError.NOT_READY)
        except ValueError as err:
            log.info("Modbus emulator: move seq %d refused: %s", seq, err)
            return self._finish(seq, ControllerError.INVALID_ARGUMENT)
        except Exception:
            log.exception("Modbus emulator: planning move seq %d failed", seq)
            return self._finish(seq, ControllerError.INTERNAL)
        self._motion = (seq, motion, time.monotonic())
        self._set("error_code", ControllerError.NONE)

    def _play(self, now: float) -> None:
        if self._motion is None:
            return
        seq, motion, start = self._motion
        fault = self._fault_code()
        if fault is not None:
            self._halt(fault)
            return
        if (now - start) * self.settings.time_scale >= motion.duration_s + motion.settle_s:
            self.world.arrive(motion)
            self._motion = None
            self._finish(seq, ControllerError.NONE)

    def _halt(self, reason: ControllerError) -> None:
        """Stop the current motion where it is now; it ends with ``reason``."""
        if self._motion is None:
            return
        seq, motion, start = self._motion
        t = min((time.monotonic() - start) * self.settings.time_scale, motion.duration_s)
        self.world.halt(motion, t)
        self._motion = None
        self._finish(seq, reason)

    def _finish(self, seq: int, error: ControllerError) -> None:
        self._set("done_seq", seq)
        self._set("error_code", error)

    def _publish(self) -> None:
        bits = StatusBit(0)
        if not self._world_flag("program_stopped"):
            bits |= StatusBit.READY
        if self._motion is not None:
            bits |= StatusBit.BUSY
            seq, motion, start = self._motion
            t = min((time.monotonic() - start) * self.settings.time_scale, motion.duration_s)
            pose = motion.pose_at(t)
        else:
            pose = self.world.reported_pose()
            if self.image[self.map.address("done_seq")]:
                bits |= (StatusBit.ERROR if self.image[self.map.address("error_code")]
                         else StatusBit.DONE)
        if self._world_flag("protective_stop"):
            bits |= StatusBit.PROTECTIVE_STOP
        if self._world_flag("emergency_stop"):
            bits |= StatusBit.EMERGENCY_STOP
        self._set("status_bits", int(bits))
        self._put("pose", self.map.pose_registers(pose))

    def _get(self, name: str) -> list[int]:
        return [self.image[a] for a in self.map.span(name)]

    def _put(self, name: str, values: list[int]) -> None:
        span = self.map.span(name)
        self.image[span.start:span.stop] = values

    def _set(self, name: str, value: int) -> None:
        self.image[self.map.address(name)] = int(value) & 0xFFFF


def start(world, host: str = "127.0.0.1", port: int = 0,
          options: Mapping[str, Any] | None = None) -> ModbusEmulator:
    """Start a Modbus/TCP controller emulator for ``world`` in a background thread.

    :param port: 0 picks a free port; read it back from the handle's ``port``
    :param options: ``EmulatorSettings`` and ``ModbusMap`` keys (as in a YAML mapping)
    :raises ConfigError: an unknown or mistyped option
    """
    options = dict(options or {})
    map_keys = {f.name for f in fields(ModbusMap)}
    register_map = dataclass_from_mapping(
        ModbusMap, {k: v for k, v in options.items() if k in map_keys},
        file="<modbus emulator options>", key="modbus")
    settings = dataclass_from_mapping(
        EmulatorSettings, {k: v for k, v in options.items() if k not in map_keys},
        file="<modbus emulator options>", key="modbus")
    emulator = ModbusEmulator(world, host, port, register_map, settings)
    emulator._start()
    return emulator
