"""``wocfd serve``: the wiring of config, store, device worker and command port.

Two processes. This one runs one asyncio event loop: the command port, signals, sd_notify, the
watchdog, the store's reads (RESULT, POSE) and the supervision of the device worker
(:mod:`wocfd.worker`), a child process that owns the robot, the camera and the calibration
engine and writes results and audit records. Nothing here blocks on a device or computes a
calibration, so PING, STATUS and ABORT are answered at once; a worker that dies is restarted
with back-off while the port stays up.
"""

from __future__ import annotations

import asyncio
import dataclasses
import gc
import logging
import os
import signal
import socket
import subprocess
import threading
import time
from collections.abc import Collection
from dataclasses import dataclass
from multiprocessing.connection import Connection

from . import __version__
from .children import module_command
from .config import Config, read_config
from .errors import CommandError, ConfigError, ErrorCode, StoreError
from .faces import Face, start_faces, stop_faces
from .server import CommandProcessor, CommandServer, JobView, Status
from .store import Store, StoredResult, camera_identity

log = logging.getLogger(__name__)


#: restart back-off of a device worker that died: first after the first value, doubling
RESTART_FIRST_S = 1.0
RESTART_MAX_S = 30.0
#: how long a stop waits for a running calibration to end after the abort
STOP_TIMEOUT_S = 10.0
#: how long a stop waits for the worker to close the devices and exit
WORKER_EXIT_S = 5.0
#: how often an unwritable state directory (disk full, read-only) is tried again
DISK_RETRY_S = 5.0


# --- sd_notify -------------------------------------------------------------------------------

def sd_notify(message: str, environ: dict[str, str] | None = None) -> bool:
    """Send ``message`` (``READY=1``, ``STATUS=...``) to systemd; a no-op without
    ``$NOTIFY_SOCKET``. Returns whether it was sent."""
    address = (os.environ if environ is None else environ).get("NOTIFY_SOCKET", "")
    if not address:
        return False
    if address[0] == "@":  # abstract namespace
        address = "\0" + address[1:]
    try:
        with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC) as sock:
            sock.connect(address)
            sock.sendall(message.encode("utf-8", "replace"))
        return True
    except OSError as err:
        log.warning("sd_notify to %r failed: %s", address, err)
        return False


#: one part of the STATUS= line (a device's reason can be a long path or address list; the log
#: has it whole) is cut to this many characters, so the parts after it still show
STATUS_PART_CHARS = 120


def status_text(parts: list[str], port: str | None) -> str:
    """The STATUS= line: each part cut to :data:`STATUS_PART_CHARS`, the port always last."""
    short = [p if len(p) <= STATUS_PART_CHARS else p[:STATUS_PART_CHARS - 3] + "..."
             for p in parts]
    return "; ".join(short + ([port] if port else []))


def watchdog_interval_s(environ: dict[str, str] | None = None) -> float | None:
    """Half of ``WatchdogSec=`` (systemd passes ``WATCHDOG_USEC``), or None when not asked."""
    env = os.environ if environ is None else environ
    try:
        usec = int(env.get("WATCHDOG_USEC", "0"))
        pid = int(env.get("WATCHDOG_PID", str(os.getpid())))
    except ValueError:
        return None
    if usec <= 0 or pid != os.getpid():
        return None
    return usec / 2e6


# --- jobs and the worker ---------------------------------------------------------------------

@dataclass(eq=False)
class Job(JobView):
    """A CAL or VERIFY run as this process sees it; the worker reports ``percent``/``step``."""

    run_id: str = ""
    full: bool = False
    percent: int = 0
    step: str = ""
    aborting: bool = False


