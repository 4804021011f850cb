"""Live-view frames for the web page's camera view: the image with the cusp and the image centre
drawn, a focus and a contrast figure, JPEG-encoded. Pure functions; the device worker calls them
and sends the result to the daemon (``("frame", {...})``)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

#: the device worker sends at most one live frame per this many seconds
MIN_PERIOD_S = 0.1
JPEG_QUALITY = 80


def sharpness(grey: np.ndarray) -> float:
    """Variance of the Laplacian: grows as the image gets sharper (compare the same scene only)."""
    import cv2

    _, std = cv2.meanStdDev(cv2.Laplacian(grey, cv2.CV_64F))  # one pass in C, not numpy's two
    return float(std[0, 0]) ** 2


def contrast(grey: np.ndarray) -> float:
    """The spread of grey levels, 98th minus 2nd percentile (0..255), as ``np.percentile``
    gives it, from the histogram of an 8-bit image: a sort of a megapixel image cost more
    than the rest of a live frame's figures."""
    import cv2

    if grey.dtype != np.uint8 or grey.ndim != 2:
        lo, hi = np.percentile(grey, (2.0, 98.0))
        return float(hi - lo)
    if grey.size < 2 ** 24:  # calcHist counts in float32: exact below 2^24 per bin
        histogram = cv2.calcHist([grey], [0], None, [256], [0, 256]).ravel().astype(np.int64)
    else:
        histogram = np.bincount(grey.ravel(), minlength=256)
    cumulative = np.cumsum(histogram)
    return _percentile(cumulative, 98.0) - _percentile(cumulative, 2.0)


def _percentile(cumulative: np.ndarray, q: float) -> float:
    """``np.percentile(values, q)`` (linear interpolation) from the values' cumulative
    histogram: the order statistics either side of rank q/100 (n - 1), interpolated."""
    rank = q / 100.0 * (int(cumulative[-1]) - 1)
    below = int(math.floor(rank))
    lo = int(np.searchsorted(cumulative, below, side="right"))
    hi = int(np.searchsorted(cumulative, below + 1, side="right"))
    t = rank - below
    if t == 0.0:
        return float(lo)
    return hi - (hi - lo) * (1.0 - t) if t >= 0.5 else lo + (hi - lo) * t  # numpy's _lerp


def detection_summary(detection: Any) -> dict[str, Any] | None:
    if detection is None:
        return None
    return {"u": float(detection.u), "v": float(detection.v), "score": float(detection.score),
            "opening_deg": math.degrees(float(detection.opening_rad))}


def frame_message(grey: np.ndarray, stamp: float, *, detection: Any = None, error: str = "",
                  target_px=None, source: str = "live", purpose: str = "",
                  seq: int = 0) -> dict[str, Any]:
    """The ``frame`` message body for one grey image; ``detection`` None with ``error`` the
    reason when no cusp was found (or none was looked for)."""
    import cv2

    from .vision import draw_detection

    height, width = grey.shape[:2]
    drawn = draw_detection(grey, detection, target_px)
    ok, jpeg = cv2.imencode(".jpg", drawn, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
    return {"jpeg": jpeg.tobytes() if ok else b"", "width": width, "height": height,
            "stamp": float(stamp), "detection": detection_summary(detection), "error": error,
            "focus": sharpness(grey), "contrast": contrast(grey), "source": source,
            "purpose": purpose, "seq": int(seq),
            "centre_px": [(width - 1) / 2.0, (height - 1) / 2.0]}


def live_frame(camera, seq: int) -> dict[str, Any]:
    """Grab one frame from an open camera and look for the cusp nearest the centre. Only the
    camera is touched: the robot never moves for the live view."""
    from . import vision
    from .errors import VisionError

    frame = camera.grab()
    try:
        detection, error = vision.find_cusp(frame.image), ""
    except VisionError as err:
        detection, error = None, str(err)
    return frame_message(frame.image, frame.stamp, detection=detection, error=error, seq=seq)
