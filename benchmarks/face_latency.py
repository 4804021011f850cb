"""Round trips of the PLC and MES faces while calibrations run, with the command port's STATUS
pollers of ``status_latency.py`` beside them.

Starts ``wocfd serve --sim --modbus-port 0 --opcua-port 0``, keeps it calibrating
(``CALW,1,600,FULL`` back to back on the command port) and measures, at a fixed rate each:
a Modbus read of the whole register map (80 registers, FC3, pyModbusTCP), an OPC UA read of
``Status/State`` and an OPC UA method call (``StartVerification``, refused as busy while a
calibration runs: a whole call through the daemon), plus N command-port clients polling STATUS.
Only samples taken while the daemon was busy are counted. Results: docs/benchmarks.md,
"PLC and MES faces".

    .venv/bin/python benchmarks/face_latency.py --clients 8 --rate-hz 10 --seconds 30
"""

from __future__ import annotations

import argparse
import asyncio
import re
import sys
import tempfile
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from asyncua import Client, ua
from pyModbusTCP.client import ModbusClient
from status_latency import calibrator, poller, summary

from tests.daemonproc import DaemonProcess

NAMESPACE = "urn:wocfd:opcua:machinevision"
STATE, BUSY = 14, 1  # docs/plc.md


def wait_for(pattern: str, daemon: DaemonProcess) -> int:
    deadline = time.monotonic() + 30
    while not (match := re.search(pattern, daemon.log)):
        if time.monotonic() > deadline:
            raise TimeoutError(pattern)
        time.sleep(0.05)
    return int(match.group(1))


def modbus_reader(port: int, rate_hz: float, stop: threading.Event, busy: list,
                  errors: list) -> None:
    client = ModbusClient(host="127.0.0.1", port=port, unit_id=1, timeout=5)
    period = 1.0 / rate_hz
    next_at = time.monotonic()
    while not stop.is_set():
        t0 = time.perf_counter()
        regs = client.read_holding_registers(0, 80)
        dt_ms = (time.perf_counter() - t0) * 1000.0
        if regs is None:
            errors.append(f"modbus: {client.last_error_as_txt}")
        elif regs[STATE] == BUSY:
            busy.append(dt_ms)
        next_at += period
        time.sleep(max(0.0, next_at - time.monotonic()))
    client.close()


async def opcua_loop(url: str, rate_hz: float, stop: threading.Event, reads: list,
                     calls: list, errors: list) -> None:
    client = Client(url, timeout=10)
    client.set_user("sim")
    client.set_password("sim")
    async with client:
        idx = await client.get_namespace_index(NAMESPACE)
        state = await client.nodes.objects.get_child(
            [f"{idx}:VisionSystem", f"{idx}:Status", f"{idx}:State"])
        auto = await client.nodes.objects.get_child(
            [f"{idx}:VisionSystem", f"{idx}:VisionStateMachine",
             f"{idx}:AutomaticModeStateMachine"])
        period = 1.0 / rate_hz
        loop = asyncio.get_running_loop()
        next_at = loop.time()
        while not stop.is_set():
            t0 = time.perf_counter()
            value = await state.read_value()
            read_ms = (time.perf_counter() - t0) * 1000.0
            t0 = time.perf_counter()
            try:
                await auto.call_method(f"{idx}:StartVerification",
                                       ua.Variant(1, ua.VariantType.UInt16))
                errors.append("opcua: StartVerification was accepted during a calibration")
                return
            except ua.UaStatusCodeError as err:
                call_ms = (time.perf_counter() - t0) * 1000.0
                refused_busy = err.code == ua.StatusCodes.BadInvalidState
            if value == "BUSY" and refused_busy:
                reads.append(read_ms)
                calls.append(call_ms)
            next_at += period
            await asyncio.sleep(max(0.0, next_at - loop.time()))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--clients", type=int, default=8, help="STATUS pollers")
    parser.add_argument("--rate-hz", type=float, default=10.0)
    parser.add_argument("--seconds", type=float, default=30.0)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="wocfd-bench-") as tmp:
        daemon = DaemonProcess(Path(tmp), "--sim", "--state-dir", str(Path(tmp) / "state"),
                               "--modbus-port", "0", "--opcua-port", "0").start()
        try:
            daemon.wait_status(lambda r: r == "OK,STATUS,IDLE", timeout=60)
            modbus_port = wait_for(r"Modbus/TCP face on 127\.0\.0\.1:(\d+)", daemon)
            opcua_port = wait_for(r"OPC UA face on 127\.0\.0\.1:(\d+)", daemon)
            url = f"opc.tcp://127.0.0.1:{opcua_port}/wocfd/"
            stop = threading.Event()
            status_busy, status_other, modbus_busy = [], [], []
            opcua_reads, opcua_calls, errors, outcomes = [], [], [], []
            threads = [threading.Thread(target=calibrator, args=(daemon.port, stop, outcomes))]
            threads += [threading.Thread(target=poller, args=(daemon.port, args.rate_hz, stop,
                                                               status_busy, status_other,
                                                               errors))
                        for _ in range(args.clients)]
            threads.append(threading.Thread(target=modbus_reader, args=(
                modbus_port, args.rate_hz, stop, modbus_busy, errors)))
            threads.append(threading.Thread(target=lambda: asyncio.run(opcua_loop(
                url, args.rate_hz, stop, opcua_reads, opcua_calls, errors))))
            for t in threads:
                t.start()
            time.sleep(args.seconds)
            stop.set()
            for t in threads:
                t.join(600)
        finally:
            code = daemon.stop()
    ok = [d for r, d in outcomes if r == "OK,CALW,1"]
    print(f"wocfd serve --sim with the Modbus and OPC UA faces, {args.clients} STATUS clients, "
          f"every loop at {args.rate_hz:g} Hz, {args.seconds:g} s")
    print(f"calibrations: {len(ok)} ok of {len(outcomes)}"
          + (f", {sum(ok) / len(ok):.1f} s wall each" if ok else ""))
    print(summary("STATUS while BUSY", status_busy))
    print(summary("Modbus read of 80 registers while BUSY", modbus_busy))
    print(summary("OPC UA read of Status/State while BUSY", opcua_reads))
    print(summary("OPC UA method call (refused busy) while BUSY", opcua_calls))
    print(f"errors: {len(errors)}" + (f" (first: {errors[0]})" if errors else ""))
    print(f"daemon exit code: {code}")
    return 0 if not errors and code == 0 and len(ok) == len(outcomes) else 1


if __name__ == "__main__":
    raise SystemExit(main())
