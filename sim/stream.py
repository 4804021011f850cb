"""A simulated world's camera view served as MJPEG over HTTP, for OpenCV's capture to read.

``start_stream(world)`` renders ``world.render()`` continuously in wall time at a fixed rate and
serves every frame as ``multipart/x-mixed-replace`` on loopback::

    handle = start_stream(world, fps=15.0)   # handle.url -> http://127.0.0.1:PORT/stream.mjpg
    cap = cv2.VideoCapture(handle.url)       # the real FFmpeg path, as for a network camera
    ...
    handle.close()

Frames are rendered only while at least one client is connected. A slow client gets the newest
frame, never a queue. ``GET /frame.jpg`` returns the newest frame once (handy for ``curl``).

The optional **frame stamp** (on by default) writes the frame counter, the wall time at which
rendering started (``time.monotonic()``, the system-wide CLOCK_MONOTONIC) and the world's clock
into the bottom rows of the image (:func:`embed_stamp`, :func:`read_stamp`). The world is read
*after* the stamp's time is taken, so a frame whose stamp says ``mono_s >= t`` shows the world
as it was at ``t`` or later. Tests use it to prove a camera never hands out a frame rendered
before a move finished. The band is low-contrast and at the image border (see
:func:`embed_stamp`); detection near the bottom edge is not meaningful with it on.
"""

from __future__ import annotations

import binascii
import ipaddress
import logging
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any

import cv2
import numpy as np

log = logging.getLogger(__name__)

BOUNDARY = "wocfdframe"
STREAM_PATH = "/stream.mjpg"
FRAME_PATH = "/frame.jpg"

# --- frame stamp -----------------------------------------------------------------------------

#: Side of one stamp cell in pixels: one JPEG block, so a cell's grey level survives compression.
STAMP_CELL_PX = 8
#: Grey-level difference between the two cells of a bit (each is base +/- half of it).
STAMP_CONTRAST = 32
_STAMP_MAGIC = 0xA5
_STAMP_BITS = 8 + 24 + 48 + 48 + 16


@dataclass(frozen=True)
class FrameStamp:
    """What a stamped frame says about itself.

    :param counter: frame number since the stream started (wraps at 2**24)
    :param mono_s: ``time.monotonic()`` just before the world was rendered
    :param world_s: the world's clock at that moment (0 when the source has no clock)
    """

    counter: int
    mono_s: float
    world_s: float


