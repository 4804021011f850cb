"""``wocfd serve`` as a subprocess on an ephemeral loopback port: the real daemon, the real
simulator and the real calibration engine, driven over TCP, signals and sd_notify."""

import math
import os
import random
import re
import signal
import socket
import struct
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from daemonproc import Client, DaemonProcess
from urscript import socket_read_ascii_float
from wocfd import geometry
from wocfd.config import pose_to_mapping
from wocfd.server import result_fields
from wocfd.sim.scene import default_scene
from wocfd.store import Store

TRUTH = np.array(default_scene().work_object.base_T_wobj)
#: accuracy the daemon must pass through untouched (the engine's own targets are tighter)
POSITION_MM = 0.5
ANGLE_DEG = 0.2


def frame_from_result(reply: str) -> np.ndarray:
    fields = reply.split(",")
    assert fields[:3] == ["OK", "RESULT", "1"], reply
    values = [float(v) for v in fields[3:]]
    return geometry.pose_from_xyz_rpy_deg(values[:3], values[3:])


def busy(reply: str) -> bool:
    return reply.startswith("OK,STATUS,BUSY")


def settled(reply: str) -> bool:
    return reply.startswith(("OK,STATUS,DONE", "OK,STATUS,ERROR", "OK,STATUS,IDLE"))


@pytest.fixture(scope="module")
def sim_daemon(tmp_path_factory):
    """One simulated cell shared by the protocol tests (each leaves it idle)."""
    workdir = tmp_path_factory.mktemp("sim-daemon")
    daemon = DaemonProcess(workdir, "--sim", "--state-dir", str(workdir / "state")).start()
    daemon.wait_status(lambda r: r == "OK,STATUS,IDLE", timeout=30)
    yield daemon
    assert daemon.stop() == 0
    assert "Traceback" not in daemon.log


@pytest.fixture(scope="module")
def calibrated(sim_daemon):
    """The shared cell after one full calibration over TCP (CALW, as a UR program does)."""
    with sim_daemon.client() as c:
        reply = c.ask("CALW,1,300")
    assert reply == "OK,CALW,1", sim_daemon.log[-3000:]
    return sim_daemon


def test_full_calibration_then_result_and_pose_over_tcp(calibrated):
    with calibrated.client() as c:
        result = c.ask("RESULT,1")
        c.send(b"POSE,1\r\n")
        values, rest = socket_read_ascii_float(c.read_raw(), 7)
        status = c.ask("STATUS")
    base_T_wobj = frame_from_result(result)
    error_mm, error_rad = geometry.frame_error(base_T_wobj, TRUTH)
    assert error_mm < POSITION_MM and math.degrees(error_rad) < ANGLE_DEG
    assert values[0] == 7 and values[1] == 0, values
    pose = geometry.pose_from_xyz_rotvec(np.array(values[2:5]) * 1000.0, values[5:8])
    d_mm, d_rad = geometry.pose_distance(pose, base_T_wobj)
    assert d_mm < 0.002 and d_rad < 1e-5  # RESULT and POSE are the same frame
    assert rest == b"\r\n"
    assert status == "OK,STATUS,DONE,CAL,1"


def test_verify_remeasures_with_the_cached_camera_calibration(calibrated):
    with calibrated.client() as c:
        reply = c.ask("VERIFY,1,300")
    fields = reply.split(",")
    assert fields[:4] == ["OK", "VERIFY", "1", "PASS"], reply
    assert float(fields[4]) < POSITION_MM and float(fields[5]) < ANGLE_DEG
    store = Store(calibrated.workdir / "state")
    record = store.read_audit(store.audit_runs()[-1])
    assert record["verb"] == "VERIFY" and record["outcome"] == "DONE"
    assert "CAMERA_ORIENTATION" not in [t["to"] for t in record["transitions"]]


def test_verify_without_a_cached_camera_calibration_is_refused_at_once(calibrated):
    cache = calibrated.workdir / "state" / "camera"
    aside = calibrated.workdir / "camera-aside"
    cache.rename(aside)
    try:
        with calibrated.client() as c:
            before = c.ask("STATUS")
            reply = c.ask("VERIFY,1,300")
            assert c.ask("STATUS") == before   # no run was started
    finally:
        aside.rename(cache)
    assert reply == "ER,VERIFY,06,no camera calibration cached; run CAL first"


