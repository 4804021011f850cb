"""The result store in the state directory (default ``/var/lib/wocfd``).

::

    <state_dir>/
      results/wobj-<id>/current.json           the current frame of work object <id>
      results/wobj-<id>/history/<run>.json     every frame ever stored for it, one file per run
      camera/<identity>.json                   the cached camera calibration per robot + camera
      audit/<run>/record.json                  what a run did: transitions, moves, timings
      audit/<run>/<nnn>-<purpose>.png          every image it took, annotated
      audit/<run>/<nnn>-<purpose>.raw.png      the same image as the camera delivered it

Every file is written atomically (temporary file in the same directory, fsync, rename, fsync
of the directory), so a crash at any moment leaves the previous version readable. Every JSON
file carries ``"wocfd_store": <version>`` and a ``"kind"``; a file that is unreadable, foreign
or from a newer wocfd raises :class:`~wocfd.errors.StoreError` naming the file and the reason.
Before such a file would be replaced it is moved aside (``<name>.unreadable-<stamp>``), so
nothing is silently destroyed.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import json
import logging
import math
import os
import re
import shutil
import stat
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from . import geometry
from .calibration.model import CameraCalibration
from .errors import StoreError

log = logging.getLogger(__name__)

STORE_VERSION = 1
_TMP_SUFFIX = ".tmp"
_SAFE = re.compile(r"[^A-Za-z0-9_.-]+")


# --- atomic files ----------------------------------------------------------------------------

def fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY | os.O_DIRECTORY | os.O_CLOEXEC)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def atomic_write(path: Path, data: bytes, mode: int = 0o640) -> None:
    """Replace ``path`` with ``data``: readers see the old or the new file, never a part."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}-{threading.get_ident()}{_TMP_SUFFIX}")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_CLOEXEC, mode)
    try:
        try:
            view = memoryview(data)
            while view:
                view = view[os.write(fd, view):]
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise
    fsync_dir(path.parent)


def make_dirs(path: Path) -> None:
    """``mkdir -p`` that fsyncs every parent it changed, so new directories survive a crash."""
    path = Path(path)
    if path.is_dir():
        return
    make_dirs(path.parent)
    try:
        path.mkdir(mode=0o750)
    except FileExistsError:
        if not path.is_dir():
            raise
        return
    fsync_dir(path.parent)


def dump_json(doc: Mapping[str, Any]) -> bytes:
    return (json.dumps(doc, indent=1, sort_keys=False, allow_nan=False) + "\n").encode()


#: the largest store file read: results and camera calibrations are kilobytes, an audit
#: record of a long run a few megabytes
MAX_FILE_BYTES = {"audit": 64 * 1024 * 1024}
MAX_SMALL_FILE_BYTES = 4 * 1024 * 1024


def read_regular(path: Path, limit: int) -> bytes:
    """The bytes of a regular file of at most ``limit`` bytes. Opened without blocking and
    checked before reading, so a FIFO, a device (``/dev/zero``) or a huge file in the state
    directory is an error at once, never a hang.

    :raises FileNotFoundError: there is no such file
    :raises StoreError: not a regular file, too large, or unreadable
    """
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | os.O_CLOEXEC | os.O_NOCTTY)
    except FileNotFoundError:
        raise
    except OSError as err:
        raise StoreError(f"{path}: cannot read: {err.strerror or err}") from err
    try:
        info = os.fstat(fd)
        if not stat.S_ISREG(info.st_mode):
            raise StoreError(f"{path}: not a regular file")
        if info.st_size > limit:
            raise StoreError(f"{path}: too large ({info.st_size} bytes, at most {limit})")
        chunks, total = [], 0
        while True:
            chunk = os.read(fd, 1 << 20)
            if not chunk:
                return b"".join(chunks)
            total += len(chunk)
            if total > limit:  # it grew while being read
                raise StoreError(f"{path}: too large (more than {limit} bytes)")
            chunks.append(chunk)
    except OSError as err:
        raise StoreError(f"{path}: cannot read: {err.strerror or err}") from err
    finally:
        os.close(fd)


