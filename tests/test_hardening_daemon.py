"""The daemon under a full disk (issue 11, item 9), as a subprocess on a real, tiny, full
filesystem: a tmpfs mounted in a private mount namespace (needs root and ``unshare``)."""

import os
import shutil
import signal
import subprocess
import sys
import time

import pytest

from daemonproc import DaemonProcess

needs_mounts = pytest.mark.skipif(
    os.geteuid() != 0 or shutil.which("unshare") is None,
    reason="needs root and unshare for a private tmpfs")

#: inside the daemon's mount namespace: a 1 MiB tmpfs on the state directory holding one
#: stored result, then filled to the last byte
FULL_DISK = r"""
set -e
mount -t tmpfs -o size=1m tmpfs "$STATE"
"$PY" - <<'EOF'
import os, numpy as np
from wocfd.store import Store
Store(os.environ["STATE"]).save_result(1, "w", np.eye(4), "before", camera_calibration_reused=False,
                                       details={})
EOF
dd if=/dev/zero of="$STATE/filler" bs=4k 2>/dev/null || true
exec "$@"
"""


class FullDiskDaemon(DaemonProcess):
    def __init__(self, workdir):
        state = workdir / "state"
        state.mkdir()
        super().__init__(workdir, "--sim", "--state-dir", str(state),
                         env={"STATE": str(state), "PY": sys.executable})
        self.state = state

    def start(self, timeout=60.0):
        real = subprocess.Popen

        def popen(argv, **kw):
            return real(["unshare", "-m", "sh", "-c", FULL_DISK, "sh", *argv], **kw)
        subprocess.Popen = popen
        try:
            return super().start(timeout)
        finally:
            subprocess.Popen = real

    def inside(self, name):
        """A path of the state directory as the daemon sees it (its own mount namespace)."""
        return f"/proc/{self.proc.pid}/root{self.state}/{name}"

    def fill(self):
        subprocess.run(["dd", "if=/dev/zero", f"of={self.inside('filler2')}", "bs=4k"],
                       stderr=subprocess.DEVNULL, check=False)


@needs_mounts
def test_a_full_state_directory_serves_results_reports_the_disk_and_recovers(tmp_path):
    daemon = FullDiskDaemon(tmp_path).start()
    try:
        assert daemon.ask("PING").startswith("OK,PING")
        assert daemon.ask("RESULT,1").startswith("OK,RESULT,1,0.000,0.000,0.000")
        status = daemon.wait_status(lambda r: "NOTREADY" in r and "disk" in r, timeout=30)
        assert daemon.ask("CAL,1").startswith("ER,CAL,05,"), status
        os.unlink(daemon.inside("filler"))
        daemon.wait_status(lambda r: r == "OK,STATUS,IDLE", timeout=40)

        # the worker killed under a run with the disk full again
        assert daemon.ask("CAL,1") == "OK,CAL,1"
        daemon.wait_status(lambda r: r.startswith("OK,STATUS,BUSY"), timeout=10)
        worker = daemon.worker_pid
        os.kill(worker, signal.SIGSTOP)
        daemon.fill()
        os.kill(worker, signal.SIGKILL)
        reply = daemon.wait_status(lambda r: "BUSY" not in r, timeout=15)
        assert reply.startswith(("OK,STATUS,ERROR,CAL,1,99", "OK,STATUS,NOTREADY")), reply
        assert daemon.ask("ABORT") == "OK,ABORT"
        t0 = time.monotonic()
    finally:
        code = daemon.stop(timeout=30)
    assert code == 0 and time.monotonic() - t0 < 8.0, daemon.log[-3000:]
    assert "Traceback" not in daemon.log, daemon.log[-3000:]


def test_sighup_with_an_alias_bomb_or_a_fifo_keeps_the_port_answering(tmp_path):
    from test_daemon import sim_config
    from test_hardening_config import ALIAS_BOMB
    path, _ = sim_config(tmp_path)
    daemon = DaemonProcess(tmp_path, "--config", str(path)).start()
    try:
        for make in (lambda: path.write_text(ALIAS_BOMB), lambda: (path.unlink(),
                                                                  os.mkfifo(path))):
            make()
            daemon.signal(signal.SIGHUP)
            with daemon.client(timeout=3.0) as c:
                for _ in range(5):
                    assert c.ask("PING").startswith("OK,PING")
                    time.sleep(0.1)
        deadline = time.monotonic() + 10
        while daemon.log.count("reload rejected") < 2 and time.monotonic() < deadline:
            time.sleep(0.1)
        assert daemon.log.count("reload rejected") == 2, daemon.log[-2000:]
        assert "alias bomb" in daemon.log and "not a regular file" in daemon.log
    finally:
        assert daemon.stop(timeout=20) == 0


