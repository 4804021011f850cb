"""Device faults against ``wocfd serve``: how each is noticed, stopped and recovered.

For each robot protocol (ur_rtde, modbus, itri7a6, each through its own emulator and the real
client library) a simulated cell runs in this process: the scene's world, the controller
emulator and the camera stream (MJPEG, read by the real stream camera plugin). ``wocfd serve``
runs as a subprocess with the matching ``examples/*-sim-cell.yaml``; one ``CALW`` first caches
the camera calibration. Then, one fault at a time:

=====================  =====================================================================
dropped mid-move       every controller connection closed while a move runs
dropped between moves  the same while idle, then ``CALW``
controller frozen      the controller stops answering (TCP stays up) while a move runs
killed and restarted   the emulator closed while a move runs, started again 3 s later
protective stop        while a move runs; cleared 3 s later (the operator's unlock)
e-stop                 while a move runs; released 3 s later (the operator)
camera closed          the stream server closed while the camera orientation step grabs
camera frozen          the stream server sends nothing (HTTP up) while it grabs
=====================  =====================================================================

Per fault: the time from the fault to the ``CALW`` reply (the run failing), the reply code,
whether a stop reached the controller after the fault (the emulator's own record: Modbus
``CMD_CODE`` 2 written, an ITRI ``STOP`` line, a UR ``stopl``), whether the robot stands
0.5 s after the reply (stopped by wocfd or by the controller itself), and the time from clearing
the fault until ``STATUS`` is ready again (IDLE/DONE/ERROR) by itself, with nothing but the
fault's own clearing done. Results: docs/benchmarks.md, "Fault matrix".

    .venv/bin/python benchmarks/fault_matrix.py                    # every protocol
    .venv/bin/python benchmarks/fault_matrix.py --protocols modbus --faults frozen
"""

from __future__ import annotations

import argparse
import logging
import sys
import tempfile
import threading
import time
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from tests.daemonproc import Client, DaemonProcess  # noqa: E402
from wocfd.sim.scene import load_scene  # noqa: E402
from wocfd.sim.stream import start_stream  # noqa: E402
from wocfd.sim.world import SimWorld  # noqa: E402

SCENE = ROOT / "sim" / "scenes" / "paper-table2.yaml"
FAULTS = ("dropped mid-move", "dropped between moves", "controller frozen",
          "killed and restarted", "protective stop", "e-stop", "camera closed", "camera frozen")
SHORT = {"dropped mid-move": "drop", "dropped between moves": "drop-idle",
         "controller frozen": "frozen", "killed and restarted": "restart",
         "protective stop": "protective", "e-stop": "estop", "camera closed": "camera-closed",
         "camera frozen": "camera-frozen"}
CLEAR_AFTER_S = 3.0
READY = ("OK,STATUS,IDLE", "OK,STATUS,DONE", "OK,STATUS,ERROR")