def test_the_audit_record_holds_images_poses_transitions_and_timings(calibrated):
    store = Store(calibrated.workdir / "state")
    records = [store.read_audit(r) for r in store.audit_runs()]
    record = next(r for r in records if r["verb"] == "CAL" and r["outcome"] == "DONE")
    run_dir = calibrated.workdir / "state" / "audit" / record["run_id"]
    pngs = [(run_dir / i["file"]).read_bytes() for i in record["images"]]
    assert pngs and all(png[:8] == b"\x89PNG\r\n\x1a\n" for png in pngs)
    assert all(png[25] == 2 for png in pngs)   # the detection drawn in colour on the grey image
    assert record["moves"] and len(record["moves"][0]["commanded"]) == 4
    assert record["transitions"][0]["from"] in ("IDLE", "idle")
    assert record["timings"]["wall_s"] > 0.0


def test_status_ping_abort_answer_at_once_and_a_second_calibration_is_busy(calibrated):
    with calibrated.client() as runner, calibrated.client() as other:
        assert runner.ask("CAL,1,FULL") == "OK,CAL,1"
        assert busy(other.ask("STATUS"))
        for _ in range(20):
            t0 = time.monotonic()
            assert other.ask("PING").startswith("OK,PING,wocfd,")
            assert busy(other.ask("STATUS")) or settled(other.ask("STATUS"))
            assert time.monotonic() - t0 < 2.0  # answered while the worker computes
        assert other.ask("CAL,1").startswith("ER,CAL,04,busy")
        assert other.ask("CALW,1,10").startswith("ER,CALW,04,busy")
        assert other.ask("VERIFY,1").startswith("ER,VERIFY,04,busy")
        assert other.ask("ABORT") == "OK,ABORT"
    assert calibrated.wait_status(settled, timeout=60) == "OK,STATUS,ERROR,CAL,1,12"
    store = Store(calibrated.workdir / "state")
    record = store.read_audit(store.audit_runs()[-1])
    assert record["outcome"] == "ABORTED" and "ABORT command" in record["message"]
    assert "aborting CAL of work object 1: ABORT command" in calibrated.log


def test_concurrent_clients_during_a_calibration(calibrated):
    errors = []
    stop = threading.Event()

    def poll(n):
        try:
            with calibrated.client() as c:
                while not stop.is_set():
                    assert c.ask("PING").startswith("OK,PING")
                    reply = c.ask("STATUS")
                    assert reply.startswith("OK,STATUS,"), reply
                    n[0] += 1
        except Exception as err:  # noqa: BLE001 (the test thread hands every failure to the test)
            errors.append(err)

    counts = [[0] for _ in range(8)]
    threads = [threading.Thread(target=poll, args=(n,)) for n in counts]
    for t in threads:
        t.start()
    with calibrated.client() as c:
        assert c.ask("CALW,1,300") == "OK,CALW,1"
    stop.set()
    for t in threads:
        t.join(30)
    assert not errors, errors
    assert all(n[0] > 0 for n in counts)


def test_bad_input_suite_keeps_the_daemon_answering_and_calibrating(calibrated):
    rng = random.Random(11)
    port = calibrated.port
    verbs = ["CAL", "CALW", "POSE", "RESULT", "VERIFY", "FROB", "PING", "STATUS", "", "?"]
    lines = []
    for _ in range(3000):
        verb = rng.choice(verbs)
        args = [rng.choice(["", "0", "-1", "99999", "1e9", "x", "1.5", "FULL", "nan", "1,,2"])
                for _ in range(rng.randint(1, 4))]
        lines.append((verb + "," + ",".join(args)).encode())
    lines += [bytes(rng.randrange(128, 256) for _ in range(rng.randint(1, 40)))
              for _ in range(500)]
    with Client(port) as c:
        for line in lines:
            if line.startswith((b"CAL,", b"CALW,", b"VERIFY,")) and \
                    (line.split(b",")[1:2] == [b"1"]):
                continue  # a well-formed CAL/VERIFY of work object 1 would start a run
            c.send(line + b"\r\n")
            reply = c.read_raw()
            assert reply.startswith((b"OK,", b"ER,", b"(")) and reply.endswith(b"\r\n"), reply
            assert len(reply) < 82
            if line.startswith(b"CAL,") and reply.startswith(b"OK"):
                assert c.ask("ABORT") == "OK,ABORT"
        # random bytes, binary junk and NULs in one go: every reply still one line
        junk = bytes(rng.randrange(256) for _ in range(64 * 1024))
        c.send(junk + b"\r\nPING\r\n")
        while True:
            reply = c.read_raw()
            if reply.startswith(b"OK,PING"):
                break
            assert reply.startswith((b"ER,", b"OK,", b"(")), reply
        # a 1 MB line: one error, then the link still works
        c.send(b"A" * (1 << 20) + b"\r\n")
        assert c.read_raw() == b"ER,?,11,line too long\r\n"
        assert c.ask("PING").startswith("OK,PING")
    for _ in range(50):  # half-open: a partial line, then the client stops sending
        s = socket.create_connection(("127.0.0.1", port))
        s.sendall(b"STAT")
        s.shutdown(socket.SHUT_WR)
        s.close()
    for _ in range(50):  # abrupt: RST in the middle of a request
        s = socket.create_connection(("127.0.0.1", port))
        s.sendall(b"RESULT,1\r\nPOSE,1\r\nSTA")
        s.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
        s.close()
    with calibrated.client() as c:
        assert c.ask("PING").startswith("OK,PING")
        calibrated.wait_status(settled, timeout=60)
        assert c.ask("CALW,1,300") == "OK,CALW,1"
        assert frame_from_result(c.ask("RESULT,1")) is not None
    log = calibrated.log
    assert "rejected input (not ASCII)" in log and "unknown command 'FROB," in log
    assert "Traceback" not in log


