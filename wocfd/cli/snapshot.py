"""``wocfd snapshot``: grab one frame, find the cusp, write an annotated PNG, print the result.

The first thing an integrator runs after mounting a camera::

    wocfd snapshot --source /dev/v4l/by-id/usb-...-video-index0 --out view.png
    wocfd snapshot --config /etc/wocfd/wocfd.yaml --out view.png --json

Pixel coordinates follow OpenCV: the centre of the top-left pixel is (0, 0), x to the right,
y down; the image centre of a W x H image is ((W - 1) / 2, (H - 1) / 2).
"""

from __future__ import annotations

import json
import math
import os
import re
import sys
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import ConfigError, VisionError
from ..plugins import CAMERA_GROUP, Camera, create_plugin

_URL = re.compile(r"^[A-Za-z][A-Za-z0-9+.-]*://")


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "snapshot", help="grab one frame, detect the cusp, write an annotated PNG",
        description="Grab one frame from a camera, run the cusp detector, write a PNG with the "
                    "detected cusp and the image centre drawn, and print the detection (pixel "
                    "coordinates in OpenCV's convention: the centre of the top-left pixel is "
                    "(0, 0)). Exits 0 when a cusp was found, 1 when not (the PNG is written "
                    "either way), 2 on errors.")
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--config", metavar="FILE",
                        help="use the camera block of this daemon config")
    source.add_argument("--source", metavar="DEVICE_OR_URL",
                        help="/dev/videoN, an index, /dev/v4l/by-id/..., a stream URL "
                             "(http://, rtsp://), an image, folder or video file, or 'sim'")
    parser.add_argument("--out", required=True, metavar="FILE.png",
                        help="where to write the annotated image")
    parser.add_argument("--json", action="store_true",
                        help="print one JSON object on stdout instead of text")
    parser.add_argument("--timeout", type=float, default=None, metavar="S",
                        help="how long to wait for a frame (default: the plugin's)")
    parser.set_defaults(func=run)


# --- building the camera -----------------------------------------------------------------------

def camera_from_source(source: str) -> Camera:
    """The camera plugin a ``--source`` string names.

    :raises ConfigError: when the string is none of the recognised forms
    """
    if source == "sim" or source.startswith("sim:"):
        world = source.partition(":")[2] or "default"
        return create_plugin(CAMERA_GROUP, {"driver": "sim", "world": world}, file="--source",
                             key="camera")
    if source.isdigit() or source.startswith("/dev/"):
        options: dict[str, Any] = {"driver": "v4l2", "device": source}
    elif _URL.match(source):
        options = {"driver": "stream", "url": source}
    elif os.path.exists(source) or any(ch in source for ch in "%*?["):
        options = {"driver": "replay", "path": source}
    else:
        raise ConfigError("--source", source,
                          "not a device (/dev/videoN, N), a URL (scheme://...) or an existing "
                          "image, folder or video")
    return create_plugin(CAMERA_GROUP, options, file="--source", key="camera")


def camera_from_config(path: str) -> Camera:
    """The camera block of a daemon config, built (not opened).

    :raises ConfigError: naming file, key and reason
    """
    from ..config import load_config

    return load_config(path).build_camera()


# --- detection and drawing ---------------------------------------------------------------------

def image_centre(image: np.ndarray) -> tuple[float, float]:
    """The centre of ``image`` in OpenCV's pixel convention."""
    height, width = image.shape[:2]
    return (width - 1) / 2.0, (height - 1) / 2.0


def detect(image: np.ndarray) -> tuple[Any | None, str | None]:
    """``(detection, None)`` or ``(None, why not)``."""
    from .. import vision
    try:
        return vision.find_cusp(image), None
    except VisionError as err:
        return None, str(err)


def detection_fields(detection: Any) -> dict[str, Any]:
    """The detection as plain JSON values (angles in degrees)."""
    return {"x": float(detection.u), "y": float(detection.v), "score": float(detection.score),
            "opening_deg": math.degrees(detection.opening_rad),
            "bisector_deg": math.degrees(detection.bisector_rad),
            "truncated": bool(detection.truncated)}


def annotate(image: np.ndarray, detection: Any | None, source: str) -> np.ndarray:
    """A BGR copy of the grey ``image`` with the image centre (blue cross), the detected cusp
    (legs green, vertex ring red; drawn by :func:`wocfd.vision.draw_detection`), its numbers
    and the source's name in the top-left corner."""
    from .. import vision

    return vision.draw_detection(image, detection, target_px=image_centre(image),
                                 extra_lines=[source])


def write_png(path: str, image: np.ndarray) -> None:
    """Write ``image`` as PNG atomically (temporary file, fsync, rename).

    :raises ConfigError: when the folder does not exist or is not writable
    """
    import cv2

    from ..store import atomic_write

    ok, data = cv2.imencode(".png", image)
    if not ok:
        raise ConfigError("--out", path, "PNG encoding failed")
    try:
        atomic_write(Path(path), data.tobytes(), mode=0o666)   # the umask decides, as for cp
    except OSError as err:
        raise ConfigError("--out", path, f"cannot write there: {err.strerror}") from err


# --- the command -------------------------------------------------------------------------------

def run(args) -> int:
    if not args.out.lower().endswith(".png"):
        raise ConfigError("--out", args.out, "must end in .png")
    camera = camera_from_config(args.config) if args.config else camera_from_source(args.source)
    describe = getattr(camera, "describe", None)
    name = describe() if callable(describe) else type(camera).__name__
    with camera:
        frame = camera.grab(timeout_s=args.timeout)
    image = frame.image
    height, width = image.shape
    cx, cy = image_centre(image)
    detection, why_not = detect(image)
    result: dict[str, Any] = {
        "source": name,
        "out": args.out,
        "image": {"width": width, "height": height},
        "frame_stamp": frame.stamp,
        "image_centre_px": [cx, cy],
        "cusp": None,
        "offset_from_centre_px": None,
        "error": None if detection is not None else f"no cusp found: {why_not}",
    }
    if detection is not None:
        fields = detection_fields(detection)
        result["cusp"] = fields
        result["offset_from_centre_px"] = [fields["x"] - cx, fields["y"] - cy]
    write_png(args.out, annotate(image, detection, name))

    if args.json:
        json.dump(result, sys.stdout)
        sys.stdout.write("\n")
    else:
        print(f"camera: {name}, {width} x {height} px")
        if detection is not None:
            f = result["cusp"]
            dx, dy = result["offset_from_centre_px"]
            print(f"cusp:   x = {f['x']:.3f} px, y = {f['y']:.3f} px, score {f['score']:.3f}")
            print(f"centre: x = {cx:.3f} px, y = {cy:.3f} px; the cusp is {abs(dx):.3f} px "
                  f"{'right' if dx >= 0 else 'left'} and {abs(dy):.3f} px "
                  f"{'below' if dy >= 0 else 'above'} it")
        else:
            print(f"cusp:   none found ({why_not})")
            print(f"centre: x = {cx:.3f} px, y = {cy:.3f} px")
        print("pixels: OpenCV convention, the centre of the top-left pixel is (0, 0)")
        print(f"wrote {args.out}")
    return 0 if detection is not None else 1
