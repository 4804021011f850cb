"""A child process for tests and benchmarks (an emulator, a sim cell, a daemon): started so that
it imports the ``wocfd`` this process imports (:func:`wocfd.children.module_command`), waited
for until it says it is ready, stopped with SIGTERM and, if that is ignored, killed."""

from __future__ import annotations

import signal
import subprocess
import time
from collections.abc import Callable, Sequence
from typing import IO, Any

from wocfd.children import module_command

#: how often :meth:`ChildProcess.wait_ready` asks
POLL_S = 0.05


class ChildProcess:
    """``argv`` running with stdin closed; ``stdout``/``stderr`` as for :class:`subprocess.Popen`
    (pipes by default, text mode). A context manager: leaving it stops the child."""

    def __init__(self, argv: Sequence[str], *, stdout: int | IO[Any] | None = subprocess.PIPE,
                 stderr: int | IO[Any] | None = subprocess.PIPE, env: dict[str, str] | None = None,
                 cwd: str | None = None, new_session: bool = False):
        self.proc = subprocess.Popen(list(argv), stdin=subprocess.DEVNULL, stdout=stdout,
                                     stderr=stderr, env=env, cwd=cwd, text=True,
                                     start_new_session=new_session)
        self.rest = ""

    @classmethod
    def module(cls, module: str, *args: str, **popen: Any) -> ChildProcess:
        """``python -m module args`` that imports what this process imports."""
        return cls(module_command(module, *args), **popen)

    @property
    def pid(self) -> int:
        return self.proc.pid

    def running(self) -> bool:
        return self.proc.poll() is None

    def wait_ready(self, ready: Callable[[], bool], timeout_s: float, what: str,
                   output: Callable[[], str] | None = None) -> None:
        """Call ``ready()`` until it returns true. If the child exits first, or ``timeout_s``
        passes, stop it and raise :class:`RuntimeError` with ``output()`` (default: what it
        wrote to a piped stderr)."""
        deadline = time.monotonic() + timeout_s
        while not ready():
            if not self.running():
                code = self.proc.returncode
                text = (output or self.stderr_text)()
                self.stop()
                raise RuntimeError(f"{what} exited with {code}: {text}")
            if time.monotonic() > deadline:
                self.stop()
                text = (output or self.stderr_text)()
                raise RuntimeError(f"{what} did not start within {timeout_s:.0f} s: {text}")
            time.sleep(POLL_S)

    def stderr_text(self) -> str:
        """What an exited child wrote to a piped stderr ("" while it runs)."""
        stream = self.proc.stderr
        if stream is None or stream.closed or self.running():
            return ""          # reading a live child's pipe could block
        return stream.read()

    def stop(self, sig: int = signal.SIGTERM, timeout_s: float = 10.0) -> int:
        """Send ``sig`` (if it still runs), wait ``timeout_s`` for it to exit, else kill it;
        keep what is left on a piped stdout in :attr:`rest`; close the pipes; return the exit
        code (negative: the signal that ended it)."""
        if self.running():
            self.proc.send_signal(sig)
            try:
                self.proc.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=10.0)
        if self.proc.stdout is not None and not self.proc.stdout.closed:
            self.rest = self.proc.stdout.read()
        for stream in (self.proc.stdout, self.proc.stderr):
            if stream is not None and not stream.closed:
                stream.close()
        return self.proc.returncode

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.stop()