# --- lifecycle: sd_notify, signals, config reload, missing devices --------------------------

def test_sd_notify_is_a_no_op_without_a_socket_and_reports_a_dead_one(tmp_path, caplog):
    from wocfd.daemon import sd_notify
    assert sd_notify("READY=1", environ={}) is False
    assert sd_notify("READY=1", environ={"NOTIFY_SOCKET": str(tmp_path / "gone")}) is False
    assert "sd_notify" in caplog.text


def test_watchdog_interval_is_half_of_watchdog_usec_for_this_process():
    from wocfd.daemon import watchdog_interval_s
    assert watchdog_interval_s({"WATCHDOG_USEC": "10000000"}) == 5.0
    assert watchdog_interval_s({"WATCHDOG_USEC": "200000", "WATCHDOG_PID": str(os.getpid())}) \
        == 0.1
    assert watchdog_interval_s({"WATCHDOG_USEC": "200000", "WATCHDOG_PID": "1"}) is None
    assert watchdog_interval_s({}) is None
    assert watchdog_interval_s({"WATCHDOG_USEC": "soon"}) is None


def test_status_line_keeps_the_port_after_long_reasons():
    from wocfd.daemon import STATUS_PART_CHARS, status_text
    reason = "robot not ready: cannot connect to " + ", ".join(f"127.0.0.{i}:30004"
                                                              for i in range(2, 40))
    text = status_text([reason, "camera not ready: /dev/video0: no such device"],
                       "port 127.0.0.1:5020")
    parts = text.split("; ")
    assert parts[0].startswith("robot not ready: cannot connect to 127.0.0.2")
    assert parts[0].endswith("...") and len(parts[0]) == STATUS_PART_CHARS
    assert parts[1:] == ["camera not ready: /dev/video0: no such device", "port 127.0.0.1:5020"]
    assert status_text(["idle"], None) == "idle"


def test_log_lines_carry_journal_priorities_under_systemd(monkeypatch, capsys):
    import logging
    from wocfd.logs import setup_logging
    root = logging.getLogger()
    saved = root.handlers[:], root.level
    try:
        monkeypatch.setenv("JOURNAL_STREAM", "8:1234")
        setup_logging("info")
        logging.getLogger("wocfd.test").warning("two\nlines")
        logging.getLogger("wocfd.test").debug("not shown")
        monkeypatch.delenv("JOURNAL_STREAM")
        setup_logging("info")
        logging.getLogger("wocfd.test").error("plain")
    finally:
        root.handlers[:], _ = saved
        root.setLevel(saved[1])
    lines = capsys.readouterr().err.splitlines()
    assert lines[0] == "<4>wocfd.test: two | lines"
    assert len(lines) == 2 and lines[1].endswith("ERROR wocfd.test: plain")


def notify_socket(tmp_path):
    path = str(tmp_path / "notify.sock")
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(path)
    sock.settimeout(30)
    return sock, path