# --- item 16: children import what the parent imported -------------------------------------

SHADOW = "raise ImportError('the shadowing checkout, not the wocfd this daemon runs')\n"


def test_the_worker_imports_the_daemons_wocfd_not_a_checkout_in_the_working_directory(tmp_path):
    """``wocfd serve`` run in a directory holding another ``wocfd/`` (a checkout next to a
    plain ``pip install .``): the worker must not import that one."""
    from cli_helpers import installed_wocfd
    (tmp_path / "wocfd").mkdir()
    (tmp_path / "wocfd" / "__init__.py").write_text(SHADOW)
    log_path = tmp_path / "serve.log"
    with open(log_path, "wb") as log:
        proc = subprocess.Popen([installed_wocfd(), "serve", "--sim", "--port", "0"],
                                cwd=tmp_path, stdin=subprocess.DEVNULL, stdout=log,
                                stderr=log, start_new_session=True)
    try:
        deadline = time.monotonic() + 30
        while "robot connected" not in log_path.read_text() and time.monotonic() < deadline:
            assert proc.poll() is None, log_path.read_text()
            time.sleep(0.1)
        text = log_path.read_text()
        assert "robot connected" in text and "shadowing checkout" not in text, text[-2000:]
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(20)


def test_a_reason_in_the_log_is_never_cut():
    from wocfd.worker import short
    reason = "robot plugin 'sim' failed to import: ModuleNotFoundError: " + "x" * 300
    assert short(RuntimeError(reason + "\nsecond line")) == reason


def test_module_command_children_import_the_parents_wocfd_from_any_directory(tmp_path):
    from wocfd.children import module_command
    (tmp_path / "wocfd").mkdir()
    (tmp_path / "wocfd" / "__init__.py").write_text(SHADOW)
    probe = subprocess.run(module_command("wocfd.children"), cwd=tmp_path, capture_output=True,
                           text=True, timeout=30)
    assert probe.returncode == 0, probe.stderr  # the shadowing package raises on import


# --- item 2: a frozen camera stream shows as NOTREADY,camera -------------------------------

def test_a_frozen_camera_stream_is_notready_camera_and_recovers(tmp_path):
    import numpy as np
    from test_daemon import sim_config
    from wocfd.sim.stream import start_stream
    image = np.full((480, 640), 200, np.uint8)
    stream = start_stream(lambda: image, fps=20.0)
    path, _ = sim_config(tmp_path, camera={"driver": "stream", "url": stream.url,
                                           "read_timeout_s": 1.0, "open_timeout_s": 1.0})
    daemon = DaemonProcess(tmp_path, "--config", str(path)).start()
    try:
        daemon.wait_status(lambda r: r == "OK,STATUS,IDLE", timeout=30)
        stream.freeze()
        daemon.wait_status(lambda r: r == "OK,STATUS,NOTREADY,camera", timeout=15)
        stream.resume()
        daemon.wait_status(lambda r: r == "OK,STATUS,IDLE", timeout=30)
    finally:
        stream.close()
        assert daemon.stop(timeout=20) == 0


# --- item 1: a UR that was lost is reconnected by itself -------------------------------------

UR_HOST = "127.0.0.47"


def test_a_lost_stopped_or_restarted_ur_is_reconnected_by_itself(tmp_path):
    from test_daemon import sim_config
    from wocfd.sim.ur.control import UrEmulatorProcess
    emulator = UrEmulatorProcess(UR_HOST)
    path, _ = sim_config(tmp_path, robot={"driver": "ur_rtde", "host": UR_HOST})
    daemon = DaemonProcess(tmp_path, "--config", str(path)).start()
    try:
        ready = lambda r: r == "OK,STATUS,IDLE"  # noqa: E731
        daemon.wait_status(ready, timeout=60)
        for fault in ("controller_lost", "emergency_stop"):
            emulator.control.fault(fault, True)
            daemon.wait_status(lambda r: r == "OK,STATUS,NOTREADY,robot", timeout=20)
            emulator.control.reset()
            daemon.wait_status(ready, timeout=45)
        emulator.proc.kill()  # killed and started again on the same address
        emulator.close()
        daemon.wait_status(lambda r: r == "OK,STATUS,NOTREADY,robot", timeout=20)
        emulator = UrEmulatorProcess(UR_HOST)
        daemon.wait_status(ready, timeout=45)
    finally:
        emulator.close()
        assert daemon.stop(timeout=30) == 0
