"""USB and other V4L2 cameras through OpenCV's V4L2 backend (camera plugin ``v4l2``).

::

    camera:
      driver: v4l2
      device: /dev/v4l/by-id/usb-Vendor_Cam_1234-video-index0   # or /dev/video0, or 0
      fourcc: MJPG
      width: 1280
      height: 720
      fps: 30
      exposure: 150        # raw V4L2 value (UVC: 100 us units); switches auto exposure off
      gain: 0
      focus: 20            # switches autofocus off

Every configured setting is applied in the order V4L2 needs (pixel format, then width and
height together, then frame rate and buffers, then the controls, each auto mode switched off
before its manual value) and read back; a value the camera silently refused fails ``open`` with
:class:`~wocfd.errors.DriverInitializationError` naming the setting, what was asked and what the
camera reports. Frames are stamped with the V4L2 buffer timestamp when it is on
``CLOCK_MONOTONIC`` (the usual case; checked on every frame), otherwise with the receive time;
either way minus ``latency_s`` (see :mod:`wocfd.drivers.opencv_capture` for the freshness
guarantee).
"""

from __future__ import annotations

import logging
import os
import stat
from dataclasses import dataclass
from typing import Literal

import cv2

from wocfd.clock import Clock
from wocfd.errors import DriverInitializationError
from wocfd.typed import require_positive

from .opencv_capture import CaptureCamera

log = logging.getLogger(__name__)

#: A V4L2 buffer timestamp further than this behind the receive time is not trusted.
MAX_TIMESTAMP_AGE_S = 1.0

# UVC auto-exposure menu values as the V4L2 backend passes them through (raw mode)
AUTO_EXPOSURE_MANUAL = 1


@dataclass(frozen=True)
class Setting:
    """One value to apply and read back. ``tolerance`` is absolute, in the property's unit."""

    key: str
    prop: int
    value: float
    tolerance: float = 0.0

    def accepts(self, granted: float) -> bool:
        return abs(granted - self.value) <= self.tolerance


def fourcc_code(text: str) -> int:
    """``"MJPG"`` -> the integer OpenCV uses for ``CAP_PROP_FOURCC``."""
    if len(text) != 4 or not text.isascii():
        raise ValueError(f"fourcc must be four ASCII characters such as MJPG or YUYV, "
                         f"got {text!r}")
    return cv2.VideoWriter_fourcc(*text)


def fourcc_text(code: float) -> str:
    value = int(code)
    return "".join(chr((value >> (8 * i)) & 0xFF) for i in range(4)).rstrip("\x00") or "none"


def device_path(device: int | str) -> str:
    """``0`` or ``"0"`` -> ``/dev/video0``; a path is returned as given."""
    if isinstance(device, int) or (isinstance(device, str) and device.isdigit()):
        index = int(device)
        if index < 0:
            raise ValueError(f"device index must not be negative, got {index}")
        return f"/dev/video{index}"
    if not device:
        raise ValueError("device must be an index or a path such as /dev/video0")
    return device


def check_device_node(path: str) -> str:
    """The real device node behind ``path`` (resolving /dev/v4l/by-id links).

    :raises DriverInitializationError: missing, not a character device, or not accessible
    """
    if not os.path.exists(path):
        raise DriverInitializationError(
            f"no V4L2 device at {path} (unplugged? `wocfd cameras` lists what this machine "
            "sees)")
    real = os.path.realpath(path)
    if not stat.S_ISCHR(os.stat(real).st_mode):
        raise DriverInitializationError(f"{path} is not a device node")
    if not os.access(real, os.R_OK | os.W_OK):
        raise DriverInitializationError(
            f"no permission to open {real}: add the user running wocfd to the 'video' group")
    return real


def refused(setting: Setting, granted: float, set_ok: bool) -> str | None:
    """Why ``setting`` did not take (``None`` when it did)."""
    if setting.accepts(granted):
        return None
    if setting.prop == cv2.CAP_PROP_FOURCC:
        shown_value, shown_granted = fourcc_text(setting.value), fourcc_text(granted)
    else:
        shown_value, shown_granted = f"{setting.value:g}", f"{granted:g}"
    how = "not supported" if not set_ok else "silently refused"
    return f"{setting.key}={shown_value} was {how} (the camera reports {shown_granted})"


