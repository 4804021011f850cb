"""Crash and loss soak of ``wocfd serve --sim``: a bad-input flood, then SIGKILL restarts.

1. Bad input: N malformed lines (unknown verbs, wrong arguments, non-ASCII), random bytes, a
   1 MB line, half-open and reset connections; then PING and a calibration must still work.
2. SIGKILL restarts: each cycle starts the daemon on the same state directory, checks that
   the current result is one that was stored (the last acknowledged or a newer one), runs
   ``CALW``, then starts ``CAL`` and kills the daemon and its device worker (the process
   that writes the store) with SIGKILL at a random moment of it (audit images, result,
   history and camera-cache writes). At the end every acknowledged
   result must be in the history and every store file readable.

3. Hostile clients (``--hostile N``): a controller polls ``STATUS`` every 0.1 s on one
   connection throughout while N clients that never read their replies, N that stall in the
   middle of a line and 4 N that only connect and hold (several source addresses, far beyond
   ``max_clients``) arrive in waves; then the daemon's descriptor limit is lowered to a few
   above what it holds (soft ``RLIMIT_NOFILE``) and another wave of connections arrives (fd
   pressure). The daemon's
   descriptors and RSS must stay bounded, the controller's connection must never be the one
   closed, and ``PING`` on a new connection must work when the hostile clients are gone.

Prints crashes (daemon exits other than the kills), lost results and unreadable files.
Results: docs/benchmarks.md, "Command port".

    .venv/bin/python benchmarks/daemon_soak.py --restarts 50 --lines 20000
"""

from __future__ import annotations

import argparse
import logging
import os
import random
import resource
import socket
import struct
import sys
import tempfile
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tests.daemonproc import Client, DaemonProcess
from wocfd.errors import StoreError
from wocfd.server import result_fields
from wocfd.store import Store


def stored_results(state: Path) -> list[str]:
    return ["OK,RESULT,1," + ",".join(result_fields(h.base_T_wobj))
            for h in Store(state).history(1)]


def bad_input(daemon: DaemonProcess, rng: random.Random, n_lines: int) -> dict:
    port = daemon.port
    replies = 0
    t0 = time.monotonic()
    with Client(port) as c:
        for _ in range(n_lines):
            kind = rng.random()
            if kind < 0.6:
                line = rng.choice([b"FROB", b"CAL", b"POSE", b"RESULT", b"CALW", b"VERIFY"]) \
                    + b"," + rng.choice([b"", b"0", b"x", b"99999", b"1e9", b"1,,2", b"-1"])
            elif kind < 0.9:
                line = bytes(rng.randrange(128, 256) for _ in range(rng.randint(1, 30)))
            else:
                line = b"A" * rng.randint(257, 4000)
            c.send(line + b"\r\n")
            reply = c.read_raw()
            if not reply.startswith((b"ER,", b"(", b"OK,")):
                raise AssertionError(f"bad reply {reply!r} to {line[:40]!r}")
            replies += 1
        c.send(bytes(rng.randrange(256) for _ in range(1 << 16)) + b"\r\nPING\r\n")
        while not c.read_raw().startswith(b"OK,PING"):
            replies += 1
        c.send(b"B" * (1 << 20) + b"\r\n")
        assert c.read_raw() == b"ER,?,11,line too long\r\n"
    flood_s = time.monotonic() - t0
    for i in range(200):
        s = socket.create_connection(("127.0.0.1", port))
        s.sendall(b"STATUS\r\nPOS")
        if i % 2:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
        else:
            s.shutdown(socket.SHUT_WR)
        s.close()
    with Client(port, timeout=600) as c:
        assert c.ask("PING").startswith("OK,PING")
        calw = c.ask("CALW,1,600")
    return {"lines": n_lines, "replies": replies, "flood_s": flood_s, "calw_after": calw}


def _fds(pid: int) -> int:
    return len(os.listdir(f"/proc/{pid}/fd"))


def _rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


