"""Round trips of the PLC and MES faces while calibrations run, with the command port's STATUS
pollers of ``status_latency.py`` beside them.

Starts ``wocfd serve --sim --modbus-port 0 --opcua-port 0``, keeps it calibrating
(``CALW,1,600,FULL`` back to back on the command port) and measures, at a fixed rate each:
a Modbus read of the whole register map (80 registers, FC3, pyModbusTCP), an OPC UA read of
``Status/State`` and an OPC UA method call (``StartCalibration`` of work object 7, which is not
configured: a whole call through the daemon's checks that can never start a run between two
calibrations), plus N command-port clients polling STATUS.
Only samples taken while the daemon was busy are counted. It also prints the CPU time the
daemon process (command port, faces, not the device worker) used, which a shared machine's
load does not change much; ``--no-faces`` runs the same calibrations and STATUS pollers
without the faces, for comparison. Results: docs/benchmarks.md, "PLC and MES faces".

    .venv/bin/python benchmarks/face_latency.py --clients 8 --rate-hz 10 --seconds 30
    .venv/bin/python benchmarks/face_latency.py --clients 8 --rate-hz 10 --seconds 30 --no-faces
"""

from __future__ import annotations

import argparse
import asyncio
import os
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
                await auto.call_method(f"{idx}:StartCalibration",
                                       ua.Variant(7, ua.VariantType.UInt16), False)
                errors.append("opcua: StartCalibration of work object 7 was accepted")
                return
            except ua.UaStatusCodeError as err:
                call_ms = (time.perf_counter() - t0) * 1000.0
                refused = err.code == ua.StatusCodes.BadInvalidArgument
            if value == "BUSY" and refused:
                reads.append(read_ms)
                calls.append(call_ms)
            next_at += period
            await asyncio.sleep(max(0.0, next_at - loop.time()))


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of a process so far (Linux /proc)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--clients", type=int, default=8, help="STATUS pollers")
    parser.add_argument("--rate-hz", type=float, default=10.0)
    parser.add_argument("--seconds", type=float, default=30.0)
    parser.add_argument("--no-faces", action="store_true",
                        help="the same load without the faces: the baseline")
    args = parser.parse_args()
    faces = [] if args.no_faces else ["--modbus-port", "0", "--opcua-port", "0"]
    with tempfile.TemporaryDirectory(prefix="wocfd-bench-") as tmp:
        daemon = DaemonProcess(Path(tmp), "--sim", "--state-dir", str(Path(tmp) / "state"),
                               *faces).start()
        try:
            daemon.wait_status(lambda r: r == "OK,STATUS,IDLE", timeout=60)
            if faces:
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
            if faces:
                threads.append(threading.Thread(target=modbus_reader, args=(
                    modbus_port, args.rate_hz, stop, modbus_busy, errors)))
                threads.append(threading.Thread(target=lambda: asyncio.run(opcua_loop(
                    url, args.rate_hz, stop, opcua_reads, opcua_calls, errors))))
            cpu0 = cpu_seconds(daemon.proc.pid)
            for t in threads:
                t.start()
            time.sleep(args.seconds)
            cpu = cpu_seconds(daemon.proc.pid) - cpu0
            stop.set()
            for t in threads:
                t.join(600)
        finally:
            code = daemon.stop()
    ok = [d for r, d in outcomes if r == "OK,CALW,1"]
    print(f"wocfd serve --sim {'without' if args.no_faces else 'with'} the Modbus and OPC UA "
          f"faces, {args.clients} STATUS clients, every loop at {args.rate_hz:g} Hz, "
          f"{args.seconds:g} s; load average {os.getloadavg()[0]:.1f}")
    print(f"daemon process CPU: {cpu:.2f} s in {args.seconds:g} s "
          f"({100.0 * cpu / args.seconds:.1f} % of one core)")
    print(f"calibrations: {len(ok)} ok of {len(outcomes)}"
          + (f", {sum(ok) / len(ok):.1f} s wall each" if ok else ""))
    print(summary("STATUS while BUSY", status_busy))
    print(summary("Modbus read of 80 registers while BUSY", modbus_busy))
    print(summary("OPC UA read of Status/State while BUSY", opcua_reads))
    print(summary("OPC UA method call while BUSY", opcua_calls))
    print(f"errors: {len(errors)}" + (f" (first: {errors[0]})" if errors else ""))
    print(f"daemon exit code: {code}")
    return 0 if not errors and code == 0 and len(ok) == len(outcomes) else 1


if __name__ == "__main__":
    raise SystemExit(main())