def receive(sock, want, timeout=30.0):
    """Datagrams until one contains ``want``; returns all of them."""
    got = []
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        sock.settimeout(max(0.01, deadline - time.monotonic()))
        try:
            got.append(sock.recv(4096).decode())
        except TimeoutError:
            break
        if want in got[-1].split("\n"):
            return got
    raise AssertionError(f"no {want!r} in {got}")


def test_sd_notify_ready_watchdog_status_and_stopping(tmp_path):
    sock, path = notify_socket(tmp_path)
    daemon = DaemonProcess(tmp_path, "--sim", env={"NOTIFY_SOCKET": path,
                                                   "WATCHDOG_USEC": "200000"})
    daemon.start()
    try:
        before = receive(sock, "READY=1")
        with daemon.client() as c:  # the port listens by the time READY=1 is sent
            assert c.ask("PING").startswith("OK,PING")
        assert any(m.startswith("STATUS=") and f"port 127.0.0.1:{daemon.port}" in m
                   for m in before)
        t0 = time.monotonic()
        pings = 0
        while time.monotonic() - t0 < 1.5:
            if receive(sock, "WATCHDOG=1", timeout=2.0):
                pings += 1
        assert pings >= 5  # every 100 ms asked; loose bound for a loaded machine
        daemon.signal(signal.SIGTERM)
        receive(sock, "STOPPING=1")
        assert daemon.stop() == 0
    finally:
        daemon.kill()
        sock.close()


def test_sd_notify_abstract_socket_name(tmp_path):
    name = f"wocfd-test-{os.getpid()}"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind("\0" + name)
    daemon = DaemonProcess(tmp_path, "--sim", env={"NOTIFY_SOCKET": "@" + name}).start()
    try:
        receive(sock, "READY=1")
    finally:
        assert daemon.stop() == 0
        sock.close()


def sim_config(tmp_path, **changes):
    scene = default_scene()
    spec = scene.work_object_spec(id=1)
    mapping = {
        "robot": {"driver": "sim", "world": "cell"},
        "camera": {"driver": "sim", "world": "cell"},
        "work_objects": [{
            "id": 1, "name": spec.name, "nominal": pose_to_mapping(spec.nominal_base_T_wobj),
            "points": {p.role: {"name": p.name, "xyz": p.nominal_mm.tolist()}
                       for p in spec.points[:3]}}],
        "state_dir": str(tmp_path / "state"),
        "server": {"terminator": "CRLF"},
    }
    for key, value in changes.items():
        mapping[key] = value
    path = tmp_path / "wocfd.yaml"
    path.write_text(yaml.safe_dump(mapping))
    return path, mapping


def test_sighup_reloads_a_good_config_and_keeps_the_old_one_on_a_bad_one(tmp_path):
    path, mapping = sim_config(tmp_path)
    sock, notify = notify_socket(tmp_path)
    daemon = DaemonProcess(tmp_path, "--config", str(path), env={"NOTIFY_SOCKET": notify})
    daemon.start()
    try:
        receive(sock, "READY=1")
        assert daemon.ask("RESULT,2") == "ER,RESULT,03,no work object 2"
        second = dict(mapping["work_objects"][0], id=2, name="second")
        mapping["work_objects"].append(second)
        mapping["server"]["terminator"] = "LF"
        mapping["state_dir"] = str(tmp_path / "elsewhere")  # takes a restart: kept
        mapping["robot"] = dict(mapping["robot"], settle_s=0.05)  # a new device worker
        path.write_text(yaml.safe_dump(mapping))
        daemon.signal(signal.SIGHUP)
        got = receive(sock, "READY=1")
        assert any(m.startswith("RELOADING=1") for m in got)
        daemon.wait_status(lambda r: r == "OK,STATUS,IDLE" and
                           daemon.log.count("device worker started") == 2, timeout=30,
                           terminator=b"\n")
        with daemon.client(terminator=b"\n") as c:
            assert c.ask("RESULT,2") == "ER,RESULT,06,no result for work object 2"
        path.write_text(yaml.safe_dump(dict(mapping, server={"port": "many"},
                                            work_objects="none")))
        daemon.signal(signal.SIGHUP)
        receive(sock, "READY=1")
        with daemon.client(terminator=b"\n") as c:  # still the good config
            assert c.ask("RESULT,2") == "ER,RESULT,06,no result for work object 2"
            assert c.ask("PING").startswith("OK,PING")
        log = daemon.log
        assert "reload rejected: 2 error(s)" in log
        assert "server.port: must be a whole number" in log and "work_objects:" in log
        assert "reloaded" in log
        assert "state_dir changed; that takes a restart" in log
    finally:
        assert daemon.stop() == 0
        sock.close()


