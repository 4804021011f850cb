"""Run ``wocfd serve`` as a subprocess on an ephemeral loopback port, and talk to it."""

from __future__ import annotations

import os
import re
import signal
import socket
import subprocess
import time
from pathlib import Path

from wocfd.sim.process import ChildProcess

LISTENING = re.compile(r"listening on 127\.0\.0\.1:(\d+)")
WEB = re.compile(r"web page on http://127\.0\.0\.1:(\d+)/")


class Client:
    """A blocking command-port client: one request line, one reply line."""

    def __init__(self, port: int, timeout: float = 30.0, terminator: bytes = b"\r\n",
                 source: str = "127.0.0.1"):
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=timeout,
                                             source_address=(source, 0))
        self.terminator = terminator
        self._buf = b""

    def send(self, data: bytes) -> None:
        self.sock.sendall(data)

    def read_raw(self, terminator: bytes | None = None) -> bytes:
        """One reply line including its terminator."""
        end = terminator or self.terminator
        while end not in self._buf:
            chunk = self.sock.recv(4096)
            if not chunk:
                raise ConnectionError(f"connection closed; buffered {self._buf!r}")
            self._buf += chunk
        i = self._buf.index(end) + len(end)
        line, self._buf = self._buf[:i], self._buf[i:]
        return line

    def ask(self, line: str) -> str:
        self.send(line.encode("ascii") + b"\r\n")
        return self.read_raw()[:-len(self.terminator)].decode("ascii")

    def close(self) -> None:
        self.sock.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class DaemonProcess:
    """``python -m wocfd serve ... --port 0`` (importing the ``wocfd`` the tests import); its
    output goes to ``log_path``."""

    def __init__(self, workdir: Path, *serve_args: str, env: dict[str, str] | None = None,
                 log_level: str = "info", name: str = "daemon"):
        self.workdir = Path(workdir)
        self.log_path = self.workdir / f"{name}.log"
        self.serve_args = serve_args
        self.env = {**os.environ, **(env or {})}
        self.log_level = log_level
        self.proc: subprocess.Popen | None = None
        self.port = 0
        self.web_port = 0

    def start(self, timeout: float = 60.0) -> DaemonProcess:
        self._log = open(self.log_path, "ab")  # noqa: SIM115 (closed in stop())
        self._offset = self.log_path.stat().st_size
        self._listening_at: float | None = None
        self.child = ChildProcess.module(
            "wocfd", "--log-level", self.log_level, "serve", "--web-port", "0",
            *self.serve_args, "--bind", "127.0.0.1", "--port", "0",
            stdout=self._log, stderr=self._log, env=self.env,
            new_session=True)  # its own process group: the daemon and its worker
        self.proc = self.child.proc
        try:
            self.child.wait_ready(self._listening, timeout, "wocfd serve",
                                  output=self._new_log)
        except RuntimeError:
            self._log.close()
            raise
        return self

    def _new_log(self) -> str:
        return self.log_path.read_bytes()[self._offset:].decode(errors="replace")

    def _listening(self) -> bool:
        """Both ports read from the log: the web page starts right after the command port (its
        imports take a few seconds on a loaded machine), unless it is switched off."""
        text = self._new_log()
        match = LISTENING.search(text)
        if not match:
            return False
        self.port = int(match.group(1))
        if self._listening_at is None:
            self._listening_at = time.monotonic()
        web = WEB.search(text)
        if web or "--no-web" in self.serve_args or time.monotonic() - self._listening_at > 30.0:
            self.web_port = int(web.group(1)) if web else 0
            return True
        return False

    @property
    def log(self) -> str:
        return self.log_path.read_text(errors="replace")

    def client(self, **kw) -> Client:
        return Client(self.port, **kw)

    def ask(self, line: str) -> str:
        with self.client() as c:
            return c.ask(line)

    def signal(self, sig: int) -> None:
        self.proc.send_signal(sig)

    def stop(self, timeout: float = 30.0) -> int:
        """SIGTERM, then SIGKILL after ``timeout``; the exit code."""
        try:
            return self.child.stop(signal.SIGTERM, timeout)
        finally:
            self._log.close()

    @property
    def worker_pid(self) -> int | None:
        """The pid of the newest device worker, from the log."""
        pids = re.findall(r"device worker started \(pid (\d+)\)", self.log)
        return int(pids[-1]) if pids else None

    def kill_group(self) -> None:
        """SIGKILL to the daemon and its worker at once, like a power cut or systemd's
        final kill: nobody gets to finish a write."""
        if self.proc is not None and self.proc.poll() is None:
            worker = self.worker_pid  # in a session of its own (wocfd/daemon.py)
            os.killpg(self.proc.pid, signal.SIGKILL)
            if worker is not None:
                try:
                    os.kill(worker, signal.SIGKILL)
                except ProcessLookupError:
                    pass
            self.proc.wait(10)

    def kill(self) -> None:
        if self.proc is not None:
            self.child.stop(signal.SIGKILL)
        self._log.close()

    def wait_status(self, predicate, timeout: float = 60.0, period: float = 0.05,
                    terminator: bytes = b"\r\n") -> str:
        """Poll STATUS until ``predicate(reply)``; returns that reply."""
        deadline = time.monotonic() + timeout
        reply = ""
        with self.client(terminator=terminator) as c:
            while time.monotonic() < deadline:
                reply = c.ask("STATUS")
                if predicate(reply):
                    return reply
                time.sleep(period)
        raise TimeoutError(f"STATUS never matched; last {reply!r}")
