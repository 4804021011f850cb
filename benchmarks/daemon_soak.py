"""Crash and loss soak of ``wocfd serve --sim``: a bad-input flood, then SIGKILL restarts.

1. Bad input: N malformed lines (unknown verbs, wrong arguments, non-ASCII), random bytes, a
   1 MB line, half-open and reset connections; then PING and a calibration must still work.
2. SIGKILL restarts: each cycle starts the daemon on the same state directory, checks that
   the current result is one that was stored (the last acknowledged or a newer one), runs
   ``CALW``, then starts ``CAL`` and kills the daemon and its device worker (the process
   that writes the store) with SIGKILL at a random moment of it (audit images, result,
   history and camera-cache writes). At the end every acknowledged
   result must be in the history and every store file readable.

Prints crashes (daemon exits other than the kills), lost results and unreadable files.
Results: docs/benchmarks.md, "Command port".

    .venv/bin/python benchmarks/daemon_soak.py --restarts 50 --lines 20000
"""

from __future__ import annotations

import argparse
import logging
import random
import socket
import struct
import sys
import tempfile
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


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--restarts", type=int, default=50)
    parser.add_argument("--lines", type=int, default=20000)
    parser.add_argument("--seed", type=int, default=1)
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
        if daemon.proc.poll() is not None:
            crashes += 1
        flood_exit = daemon.stop()
        print(f"bad input: {flood['lines']} malformed lines ({flood['replies']} replies) in "
              f"{flood['flood_s']:.1f} s, 64 KiB random bytes, a 1 MB line, 200 half-open/reset "
              f"connections; then CALW: {flood['calw_after']}; exit {flood_exit}")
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