def test_a_bad_config_at_start_exits_78_naming_every_error(tmp_path):
    path, mapping = sim_config(tmp_path, log_level="loud", server={"port": -1})
    daemon = DaemonProcess(tmp_path, "--config", str(path))
    with pytest.raises(RuntimeError, match="exited with 78"):
        daemon.start()
    assert "log_level" in daemon.log and "server.port" in daemon.log


def test_missing_devices_keep_the_daemon_up_and_are_retried(tmp_path):
    scene_file = tmp_path / "arrives-later.yaml"
    block = {"driver": "sim", "world": "late", "scene": str(scene_file)}
    path, _ = sim_config(tmp_path, robot=block, camera=dict(block))
    daemon = DaemonProcess(tmp_path, "--config", str(path)).start()
    try:
        assert daemon.ask("STATUS") == "OK,STATUS,NOTREADY,robot+camera"
        reply = daemon.ask("CAL,1")
        assert reply == "ER,CAL,05,robot+camera not ready"
        assert daemon.ask("PING").startswith("OK,PING")
        time.sleep(1.5)  # a few retries fail first
        scene_file.write_text(Path(default_scene().source).read_text())
        daemon.wait_status(lambda r: r == "OK,STATUS,IDLE", timeout=40, period=0.2)
        assert "robot not ready" in daemon.log and "robot connected" in daemon.log
    finally:
        assert daemon.stop() == 0


def test_an_unreachable_ur_controller_is_reported_not_fatal(tmp_path):
    # nothing listens on 127.0.0.9: the real driver's connect fails at once
    path, _ = sim_config(tmp_path, robot={"driver": "ur_rtde", "host": "127.0.0.9"})
    daemon = DaemonProcess(tmp_path, "--config", str(path)).start()
    try:
        assert daemon.wait_status(lambda r: r == "OK,STATUS,NOTREADY,robot", timeout=30)
        assert daemon.ask("CAL,1") == "ER,CAL,05,robot not ready"
        assert daemon.ask("PING").startswith("OK,PING")
    finally:
        assert daemon.stop() == 0
    assert "robot not ready: cannot connect to the UR controller at 127.0.0.9" in daemon.log


def test_sigterm_during_a_calibration_aborts_records_and_exits_cleanly(tmp_path):
    daemon = DaemonProcess(tmp_path, "--sim", "--state-dir", str(tmp_path / "state")).start()
    try:
        daemon.wait_status(lambda r: r == "OK,STATUS,IDLE", timeout=30)
        with daemon.client() as c:
            assert c.ask("CAL,1") == "OK,CAL,1"
            daemon.wait_status(lambda r: busy(r) and r.split(",")[5] != "0", timeout=60,
                               period=0.01)
            daemon.signal(signal.SIGTERM)
            assert daemon.proc.wait(30) == 0
    finally:
        daemon.kill()
    store = Store(tmp_path / "state")
    record = store.read_audit(store.audit_runs()[-1])
    assert record["outcome"] == "ABORTED" and "SIGTERM" in record["message"], record["message"]
    assert "aborting CAL of work object 1: SIGTERM" in daemon.log
    assert store.current(1) is None


def test_a_killed_daemon_leaves_no_worker_behind(tmp_path):
    daemon = DaemonProcess(tmp_path, "--sim").start()
    daemon.wait_status(lambda r: r == "OK,STATUS,IDLE", timeout=30)
    worker = daemon.worker_pid
    with daemon.client() as c:
        assert c.ask("CAL,1") == "OK,CAL,1"
    daemon.proc.kill()  # the daemon alone: the worker sees its link close
    daemon.kill()
    deadline = time.monotonic() + 20
    while time.monotonic() < deadline:
        try:
            os.kill(worker, 0)
        except ProcessLookupError:
            break
        time.sleep(0.05)
    else:
        os.kill(worker, signal.SIGKILL)
        pytest.fail("the device worker outlived its daemon")
    assert "the daemon went away: stopping" in daemon.log


def stored_results(state):
    """Every frame in the history, as RESULT would report it."""
    return ["OK,RESULT,1," + ",".join(result_fields(h.base_T_wobj))
            for h in Store(state).history(1)]


