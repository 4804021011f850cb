"""STATUS round trip on the command port while calibrations run.

Starts ``wocfd serve --sim`` on an ephemeral loopback port, keeps it calibrating (``CALW,1,...``
back to back, ``FULL`` every time so each run has the camera steps), and lets N clients poll
``STATUS`` at a fixed rate. Prints p50/p90/p99/max of the round trips answered BUSY (during a
calibration) and of the others. Results: docs/benchmarks.md, "Command port".

    .venv/bin/python benchmarks/status_latency.py --clients 8 --rate-hz 10 --seconds 60

``--browser`` adds a headless Chromium (Debian's ``chromium`` and ``chromium-driver``, through
Selenium) with two windows on the web page: the status page (server-sent events, the step's
images) and the live camera; it prints the frames per second the camera page counted.
``--watcher`` instead makes the same requests as those two pages (two event streams, two
live-frame loops) from a separate process without drawing anything: the daemon's side of a
browser watching, without the browser's own CPU on the same cores.

``--cgroups`` (root, Linux) runs the daemon as ``systemd/wocfd.service`` runs it on a cell PC:
in a CPU cgroup of its own with the weight of ``systemd/wocfd.slice``, while the browser (or the
watcher) stays in the root group as a user's program does. The polling clients stand for the
robot controller, which has its own computer: they get a group of the same weight, so what is
measured is the daemon's delay, not the clients' own wait for a CPU behind the browser.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tests.daemonproc import Client, DaemonProcess


def percentile(values: list[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, int(round(q / 100.0 * (len(ordered) - 1))))]


def poller(port: int, rate_hz: float, stop: threading.Event, busy: list, other: list,
           errors: list) -> None:
    period = 1.0 / rate_hz
    try:
        with Client(port) as c:
            next_at = time.monotonic()
            while not stop.is_set():
                t0 = time.perf_counter()
                reply = c.ask("STATUS")
                dt_ms = (time.perf_counter() - t0) * 1000.0
                if not reply.startswith("OK,STATUS,"):
                    errors.append(reply)
                (busy if reply.startswith("OK,STATUS,BUSY") else other).append(dt_ms)
                next_at += period
                time.sleep(max(0.0, next_at - time.monotonic()))
    except Exception as err:  # noqa: BLE001 (report, do not hide)
        errors.append(repr(err))


def calibrator(port: int, stop: threading.Event, outcomes: list) -> None:
    with Client(port, timeout=600) as c:
        while not stop.is_set():
            t0 = time.monotonic()
            reply = c.ask("CALW,1,600,FULL")
            outcomes.append((reply, time.monotonic() - t0))


def summary(name: str, values: list[float]) -> str:
    if not values:
        return f"{name}: no samples"
    return (f"{name}: n={len(values)} p50={percentile(values, 50):.2f} ms "
            f"p90={percentile(values, 90):.2f} ms p99={percentile(values, 99):.2f} ms "
            f"max={max(values):.2f} ms")


#: systemd/wocfd.slice's CPUWeight (the default weight, of user.slice too, is 100)
SLICE_CPU_WEIGHT = 1000


class CpuGroups:
    """CPU cgroups ``wocfd-bench-daemon`` and ``wocfd-bench-clients`` with systemd's weight
    ``SLICE_CPU_WEIGHT``, under the cgroup v2 root or the v1 ``cpu`` hierarchy (where systemd
    writes ``cpu.shares`` = weight x 1024 / 100). Removed again by :meth:`close`."""

    def __init__(self, weight: int = SLICE_CPU_WEIGHT):
        import os
        self.root, self.v2 = self.cpu_hierarchy()
        self.paths = {}
        if self.v2:
            with open(os.path.join(self.root, "cgroup.subtree_control"), "w") as fh:
                fh.write("+cpu")
        for name in ("daemon", "clients"):
            path = os.path.join(self.root, f"wocfd-bench-{name}")
            os.makedirs(path, exist_ok=True)
            knob, value = (("cpu.weight", weight) if self.v2
                           else ("cpu.shares", weight * 1024 // 100))
            with open(os.path.join(path, knob), "w") as fh:
                fh.write(str(value))
            self.paths[name] = path

    @staticmethod
    def cpu_hierarchy() -> tuple[str, bool]:
        """(mount point, is v2) of the cgroup hierarchy with the cpu controller."""
        with open("/proc/self/mountinfo") as fh:
            mounts = [line.split(" - ") for line in fh]
        for head, tail in mounts:
            fstype, options = tail.split()[0], tail.split()[2].split(",")
            point = head.split()[4]
            if fstype == "cgroup" and "cpu" in options:
                return point, False
        for head, tail in mounts:
            point = head.split()[4]
            if tail.split()[0] == "cgroup2":
                try:
                    with open(f"{point}/cgroup.controllers") as fh:
                        if "cpu" in fh.read().split():
                            return point, True
                except OSError:
                    pass
        raise SystemExit("--cgroups: no cgroup hierarchy with the cpu controller is mounted")

    def move(self, pid: int, name: str | None) -> None:
        """Process ``pid`` (all its threads) into group ``name``, or back to the root (None)."""
        import os
        path = self.paths[name] if name else self.root
        with open(os.path.join(path, "cgroup.procs"), "w") as fh:
            fh.write(str(pid))

    def group_of(self, pid: int) -> str:
        """The cpu cgroup of ``pid`` ("/" is the root)."""
        with open(f"/proc/{pid}/cgroup") as fh:
            for line in fh:
                _, controllers, path = line.rstrip("\n").split(":", 2)
                if ("cpu" in controllers.split(",")) if not self.v2 else controllers == "":
                    return path
        return "?"

    def close(self) -> None:
        import os
        self.move(os.getpid(), None)
        for path in self.paths.values():
            try:
                os.rmdir(path)
            except OSError as err:
                print(f"--cgroups: {path} not removed: {err}")


def open_browser(web_port: int, nice: int = 0, own_session: bool = True,
                 cgroup_root: str | None = None):
    """Headless Chromium with the status page and the live camera open, each in a window;
    ``nice`` > 0 runs the browser at that lower CPU priority (as if it were on another
    machine: the daemon gets the CPU first). ``own_session``: in a session of its own, so in
    a scheduling group (Linux autogroup) of its own, as a browser a person starts is; in this
    script's session it would share a group with the STATUS pollers and delay *their*
    wake-ups, which is the client's latency, not the daemon's."""
    import os
    import shutil

    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    profile = tempfile.mkdtemp(prefix="wocfd-bench-chromium-")
    options = webdriver.ChromeOptions()
    options.binary_location = shutil.which("chromium")
    for arg in ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
                "--no-first-run", "--disable-background-networking",
                "--disable-component-update", "--disable-sync", "--disable-dev-shm-usage",
                "--disable-background-timer-throttling", "--disable-renderer-backgrounding",
                f"--user-data-dir={profile}", "--window-size=1280,900"):
        options.add_argument(arg)
    driver_path = shutil.which("chromedriver")
    if nice > 0 or own_session or cgroup_root:
        wrapper = os.path.join(profile, "chromedriver-wrapped")
        with open(wrapper, "w") as fh:
            fh.write("#!/bin/sh\n" + (f"echo $$ > {cgroup_root}/cgroup.procs\n"
                                       if cgroup_root else "")
                     + f"exec {'setsid ' if own_session else ''}"
                     f"nice -n {int(nice)} {driver_path} \"$@\"\n")
        os.chmod(wrapper, 0o755)
        driver_path = wrapper
    driver = webdriver.Chrome(service=Service(driver_path), options=options)
    if nice > 0 and own_session:
        # nice orders threads within one scheduling group only; the browser's session is a
        # group of its own, so its group gets the nice value too (raising it needs no rights)
        try:
            with open(f"/proc/{driver.service.process.pid}/autogroup", "w") as fh:
                fh.write(str(int(nice)))
        except OSError as err:
            print(f"browser: autogroup nice not set: {err}")
    driver.get(f"http://127.0.0.1:{web_port}/status")
    driver.switch_to.new_window("window")
    driver.get(f"http://127.0.0.1:{web_port}/camera")
    return driver, profile


def cpu_s(pid: int | None) -> float:
    """CPU seconds (user + system) a process has used so far; 0 when it is gone."""
    import os
    try:
        with open(f"/proc/{pid}/stat") as fh:
            fields = fh.read().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, TypeError, IndexError, ValueError):
        return 0.0


def watcher(web_port: int, frame_loops: int = 2, streams: int = 2) -> None:
    """What the status page and the camera page ask of the daemon, without a browser: the
    event streams read line by line and live frames fetched one after another (long poll
    ``?after=SEQ``), until killed. Runs in a process of its own."""
    import http.client
    import json

    def stream() -> None:
        conn = http.client.HTTPConnection("127.0.0.1", web_port)
        conn.request("GET", "/api/v1/events")
        response = conn.getresponse()
        while response.readline():
            pass

    def frames() -> None:
        conn = http.client.HTTPConnection("127.0.0.1", web_port)
        seq = 0
        while True:
            conn.request("GET", f"/api/v1/camera/frame?after={seq}")
            response = conn.getresponse()
            response.read()
            if response.status == 200:
                seq = json.loads(response.headers["X-Wocfd-Frame"])["seq"]
            else:
                time.sleep(1.0)

    threads = [threading.Thread(target=stream, daemon=True) for _ in range(streams)]
    threads += [threading.Thread(target=frames, daemon=True) for _ in range(frame_loops)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()


def descendants(pid: int) -> list[int]:
    """``pid`` and every process below it (the browser: chromedriver and Chromium's processes)."""
    import os
    parents = {}
    for name in os.listdir("/proc"):
        if name.isdigit():
            try:
                with open(f"/proc/{name}/stat") as fh:
                    parents[int(name)] = int(fh.read().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                pass
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        out.append(p)
        todo += [c for c, parent in parents.items() if parent == p]
    return out


def schedstat(pid: int | None, tid: int | None = None) -> tuple[float, float, int]:
    """(seconds on a CPU, seconds waiting for one, time slices) of a thread (``tid``) or of
    every thread of ``pid`` (Linux ``schedstat``); zeros when it is gone."""
    import os
    tids = [tid] if tid is not None else []
    if tid is None:
        try:
            tids = [int(t) for t in os.listdir(f"/proc/{pid}/task")]
        except (OSError, TypeError):
            return 0.0, 0.0, 0
    run = wait = slices = 0
    for t in tids:
        try:
            with open(f"/proc/{pid}/task/{t}/schedstat") as fh:
                a, b, c = fh.read().split()
        except (OSError, ValueError):
            continue
        run, wait, slices = run + int(a), wait + int(b), slices + int(c)
    return run / 1e9, wait / 1e9, slices


def camera_fps(driver) -> str:
    try:
        return driver.find_element("id", "fps").text
    except Exception as err:  # noqa: BLE001 (report, do not hide)
        return repr(err)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--clients", type=int, default=8)
    parser.add_argument("--rate-hz", type=float, default=10.0)
    parser.add_argument("--seconds", type=float, default=60.0)
    parser.add_argument("--scene", help="scene file (default: the bundled default scene)")
    parser.add_argument("--idle", action="store_true",
                        help="no calibrations: the baseline of the machine and the client")
    parser.add_argument("--browser", action="store_true",
                        help="a headless Chromium watches the status page and the live camera")
    parser.add_argument("--browser-nice", type=int, default=0, metavar="N",
                        help="run that browser at nice N (a stand-in for a browser elsewhere)")
    parser.add_argument("--watcher", action="store_true",
                        help="the status and camera pages' requests from a process, no browser")
    parser.add_argument("--browser-same-session", action="store_true",
                        help="start that browser in this script's session (the pollers' "
                             "scheduling group) instead of a session of its own")
    parser.add_argument("--cgroups", action="store_true",
                        help="the daemon in a CPU group with systemd/wocfd.slice's weight, the "
                             "clients in another, the browser outside both (needs root)")
    args = parser.parse_args()
    import os
    groups = CpuGroups() if args.cgroups else None
    if groups:
        groups.move(os.getpid(), "clients")
    try:
        return measure(args, groups)
    finally:
        if groups:
            groups.close()


def measure(args, groups: CpuGroups | None) -> int:
    import os
    with tempfile.TemporaryDirectory(prefix="wocfd-bench-") as tmp:
        serve = ["--sim", "--state-dir", str(Path(tmp) / "state")]
        if args.scene:
            serve += ["--scene", args.scene]
        daemon = DaemonProcess(Path(tmp), *serve).start()
        try:
            daemon.wait_status(lambda r: r == "OK,STATUS,IDLE", timeout=60)
            if groups:
                for pid in descendants(daemon.proc.pid):  # the worker and anything it started
                    groups.move(pid, "daemon")
            browser = (open_browser(daemon.web_port, args.browser_nice,
                                    not args.browser_same_session,
                                    groups.root if groups else None)
                       if args.browser else None)
            watching = None
            if args.watcher:
                import multiprocessing
                watching = multiprocessing.get_context("spawn").Process(
                    target=watcher, args=(daemon.web_port,), daemon=True)
                watching.start()
                if groups:
                    groups.move(watching.pid, None)
            stop = threading.Event()
            busy: list[float] = []
            other: list[float] = []
            errors: list = []
            outcomes: list = []
            cal = threading.Thread(target=calibrator, args=(daemon.port, stop, outcomes))
            if not args.idle:
                cal.start()
            pollers = [threading.Thread(target=poller, args=(daemon.port, args.rate_hz, stop,
                                                              busy, other, errors))
                       for _ in range(args.clients)]
            for t in pollers:
                t.start()
            pids = {"daemon": daemon.proc.pid, "worker": daemon.worker_pid}
            bpids = descendants(browser[0].service.process.pid) if browser else []
            browser_groups = sorted({groups.group_of(p) for p in bpids}) if groups else []
            cpu0 = {name: cpu_s(pid) for name, pid in pids.items()}
            b0 = sum(cpu_s(p) for p in bpids)
            w0 = cpu_s(watching.pid) if watching is not None else 0.0
            loop0 = schedstat(daemon.proc.pid, daemon.proc.pid)
            me0 = schedstat(os.getpid())
            time.sleep(args.seconds)
            cpu = {name: cpu_s(pid) - cpu0[name] for name, pid in pids.items()}
            if browser:
                cpu["browser"] = sum(cpu_s(p) for p in bpids) - b0
            if watching is not None:
                cpu["watcher"] = cpu_s(watching.pid) - w0
            loop1 = schedstat(daemon.proc.pid, daemon.proc.pid)
            me1 = schedstat(os.getpid())
            loop = [b - a for a, b in zip(loop0, loop1)]
            me = [b - a for a, b in zip(me0, me1)]
            fps = camera_fps(browser[0]) if browser else ""
            stop.set()
            for t in pollers:
                t.join(30)
            if not args.idle:
                cal.join(600)
            if watching is not None:
                watching.kill()
            if browser:
                browser[0].quit()
                import shutil
                shutil.rmtree(browser[1], ignore_errors=True)
        finally:
            code = daemon.stop()
        ok = [d for r, d in outcomes if r == "OK,CALW,1"]
        print(f"wocfd serve --sim, {args.clients} clients polling STATUS at {args.rate_hz:g} Hz "
              f"for {args.seconds:g} s")
        print(f"calibrations: {len(ok)} ok of {len(outcomes)}"
              + (f", {sum(ok) / len(ok):.1f} s wall each" if ok else ""))
        print(summary("STATUS while BUSY", busy))
        print(summary("STATUS otherwise", other))
        print("CPU over the run: " + ", ".join(f"{name} {seconds:.1f} s" for name, seconds
                                               in cpu.items()))
        print(f"daemon event-loop thread: on CPU {loop[0]:.2f} s, waiting for a CPU "
              f"{loop[1]:.2f} s over {loop[2]} slices ({1000 * loop[1] / max(1, loop[2]):.2f} "
              f"ms each); this client: on CPU {me[0]:.2f} s, waiting {me[1]:.2f} s "
              f"({1000 * me[1] / max(1, me[2]):.2f} ms per slice)")
        if args.browser:
            print(f"browser (nice {args.browser_nice}): status page and live camera open; camera "
                  f"page at the end: {fps} fps")
        if groups:
            print(f"CPU groups ({'v2' if groups.v2 else 'v1'}): daemon and clients at weight "
                  f"{SLICE_CPU_WEIGHT}; the browser's processes were in {browser_groups}")
        print(f"errors: {len(errors)}" + (f" (first: {errors[0]})" if errors else ""))
        print(f"daemon exit code: {code}")
        return 0 if not errors and code == 0 and len(ok) == len(outcomes) else 1


if __name__ == "__main__":
    raise SystemExit(main())