def apply_settings(cap, settings: list[Setting], source: str) -> dict[str, float]:
    """Set each value in order, read it back; return what the camera reports.

    :raises DriverInitializationError: on the first setting the camera did not take
    """
    granted_all: dict[str, float] = {}
    for setting in settings:
        set_ok = bool(cap.set(setting.prop, setting.value))
        if setting.prop == cv2.CAP_PROP_FRAME_WIDTH:
            continue        # V4L2 applies width with height: checked after the height
        if setting.prop == cv2.CAP_PROP_FRAME_HEIGHT:
            for pair in settings:
                if pair.prop == cv2.CAP_PROP_FRAME_WIDTH:
                    granted = cap.get(pair.prop)
                    granted_all[pair.key] = granted
                    why = refused(pair, granted, True)
                    if why:
                        raise DriverInitializationError(f"{source}: {why}; `wocfd cameras` "
                                                        "lists the supported modes")
        granted = cap.get(setting.prop)
        granted_all[setting.key] = granted
        why = refused(setting, granted, set_ok)
        if why:
            hint = ("`wocfd cameras` lists the supported modes"
                    if setting.prop in (cv2.CAP_PROP_FOURCC, cv2.CAP_PROP_FRAME_HEIGHT,
                                        cv2.CAP_PROP_FPS)
                    else "check the control's range with `v4l2-ctl --list-ctrls`")
            raise DriverInitializationError(f"{source}: {why}; {hint}")
    return granted_all