def _connect(port: int, source: str, rcvbuf: int | None = None) -> socket.socket | None:
    sock = socket.socket()
    try:
        if rcvbuf:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
        sock.bind((source, 0))
        sock.settimeout(2.0)
        sock.connect(("127.0.0.1", port))
        return sock
    except OSError:
        sock.close()
        return None


def hostile_clients(daemon: DaemonProcess, n: int) -> dict:
    """Section 3 of the module docstring; returns the numbers it prints."""
    pid, port = daemon.proc.pid, daemon.port
    stop = threading.Event()
    controller = {"replies": 0, "failures": [], "max_ms": 0.0}

    def poll():
        try:
            with Client(port, timeout=10.0) as c:
                while not stop.is_set():
                    t0 = time.perf_counter()
                    reply = c.ask("STATUS")
                    controller["max_ms"] = max(controller["max_ms"],
                                               (time.perf_counter() - t0) * 1000)
                    if not reply.startswith("OK,STATUS"):
                        controller["failures"].append(reply)
                    controller["replies"] += 1
                    time.sleep(0.1)
        except Exception as err:  # noqa: BLE001 - the controller's connection closed: the one thing not allowed
            controller["failures"].append(repr(err))

    base_fds, base_rss = _fds(pid), _rss_mb(pid)
    peak_fds, peak_rss = base_fds, base_rss
    thread = threading.Thread(target=poll, daemon=True)
    thread.start()
    time.sleep(0.5)
    held: list[socket.socket] = []

    def sample():
        nonlocal peak_fds, peak_rss
        peak_fds, peak_rss = max(peak_fds, _fds(pid)), max(peak_rss, _rss_mb(pid))

    t0 = time.monotonic()
    for i in range(n):  # never read: a tiny receive buffer, a flood of requests
        sock = _connect(port, f"127.0.1.{1 + i % 200}", rcvbuf=2048)
        if sock is not None:
            sock.setblocking(False)
            try:
                sock.send(b"HELP\n" * 6000)
            except OSError:
                pass
            held.append(sock)
        sample()
    for i in range(n):  # stalled mid-line
        sock = _connect(port, f"127.0.2.{1 + i % 200}")
        if sock is not None:
            sock.sendall(b"STAT")
            held.append(sock)
        sample()
    for i in range(4 * n):  # connect and hold
        sock = _connect(port, f"127.0.3.{1 + i % 50}")
        if sock is not None:
            held.append(sock)
        if i % 20 == 0:
            sample()
    waves_s = time.monotonic() - t0
    # fd pressure: the daemon may open only a few descriptors more than it holds now
    now_fds = _fds(pid)
    limits = resource.prlimit(pid, resource.RLIMIT_NOFILE)
    resource.prlimit(pid, resource.RLIMIT_NOFILE, (now_fds + 4, limits[1]))  # soft only
    shed = 0
    for i in range(4 * n):
        sock = _connect(port, f"127.0.4.{1 + i % 50}")
        if sock is None:
            shed += 1
        else:
            held.append(sock)
        if i % 20 == 0:
            sample()
    time.sleep(1.0)
    sample()
    for sock in held:
        sock.close()
    resource.prlimit(pid, resource.RLIMIT_NOFILE, limits)
    time.sleep(2.0)
    with Client(port, timeout=10.0) as c:
        ping = c.ask("PING")
    stop.set()
    thread.join(10.0)
    return {"clients": len(held), "waves_s": waves_s, "base_fds": base_fds,
            "peak_fds": peak_fds, "end_fds": _fds(pid), "base_rss": base_rss,
            "peak_rss": peak_rss, "end_rss": _rss_mb(pid), "shed": shed,
            "controller": controller, "ping": ping,
            "fd_warnings": daemon.log.count("out of file descriptors")}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--restarts", type=int, default=50)
    parser.add_argument("--lines", type=int, default=20000)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--hostile", type=int, default=100,
                        help="non-reading and partial-line clients each (0: skip)")
    args = parser.parse_args()
    logging.basicConfig(level=logging.ERROR)  # the store reports interrupted runs: expected
    rng = random.Random(args.seed)
    crashes = 0
    with tempfile.TemporaryDirectory(prefix="wocfd-soak-") as tmp:
        tmp = Path(tmp)
        state = tmp / "state"
        daemon = DaemonProcess(tmp, "--sim", "--state-dir", str(state), name="flood").start()
        daemon.wait_status(lambda r: r == "OK,STATUS,IDLE", timeout=60)
        flood = bad_input(daemon, rng, args.lines)
        hostile = hostile_clients(daemon, args.hostile) if args.hostile else None
        if daemon.proc.poll() is not None:
            crashes += 1
        flood_exit = daemon.stop()
        print(f"bad input: {flood['lines']} malformed lines ({flood['replies']} replies) in "
              f"{flood['flood_s']:.1f} s, 64 KiB random bytes, a 1 MB line, 200 half-open/reset "
              f"connections; then CALW: {flood['calw_after']}; exit {flood_exit}")
        if hostile:
            h, ctl = hostile, hostile["controller"]
            print(f"hostile clients: {args.hostile} non-reading + {args.hostile} partial-line "
                  f"+ {4 * args.hostile} holding in {h['waves_s']:.1f} s, then "
                  f"{4 * args.hostile} under fd pressure ({h['shed']} refused, "
                  f"{h['fd_warnings']} fd warnings logged); daemon fds {h['base_fds']} -> peak "
                  f"{h['peak_fds']} -> {h['end_fds']}, RSS {h['base_rss']:.0f} -> peak "
                  f"{h['peak_rss']:.0f} -> {h['end_rss']:.0f} MB; controller: "
                  f"{ctl['replies']} STATUS, {len(ctl['failures'])} failures "
                  f"{ctl['failures'][:2]}, slowest {ctl['max_ms']:.1f} ms; then {h['ping']}")
            if ctl["failures"] or not h["ping"].startswith("OK,PING"):
                crashes += 1
        acknowledged = stored_results(state)[-1:]
        starts, cal_s, lost, wrong_current = [], [], 0, 0
        for cycle in range(args.restarts):
            t0 = time.monotonic()
            daemon = DaemonProcess(tmp, "--sim", "--state-dir", str(state),
                                   name=f"cycle-{cycle}").start()
            starts.append(time.monotonic() - t0)
            try:
                daemon.wait_status(lambda r: not r.startswith("OK,STATUS,NOTREADY"), 60)
                with Client(daemon.port, timeout=600) as c:
                    if acknowledged and c.ask("RESULT,1") not in stored_results(state):
                        wrong_current += 1
                    t1 = time.monotonic()
                    if c.ask("CALW,1,600") == "OK,CALW,1":
                        cal_s.append(time.monotonic() - t1)
                        acknowledged.append(c.ask("RESULT,1"))
                    c.ask("CAL,1")
                    time.sleep(rng.uniform(0.0, (cal_s[-1] if cal_s else 1.0) * 1.2))
                if daemon.proc.poll() is not None:
                    crashes += 1
            finally:
                daemon.kill_group()  # daemon and device worker at once: a power cut
                daemon.kill()
            present = set(stored_results(state))
            lost = sum(1 for a in acknowledged if a not in present)
        unreadable = 0
        store = Store(state)
        try:
            store.current(1)
        except StoreError:
            unreadable += 1
        for run in store.audit_runs():
            try:
                store.read_audit(run)
            except (StoreError, FileNotFoundError):
                unreadable += 1
        print(f"SIGKILL restarts: {args.restarts}; daemon start to listening: median "
              f"{sorted(starts)[len(starts) // 2]:.2f} s; CALW (cached camera) median "
              f"{sorted(cal_s)[len(cal_s) // 2]:.2f} s" if cal_s else "no CALW succeeded")
        print(f"results acknowledged: {len(acknowledged)}, lost: {lost}, current result not a "
              f"stored one: {wrong_current}, unreadable store files: {unreadable}, "
              f"crashes: {crashes}")
        return 0 if not (lost or wrong_current or unreadable or crashes) else 1


if __name__ == "__main__":
    raise SystemExit(main())
