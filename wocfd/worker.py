"""The device worker: the child process of ``wocfd serve`` that owns the robot, the camera and
the calibration engine.

Why a process: the engine and the simulator compute in Python; in the daemon's own process
they would hold the GIL and delay every STATUS by milliseconds (measured: docs/benchmarks.md,
"Command port"). Here they cannot touch the command port's latency, and a crash in a vendor
library costs a restart of this process, not the daemon.

The parent sends (over a socket pair, ``multiprocessing.connection`` framing) ``("job",
{...})``, ``("abort", reason)``, ``("log_level", level)``, ``("preview", None)`` and
``("shutdown", None)``; the worker sends ``("devices", {...})``, ``("progress", {...})``,
``("finished", {...})`` and ``("frame", {...})``. A ``preview`` asks for one live-view frame
(:mod:`wocfd.preview`): while idle the main thread grabs one, during a run the last image the
run took is sent; at most one per ``preview.MIN_PERIOD_S``, and the robot never moves for it.
The main thread connects the devices (with back-off), checks them while idle and runs one job at a
time; a receiver thread takes the parent's messages, so an abort (and ``Robot.stop()``) gets
through while a move blocks. When the parent goes away the worker aborts, stops the robot and
exits.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import queue
import signal
import sys
import threading
import time
from multiprocessing.connection import Connection
from typing import Any

from . import __version__, geometry, preview
from .calibration.engine import calibrate
from .config import Config
from .errors import CalibrationAborted, CommandError, ErrorCode, WocfdError
from .logs import setup_logging
from .plugins import RobotFault
from .replay import RecordingRobot, replay_inputs
from .store import Store, camera_identity

log = logging.getLogger("wocfd.worker")

#: (re)connect back-off: first retry after the first value, doubling up to the last
RETRY_FIRST_S = 1.0
RETRY_MAX_S = 30.0
#: how often connected devices are checked when idle
HEALTH_PERIOD_S = 2.0
#: robot faults that only a new connection can clear (protective and emergency stops clear
#: on the open connection once the operator has released them)
RECONNECT_FAULTS = (RobotFault.CONNECTION_LOST, RobotFault.PROGRAM_STOPPED)


def short(err: BaseException) -> str:
    """The first line of an error: a reason is never cut (a cut one misleads)."""
    text = str(err).strip()
    return text.splitlines()[0] if text else type(err).__name__


def close_quietly(device) -> None:
    try:
        device.close()
    except Exception as err:  # noqa: BLE001 (closing is best effort)
        log.warning("closing %s: %s", type(device).__name__, err)


def _drawer():
    """``wocfd.vision.draw_detection`` (the feature, the target pixel and a line of text) for
    the audit images; a drawing failure leaves the image as it is."""
    from .vision import draw_detection

    def draw(image, detection, target_px=None):
        try:
            return draw_detection(image, detection, target_px)
        except Exception as err:  # noqa: BLE001 (a drawing bug must not fail a calibration)
            log.debug("draw_detection failed: %s", err)
            return image
    return draw


@dataclasses.dataclass
class WorkerJob:
    """What the worker needs of a job; the parent keeps its own :class:`~wocfd.daemon.Job`."""

    run_id: str
    verb: str
    wobj: int
    full: bool
    config: Config
    camera_calibration: Any = None  # the daemon's cached one (VERIFY, CAL without FULL) or None
    stored_base_T_wobj: Any = None
    stored_run_id: str = ""
    origin: str = ""
    abort: threading.Event = dataclasses.field(default_factory=threading.Event)
    abort_reason: str = ""
    percent: int = 0
    step: str = ""


class _Observer:
    """The engine's observer: feeds the audit record and the parent's STATUS."""

    def __init__(self, worker: DeviceWorker, job: WorkerJob, audit, draw):
        self.worker = worker
        self.job = job
        self.audit = audit
        self.draw = draw

    def on_transition(self, old, new, reason: str) -> None:
        old, new = str(getattr(old, "name", old)), str(getattr(new, "name", new))
        self.job.step = new
        # the engine logs its transitions itself: one line per event
        log.debug("%s work object %d: %s -> %s%s", self.job.verb, self.job.wobj, old, new,
                  f" ({reason})" if reason else "")
        self.audit.transition(old, new, reason)
        self.worker.progress(self.job)

    def on_move(self, commanded, reached, duration_s: float) -> None:
        self.audit.move(commanded, reached, duration_s)

    def on_image(self, image, stamp: float, detection: Any, purpose: str) -> None:
        target = self.job.config.calibration.target_px
        self.audit.image(self.draw(image, detection, target), stamp, purpose, detection,
                         raw=image)
        self.worker.last_image = (image, stamp, detection, target, purpose)

    def on_progress(self, fraction: float, message: str) -> None:
        percent = int(max(0.0, min(1.0, float(fraction))) * 100)
        if percent != self.job.percent:
            self.job.percent = percent
            self.worker.progress(self.job)
        self.audit.progress(fraction, message)


class DeviceWorker:
    """The worker's state: devices, the store (for writing) and the job queue."""

    def __init__(self, config: Config, conn: Connection):
        self.config = config
        self.conn = conn
        self.store = Store(config.state_dir, keep_runs=config.audit.keep_runs,
                           keep_days=config.audit.keep_days, images=config.audit.images,
                           housekeeping=False, probe=False)  # the daemon watches the disk
        self.robot = None
        self.camera = None
        self.robot_error = "not connected yet"
        self.camera_error = "not opened yet"
        self.jobs: queue.Queue[WorkerJob] = queue.Queue()
        self.early_aborts: dict[str, str] = {}
        self._job_lock = threading.Lock()
        self.job: WorkerJob | None = None
        self.wake = threading.Event()
        self.stopping = threading.Event()
        self._send_lock = threading.Lock()
        self._reported = None
        self._reconnect_reason = ""
        self._draw = _drawer()
        #: the live view: a frame was asked for; the last image a run took; frames sent
        self.preview_wanted = threading.Event()
        self.last_image: tuple | None = None
        self._preview_seq = 0
        self._preview_sent = 0.0

    # messages --------------------------------------------------------------------------------
    def send(self, kind: str, body: Any) -> None:
        try:
            with self._send_lock:
                self.conn.send((kind, body))
        except (OSError, EOFError, ValueError):
            self.parent_gone()

    def parent_gone(self) -> None:
        if not self.stopping.is_set():
            log.warning("the daemon went away: stopping")
            self.abort("the daemon went away")
            self.stopping.set()
            self.wake.set()

    def receive(self) -> None:
        """The receiver thread: the parent's messages, until it closes the connection."""
        while not self.stopping.is_set():
            try:
                kind, body = self.conn.recv()
            except (EOFError, OSError):
                self.parent_gone()
                return
            if kind == "job":
                self.jobs.put(WorkerJob(**body))
                self.wake.set()
            elif kind == "abort":
                self.abort(body["reason"], body["run_id"])
            elif kind == "log_level":
                logging.getLogger().setLevel(str(body).upper())
            elif kind == "preview":
                if self.job is not None:
                    self.run_preview()
                else:
                    self.preview_wanted.set()
                    self.wake.set()
            elif kind == "shutdown":
                self.stopping.set()
                self.wake.set()
                return

    def abort(self, reason: str, run_id: str | None = None) -> None:
        """Abort the running job (``run_id`` None: whatever runs); an abort that overtook its
        job in the queue is kept until the job starts."""
        with self._job_lock:
            job = self.job
            if job is None or (run_id is not None and job.run_id != run_id):
                if run_id is not None:
                    self.early_aborts[run_id] = reason
                return
        if job.abort.is_set():
            return
        job.abort_reason = reason
        job.abort.set()
        robot = self.robot
        if robot is not None:
            try:  # at once, also in the middle of a move; the engine stops it again
                robot.stop()
            except Exception as err:  # noqa: BLE001 (the stop is best effort; the engine stops it again)
                log.error("robot stop failed: %s", err)

    def report_devices(self) -> None:
        state = (self.robot_error, self.camera_error)
        if state != self._reported:
            self._reported = state
            self.send("devices", {"robot_error": self.robot_error,
                                  "camera_error": self.camera_error})

    def progress(self, job: WorkerJob) -> None:
        self.send("progress", {"run_id": job.run_id, "percent": job.percent, "step": job.step})

    # the live view ---------------------------------------------------------------------------
    def _preview_due(self) -> bool:
        now = time.monotonic()
        if now - self._preview_sent < preview.MIN_PERIOD_S:
            return False
        self._preview_sent = now
        self._preview_seq += 1
        return True

    def run_preview(self) -> None:
        """During a run (receiver thread): the image the running step took last, if new."""
        last = self.last_image
        if last is None or not self._preview_due():
            return
        self.last_image = None
        image, stamp, detection, target, purpose = last
        try:
            self.send("frame", preview.frame_message(
                image, stamp, detection=detection, target_px=target, source="run",
                purpose=purpose, seq=self._preview_seq))
        except Exception as err:  # noqa: BLE001 (the live view must never disturb a run)
            log.debug("live view frame: %s", err)

    def idle_preview(self) -> None:
        """While idle (main thread, which owns the camera): grab one live frame if asked."""
        if not self.preview_wanted.is_set() or self.camera is None or not self.camera.is_open:
            return
        wait = preview.MIN_PERIOD_S - (time.monotonic() - self._preview_sent)
        if wait > 0.0:
            time.sleep(wait)
        self.preview_wanted.clear()
        self._preview_due()
        try:
            self.send("frame", preview.live_frame(self.camera, self._preview_seq))
        except Exception as err:  # noqa: BLE001 (the live view is best effort)
            log.debug("live view frame: %s", err)
            self.send("frame", {"jpeg": b"", "error": f"camera: {short(err)}",
                                "seq": self._preview_seq, "source": "live"})

    # devices ---------------------------------------------------------------------------------
    def needs_connect(self) -> bool:
        return (self.robot is None or not self.robot.connected or self.camera is None or
                not self.camera.is_open)

    def connect_missing(self) -> bool:
        config = self.config
        if self.robot is None or not self.robot.connected:
            try:
                if self.robot is None:
                    self.robot = config.build_robot()
                self.robot.connect()
                self.robot_error = ""
                log.info("robot connected (%s)", config.robot.get("driver"))
            except Exception as err:  # noqa: BLE001 (any driver failure is a not-ready robot)
                self.robot_error = short(err)
        if self.camera is None or not self.camera.is_open:
            try:
                if self.camera is None:
                    self.camera = config.build_camera()
                self.camera.open()
                self.camera_error = ""
                log.info("camera opened (%s)", config.camera.get("driver"))
            except Exception as err:  # noqa: BLE001 (any driver failure is a not-ready camera)
                self.camera_error = short(err)
        return not self.needs_connect()

    def health_check(self) -> None:
        """Notice a lost robot, a robot fault or a camera that delivers no frames while idle."""
        self.camera_check()
        robot = self.robot
        if robot is None or not robot.connected:
            return
        try:
            state = robot.state()
        except Exception as err:  # noqa: BLE001 (any driver failure is a lost robot)
            self.robot_error = f"lost: {short(err)}"
            log.error("robot %s", self.robot_error)
            close_quietly(robot)
            return
        fault = getattr(state, "fault", None)
        text = f"fault: {fault.value}" if fault is not None else ""
        if fault in RECONNECT_FAULTS and robot.reconnect_on_loss:
            # Nothing will clear these on the open connection: a lost link, a control program
            # that ended (after an e-stop, a controller restart). Reconnect with back-off; a
            # connect succeeds once the controller is back and the operator has done their part.
            self.robot_error = f"{text} ({state.detail})" if state.detail else text
            if self.robot_error != self._reconnect_reason:  # once, not every 2 s it persists
                log.error("robot %s: reconnecting", self.robot_error)
            self._reconnect_reason = self.robot_error
            close_quietly(robot)
            return
        self._reconnect_reason = ""
        if text != self.robot_error:
            (log.warning if text else log.info)("robot %s", text or "fault cleared")
            self.robot_error = text

    def camera_check(self) -> None:
        camera = self.camera
        if camera is None or not camera.is_open:
            return
        try:
            text = camera.problem()
        except Exception as err:  # noqa: BLE001 (a plugin bug: say so, do not stop the worker)
            text = f"camera health check failed: {short(err)}"
        if text != self.camera_error:
            (log.warning if text else log.info)("camera %s", text or "delivers frames again")
            self.camera_error = text

    def close_devices(self) -> None:
        for device in (self.robot, self.camera):
            if device is not None:
                close_quietly(device)

    # the loop --------------------------------------------------------------------------------
    def run(self) -> None:
        threading.Thread(target=self.receive, name="from-daemon", daemon=True).start()
        delay = RETRY_FIRST_S
        while not self.stopping.is_set():
            try:
                job = self.jobs.get_nowait()
            except queue.Empty:
                job = None
            if job is not None:
                self.run_job(job)
                continue
            self.wake.clear()
            if not self.needs_connect():
                self.health_check()
                self.report_devices()
                self.wake.wait(HEALTH_PERIOD_S)
                self.idle_preview()
                continue
            before = (self.robot_error, self.camera_error)
            up = self.connect_missing()
            self.report_devices()
            if up:
                delay = RETRY_FIRST_S
                continue
            if (self.robot_error, self.camera_error) != before or \
                    delay in (RETRY_FIRST_S, RETRY_MAX_S):
                for name, error in (("robot", self.robot_error), ("camera", self.camera_error)):
                    if error:
                        log.warning("%s not ready: %s (retry in %.0f s)", name, error, delay)
            self.wake.wait(delay)
            delay = min(delay * 2.0, RETRY_MAX_S)
        while True:  # a job sent just before the shutdown: say it did not run
            try:
                job = self.jobs.get_nowait()
            except queue.Empty:
                break
            self.send("finished", {"run_id": job.run_id, "code": ErrorCode.ABORTED,
                                   "message": "aborted: stopping"})
        self.close_devices()

    # jobs ------------------------------------------------------------------------------------
    def run_job(self, job: WorkerJob) -> None:
        with self._job_lock:
            self.job = job
            if job.run_id in self.early_aborts:
                job.abort_reason = self.early_aborts.pop(job.run_id)
                job.abort.set()
        t0 = time.monotonic()
        audit = None
        code, message, outcome = None, "", {}
        try:
            config = job.config
            spec = config.work_object(job.wobj)
            audit = self.store.begin_audit(job.run_id, {
                "verb": job.verb, "work_object": {"id": spec.id, "name": spec.name},
                "full": job.full, "origin": job.origin, "wocfd_version": __version__,
                "config": config.source,
                "devices": {"robot": dict(config.robot), "camera": dict(config.camera)}})
            observer = _Observer(self, job, audit, self._draw)
            outcome = self.calibrate(job, config, spec, observer)
            audit.finish("DONE", timings={"total_s": time.monotonic() - t0}, result=outcome)
        except CalibrationAborted as err:
            code, message = ErrorCode.ABORTED, f"aborted: {job.abort_reason or err}"
        except WocfdError as err:
            code = ErrorCode(err.code)
            message = getattr(err, "text", None) or str(err)
        except OSError as err:  # the state directory: disk full, permissions, I/O error
            log.error("%s of work object %d: writing the state directory: %s", job.verb,
                      job.wobj, err)
            code = ErrorCode.STORE_UNREADABLE
            message = f"state directory: {err.strerror or err}"
        except Exception as err:
            log.exception("%s of work object %d: internal error", job.verb, job.wobj)
            code = ErrorCode.INTERNAL
            message = f"internal error: {type(err).__name__}: {err}"
        if code is not None and job.abort.is_set():
            code, message = ErrorCode.ABORTED, f"aborted: {job.abort_reason or 'abort'}"
        if code is not None and audit is not None:
            try:
                audit.finish("ABORTED" if code is ErrorCode.ABORTED else "FAILED",
                             code=code, message=message,
                             timings={"total_s": time.monotonic() - t0})
            except Exception as err:  # noqa: BLE001 (the run's outcome still goes out)
                log.error("could not finish the audit record: %s", err)
        try:
            self.store.prune_audit(keep={job.run_id})
        except OSError as err:
            log.error("audit retention: %s", err)
        self.job = None
        if code is ErrorCode.CAMERA_ERROR and self.camera is not None:
            close_quietly(self.camera)  # a camera that failed once is opened afresh
        self.send("finished", {"run_id": job.run_id, "code": code, "message": message,
                               **outcome.get("verify", {})})
        finished = getattr(self.robot, "run_finished", None)
        if finished is not None:  # a robot whose own program moves is told the run ended,
            try:                  # after the daemon (the program may start the next run)
                finished(job.wobj, code, message)
            except Exception as err:  # noqa: BLE001 (a plugin bug must not stop the worker)
                log.error("telling the robot the run ended: %s", err)

    def calibrate(self, job: WorkerJob, config: Config, spec, observer) -> dict:
        identity = camera_identity(dict(config.robot), dict(config.camera))
        cached = job.camera_calibration   # VERIFY's preconditions: checked by the daemon
        if job.verb == "VERIFY":
            # Search where the part was last measured, not where the config says it should be.
            spec = dataclasses.replace(spec, nominal_base_T_wobj=job.stored_base_T_wobj)
        # A fault since the last health check (say a control program that the controller's
        # watchdog stopped while the link was down) is a reconnect now, not a failed run later.
        if not self.needs_connect():
            self.health_check()
        if self.needs_connect():
            self.connect_missing()
            self.report_devices()
        if self.needs_connect() or self.robot_error or self.camera_error:
            raise CommandError(ErrorCode.NOT_READY, "robot or camera not ready")
        if job.abort.is_set():
            raise CalibrationAborted("START", job.abort_reason or "aborted")
        observer.audit.note("replay", replay_inputs(spec, config.calibration, cached))
        self.robot.run_started(job.wobj)
        result = calibrate(RecordingRobot(self.robot, observer.audit), self.camera, spec,
                           config.calibration, camera_calibration=cached, observer=observer,
                           abort=job.abort,
                           camera_moved="fail" if job.verb == "VERIFY" else "recalibrate")
        summary = result.to_dict()
        if job.verb == "VERIFY":
            drift_mm, drift_rad = geometry.frame_error(result.base_T_wobj,
                                                        job.stored_base_T_wobj)
            tol = config.verify
            passed = drift_mm <= tol.position_tolerance_mm and \
                drift_rad <= tol.angle_tolerance_rad
            log.info("VERIFY work object %d: %s, drift %.3f mm %.4f deg (tolerance %.3f mm "
                     "%.4f deg)", job.wobj, "PASS" if passed else "FAIL", drift_mm,
                     math.degrees(drift_rad), tol.position_tolerance_mm,
                     math.degrees(tol.angle_tolerance_rad))
            return {"verify": {"passed": passed, "drift_mm": drift_mm,
                               "drift_deg": math.degrees(drift_rad),
                               "against_run": job.stored_run_id}, "calibration": summary}
        reused = cached is not None and not result.camera_steps_run    # else the camera moved
        stored = self.store.save_result(job.wobj, spec.name, result.base_T_wobj, job.run_id,
                                        camera_calibration_reused=reused, details=summary)
        if not reused:
            self.store.save_camera_calibration(identity, result.camera_calibration, job.run_id,
                                               {"robot": dict(config.robot),
                                                "camera": dict(config.camera)})
        xyz, rpy = geometry.pose_to_xyz_rpy_deg(stored.base_T_wobj)
        log.info("CAL work object %d: done, xyz %s mm rpy %s deg, residual %.3f mm%s",
                 job.wobj, " ".join(f"{v:.3f}" for v in xyz), " ".join(f"{v:.4f}" for v in rpy),
                 result.residual_mm, " (cached camera calibration)" if reused else "")
        return {"calibration": summary}


def main(argv: list[str] | None = None) -> int:
    """``python -m wocfd.worker FD``: started by the daemon, never by hand."""
    argv = sys.argv[1:] if argv is None else argv
    conn = Connection(int(argv[0]))
    # The daemon orchestrates the stop (abort, robot stop, audit): a SIGTERM or Ctrl-C that
    # reaches the whole process group must not kill the worker in the middle of a move.
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    kind, body = conn.recv()
    assert kind == "init", kind
    setup_logging(body["log_level"])
    worker = DeviceWorker(body["config"], conn)
    log.debug("device worker %s up", __version__)
    worker.run()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
