"""What every OpenCV camera plugin shares: grey conversion, optional lens-distortion correction,
and, for live sources, a capture worker thread that guarantees fresh frames.

**Freshness.** A live source (:class:`CaptureCamera`) is read continuously by its own worker
thread, which owns the ``cv2.VideoCapture`` (nothing else touches it). Every grabbed frame gets a
*lower bound* of the time its exposure started, on the camera's clock: the source's own
timestamp where it has a trustworthy one (V4L2 buffer timestamps), otherwise the time it was
received, minus ``latency_s``, an upper bound of how long exposure, transfer and decoding take.
``grab(not_before)`` hands out only a frame whose bound is at or after ``not_before`` and decodes
only that one; older and buffered frames are skipped. Because the worker keeps reading, no queue
of old frames builds up in the driver, the network or the decoder.

**Deadlines.** ``grab`` waits for the worker with its own deadline, so a camera stalled inside
OpenCV (a V4L2 ``select`` blocks ~10 s) cannot freeze the caller: it gets
:class:`~wocfd.errors.CameraTimeoutError`. A source that stops (unplugged, stream ended) is
reported at once as :class:`~wocfd.errors.CameraError` and reopened in the background with
backoff; ``grab`` works again as soon as frames flow.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from abc import abstractmethod
from dataclasses import dataclass, field

import cv2
import numpy as np

from wocfd.clock import Clock
from wocfd.errors import (CameraError, CameraTimeoutError, DriverInitializationError,
                          WocfdError)
from wocfd.plugins import Camera, Frame
from wocfd.typed import require_positive

log = logging.getLogger(__name__)

#: How long ``close`` waits for a worker blocked inside OpenCV before leaving it behind.
CLOSE_JOIN_S = 3.0
#: First reconnect delay after a loss; doubles up to ``reconnect_max_s``.
RECONNECT_FIRST_S = 0.25


# --- images ----------------------------------------------------------------------------------

def to_grey(image: np.ndarray | None, source: str) -> np.ndarray:
    """A contiguous grey uint8 H x W image from whatever OpenCV delivered (BGR, BGRA, one
    channel; 16-bit is scaled to 8-bit).

    :raises CameraError: no image, or a pixel type that has no sensible grey
    """
    if image is None or image.size == 0:
        raise CameraError(f"{source} delivered an empty image")
    if image.ndim == 3:
        channels = image.shape[2]
        if channels == 3:
            image = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        elif channels == 4:
            image = cv2.cvtColor(image, cv2.COLOR_BGRA2GRAY)
        elif channels == 1:
            image = image[:, :, 0]
        else:
            raise CameraError(f"{source} delivered an image with {channels} channels")
    if image.ndim != 2:
        raise CameraError(f"{source} delivered an image of shape {image.shape}")
    if image.dtype == np.uint16:
        image = (image >> 8).astype(np.uint8)
    elif image.dtype != np.uint8:
        raise CameraError(f"{source} delivered {image.dtype} pixels; expected 8 or 16 bit")
    return np.ascontiguousarray(image)


class Undistorter:
    """Lens-distortion correction from user-supplied intrinsics (OpenCV's model).

    The corrected image keeps the same camera matrix, so pixel scale and principal point do not
    move; only the distortion is removed. Maps are built once per image size.

    :param camera_matrix: 3 x 3 ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`` in pixels
    :param dist_coeffs: OpenCV order ``k1, k2, p1, p2[, k3[, k4, k5, k6[, s1..s4[, tx, ty]]]]``
    :param resolution: ``(width, height)`` the intrinsics belong to; other sizes are refused
    :raises ValueError: malformed intrinsics
    """

    def __init__(self, camera_matrix, dist_coeffs, resolution: tuple[int, int] | None = None):
        k = np.asarray(camera_matrix, dtype=float)
        if k.shape != (3, 3):
            raise ValueError(f"camera_matrix must be 3 x 3, got shape {k.shape}")
        if not (k[0, 0] > 0 and k[1, 1] > 0 and np.allclose(k[2], [0, 0, 1])
                and k[1, 0] == 0 and np.all(np.isfinite(k))):
            raise ValueError("camera_matrix must be [[fx, s, cx], [0, fy, cy], [0, 0, 1]] "
                             "with fx, fy > 0")
        d = np.asarray(dist_coeffs, dtype=float).reshape(-1)
        if d.size not in (4, 5, 8, 12, 14) or not np.all(np.isfinite(d)):
            raise ValueError(f"dist_coeffs must have 4, 5, 8, 12 or 14 finite values, "
                             f"got {d.size}")
        if resolution is not None and (len(resolution) != 2 or min(resolution) <= 0):
            raise ValueError(f"intrinsics_resolution must be [width, height], got {resolution}")
        self.camera_matrix = k
        self.dist_coeffs = d
        self.resolution = tuple(resolution) if resolution is not None else None
        self._maps: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = {}

    def __call__(self, image: np.ndarray) -> np.ndarray:
        height, width = image.shape[:2]
        if self.resolution is not None and (width, height) != self.resolution:
            raise CameraError(f"frame is {width} x {height} px but the intrinsics are for "
                              f"{self.resolution[0]} x {self.resolution[1]} px")
        maps = self._maps.get((width, height))
        if maps is None:
            maps = cv2.initUndistortRectifyMap(self.camera_matrix, self.dist_coeffs, None,
                                               self.camera_matrix, (width, height),
                                               cv2.CV_16SC2)
            self._maps[(width, height)] = maps
        return cv2.remap(image, maps[0], maps[1], cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_REPLICATE)


def make_undistorter(camera_matrix, dist_coeffs, resolution) -> Undistorter | None:
    """An :class:`Undistorter` when intrinsics are configured, else ``None``."""
    if camera_matrix is None and dist_coeffs is None:
        if resolution is not None:
            raise ValueError("intrinsics_resolution needs camera_matrix and dist_coeffs")
        return None
    if camera_matrix is None or dist_coeffs is None:
        raise ValueError("lens correction needs both camera_matrix and dist_coeffs")
    return Undistorter(camera_matrix, dist_coeffs, resolution)


# --- live capture ----------------------------------------------------------------------------

@dataclass
class _Request:
    """One pending ``grab``: the worker fills ``frame`` or ``error`` and sets ``done``."""

    not_before: float
    done: threading.Event = field(default_factory=threading.Event)
    frame: Frame | None = None
    error: WocfdError | None = None


@dataclass
class _Session:
    """One worker thread and its fate; a new one per ``open``."""

    stop: threading.Event = field(default_factory=threading.Event)
    ready: threading.Event = field(default_factory=threading.Event)
    open_error: WocfdError | None = None
    thread: threading.Thread | None = None


@dataclass
class CaptureStats:
    """Counters of a live source (for diagnostics and benchmarks)."""

    frames: int = 0          # frames grabbed from the source
    delivered: int = 0       # frames handed out by grab
    skipped_stale: int = 0   # grabbed while a request waited, but exposed too early
    losses: int = 0          # times the source stopped
    reconnects: int = 0      # times it came back


class CaptureCamera(Camera):
    """Base of the live OpenCV sources (V4L2 devices, network streams).

    Subclasses implement :meth:`_open_capture` (open, apply settings, verify them) and
    :meth:`describe`; they may refine :meth:`_exposure_start` and :meth:`_loss_reason`.

    :param latency_s: upper bound of the time from a frame's exposure start to the reference
        time of :meth:`_exposure_start` (receive time, or the source's timestamp)
    :param open_timeout_s: how long ``open`` waits for the first frame
    :param reconnect_max_s: longest delay between reconnect attempts after a loss
    :param discard_frames: frames dropped after every (re)connect, whatever their stamp
    :param camera_matrix, dist_coeffs, intrinsics_resolution: optional lens correction
    """

    def __init__(self, *, clock: Clock | None = None, grab_timeout_s: float = 2.0,
                 latency_s: float = 0.1, open_timeout_s: float = 5.0,
                 reconnect_max_s: float = 2.0, discard_frames: int = 1,
                 camera_matrix: list[list[float]] | None = None,
                 dist_coeffs: list[float] | None = None,
                 intrinsics_resolution: tuple[int, int] | None = None):
        super().__init__(clock=clock, grab_timeout_s=grab_timeout_s)
        if not (latency_s >= 0.0 and math.isfinite(latency_s)):
            raise ValueError("latency_s must be a non-negative number")
        require_positive(open_timeout_s=open_timeout_s)
        if not reconnect_max_s >= RECONNECT_FIRST_S:
            raise ValueError(f"reconnect_max_s must be at least {RECONNECT_FIRST_S}")
        if discard_frames < 0:
            raise ValueError("discard_frames must not be negative")
        self.latency_s = float(latency_s)
        self.open_timeout_s = float(open_timeout_s)
        self.reconnect_max_s = float(reconnect_max_s)
        self.discard_frames = int(discard_frames)
        self.undistort = make_undistorter(camera_matrix, dist_coeffs, intrinsics_resolution)
        self.stats = CaptureStats()
        self._cond = threading.Condition()
        self._grab_lock = threading.Lock()
        self._session: _Session | None = None
        self._request: _Request | None = None
        self._lost: str | None = None
        self._last_frame_mono: float | None = None
        self._lost_base = "no frame: the source stopped delivering"   # worker thread only
        #: why frames cannot be stamped, when a subclass knows (shown in timeout errors)
        self.stamp_problem: str | None = None

    # subclass hooks
    @abstractmethod
    def describe(self) -> str:
        """What the camera is, for messages: ``V4L2 camera /dev/video0``."""

    @abstractmethod
    def _open_capture(self) -> cv2.VideoCapture:
        """Open the source, apply and verify its settings; runs in the worker thread.

        :raises DriverInitializationError: the source is missing or refused a setting
        """

    def _exposure_start(self, cap: cv2.VideoCapture, received_mono: float,
                        received: float) -> float:
        """Lower bound of the exposure start of the frame just grabbed, on ``self.clock``.

        :param received_mono: ``time.monotonic()`` right after ``grab`` returned
        :param received: ``self.clock.now()`` at the same moment
        """
        return received - self.latency_s

    def _loss_reason(self) -> str:
        return "no frame: the source stopped delivering"

    # lifecycle
    def _open_device(self) -> None:
        session = _Session()
        session.thread = threading.Thread(target=self._run, args=(session,), daemon=True,
                                          name=f"camera:{self.describe()}")
        with self._cond:
            self._lost = None
            self._request = None
        self._session = session
        session.thread.start()
        if not session.ready.wait(self.open_timeout_s + 1.0):
            session.stop.set()
            self._session = None
            raise DriverInitializationError(
                f"{self.describe()} did not deliver a frame within {self.open_timeout_s:.1f} s")
        if session.open_error is not None:
            self._session = None
            raise session.open_error

    def _close_device(self) -> None:
        session, self._session = self._session, None
        if session is None:
            return
        session.stop.set()
        self._fail_request(CameraError(f"{self.describe()} was closed"))
        if session.thread is not None:
            session.thread.join(CLOSE_JOIN_S)
            if session.thread.is_alive():
                log.warning("%s: capture thread still blocked inside OpenCV after %.1f s; it "
                            "releases the device when that call returns", self.describe(),
                            CLOSE_JOIN_S)

    # grabbing
    def _grab(self, not_before: float, timeout_s: float) -> Frame:
        with self._grab_lock:
            request = _Request(not_before)
            with self._cond:
                if self._lost is not None:
                    raise CameraError(f"{self.describe()} is disconnected: {self._lost}; "
                                      "reconnecting in the background")
                self._request = request
                frames_before = self.stats.frames
            if request.done.wait(timeout_s):
                return self._finish(request)
            with self._cond:
                if self._request is request:
                    self._request = None
                frames_during = self.stats.frames - frames_before
                last = self._last_frame_mono
            if request.done.is_set():       # delivered while we gave up
                return self._finish(request)
            if frames_during:
                detail = (f"{frames_during} frames arrived, all exposed before the asked time "
                          f"(latency_s={self.latency_s:g} s)")
                if self.stamp_problem:
                    detail += f"; {self.stamp_problem}"
            elif last is None:
                detail = "no frame has arrived yet"
            else:
                detail = (f"no frame for {time.monotonic() - last:.1f} s: the camera may have "
                          "stalled")
            raise CameraTimeoutError(
                f"no fresh frame from {self.describe()} within {timeout_s:.1f} s ({detail})")

    #: a live source silent for this long counts as stalled (its frames come every ~0.1 s)
    stall_s = 2.0

    def problem(self) -> str:
        with self._cond:
            lost, last = self._lost, self._last_frame_mono
        if lost is not None:
            return f"{self.describe()} is disconnected: {lost}"
        if last is not None and time.monotonic() - last > self.stall_s:
            return (f"{self.describe()}: no frame for {time.monotonic() - last:.0f} s: the "
                    "camera has stalled")
        return ""

    @staticmethod
    def _finish(request: _Request) -> Frame:
        if request.error is not None:
            raise request.error
        assert request.frame is not None
        return request.frame

    def _fail_request(self, error: WocfdError) -> None:
        with self._cond:
            request, self._request = self._request, None
        if request is not None:
            request.error = error
            request.done.set()

    # the worker
    def _run(self, session: _Session) -> None:
        cap = None
        delay = 0.0
        attempts = 0
        discard = 0
        try:
            while not session.stop.is_set():
                if cap is None:
                    if delay and session.stop.wait(delay):
                        break
                    try:
                        cap = self._open_capture()
                    except Exception as err:  # noqa: BLE001 (any failure is one failed attempt)
                        if session.stop.is_set():   # closed meanwhile: this worker is retired
                            break
                        if not isinstance(err, WocfdError):
                            err = DriverInitializationError(
                                f"{self.describe()}: {type(err).__name__}: {err}")
                        if not session.ready.is_set():
                            session.open_error = err
                            session.ready.set()
                            return
                        attempts += 1
                        self._set_lost(f"{self._lost_base}; reconnect attempt {attempts} "
                                       f"failed: {err}", count=False)
                        delay = min(max(2.0 * delay, RECONNECT_FIRST_S), self.reconnect_max_s)
                        continue
                    discard = self.discard_frames
                    if session.ready.is_set():
                        log.warning("%s: reconnected after %d attempt(s)", self.describe(),
                                    attempts + 1)
                        with self._cond:
                            self.stats.reconnects += 1
                    delay, attempts = 0.0, 0
                try:
                    ok = cap.grab()
                except cv2.error as err:    # a backend that raises instead of returning False
                    log.warning("%s: grab raised: %s", self.describe(), err)
                    ok = False
                received_mono = time.monotonic()
                received = self.clock.now()
                if session.stop.is_set():
                    break
                if not ok:
                    cap.release()
                    cap = None
                    if not session.ready.is_set():
                        session.open_error = DriverInitializationError(
                            f"{self.describe()} opened but delivered no frame")
                        session.ready.set()
                        return
                    self._lost_base = self._loss_reason()
                    self._set_lost(self._lost_base, count=True)
                    log.warning("%s: lost: %s", self.describe(), self._lost_base)
                    delay = RECONNECT_FIRST_S
                    continue
                with self._cond:
                    self._lost = None
                    self._last_frame_mono = received_mono
                    self.stats.frames += 1
                if not session.ready.is_set():
                    session.ready.set()
                if discard:
                    discard -= 1
                    continue
                self._serve(cap, self._exposure_start(cap, received_mono, received))
        except Exception as err:  # never die silently: fail the caller with the reason
            log.exception("%s: capture thread failed", self.describe())
            failure = CameraError(f"{self.describe()}: capture thread failed: "
                                  f"{type(err).__name__}: {err}")
            if not session.ready.is_set():
                session.open_error = failure
                session.ready.set()
            if not session.stop.is_set():
                self._set_lost(str(failure), count=True)
        finally:
            if cap is not None:
                cap.release()

    def _set_lost(self, reason: str, *, count: bool) -> None:
        with self._cond:
            self._lost = reason
            if count:
                self.stats.losses += 1
        self._fail_request(CameraError(f"{self.describe()} is disconnected: {reason}; "
                                       "reconnecting in the background"))

    def _serve(self, cap: cv2.VideoCapture, exposure_start: float) -> None:
        """Decode the frame just grabbed if a waiting request accepts it."""
        with self._cond:
            request = self._request
            if request is None:
                return
            if exposure_start < request.not_before:
                self.stats.skipped_stale += 1
                return
            seq = self.stats.frames
        try:
            ok, image = cap.retrieve()
            if not ok:
                raise CameraError(f"{self.describe()}: could not decode the frame")
            grey = to_grey(image, self.describe())
            if self.undistort is not None:
                grey = self.undistort(grey)
        except CameraError as err:
            request.error = err
        else:
            request.frame = Frame(image=grey, stamp=exposure_start, sequence=seq)
            with self._cond:
                self.stats.delivered += 1
        with self._cond:
            if self._request is request:
                self._request = None
        request.done.set()