def read_json(path: Path, kind: str) -> dict[str, Any]:
    """A store file of ``kind``.

    :raises FileNotFoundError: there is no such file
    :raises StoreError: it is unreadable, not JSON, foreign, another kind or from a newer wocfd
    """
    raw = read_regular(path, MAX_FILE_BYTES.get(kind, MAX_SMALL_FILE_BYTES))
    try:
        doc = json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise StoreError(f"{path}: not a wocfd store file (not valid JSON: {err})") from err
    except RecursionError as err:
        raise StoreError(f"{path}: not a wocfd store file (JSON nested too deeply)") from err
    if not isinstance(doc, dict) or "wocfd_store" not in doc:
        raise StoreError(f"{path}: not a wocfd store file (no 'wocfd_store' version key)")
    version = doc["wocfd_store"]
    if not isinstance(version, int) or isinstance(version, bool) or version < 1:
        raise StoreError(f"{path}: not a wocfd store file (bad version {version!r})")
    if version > STORE_VERSION:
        raise StoreError(f"{path}: written by a newer wocfd (store version {version}, this "
                         f"wocfd reads up to {STORE_VERSION}); please update wocfd")
    if doc.get("kind") != kind:
        raise StoreError(f"{path}: is a {doc.get('kind')!r} file, expected {kind!r}")
    return doc


def _move_aside(path: Path) -> Path:
    aside = path.with_name(f"{path.name}.unreadable-{time.strftime('%Y%m%dT%H%M%S')}")
    os.replace(path, aside)
    fsync_dir(path.parent)
    log.warning("moved unreadable %s aside to %s", path, aside.name)
    return aside


def utc_now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="milliseconds")


# --- PNG -------------------------------------------------------------------------------------

def encode_png(image: np.ndarray) -> bytes:
    """A PNG of a grey (H, W) or BGR (H, W, 3) uint8 image, through OpenCV's encoder."""
    import cv2

    img = np.asarray(image)
    if img.dtype != np.uint8 or img.ndim not in (2, 3) or (img.ndim == 3 and img.shape[2] != 3):
        raise ValueError(f"cannot encode a {img.dtype} image of shape {img.shape} as PNG")
    ok, data = cv2.imencode(".png", img, [cv2.IMWRITE_PNG_COMPRESSION, 3])
    if not ok:
        raise ValueError(f"OpenCV could not encode a {img.shape} image as PNG")
    return data.tobytes()


# --- records ---------------------------------------------------------------------------------

@dataclass(frozen=True)
class StoredResult:
    """The frame of one work object as stored by one run."""

    work_object: int
    name: str
    base_T_wobj: np.ndarray
    run_id: str
    time_utc: str
    camera_calibration_reused: bool
    path: Path
    details: Mapping[str, Any] = field(default_factory=dict)


def _matrix(value: Any, path: Path, key: str) -> np.ndarray:
    try:
        m = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as err:
        raise StoreError(f"{path}: {key} is not a matrix") from err
    if m.shape != (4, 4) or not np.all(np.isfinite(m)):
        raise StoreError(f"{path}: {key} is not a finite 4x4 transform")
    r = m[:3, :3]
    if np.max(np.abs(r.T @ r - np.eye(3))) > 1e-6 or np.linalg.det(r) <= 0.0:
        raise StoreError(f"{path}: {key} does not hold a proper rotation")
    return m


def _stored_result(doc: Mapping[str, Any], path: Path) -> StoredResult:
    try:
        wobj = doc["work_object"]
        return StoredResult(work_object=int(wobj["id"]), name=str(wobj.get("name", "")),
                            base_T_wobj=_matrix(doc["base_T_wobj"], path, "base_T_wobj"),
                            run_id=str(doc["run_id"]), time_utc=str(doc["time_utc"]),
                            camera_calibration_reused=bool(doc.get("camera_calibration_reused")),
                            path=path, details=doc.get("details", {}))
    except StoreError:
        raise
    except (KeyError, TypeError, ValueError) as err:
        raise StoreError(f"{path}: not a valid result record ({type(err).__name__}: {err})") \
            from err


def camera_identity(robot: Mapping[str, Any], camera: Mapping[str, Any]) -> str:
    """A file-name-safe key for one robot + camera: the driver names and the options that
    identify the devices (everything in the config blocks, canonically ordered)."""
    canon = json.dumps({"robot": robot, "camera": camera}, sort_keys=True, default=str)
    digest = hashlib.sha256(canon.encode()).hexdigest()[:12]
    label = _SAFE.sub("_", f"{robot.get('driver', 'robot')}-{camera.get('driver', 'camera')}")
    return f"{label}-{digest}"


