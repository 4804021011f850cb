"""Network cameras through OpenCV's FFmpeg backend (camera plugin ``stream``).

::

    camera:
      driver: stream
      url: rtsp://192.168.1.20:554/stream1     # or http://.../video.mjpg (MJPEG over HTTP)
      latency_s: 0.5

Any URL FFmpeg reads works: MJPEG over HTTP (``multipart/x-mixed-replace``), RTSP, HTTP
live streams. Streams carry no exposure timestamp OpenCV can relate to the local clock, so a
frame's exposure start is bounded by its receive time minus ``latency_s``: set it to more than
the camera's glass-to-socket latency plus decoding (RTSP cameras: often 0.2-0.5 s; the wocfd sim
stream: ~0.05 s, see docs/camera.md). The worker thread reads every frame as it arrives, so
no backlog builds up in FFmpeg or the socket.
"""

from __future__ import annotations

import logging
import time
from urllib.parse import urlsplit, urlunsplit

import cv2

from wocfd.clock import Clock
from wocfd.errors import DriverInitializationError
from wocfd.typed import require_positive

from .opencv_capture import CaptureCamera

log = logging.getLogger(__name__)


def redact_url(url: str) -> str:
    """``url`` with any password replaced by ``***``, for messages and logs."""
    parts = urlsplit(url)
    if parts.password is None:
        return url
    host = parts.hostname or ""
    if parts.port is not None:
        host = f"{host}:{parts.port}"
    return urlunsplit(parts._replace(netloc=f"{parts.username}:***@{host}"))


class StreamCamera(CaptureCamera):
    """A network stream read through ``cv2.VideoCapture(url, cv2.CAP_FFMPEG)``.

    :param url: ``scheme://...`` that FFmpeg can open (http, https, rtsp, rtsps, ...)
    :param latency_s: upper bound of exposure start to receive time
    :param open_timeout_s: FFmpeg's connect timeout, and how long ``open`` waits
    :param read_timeout_s: FFmpeg gives up on a connection silent for this long; the
        plugin then reconnects
    """

    def __init__(self, *, url: str, latency_s: float = 0.5, clock: Clock | None = None,
                 grab_timeout_s: float = 3.0, open_timeout_s: float = 5.0,
                 read_timeout_s: float = 2.0, reconnect_max_s: float = 2.0,
                 discard_frames: int = 1, camera_matrix: list[list[float]] | None = None,
                 dist_coeffs: list[float] | None = None,
                 intrinsics_resolution: tuple[int, int] | None = None):
        super().__init__(clock=clock, grab_timeout_s=grab_timeout_s, latency_s=latency_s,
                         open_timeout_s=open_timeout_s, reconnect_max_s=reconnect_max_s,
                         discard_frames=discard_frames, camera_matrix=camera_matrix,
                         dist_coeffs=dist_coeffs, intrinsics_resolution=intrinsics_resolution)
        parts = urlsplit(url)
        if not parts.scheme or not (parts.netloc or parts.path):
            raise ValueError(f"url must look like scheme://host/path, got {url!r}")
        require_positive(read_timeout_s=read_timeout_s)
        self.url = url
        self.read_timeout_s = float(read_timeout_s)

    def describe(self) -> str:
        return f"stream {redact_url(self.url)}"

    def _open_capture(self) -> cv2.VideoCapture:
        params = [cv2.CAP_PROP_OPEN_TIMEOUT_MSEC, int(self.open_timeout_s * 1000),
                  cv2.CAP_PROP_READ_TIMEOUT_MSEC, int(self.read_timeout_s * 1000)]
        t0 = time.monotonic()
        cap = cv2.VideoCapture(self.url, cv2.CAP_FFMPEG, params)
        if not cap.isOpened():
            cap.release()
            waited = time.monotonic() - t0
            when = (f"within {self.open_timeout_s:g} s" if waited >= 0.9 * self.open_timeout_s
                    else f"(gave up after {waited:.1f} s)")
            raise DriverInitializationError(
                f"could not open {self.describe()} {when} "
                "(refused, unreachable, or not a video stream FFmpeg reads)")
        return cap

    def _loss_reason(self) -> str:
        return (f"the stream ended or was silent for {self.read_timeout_s:g} s")