class WorkerProcess:
    """The handle on one device worker process (``python -m wocfd.worker FD``)."""

    def __init__(self, config: Config, log_level: str, on_message):
        self.config = config
        self.log_level = log_level
        self.on_message = on_message
        self.proc: subprocess.Popen | None = None
        self.conn: Connection | None = None
        self.exited: asyncio.Future | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._reaping = False

    @property
    def alive(self) -> bool:
        return self.exited is not None and not self.exited.done()

    def start(self) -> None:
        self._loop = asyncio.get_running_loop()
        ours, theirs = socket.socketpair()
        try:
            # Its own session, so its own scheduling group (Linux autogroup): in one group the
            # worker's busy core set the group's weight on every CPU, and the event loop, a
            # few per cent of a core, got almost no share against another program's (a
            # browser's) group, so STATUS waited for a CPU (docs/benchmarks.md, "Web page").
            # It ignores SIGINT/SIGTERM anyway; it exits when the daemon's connection closes.
            self.proc = subprocess.Popen(
                module_command("wocfd.worker", str(theirs.fileno())),
                pass_fds=(theirs.fileno(),), stdin=subprocess.DEVNULL, start_new_session=True)
        finally:
            theirs.close()
        self.conn = Connection(ours.detach())
        self.exited = self._loop.create_future()
        self.conn.send(("init", {"config": self.config, "log_level": self.log_level}))
        threading.Thread(target=self._read, name="from-worker", daemon=True).start()
        log.info("device worker started (pid %d)", self.proc.pid)

    def send(self, kind: str, body) -> bool:
        if not self.alive:
            return False
        try:
            self.conn.send((kind, body))
            return True
        except OSError:  # the worker is gone: wake the reader, which closes the connection
            try:
                with socket.socket(fileno=os.dup(self.conn.fileno())) as sock:
                    sock.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
            return False

    def _read(self) -> None:
        """The worker's messages, read in a thread and handed to the event loop in order. A
        large message (a live-view frame) can arrive in pieces; a blocking read of it on the
        event loop would hold up every STATUS meanwhile (docs/benchmarks.md, "Web page")."""
        try:
            while True:
                message = self.conn.recv()
                self._loop.call_soon_threadsafe(self._handle, *message)
        except (EOFError, OSError):
            pass
        finally:
            self.conn.close()  # only this thread closes it
            try:
                self._loop.call_soon_threadsafe(self._lost)
            except RuntimeError:  # the event loop is already closed
                pass

    def _handle(self, kind: str, body) -> None:
        try:
            self.on_message(kind, body)
        except Exception:  # a bug here must not cut the daemon off from its worker
            log.exception("handling %r from the device worker", kind)

    def _lost(self) -> None:
        if not self._reaping and self.exited is not None and not self.exited.done():
            self._reaping = True
            self._loop.run_in_executor(None, self._reap)

    def _reap(self) -> None:
        code = self.proc.wait()
        self._loop.call_soon_threadsafe(
            lambda: self.exited.done() or self.exited.set_result(code))

    async def stop(self) -> None:
        """Ask the worker to close the devices and exit; kill it when it does not."""
        if not self.alive:
            return
        self.send("shutdown", None)
        try:
            await asyncio.wait_for(asyncio.shield(self.exited), WORKER_EXIT_S)
        except asyncio.TimeoutError:
            log.error("device worker did not exit within %.0f s: killing it", WORKER_EXIT_S)
            self.proc.kill()
            await self.exited


# --- the daemon ------------------------------------------------------------------------------