class Store:
    """Results, history, camera calibrations and audit records in ``root``.

    :param keep_runs: audit records kept (newest first)
    :param keep_days: audit records older than this are deleted (0 = no age limit)
    :raises StoreError: ``root`` cannot be created or written
    """

    def __init__(self, root: str | Path, *, keep_runs: int = 200, keep_days: float = 0.0,
                 images: bool = True, housekeeping: bool = True, probe: bool = True):
        self.root = Path(root)
        self.keep_runs = keep_runs
        self.keep_days = keep_days
        self.images = images
        self._lock = threading.Lock()
        self._run_counter = 0
        try:
            for sub in ("results", "camera", "audit"):
                make_dirs(self.root / sub)
        except OSError as err:
            raise StoreError(f"state directory {self.root}: not usable: "
                             f"{err.strerror or err}") from err
        if probe:
            problem = self.write_problem()
            if problem:
                raise StoreError(f"state directory {self.root}: not usable: {problem}")
        if housekeeping:  # only the process that owns the directory, once at its start
            self.housekeeping()

    def write_problem(self) -> str:
        """Why nothing can be written to the state directory now ("" when it can): a small
        file is written, synced and removed, as a result would be."""
        probe = self.root / f".probe-{os.getpid()}"
        try:
            atomic_write(probe, b"wocfd write probe\n" * 16)
            probe.unlink()
        except OSError as err:
            return str(err.strerror or err)
        return ""

    # results ---------------------------------------------------------------------------------
    def _wobj_dir(self, wobj: int) -> Path:
        return self.root / "results" / f"wobj-{int(wobj)}"

    def current(self, wobj: int) -> StoredResult | None:
        """The current frame of work object ``wobj``, or None when none was stored.

        :raises StoreError: the file exists but is unreadable or foreign
        """
        path = self._wobj_dir(wobj) / "current.json"
        try:
            doc = read_json(path, "result")
        except FileNotFoundError:
            return None
        return self._checked_result(doc, path, wobj)

    @staticmethod
    def _checked_result(doc: Mapping[str, Any], path: Path, wobj: int) -> StoredResult:
        result = _stored_result(doc, path)
        if result.work_object != int(wobj):
            raise StoreError(f"{path}: holds work object {result.work_object}, not {wobj}")
        return result

    def history(self, wobj: int) -> list[StoredResult]:
        """Every stored frame of ``wobj``, oldest first; unreadable entries are logged and
        skipped (the history never blocks the current result)."""
        out = []
        hdir = self._wobj_dir(wobj) / "history"
        if not hdir.is_dir():
            return out
        for path in sorted(hdir.glob("*.json")):
            try:
                out.append(_stored_result(read_json(path, "result"), path))
            except (StoreError, OSError) as err:
                log.error("skipping history entry: %s", err)
        return out

    def save_result(self, wobj: int, name: str, base_T_wobj: np.ndarray, run_id: str, *,
                    camera_calibration_reused: bool, details: Mapping[str, Any]) -> StoredResult:
        """Store a new current frame for ``wobj`` (history entry first, then current)."""
        base_T_wobj = np.asarray(base_T_wobj, dtype=float)
        xyz, rpy = geometry.pose_to_xyz_rpy_deg(base_T_wobj)
        doc = {
            "wocfd_store": STORE_VERSION, "kind": "result",
            "work_object": {"id": int(wobj), "name": name},
            "run_id": run_id, "time_utc": utc_now(),
            "base_T_wobj": base_T_wobj.tolist(),
            "xyz_mm": [float(v) for v in xyz], "rpy_deg": [float(v) for v in rpy],
            "camera_calibration_reused": bool(camera_calibration_reused),
            "details": _jsonable(details),
        }
        data = dump_json(doc)
        wdir = self._wobj_dir(wobj)
        with self._lock:
            make_dirs(wdir / "history")
            atomic_write(wdir / "history" / f"{_SAFE.sub('_', run_id)}.json", data)
            current = wdir / "current.json"
            self._aside_if_unreadable(current, "result",
                                      lambda doc: self._checked_result(doc, current, wobj))
            atomic_write(current, data)
        return _stored_result(doc, current)

    def _aside_if_unreadable(self, path: Path, kind: str, check=None) -> None:
        """Keep a file that wocfd cannot use before it is replaced: unreadable, foreign, or
        with content ``check`` refuses (a non-rotation, NaN, another work object's id)."""
        if not os.path.lexists(path):
            return
        try:
            doc = read_json(path, kind)
            if check is not None:
                check(doc)
        except StoreError:
            _move_aside(path)
        except FileNotFoundError:
            pass

    # camera calibration ----------------------------------------------------------------------
    def camera_calibration(self, identity: str) -> CameraCalibration | None:
        """The cached camera calibration of ``identity`` or None.

        :raises StoreError: the cache file is unreadable or foreign
        """
        path = self.root / "camera" / f"{identity}.json"
        try:
            doc = read_json(path, "camera_calibration")
        except FileNotFoundError:
            return None
        try:
            return CameraCalibration.from_dict(doc["calibration"])
        except (KeyError, TypeError, ValueError) as err:
            raise StoreError(f"{path}: not a valid camera calibration "
                             f"({type(err).__name__}: {err})") from err

    def save_camera_calibration(self, identity: str, calibration: CameraCalibration, run_id: str,
                                devices: Mapping[str, Any]) -> Path:
        path = self.root / "camera" / f"{identity}.json"
        doc = {"wocfd_store": STORE_VERSION, "kind": "camera_calibration", "run_id": run_id,
               "time_utc": utc_now(), "devices": _jsonable(devices),
               "calibration": calibration.to_dict()}
        def check(doc):
            try:
                CameraCalibration.from_dict(doc["calibration"])
            except (KeyError, TypeError, ValueError) as err:
                raise StoreError(f"{path}: not a valid camera calibration") from err
        with self._lock:
            self._aside_if_unreadable(path, "camera_calibration", check)
            atomic_write(path, dump_json(doc))
        return path

    def forget_camera_calibration(self, identity: str) -> bool:
        """Drop the cached camera calibration (it is kept as ``.forgotten-<stamp>``)."""
        path = self.root / "camera" / f"{identity}.json"
        if not path.exists():
            return False
        os.replace(path, path.with_name(f"{path.name}.forgotten-{time.strftime('%Y%m%dT%H%M%S')}"))
        fsync_dir(path.parent)
        return True

    # audit -----------------------------------------------------------------------------------
    def new_run_id(self, verb: str, wobj: int) -> str:
        with self._lock:
            self._run_counter += 1
            stamp = _dt.datetime.now(_dt.timezone.utc).strftime("%Y%m%dT%H%M%S.%fZ")
            return f"{stamp}-{verb.lower()}-w{int(wobj)}-{os.getpid()}-{self._run_counter}"

    def begin_audit(self, run_id: str, meta: Mapping[str, Any]) -> AuditRecord:
        return AuditRecord(self, run_id, meta)

    def audit_runs(self) -> list[str]:
        """Run ids with an audit record, oldest first."""
        return sorted(p.name for p in (self.root / "audit").iterdir() if p.is_dir())

    def read_audit(self, run_id: str) -> dict[str, Any]:
        return read_json(self.root / "audit" / run_id / "record.json", "audit")

    def prune_audit(self, keep: set[str] = frozenset()) -> list[str]:
        """Delete audit records beyond ``keep_runs`` or older than ``keep_days``; returns them."""
        runs = self.audit_runs()
        doomed = set(runs[:-self.keep_runs]) if len(runs) > self.keep_runs else set()
        if self.keep_days > 0.0:
            limit = time.time() - self.keep_days * 86400.0
            for run in runs:
                try:
                    if (self.root / "audit" / run).stat().st_mtime < limit:
                        doomed.add(run)
                except OSError:
                    pass
        removed = []
        for run in sorted(doomed - set(keep)):
            shutil.rmtree(self.root / "audit" / run, ignore_errors=True)
            removed.append(run)
        if removed:
            fsync_dir(self.root / "audit")
        return removed

    # start-up housekeeping -------------------------------------------------------------------
    def housekeeping(self) -> None:
        """After a crash of the writer: drop its temporary files, close its open records."""
        self._remove_stale_temporaries()
        self._close_interrupted_runs()

    def _remove_stale_temporaries(self) -> None:
        """Temporary files left by a crash mid-write: the target still holds the old data."""
        for dirpath, _dirs, files in os.walk(self.root):
            for name in files:
                if name.startswith(".") and name.endswith(_TMP_SUFFIX):
                    try:
                        os.unlink(os.path.join(dirpath, name))
                        log.info("removed a temporary file left by a crash: %s",
                                 os.path.join(dirpath, name))
                    except OSError:
                        pass

    def _close_interrupted_runs(self) -> None:
        """Audit records still marked running belong to a process that died: say so."""
        for run in self.audit_runs():
            self.mark_interrupted(run)

    def mark_interrupted(self, run: str, message: str = "") -> None:
        """Close the record of ``run`` if it still says RUNNING (its process died)."""
        path = self.root / "audit" / run / "record.json"
        make_dirs(path.parent)  # a run that died before it began still gets its record
        try:
            doc = read_json(path, "audit")
        except FileNotFoundError:  # killed before the record's first write
            doc = {"wocfd_store": STORE_VERSION, "kind": "audit", "run_id": run,
                   "outcome": "RUNNING", "transitions": [], "moves": [], "images": []}
        except StoreError as err:
            log.error("audit record unreadable: %s", err)
            return
        if doc.get("outcome") == "RUNNING":
            doc["outcome"] = "INTERRUPTED"
            doc["message"] = message or "the daemon stopped during this run (crash or kill)"
            atomic_write(path, dump_json(doc))
            log.warning("audit record %s: run was interrupted", run)