class V4l2Camera(CaptureCamera):
    """A V4L2 device read through ``cv2.VideoCapture(path, cv2.CAP_V4L2)``.

    :param device: ``/dev/v4l/by-id/...`` (stable across replugs; recommended), ``/dev/videoN``
        or an index N
    :param fourcc: pixel format (``MJPG`` for full frame rate at high resolution, ``YUYV`` or
        ``GREY`` uncompressed); ``None`` keeps OpenCV's choice
    :param width, height: frame size in pixels; give both or neither
    :param fps: frame rate
    :param buffer_size: V4L2 buffers (1..10); ``None`` keeps OpenCV's 4 (freshness does not
        depend on it)
    :param exposure: manual exposure, raw V4L2 value (UVC: units of 100 us); switches auto
        exposure off. ``None`` leaves exposure as the camera has it
    :param gain: raw V4L2 gain
    :param focus: manual focus, raw V4L2 value; switches autofocus off
    :param timestamps: ``auto`` uses the V4L2 buffer timestamp when it is on CLOCK_MONOTONIC and
        falls back to the receive time; ``buffer`` insists on it; ``receive`` never uses it
    :param latency_s: upper bound of exposure start to buffer timestamp (or to receive time):
        at least the exposure time plus one frame period
    """

    def __init__(self, *, device: int | str = 0, fourcc: str | None = None,
                 width: int | None = None, height: int | None = None, fps: float | None = None,
                 buffer_size: int | None = None, exposure: float | None = None,
                 gain: float | None = None, focus: float | None = None,
                 timestamps: Literal["auto", "buffer", "receive"] = "auto",
                 latency_s: float = 0.1, clock: Clock | None = None,
                 grab_timeout_s: float = 2.0, open_timeout_s: float = 5.0,
                 reconnect_max_s: float = 2.0, discard_frames: int = 1,
                 camera_matrix: list[list[float]] | None = None,
                 dist_coeffs: list[float] | None = None,
                 intrinsics_resolution: tuple[int, int] | None = None):
        super().__init__(clock=clock, grab_timeout_s=grab_timeout_s, latency_s=latency_s,
                         open_timeout_s=open_timeout_s, reconnect_max_s=reconnect_max_s,
                         discard_frames=discard_frames, camera_matrix=camera_matrix,
                         dist_coeffs=dist_coeffs, intrinsics_resolution=intrinsics_resolution)
        self.path = device_path(device)
        if (width is None) != (height is None):
            raise ValueError("give both width and height, or neither")
        if buffer_size is not None and not 1 <= buffer_size <= 10:
            raise ValueError(f"buffer_size must be 1..10, got {buffer_size}")
        if fps is not None:
            require_positive(fps=fps)
        if timestamps not in ("auto", "buffer", "receive"):
            raise ValueError(f"timestamps must be auto, buffer or receive, got {timestamps!r}")
        if (any(v is not None for v in (exposure, gain, focus))
                and os.environ.get("OPENCV_VIDEOIO_V4L_RANGE_NORMALIZED", "0") not in ("", "0")):
            raise ValueError("OPENCV_VIDEOIO_V4L_RANGE_NORMALIZED is set: exposure, gain and "
                             "focus are raw V4L2 values here; unset it")
        self.timestamps = timestamps
        self.settings = self._settings(fourcc, width, height, fps, buffer_size, exposure,
                                       gain, focus)
        self.granted: dict[str, float] = {}
        self._use_buffer_stamps = timestamps != "receive"

    @staticmethod
    def _settings(fourcc, width, height, fps, buffer_size, exposure, gain,
                  focus) -> list[Setting]:
        """The order that works with V4L2: a pixel-format change resets the stream, and width
        takes effect only once height is set too; auto modes off before manual values."""
        out: list[Setting] = []
        if fourcc is not None:
            out.append(Setting("fourcc", cv2.CAP_PROP_FOURCC, fourcc_code(fourcc)))
        if width is not None:
            out.append(Setting("width", cv2.CAP_PROP_FRAME_WIDTH, width))
            out.append(Setting("height", cv2.CAP_PROP_FRAME_HEIGHT, height))
        if fps is not None:
            out.append(Setting("fps", cv2.CAP_PROP_FPS, fps, tolerance=0.02 * fps))
        if buffer_size is not None:
            out.append(Setting("buffer_size", cv2.CAP_PROP_BUFFERSIZE, buffer_size))
        if exposure is not None:
            out.append(Setting("exposure (auto off)", cv2.CAP_PROP_AUTO_EXPOSURE,
                               AUTO_EXPOSURE_MANUAL))
            out.append(Setting("exposure", cv2.CAP_PROP_EXPOSURE, exposure,
                               tolerance=max(1.0, 0.05 * abs(exposure))))
        if gain is not None:
            out.append(Setting("gain", cv2.CAP_PROP_GAIN, gain,
                               tolerance=max(1.0, 0.05 * abs(gain))))
        if focus is not None:
            out.append(Setting("focus (autofocus off)", cv2.CAP_PROP_AUTOFOCUS, 0))
            out.append(Setting("focus", cv2.CAP_PROP_FOCUS, focus,
                               tolerance=max(1.0, 0.05 * abs(focus))))
        return out

    def describe(self) -> str:
        return f"V4L2 camera {self.path}"

    def _open_capture(self) -> cv2.VideoCapture:
        real = check_device_node(self.path)
        cap = cv2.VideoCapture(self.path, cv2.CAP_V4L2)
        if not cap.isOpened():
            raise DriverInitializationError(
                f"OpenCV's V4L2 backend could not open {self.path} ({real}): busy (see "
                f"`fuser {real}`), not a video capture node, or no pixel format OpenCV reads")
        try:
            self.granted = apply_settings(cap, self.settings, self.describe())
        except Exception:
            cap.release()
            raise
        log.info("%s: opened (%s), granted %s", self.describe(), real, self.granted)
        return cap

    def _exposure_start(self, cap, received_mono: float, received: float) -> float:
        if self._use_buffer_stamps:
            buffer_s = cap.get(cv2.CAP_PROP_POS_MSEC) / 1000.0
            behind = received_mono - buffer_s
            if 0.0 <= behind <= MAX_TIMESTAMP_AGE_S:
                return buffer_s + (received - received_mono) - self.latency_s
            if self.timestamps == "buffer":
                # never accepted: grab times out and says why
                self.stamp_problem = (f"V4L2 buffer timestamps are {behind:.3f} s off "
                                      "CLOCK_MONOTONIC and timestamps: buffer insists on them")
                return float("-inf")
            log.warning("%s: V4L2 buffer timestamps are not on CLOCK_MONOTONIC (%.3f s off); "
                        "using the receive time minus latency_s=%g s", self.describe(), behind,
                        self.latency_s)
            self._use_buffer_stamps = False
        return received - self.latency_s

    def _loss_reason(self) -> str:
        if not os.path.exists(self.path):
            return f"device node {self.path} disappeared (unplugged?)"
        return "the camera stopped delivering frames"