def stamp_band_rows(width: int, height: int) -> int:
    """Pixel rows at the bottom of a ``width`` x ``height`` image that the stamp occupies."""
    cells_per_row = width // STAMP_CELL_PX
    if cells_per_row < 1:
        raise ValueError(f"image {width} px wide is too narrow for a frame stamp")
    cell_rows = -(-2 * _STAMP_BITS // cells_per_row)
    rows = height - _band_top(height, cell_rows)
    if rows > height // 4:
        raise ValueError(f"a frame stamp would cover {rows} of {height} rows; image too small")
    return rows


def _band_top(height: int, cell_rows: int) -> int:
    # aligned to the JPEG 8 x 8 grid, which starts at the top-left pixel
    return (height // STAMP_CELL_PX - cell_rows) * STAMP_CELL_PX


def _payload_bits(stamp: FrameStamp) -> np.ndarray:
    mono_us = int(round(stamp.mono_s * 1e6)) & ((1 << 48) - 1)
    world_us = int(round(max(stamp.world_s, 0.0) * 1e6)) & ((1 << 48) - 1)
    body = bytes([_STAMP_MAGIC]) + (stamp.counter & 0xFFFFFF).to_bytes(3, "big") \
        + mono_us.to_bytes(6, "big") + world_us.to_bytes(6, "big")
    crc = binascii.crc_hqx(body, 0xFFFF)
    return np.unpackbits(np.frombuffer(body + crc.to_bytes(2, "big"), dtype=np.uint8))


def embed_stamp(image: np.ndarray, stamp: FrameStamp) -> np.ndarray:
    """A copy of the grey ``image`` with ``stamp`` written into its bottom rows.

    Each bit is two adjacent 8 x 8 cells (Manchester: 1 = bright, dark; 0 = dark, bright) at the
    image's median grey +/- 16, so reading needs no threshold and the band shows no strong edge.
    Cells run left to right, then down; unused cells and columns are left at the median.
    """
    if image.dtype != np.uint8 or image.ndim != 2:
        raise ValueError("embed_stamp takes a grey uint8 image")
    height, width = image.shape
    rows = stamp_band_rows(width, height)
    top = height - rows
    out = image.copy()
    # a subsampled median is plenty for picking the band's grey and costs far less
    base = int(np.clip(np.median(image[:top:4, ::4]), 16 + STAMP_CONTRAST // 2,
                       239 - STAMP_CONTRAST // 2))
    lo, hi = base - STAMP_CONTRAST // 2, base + STAMP_CONTRAST // 2
    bits = _payload_bits(stamp)
    per_row = width // STAMP_CELL_PX
    cells = np.full(rows // STAMP_CELL_PX * per_row, base, dtype=np.uint8)
    cells[0:2 * bits.size:2] = np.where(bits, hi, lo)
    cells[1:2 * bits.size:2] = np.where(bits, lo, hi)
    block = np.kron(cells.reshape(-1, per_row), np.ones((STAMP_CELL_PX, STAMP_CELL_PX), np.uint8))
    out[top:] = base
    out[top:top + block.shape[0], :block.shape[1]] = block
    return out


def read_stamp(image: np.ndarray) -> FrameStamp | None:
    """The stamp written by :func:`embed_stamp`, or ``None`` when there is none (or it is
    damaged: the magic byte and a CRC-16 are checked). Accepts grey or BGR images."""
    if image.ndim == 3:
        image = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    height, width = image.shape
    try:
        rows = stamp_band_rows(width, height)
    except ValueError:
        return None
    top = height - rows
    per_row = width // STAMP_CELL_PX
    c = STAMP_CELL_PX
    band = image[top:top + rows // c * c, :per_row * c].astype(np.float32)
    # mean of each cell's inner 4 x 4 pixels, away from JPEG ringing at the cell edges
    cells = band.reshape(rows // c, c, per_row, c)[:, 2:c - 2, :, 2:c - 2].mean(axis=(1, 3))
    means = cells.reshape(-1)[:2 * _STAMP_BITS]
    bits = (means[0::2] > means[1::2]).astype(np.uint8)
    raw = np.packbits(bits).tobytes()
    body, crc = raw[:-2], int.from_bytes(raw[-2:], "big")
    if body[0] != _STAMP_MAGIC or binascii.crc_hqx(body, 0xFFFF) != crc:
        return None
    counter = int.from_bytes(body[1:4], "big")
    mono_us = int.from_bytes(body[4:10], "big")
    world_us = int.from_bytes(body[10:16], "big")
    return FrameStamp(counter=counter, mono_s=mono_us / 1e6, world_s=world_us / 1e6)


# --- the server ------------------------------------------------------------------------------

RenderFn = Callable[[], np.ndarray]


def _render_source(source: Any) -> tuple[RenderFn, Callable[[], float] | None]:
    """``(render, world_clock)`` from a SimWorld (``.render()``, ``.clock.now()``) or from a
    plain callable returning a grey image."""
    render = getattr(source, "render", None)
    if callable(render):
        clock = getattr(source, "clock", None)
        return render, (clock.now if clock is not None else None)
    if callable(source):
        return source, None
    raise TypeError(f"start_stream needs a world with render() or a callable, got {source!r}")


class StreamHandle:
    """A running MJPEG stream: ``url``, ``close()``, and fault switches for tests.

    Use :func:`start_stream` to make one.
    """

    def __init__(self, source: Any, host: str, port: int, fps: float, quality: int,
                 stamp: bool):
        self._render, self._world_clock = _render_source(source)
        self.fps = float(fps)
        self.quality = int(quality)
        self.stamp = bool(stamp)
        self._cond = threading.Condition()
        self._jpeg: bytes | None = None
        self._seq = 0
        self._clients: set[socket.socket] = set()
        self._frozen = False
        self._closing = False
        self.frames_rendered = 0
        self.render_errors = 0
        self.last_error: str | None = None
        self._server = _Server((host, port), _Handler)
        self._server.stream = self
        self.host, self.port = self._server.server_address[:2]
        self.url = f"http://{self.host}:{self.port}{STREAM_PATH}"
        self._serve_thread = threading.Thread(target=self._server.serve_forever,
                                              kwargs={"poll_interval": 0.1},
                                              name=f"mjpeg-serve:{self.port}", daemon=True)
        self._render_thread = threading.Thread(target=self._render_loop,
                                               name=f"mjpeg-render:{self.port}", daemon=True)
        self._serve_thread.start()
        self._render_thread.start()

    # lifecycle
    def close(self) -> None:
        """Stop rendering, drop every client and free the port; safe to call twice."""
        with self._cond:
            if self._closing:
                return
            self._closing = True
            self._cond.notify_all()
        self._server.shutdown()
        self.drop_clients()
        self._server.server_close()
        self._render_thread.join(timeout=5.0)
        self._serve_thread.join(timeout=5.0)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    @property
    def clients(self) -> int:
        with self._cond:
            return len(self._clients)

    # fault switches
    def freeze(self) -> None:
        """Stop producing frames but keep connections open: a camera that stalls."""
        with self._cond:
            self._frozen = True

    def resume(self) -> None:
        with self._cond:
            self._frozen = False
            self._cond.notify_all()

    def drop_clients(self) -> None:
        """Cut every client connection at once (the server keeps listening): a cable glitch."""
        with self._cond:
            clients = list(self._clients)
        for sock in clients:
            try:
                sock.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass

    # rendering
    def _render_once(self) -> bytes:
        mono = time.monotonic()
        world_s = self._world_clock() if self._world_clock is not None else 0.0
        image = np.asarray(self._render())
        if image.ndim == 3:
            image = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        if image.dtype != np.uint8:
            raise TypeError(f"render() gave a {image.dtype} image, expected uint8")
        if self.stamp:
            image = embed_stamp(image, FrameStamp(self.frames_rendered, mono, world_s))
        ok, jpeg = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, self.quality])
        if not ok:
            raise RuntimeError("JPEG encoding failed")
        return jpeg.tobytes()

    def _render_loop(self) -> None:
        period = 1.0 / self.fps
        next_at = time.monotonic()
        while True:
            with self._cond:
                while not self._closing and (self._frozen or not self._clients):
                    self._cond.wait(0.1)
                    next_at = time.monotonic()
                if self._closing:
                    return
            try:
                jpeg = self._render_once()
            except Exception as err:  # noqa: BLE001 (a broken world must not kill the server thread)
                error = f"{type(err).__name__}: {err}"
                if error != self.last_error:        # once per kind of failure, not per frame
                    log.error("stream %s: render failed, no frames until it works again: %s",
                              self.url, error)
                self.render_errors += 1
                self.last_error = error
                time.sleep(min(period, 0.5))
                continue
            if self.last_error is not None:
                log.info("stream %s: rendering again after %s", self.url, self.last_error)
                self.last_error = None
            with self._cond:
                if self._frozen:        # frozen while rendering: that frame is never shown
                    continue
                self._jpeg = jpeg
                self._seq += 1
                self.frames_rendered += 1
                self._cond.notify_all()
            next_at += period
            delay = next_at - time.monotonic()
            if delay > 0.0:
                time.sleep(delay)
            else:                       # fell behind: do not try to catch up in a burst
                next_at = time.monotonic()

    # serving (called from handler threads)
    def _next_frame(self, after: int, timeout_s: float) -> tuple[int, bytes | None]:
        with self._cond:
            self._cond.wait_for(lambda: self._closing or self._seq > after, timeout_s)
            if self._closing:
                return after, None
            return self._seq, (self._jpeg if self._seq > after else None)

    def _add_client(self, sock: socket.socket) -> None:
        with self._cond:
            self._clients.add(sock)
            self._cond.notify_all()

    def _remove_client(self, sock: socket.socket) -> None:
        with self._cond:
            self._clients.discard(sock)

    @property
    def closing(self) -> bool:
        return self._closing


class _Server(ThreadingHTTPServer):
    daemon_threads = True
    allow_reuse_address = True
    stream: StreamHandle


class _Handler(BaseHTTPRequestHandler):
    server: _Server
    protocol_version = "HTTP/1.0"

    def do_GET(self):
        stream = self.server.stream
        path = self.path.split("?", 1)[0]
        if path in (STREAM_PATH, "/"):
            self._serve_stream(stream)
        elif path == FRAME_PATH:
            self._serve_frame(stream)
        else:
            self.send_error(HTTPStatus.NOT_FOUND, f"try {STREAM_PATH} or {FRAME_PATH}")

    def _serve_stream(self, stream: StreamHandle) -> None:
        self.send_response(HTTPStatus.OK)
        self.send_header("Content-Type", f"multipart/x-mixed-replace; boundary={BOUNDARY}")
        self.send_header("Cache-Control", "no-cache, no-store")
        self.send_header("Connection", "close")
        self.end_headers()
        stream._add_client(self.connection)
        try:
            seq = 0
            while not stream.closing:
                seq, jpeg = stream._next_frame(seq, 0.2)
                if jpeg is None:
                    continue
                head = (f"--{BOUNDARY}\r\nContent-Type: image/jpeg\r\n"
                        f"Content-Length: {len(jpeg)}\r\n\r\n").encode("ascii")
                self.wfile.write(head + jpeg + b"\r\n")
                self.wfile.flush()
        except (BrokenPipeError, ConnectionResetError, OSError):
            pass                        # the client went away
        finally:
            stream._remove_client(self.connection)

    def _serve_frame(self, stream: StreamHandle) -> None:
        stream._add_client(self.connection)     # so that frames are rendered
        try:
            _, jpeg = stream._next_frame(stream._seq, 2.0)
        finally:
            stream._remove_client(self.connection)
        if jpeg is None:
            self.send_error(HTTPStatus.SERVICE_UNAVAILABLE, "no frame (frozen or closing)")
            return
        self.send_response(HTTPStatus.OK)
        self.send_header("Content-Type", "image/jpeg")
        self.send_header("Content-Length", str(len(jpeg)))
        self.end_headers()
        self.wfile.write(jpeg)

    def log_message(self, format, *args):  # noqa: A002 (http.server's signature)
        log.debug("stream %s: " + format, self.server.stream.url, *args)


def start_stream(world: Any, host: str = "127.0.0.1", port: int = 0, fps: float = 15.0,
                 quality: int = 95, stamp: bool = True) -> StreamHandle:
    """Serve ``world``'s camera view as MJPEG over HTTP until ``close()``.

    :param world: a SimWorld (``render()``, ``clock``) or a callable returning a grey uint8 image
    :param host: a loopback address (the simulator never listens elsewhere)
    :param port: TCP port; 0 picks a free one (read it back from ``handle.port``)
    :param fps: render rate in wall time
    :param quality: JPEG quality, 1..100 (see docs/camera.md for its effect on detection)
    :param stamp: write a :class:`FrameStamp` into the bottom rows of every frame
    :raises ValueError: a non-loopback host or a bad rate or quality
    """
    if not ipaddress.ip_address(socket.gethostbyname(host)).is_loopback:
        raise ValueError(f"the sim stream listens on loopback only, not {host!r}")
    if not 0.0 < fps <= 240.0:
        raise ValueError(f"fps must be in (0, 240], got {fps}")
    if not 1 <= quality <= 100:
        raise ValueError(f"quality must be 1..100, got {quality}")
    return StreamHandle(world, host, port, fps, quality, stamp)


__all__ = ["FrameStamp", "StreamHandle", "embed_stamp", "read_stamp", "start_stream",
           "stamp_band_rows", "STREAM_PATH", "FRAME_PATH"]