class AuditRecord:
    """The audit record of one run, written as it goes: images at once, the record at every
    state transition and at the end, so a crash leaves what happened up to then."""

    def __init__(self, store: Store, run_id: str, meta: Mapping[str, Any]):
        self.store = store
        self.run_id = run_id
        self.dir = store.root / "audit" / _SAFE.sub("_", run_id)
        self._lock = threading.Lock()
        self._t0 = time.monotonic()
        self._images = 0
        self.doc: dict[str, Any] = {
            "wocfd_store": STORE_VERSION, "kind": "audit", "run_id": run_id,
            "started_utc": utc_now(), "finished_utc": None, "outcome": "RUNNING",
            "code": None, "message": "", **_jsonable(meta),
            "transitions": [], "moves": [], "images": [], "progress": [], "timings": {},
        }
        make_dirs(self.dir)
        self._flush()

    def _t(self) -> float:
        return round(time.monotonic() - self._t0, 6)

    def _flush(self) -> None:
        atomic_write(self.dir / "record.json", dump_json(self.doc))

    def transition(self, old: str, new: str, reason: str) -> None:
        with self._lock:
            self.doc["transitions"].append({"t_s": self._t(), "from": old, "to": new,
                                            "reason": reason})
            self._flush()

    def move(self, commanded: np.ndarray, reached: np.ndarray, duration_s: float) -> None:
        with self._lock:
            self.doc["moves"].append({"t_s": self._t(),
                                      "commanded": np.asarray(commanded, float).tolist(),
                                      "reached": np.asarray(reached, float).tolist(),
                                      "duration_s": float(duration_s)})

    def image(self, image: np.ndarray, stamp: float, purpose: str, detection: Any,
              raw: np.ndarray | None = None) -> None:
        """One image: ``image`` as drawn for people, ``raw`` as taken (what a replay re-reads)."""
        with self._lock:
            self._images += 1
            entry = {"t_s": self._t(), "stamp": float(stamp), "purpose": purpose,
                     "detection": _jsonable(detection)}
            if self.store.images:
                stem = f"{self._images:03d}-{_SAFE.sub('_', purpose)[:40] or 'image'}"
                atomic_write(self.dir / f"{stem}.png", encode_png(image))
                entry["file"] = f"{stem}.png"
                if raw is not None:
                    atomic_write(self.dir / f"{stem}.raw.png", encode_png(raw))
                    entry["raw_file"] = f"{stem}.raw.png"
            self.doc["images"].append(entry)

    def robot_call(self, call: Mapping[str, Any]) -> None:
        """One call the calibration made on the robot and its answer (a replay hands it back)."""
        with self._lock:
            self.doc.setdefault("robot_calls", []).append({"t_s": self._t(), **_jsonable(call)})

    def note(self, key: str, value: Any) -> None:
        """Keep ``value`` under ``key`` in the record (written with the next flush)."""
        with self._lock:
            self.doc[key] = _jsonable(value)

    def progress(self, fraction: float, message: str) -> None:
        with self._lock:
            self.doc["progress"].append({"t_s": self._t(), "fraction": float(fraction),
                                         "message": message})

    def finish(self, outcome: str, *, code: str | None = None, message: str = "",
               timings: Mapping[str, Any] | None = None,
               result: Mapping[str, Any] | None = None) -> None:
        with self._lock:
            self.doc.update(finished_utc=utc_now(), outcome=outcome, code=code, message=message)
            self.doc["timings"] = {"wall_s": self._t(), **_jsonable(timings or {})}
            if result is not None:
                self.doc["result"] = _jsonable(result)
            self._flush()


def _jsonable(value: Any) -> Any:
    """Plain JSON data from numpy arrays, dataclasses with ``to_dict`` and the like; anything
    else becomes its ``repr`` so that a record can always be written."""
    if value is None or isinstance(value, (bool, int, str)):
        return value
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, np.generic):
        return _jsonable(value.item())
    if isinstance(value, np.ndarray):
        return _jsonable(value.tolist())
    if isinstance(value, Mapping):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    to_dict = getattr(value, "to_dict", None)
    if callable(to_dict):
        try:
            return _jsonable(to_dict())
        except Exception:  # noqa: BLE001 (a broken to_dict must not lose the record)
            pass
    if hasattr(value, "__dataclass_fields__"):
        return {k: _jsonable(getattr(value, k)) for k in value.__dataclass_fields__}
    return repr(value)