class Cell:
    """One simulated cell of one protocol in this process, with its fault switches."""

    def __init__(self, protocol: str, host: str, port: int, stream_port: int):
        self.protocol, self.host, self.port, self.stream_port = protocol, host, port, stream_port
        self.world = SimWorld(load_scene(str(SCENE)))
        self.emulator = None
        self.start_emulator()
        self.stream = start_stream(self.world, host, stream_port)

    # emulator lifecycle
    def start_emulator(self) -> None:
        if self.protocol == "ur":
            from wocfd.sim.ur.control import UrEmulatorControl
            from wocfd.sim.ur.servers import start
            self.emulator = start(self.world, self.host, None, {})
            self.control = UrEmulatorControl(self.host)
        elif self.protocol == "modbus":
            from wocfd.sim.modbus_emulator import start
            self.emulator = start(self.world, self.host, self.port, {})
        else:
            from wocfd.sim.itri_emulator import start
            self.emulator = start(self.world, self.host, self.port, {})

    def close_emulator(self) -> None:
        if self.protocol == "ur":
            self.control.close()
        self.emulator.close()

    def close(self) -> None:
        self.close_emulator()
        self.stream.close()

    # what the controller saw
    def moving(self) -> bool:
        if self.protocol == "ur":
            return self.emulator.controller.motion is not None
        if self.protocol == "modbus":
            return self.emulator._motion is not None
        return self.emulator.controller._motion is not None

    def stop_mark(self):
        """Something to compare with :meth:`stopped_since`."""
        if self.protocol == "ur":
            return self.emulator.controller.event_seq
        if self.protocol == "modbus":
            return self.emulator.writes
        return self.emulator.requests  # the history is a bounded deque: count requests

    def stopped_since(self, mark) -> bool:
        if self.protocol == "ur":
            return any(e.get("event") in ("stopl", "stopj", "stop_script") and e["seq"] > mark
                       for e in list(self.emulator.controller.events))
        if self.protocol == "modbus":
            return self.emulator.writes > mark and \
                self.emulator.image[self.emulator.map.address("cmd_code")] == 2
        new = self.emulator.requests - mark
        lines = list(self.emulator.controller.history)[-new:] if new > 0 else []
        return any(line.split()[0].upper() == "STOP" for line in lines if line.split())

    # faults: inject() returns clear()
    def inject(self, fault: str):
        if fault in ("dropped mid-move", "dropped between moves"):
            if self.protocol == "ur":
                self.control.fault("controller_lost", True, "drop")
                return lambda: self.control.fault("controller_lost", False)
            self.emulator.drop_connections()
            return lambda: None
        if fault == "controller frozen":
            if self.protocol == "ur":
                self.control.fault("controller_lost", True, "freeze")
                return lambda: self.control.fault("controller_lost", False)
            self.emulator.faults.unresponsive = True
            return lambda: setattr(self.emulator.faults, "unresponsive", False)
        if fault == "killed and restarted":
            self.close_emulator()
            return self.start_emulator
        if fault in ("protective stop", "e-stop"):
            name = "protective_stop" if fault == "protective stop" else "emergency_stop"
            if self.protocol == "ur":
                self.control.fault(name, True)
                return lambda: self.control.fault(name, False)
            setattr(self.world.faults, name, True)
            return lambda: setattr(self.world.faults, name, False)
        if fault == "camera closed":
            self.stream.close()

            def reopen():
                self.stream = start_stream(self.world, self.host, self.stream_port)
            return reopen
        if fault == "camera frozen":
            self.stream.freeze()
            return self.stream.resume
        raise ValueError(fault)


def config_for(protocol: str, cell: Cell, state_dir: Path) -> dict:
    name = {"ur": "ur", "modbus": "modbus", "itri7a6": "itri7a6"}[protocol]
    config = yaml.safe_load((ROOT / "examples" / f"{name}-sim-cell.yaml").read_text())
    robot = config["robot"]
    if protocol == "ur":
        robot["host"] = cell.host
    elif protocol == "modbus":
        robot.update(host=cell.host, port=cell.port)
    else:
        robot["url"] = f"socket://{cell.host}:{cell.port}"
    config["camera"]["url"] = f"http://{cell.host}:{cell.stream_port}/stream.mjpg"
    config["state_dir"] = str(state_dir)
    return config


def calw(port: int, out: dict) -> None:
    """CALW in a thread: its reply and when it came."""
    try:
        with Client(port, timeout=700) as c:
            out["reply"] = c.ask("CALW,1,600")
    except Exception as err:  # noqa: BLE001 - a benchmark reports whatever happened
        out["reply"] = f"client error: {err!r}"
    out["t"] = time.monotonic()


def wait(predicate, timeout: float, period: float = 0.02) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(period)
    return False


def status(daemon: DaemonProcess) -> str:
    try:
        return daemon.ask("STATUS")
    except OSError as err:
        return f"no answer: {err}"