class Daemon:
    """The running service; implements :class:`wocfd.server.Backend`.

    :param config: validated configuration
    :param config_path: file SIGHUP re-reads (None: nothing to reload)
    :param cli_log_level: a ``--log-level`` given on the command line (wins over the config)
    :param overrides: applies ``--bind``/``--port``/``--state-dir`` to a (re)loaded config
    """

    def __init__(self, config: Config, *, config_path: str | None = None,
                 cli_log_level: str | None = None, overrides=None):
        self.config = config
        self.config_path = config_path
        self.cli_log_level = cli_log_level
        #: command-line settings that win over the file, also after a reload
        self.overrides = overrides or (lambda cfg: cfg)
        #: why the state directory cannot be written ("" when it can): the daemon still serves
        #: what it can (PING, STATUS, RESULT, POSE), reports ``disk`` and retries
        self.disk_error = ""
        store_options = dict(keep_runs=config.audit.keep_runs, keep_days=config.audit.keep_days,
                             images=config.audit.images)
        try:
            self.store = Store(config.state_dir, **store_options)
        except StoreError as err:
            self.store = Store(config.state_dir, **store_options, probe=False,
                               housekeeping=False)  # still raises when there is no directory
            self.disk_error = str(err)
            log.error("%s; serving stored results, retrying every %.0f s", err, DISK_RETRY_S)
        self._disk_checked = asyncio.Event()
        self.robot_error = "device worker starting"
        self.camera_error = "device worker starting"
        self.worker: WorkerProcess | None = None
        self._restart_worker = False   # restart once the running job has ended
        self._planned_restart = False  # the next worker exit was asked for: no back-off
        self._job: Job | None = None
        self._last: Job | None = None
        self._stopping = False
        self._stop_event: asyncio.Event | None = None
        self._stop_reason = ""
        self._status_text = ""
        self.server: CommandServer | None = None
        self.faces: list[Face] = []
        self.exit_code = 0
        #: called with (kind, body) for every worker message and ("job_finished", job)
        self.listeners: list = []
        self.web = None  # wocfd.web.WebFace, when config.web.enabled

    @property
    def log_level(self) -> str:
        return self.cli_log_level or self.config.log_level

    # Backend ---------------------------------------------------------------------------------
    @property
    def verify_timeout_s(self) -> float:
        return self.config.verify.timeout_s

    def work_object_ids(self) -> Collection[int]:
        return self.config.work_objects.keys()

    def missing(self) -> tuple[str, ...]:
        return tuple(name for name, error in (("robot", self.robot_error),
                                              ("camera", self.camera_error),
                                              ("disk", self.disk_error)) if error)

    def status(self) -> Status:
        job = self._job
        if job is not None:
            return Status("BUSY", job.verb, job.wobj, job.percent, job.step)
        missing = self.missing()
        if missing:
            return Status("NOTREADY", missing=missing)
        if self._last is not None:
            if self._last.code is None:
                return Status("DONE", self._last.verb, self._last.wobj)
            return Status("ERROR", self._last.verb, self._last.wobj, code=self._last.code)
        return Status("IDLE")

    def current_result(self, wobj: int) -> StoredResult | None:
        return self.store.current(wobj)

    def _cached_camera_calibration(self, *, required: bool):
        """The camera calibration cached for this robot and camera, the one place a run's
        preconditions on it are checked (the worker runs with what it is sent).

        :raises CommandError: ``required`` (VERIFY) and none is cached (06)
        :raises StoreError: ``required`` and the cache is unreadable; without ``required`` that
            is logged and the run calibrates the camera afresh
        """
        identity = camera_identity(dict(self.config.robot), dict(self.config.camera))
        try:
            cached = self.store.camera_calibration(identity)
        except StoreError as err:
            if required:
                raise
            log.error("ignoring the cached camera calibration: %s", err)
            return None
        if cached is None and required:
            raise CommandError(ErrorCode.NO_RESULT, "no camera calibration cached; run CAL first")
        return cached

    @property
    def last_job(self) -> Job | None:
        """The last finished run (for the faces: its code, VERIFY's drift and verdict)."""
        return self._last

    def start_job(self, verb: str, wobj: int, *, full: bool, origin: str = "command port") -> Job:
        if self._stopping:
            raise CommandError(ErrorCode.NOT_READY, "shutting down")
        if self._job is not None:
            raise CommandError(ErrorCode.BUSY,
                               f"busy: {self._job.verb} of work object {self._job.wobj}")
        missing = self.missing()
        if missing or self.worker is None or not self.worker.alive:
            # the reasons are long (paths, addresses): the log and STATUS= have them
            raise CommandError(ErrorCode.NOT_READY,
                               f"{'+'.join(missing or ('robot', 'camera'))} not ready")
        config = self.config
        stored = None
        if verb == "VERIFY":
            stored = self.store.current(wobj)
            if stored is None:
                raise CommandError(ErrorCode.NO_RESULT,
                                   f"no result for work object {wobj} to verify")
        # VERIFY needs the cached camera calibration; CAL reuses it unless FULL
        cached = (None if verb == "CAL" and full
                  else self._cached_camera_calibration(required=verb == "VERIFY"))
        job = Job(verb=verb, wobj=wobj, full=full, run_id=self.store.new_run_id(verb, wobj))
        sent = self.worker.send("job", {
            "run_id": job.run_id, "verb": verb, "wobj": wobj, "full": full, "config": config,
            "camera_calibration": cached,
            "stored_base_T_wobj": None if stored is None else stored.base_T_wobj,
            "stored_run_id": "" if stored is None else stored.run_id, "origin": origin})
        if not sent:
            raise CommandError(ErrorCode.NOT_READY, "device worker not running")
        self._job = job
        log.info("%s work object %d started from the %s (run %s%s)", verb, wobj, origin,
                 job.run_id, ", full recalibration" if full else "")
        self._update_status()
        return job

    def abort(self, reason: str) -> bool:
        job = self._job
        if job is None:
            log.info("abort (%s): nothing running", reason)
            return False
        if not job.aborting:
            log.warning("aborting %s of work object %d: %s", job.verb, job.wobj, reason)
            job.aborting = True
            if self.worker is not None:
                self.worker.send("abort", {"run_id": job.run_id, "reason": reason})
        return True

    def request_frame(self) -> bool:
        """Ask the device worker for one live-view frame (it rate-limits and never moves the
        robot); it arrives as a ``frame`` message to the listeners."""
        return self.worker is not None and self.worker.send("preview", None)

    def _tell(self, kind: str, body) -> None:
        for listener in list(self.listeners):
            try:
                listener(kind, body)
            except Exception:  # a listener's bug must not cut the daemon off from its worker
                log.exception("listener of %r", kind)

    # messages from the worker ----------------------------------------------------------------
    def _on_worker_message(self, kind: str, body: dict) -> None:
        self._tell(kind, body)
        if kind == "devices":
            self.robot_error = body["robot_error"]
            self.camera_error = body["camera_error"]
        elif kind == "progress":
            job = self._job
            if job is not None and job.run_id == body["run_id"]:
                job.percent, job.step = body["percent"], body["step"]
        elif kind == "finished":
            job = self._job
            if job is not None and job.run_id == body["run_id"]:
                job.code = body["code"]
                job.message = body["message"]
                job.drift_mm = body.get("drift_mm", 0.0)
                job.drift_deg = body.get("drift_deg", 0.0)
                job.passed = bool(body.get("passed", False))
                self._job_finished(job)
        self._update_status()

    def _job_finished(self, job: Job) -> None:
        self._job = None
        self._last = job
        job.done.set()
        self._tell("job_finished", job)
        if job.code is None:
            log.info("%s work object %d finished", job.verb, job.wobj)
        else:
            log.error("%s of work object %d failed (%s %s): %s", job.verb, job.wobj, job.code,
                      job.code.text, job.message)
        if job.code == ErrorCode.STORE_UNREADABLE:  # the state directory may be full: look
            self._disk_checked.set()
        if self._restart_worker and self.worker is not None:
            self.worker.send("shutdown", None)  # the supervisor starts the new one
        self._update_status()

    async def _watch_disk(self) -> None:
        """Probe the state directory when a write failed (and at start); while it cannot be
        written, report ``disk`` and probe again every ``DISK_RETRY_S``."""
        while True:
            await self._disk_checked.wait()
            self._disk_checked.clear()
            problem = await asyncio.to_thread(self.store.write_problem)
            if problem and not self.disk_error:
                log.error("state directory %s: %s; retrying every %.0f s",
                          self.store.root, problem, DISK_RETRY_S)
            self.disk_error = f"state directory: {problem}" if problem else ""
            if not problem:
                try:
                    await asyncio.to_thread(self.store.housekeeping)
                except (OSError, StoreError) as err:
                    log.error("state directory housekeeping: %s", err)
                    self.disk_error = f"state directory: {err}"
                if not self.disk_error:
                    log.info("state directory %s writable", self.store.root)
            self._update_status()
            if self.disk_error:
                await asyncio.sleep(DISK_RETRY_S)
                self._disk_checked.set()

    async def _supervise(self) -> None:
        """Keep one device worker running, whatever goes wrong in the supervision itself (a
        silent end of this task would leave STATUS BUSY for ever)."""
        while not self._stopping:
            try:
                await self._supervise_workers()
            except Exception:
                log.exception("device worker supervision failed; resuming")
                job = self._job
                if job is not None and (self.worker is None or not self.worker.alive):
                    job.code = ErrorCode.INTERNAL
                    job.message = "device worker lost during the run"
                    self._job_finished(job)
                await asyncio.sleep(RESTART_FIRST_S)

    async def _supervise_workers(self) -> None:
        """Keep one device worker running; restart a dead one with back-off."""
        delay = RESTART_FIRST_S
        while not self._stopping:
            self.robot_error = self.camera_error = "device worker starting"
            worker = WorkerProcess(self.config, self.log_level, self._on_worker_message)
            self.worker = worker
            self._restart_worker = False
            started = time.monotonic()
            try:
                worker.start()
            except OSError as err:
                log.error("cannot start the device worker: %s", err)
                code = None
            else:
                code = await worker.exited
            job = self._job
            if job is not None:  # it died under a run: say so, on the port and in the record
                job.code = ErrorCode.INTERNAL
                job.message = f"device worker exited ({code}) during the run"
                try:  # a full disk must not stop the supervision (STATUS BUSY for ever)
                    self.store.mark_interrupted(job.run_id, job.message)
                except (OSError, StoreError) as err:
                    log.error("audit record of run %s: %s", job.run_id, err)
                    self._disk_checked.set()
                self._job_finished(job)
            self.robot_error = self.camera_error = "device worker not running"
            self._update_status()
            if code != 0:  # it may have died in the middle of a write
                try:
                    self.store.housekeeping()
                except (OSError, StoreError) as err:
                    log.error("state directory housekeeping: %s", err)
                    self._disk_checked.set()
            if self._stopping:
                break
            if self._planned_restart:
                self._planned_restart = False
                delay = RESTART_FIRST_S
                continue
            if time.monotonic() - started > 60.0:
                delay = RESTART_FIRST_S
            log.error("device worker exited with %s; restarting in %.0f s", code, delay)
            try:
                await asyncio.wait_for(self._stop_event.wait(), delay)
            except asyncio.TimeoutError:
                pass
            delay = min(delay * 2.0, RESTART_MAX_S)

    def _request_worker_restart(self) -> None:
        """New device settings: a fresh worker, now or after the running job."""
        self._planned_restart = True
        if self._job is None:
            if self.worker is not None:
                self.worker.send("shutdown", None)
        else:
            self._restart_worker = True

    # status for systemd ----------------------------------------------------------------------
    def status_line(self) -> str:
        job = self._job
        parts = []
        if job is not None:
            parts.append(f"{'calibrating' if job.verb == 'CAL' else 'verifying'} work object "
                         f"{job.wobj} ({job.percent}%{', ' + job.step if job.step else ''})")
        errors = {"robot": self.robot_error, "camera": self.camera_error,
                  "disk": self.disk_error}
        for name in self.missing():
            parts.append(f"{name} not ready: {errors[name]}")
        if not parts:
            last = self._last
            if last is None:
                parts.append("idle")
            elif last.code is None:
                parts.append(f"idle; last {last.verb} of work object {last.wobj} done")
            else:
                parts.append(f"idle; last {last.verb} of work object {last.wobj} failed "
                             f"({last.code})")
        port = None
        if self.server is not None and self.server.listening:
            host, number = self.server.address
            port = f"port {host}:{number}"
        return status_text(parts, port)

    def _update_status(self) -> None:
        text = self.status_line()
        if text != self._status_text:
            self._status_text = text
            sd_notify(f"STATUS={text}")

    # reload ----------------------------------------------------------------------------------
    def _on_sighup(self) -> None:
        """SIGHUP: reload in a task, one at a time (a second SIGHUP during a reload waits)."""
        self._reloads = getattr(self, "_reloads", 0) + 1
        if self._reloads == 1:
            asyncio.get_running_loop().create_task(self._reload_queued(), name="reload")

    async def _reload_queued(self) -> None:
        try:
            while self._reloads:
                await self.reload()
                self._reloads -= 1
        finally:
            self._reloads = 0

    @staticmethod
    def _read_config(path: str):
        """``(errors, config)`` of ``path``: parsed in a thread, never on the event loop."""
        config, errors = read_config(path)
        return errors, config

    async def reload(self) -> bool:
        """Re-read the config file (SIGHUP). A bad file is rejected and the old one stays.
        The file is read and validated off the event loop (with the config limits), so the
        port and the watchdog keep running whatever the file holds."""
        if self.config_path is None:
            log.warning("SIGHUP: no config file to reload (sim mode)")
            return False
        now_us = time.clock_gettime_ns(time.CLOCK_MONOTONIC) // 1000
        sd_notify(f"RELOADING=1\nMONOTONIC_USEC={now_us}")
        try:
            errors, loaded = await asyncio.to_thread(self._read_config, self.config_path)
            if errors:
                for err in errors:
                    log.error("reload: %s", err)
                log.error("reload rejected: %d error(s) in %s; the running configuration stays",
                          len(errors), self.config_path)
                return False
            new = self.overrides(loaded)
            old = self.config
            kept = []
            if (new.server.bind, new.server.port) != (old.server.bind, old.server.port):
                kept.append(f"server.bind/port ({old.server.bind}:{old.server.port})")
            if new.state_dir != old.state_dir:
                kept.append(f"state_dir ({old.state_dir})")
            if new.web != old.web:
                kept.append("web (as started)")
            kept += [f"{face} (as started)" for face in ("plc", "opcua")
                     if getattr(new, face) != getattr(old, face)]
            new = new.replace(server=dataclasses.replace(new.server, bind=old.server.bind,
                                                         port=old.server.port),
                              state_dir=old.state_dir, web=old.web, plc=old.plc,
                              opcua=old.opcua)
            if kept:
                log.warning("reload: %s changed; that takes a restart, keeping %s",
                            ", ".join(k.split(" ")[0] for k in kept), ", ".join(kept))
            devices_changed = (dict(new.robot), dict(new.camera), new.safety) != \
                (dict(old.robot), dict(old.camera), old.safety)
            self.config = new
            self.store.keep_runs = new.audit.keep_runs
            self.store.keep_days = new.audit.keep_days
            self.store.images = new.audit.images
            if self.server is not None:
                self.server.reconfigure(networks=new.server.networks,
                                        terminator=new.server.terminator_bytes,
                                        max_clients=new.server.max_clients,
                                        max_clients_per_address=new.server.max_clients_per_address)
            if self.cli_log_level is None:
                logging.getLogger().setLevel(new.log_level.upper())
                if self.worker is not None:
                    self.worker.send("log_level", new.log_level)
            if devices_changed:
                log.info("reload: robot, camera or safety settings changed; reconnecting%s",
                         " after the running job" if self._job else "")
                self._request_worker_restart()
            log.info("reloaded %s (%d work objects)", self.config_path, len(new.work_objects))
            return True
        except (ConfigError, OSError) as err:
            log.error("reload rejected: %s; the running configuration stays", err)
            return False
        finally:
            sd_notify("READY=1")
            self._update_status()

    # lifecycle -------------------------------------------------------------------------------
    def request_stop(self, reason: str) -> None:
        if self._stop_event is not None and not self._stop_event.is_set():
            log.info("stopping: %s", reason)
            self._stop_reason = reason
            self._stop_event.set()

    async def run(self) -> int:
        """Serve until SIGTERM/SIGINT. Returns the exit code."""
        self._stop_event = asyncio.Event()
        loop = asyncio.get_running_loop()
        cfg = self.config.server
        self.server = CommandServer(CommandProcessor(self), bind=cfg.bind, port=cfg.port,
                                    networks=cfg.networks, terminator=cfg.terminator_bytes,
                                    max_clients=cfg.max_clients,
                                    max_clients_per_address=cfg.max_clients_per_address)
        for sig, reason in ((signal.SIGTERM, "SIGTERM"), (signal.SIGINT, "SIGINT")):
            loop.add_signal_handler(sig, self.request_stop, reason)
        loop.add_signal_handler(signal.SIGHUP, self._on_sighup)
        tasks = []
        try:
            await self.server.start()
            host, port = self.server.address
            log.info("wocfd %s listening on %s:%d (state in %s)", __version__, host, port,
                     self.config.state_dir)
            tasks.append(asyncio.create_task(self._supervise(), name="worker"))
            tasks.append(asyncio.create_task(self._watch_disk(), name="disk"))
            if self.disk_error:
                self._disk_checked.set()
            await asyncio.sleep(0)  # the worker starts first: the web page takes a while to import
            if self.config.web.enabled:
                from .web import WebFace
                self.web = WebFace(self)
                try:
                    await self.web.start()
                except OSError as err:  # the cell runs on without its page
                    log.error("web page not started on %s:%d: %s; the command port runs on",
                              self.config.web.bind, self.config.web.port, err)
                    self.web = None
            self.faces = await start_faces(self)
            # What start-up loaded (modules, config, the web app) lives as long as the daemon:
            # out of the collector's sight, a full collection no longer walks it (measured:
            # 85-100 ms with the event loop stopped, now and then; docs/benchmarks.md)
            gc.collect()
            gc.freeze()
            interval = watchdog_interval_s()
            if interval:
                tasks.append(asyncio.create_task(self._watchdog(interval), name="watchdog"))
            self._update_status()
            sd_notify("READY=1")
            await self._stop_event.wait()
        finally:
            self._stopping = True
            sd_notify("STOPPING=1")
            await self._shutdown(tasks)
            for sig in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP):
                loop.remove_signal_handler(sig)
        return self.exit_code

    async def _watchdog(self, interval: float) -> None:
        while True:
            sd_notify("WATCHDOG=1")
            await asyncio.sleep(interval)

    async def _shutdown(self, tasks: list[asyncio.Task]) -> None:
        if self.server is not None:
            self.server.stop_listening()
        job = self._job
        if job is not None:
            self.abort(self._stop_reason or "stopping")
            try:
                await asyncio.wait_for(job.done.wait(), STOP_TIMEOUT_S)
            except asyncio.TimeoutError:
                log.error("%s of work object %d did not stop within %.0f s; exiting anyway",
                          job.verb, job.wobj, STOP_TIMEOUT_S)
                self.exit_code = 1
        await asyncio.sleep(0.2)  # let waiting CALW clients write their replies
        await stop_faces(self.faces)
        if self.server is not None:
            await self.server.close()
        if self.web is not None:
            await self.web.close()
        if self.worker is not None:
            await self.worker.stop()
        for task in tasks:
            task.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        log.info("stopped")