def test_a_device_worker_that_dies_is_restarted_and_the_port_stays_up(tmp_path):
    daemon = DaemonProcess(tmp_path, "--sim", "--state-dir", str(tmp_path / "state")).start()
    try:
        daemon.wait_status(lambda r: r == "OK,STATUS,IDLE", timeout=30)
        worker = daemon.worker_pid
        with daemon.client() as c:
            assert c.ask("CAL,1") == "OK,CAL,1"
            daemon.wait_status(lambda r: busy(r) and r.split(",")[5] != "0", timeout=30,
                               period=0.01)  # the worker is in the middle of the run
            os.kill(worker, signal.SIGKILL)
            assert daemon.wait_status(settled, timeout=30, period=0.01) == \
                "OK,STATUS,ERROR,CAL,1,99"
            assert c.ask("PING").startswith("OK,PING")
        daemon.wait_status(lambda r: r == "OK,STATUS,ERROR,CAL,1,99" and
                           daemon.log.count("device worker started") == 2, timeout=30)
        with daemon.client() as c:
            assert c.ask("CALW,1,300") == "OK,CALW,1"
    finally:
        assert daemon.stop() == 0
    store = Store(tmp_path / "state")
    first = store.read_audit(store.audit_runs()[0])
    assert first["outcome"] == "INTERRUPTED" and "device worker exited" in first["message"]
    assert "device worker exited with -9; restarting in 1 s" in daemon.log


#: SIGKILL restarts in the suite; the benchmark runs 50 (docs/benchmarks.md)
KILL_RESTARTS = 4


def test_sigkill_during_store_writes_then_restart_finds_every_result(tmp_path):
    rng = random.Random(5)
    state = tmp_path / "state"
    acknowledged = []
    for cycle in range(KILL_RESTARTS):
        daemon = DaemonProcess(tmp_path, "--sim", "--state-dir", str(state),
                               name=f"daemon-{cycle}").start()
        try:
            daemon.wait_status(lambda r: not r.startswith("OK,STATUS,NOTREADY"), timeout=30)
            with daemon.client() as c:
                if acknowledged:  # the last acknowledged result, or one stored after it
                    assert c.ask("RESULT,1") in stored_results(state)
                assert c.ask("CALW,1,300") == "OK,CALW,1"
                acknowledged.append(c.ask("RESULT,1"))
                assert c.ask("CAL,1") == "OK,CAL,1"
                time.sleep(rng.uniform(0.0, 1.5))
        finally:
            daemon.kill_group()
            daemon.kill()
        stored = stored_results(state)
        assert set(acknowledged) <= set(stored)
        assert Store(state).current(1) is not None
    store = Store(state)
    assert [r["outcome"] for r in map(store.read_audit, store.audit_runs())].count("RUNNING") == 0


EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def documented_sessions():
    """(request bytes, expected reply lines) for every ``printf ... | nc`` in the example."""
    text = (EXAMPLES / "netcat-session.md").read_text()
    sessions = []
    lines = text.splitlines()
    for i, line in enumerate(lines):
        match = re.match(r"\$ printf '(.*)' \| nc ", line)
        if not match:
            continue
        request = match.group(1).encode().decode("unicode_escape").encode()
        replies = []
        for reply in lines[i + 1:]:
            if not reply.strip() or reply.startswith(("$", "```")):
                break
            replies.append(reply.split("  <-")[0].rstrip())
        sessions.append((request, replies))
    return sessions


def shape(reply: str) -> str:
    """A reply with what differs from run to run (decimals, progress) blanked."""
    reply = re.sub(r"^OK,STATUS,BUSY,(\w+),(\d+),.*$", r"OK,STATUS,BUSY,\1,\2,...", reply)
    return re.sub(r"-?\d+\.\d+", "N", reply)


def test_the_netcat_session_in_the_examples_is_what_the_daemon_says(tmp_path):
    sessions = documented_sessions()
    assert len(sessions) >= 5
    daemon = DaemonProcess(tmp_path, "--sim").start()
    try:
        daemon.wait_status(lambda r: r == "OK,STATUS,IDLE", timeout=30)
        for request, expected in sessions:
            if request.startswith((b"calibrate", b"get status")):
                continue  # the polling example depends on timing
            got = []
            with daemon.client() as c:
                c.send(request)
                for _ in expected:
                    got.append(c.read_raw().decode().rstrip("\r\n"))
            assert [shape(g) for g in got] == [shape(e) for e in expected], request
            daemon.wait_status(settled, timeout=120)
    finally:
        assert daemon.stop() == 0