def one_fault(daemon: DaemonProcess, cell: Cell, fault: str) -> dict:
    row = {"fault": fault}
    if not wait(lambda: status(daemon).startswith(READY), 120, 0.2):
        return {**row, "error": f"not ready before the fault: {status(daemon)}"}
    out: dict = {}
    thread = None
    if fault == "dropped between moves":
        mark = cell.stop_mark()
        t_fault = time.monotonic()
        clear = cell.inject(fault)
        time.sleep(0.2)
        calw(daemon.port, out)
    else:
        camera = fault.startswith("camera")
        for _ in range(3):  # a CALW refused (05) in the moment a health check reconnects
            out = {}
            thread = threading.Thread(target=calw, args=(daemon.port, out), daemon=True)
            thread.start()
            # the camera faults strike while the run grabs, the others while a move runs
            wait(lambda out=out: "t" in out or (status(daemon).startswith("OK,STATUS,BUSY")
                                                and (camera or cell.moving())), 60, 0.005)
            if "t" not in out:
                break
            wait(lambda: status(daemon).startswith(READY), 60, 0.2)
        else:
            return {**row, "error": f"no move to fault: CALW answered {out.get('reply')}"}
        if camera:
            time.sleep(0.3)
        mark = cell.stop_mark()
        t_fault = time.monotonic()
        clear = cell.inject(fault)
        thread.join(120)
    if "t" not in out:
        clear()
        return {**row, "error": "CALW did not answer within 120 s"}
    reply = out["reply"]
    row["fail_s"] = out["t"] - t_fault
    row["reply"] = reply.split(",")[2] if reply.startswith("ER,") else reply[:12]
    row["stop"] = cell.stopped_since(mark)
    time.sleep(0.5)
    # stopped by wocfd or by the controller itself (a killed controller moves nothing)
    row["halted"] = "n/a" if fault == "killed and restarted" else not cell.moving()
    row["status_during"] = status(daemon)
    time.sleep(max(0.0, CLEAR_AFTER_S - (time.monotonic() - t_fault)))
    clear()
    t_clear = time.monotonic()
    ok = wait(lambda: status(daemon).startswith(READY), 120, 0.1)
    # a stop held up by the fault (a frozen controller) may arrive once it is cleared
    row["stop_late"] = not row["stop"] and cell.stopped_since(mark)
    row["ready_s"] = time.monotonic() - t_clear if ok else float("nan")
    row["status_after"] = status(daemon)
    return row


def run_protocol(protocol: str, faults: list[str], index: int, tmp: Path) -> list[dict]:
    host = f"127.0.0.{60 + index}"
    cell = Cell(protocol, host, 15100 + index, 18100 + index)
    workdir = tmp / protocol
    workdir.mkdir()
    path = workdir / "cell.yaml"
    path.write_text(yaml.safe_dump(config_for(protocol, cell, workdir / "state")))
    daemon = DaemonProcess(workdir, "--config", str(path), name=protocol).start()
    rows = []
    try:
        wait(lambda: status(daemon).startswith(READY), 120, 0.2)
        out: dict = {}
        t0 = time.monotonic()
        calw(daemon.port, out)   # caches the camera calibration: later runs start with POINTS
        print(f"{protocol}: first CALW {out.get('reply')} in {time.monotonic() - t0:.1f} s",
              flush=True)
        for fault in faults:
            row = {"protocol": protocol, **one_fault(daemon, cell, fault)}
            rows.append(row)
            print(format_row(row), flush=True)
    finally:
        daemon.stop(timeout=60)
        cell.close()
    return rows


def format_row(row: dict) -> str:
    if "error" in row:
        return f"|{row['protocol']}|{row['fault']}|{row['error']}|||||"
    stop = "yes" if row["stop"] else ("after clearing" if row.get("stop_late") else "no")
    halted = {True: "yes", False: "**no**"}.get(row["halted"], row["halted"])
    return (f"|{row['protocol']}|{row['fault']}|{row['fail_s']:.2f} s|{row['reply']}|{stop}|"
            f"{halted}|{row['ready_s']:.1f} s|")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--protocols", default="ur,modbus,itri7a6")
    parser.add_argument("--faults", default=",".join(SHORT.values()),
                        help=f"comma-separated: {', '.join(SHORT.values())}")
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING)
    for noisy in ("pymodbus", "wocfd.sim"):
        logging.getLogger(noisy).setLevel(logging.ERROR)
    wanted = set(args.faults.split(","))
    faults = [f for f in FAULTS if SHORT[f] in wanted]
    protocols = args.protocols.split(",")
    print("|protocol|fault|run fails after|reply code|stop reached the controller|"
          "robot standing 0.5 s later|ready again after clearing|")
    print("|-|-|-|-|-|-|-|")
    with tempfile.TemporaryDirectory(prefix="wocfd-faults-") as tmp:
        for i, protocol in enumerate(protocols):
            # the camera is one plugin whatever the robot: its faults once, with the first
            mine = [f for f in faults if not f.startswith("camera") or i == 0]
            run_protocol(protocol, mine, i, Path(tmp))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
