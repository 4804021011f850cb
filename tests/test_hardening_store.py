"""Hostile files in the state directory (issue 11, item 10): each test is named after the
behaviour that failed before its fix."""

import json
import os
import threading

import numpy as np
import pytest

from test_store import camera_calibration, frame, save
from wocfd.errors import StoreError
from wocfd.store import Store

NESTED = ("[" * 100_000 + "]" * 100_000).encode()


def in_time(fn, seconds=5.0):
    """``fn()`` in a thread; fails the test (instead of hanging it) when it blocks."""
    out = {}

    def target():
        try:
            out["value"] = fn()
        except BaseException as err:  # noqa: BLE001 - handed to the test
            out["error"] = err
    thread = threading.Thread(target=target, daemon=True)
    thread.start()
    thread.join(seconds)
    assert not thread.is_alive(), f"blocked for more than {seconds} s"
    if "error" in out:
        raise out["error"]
    return out.get("value")


def current_path(store, wobj=1):
    path = store.root / "results" / f"wobj-{wobj}" / "current.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    return path


def asides(path):
    return sorted(p.name for p in path.parent.glob(path.name + ".unreadable-*"))


def test_a_deeply_nested_current_json_is_a_store_error_and_moved_aside_on_save(tmp_path):
    store = Store(tmp_path)
    path = current_path(store)
    path.write_bytes(NESTED)
    with pytest.raises(StoreError, match="nested"):
        store.current(1)
    save(store)
    assert store.current(1) is not None and len(asides(path)) == 1


def test_a_deeply_nested_camera_file_is_a_store_error_and_moved_aside_on_save(tmp_path):
    store = Store(tmp_path)
    path = store.root / "camera" / "cam.json"
    path.write_bytes(NESTED)
    with pytest.raises(StoreError):
        store.camera_calibration("cam")
    store.save_camera_calibration("cam", camera_calibration(), "r1", {})
    assert store.camera_calibration("cam") is not None and len(asides(path)) == 1


def test_a_deeply_nested_audit_record_does_not_stop_the_store_from_opening(tmp_path):
    (tmp_path / "audit" / "run-1").mkdir(parents=True)
    (tmp_path / "audit" / "run-1" / "record.json").write_bytes(NESTED)
    Store(tmp_path)  # housekeeping reads every record


def test_a_fifo_as_current_json_is_refused_without_blocking(tmp_path):
    store = Store(tmp_path)
    path = current_path(store)
    os.mkfifo(path)
    with pytest.raises(StoreError, match="not a regular file"):
        in_time(lambda: store.current(1))
    in_time(lambda: save(store))
    assert store.current(1) is not None and len(asides(path)) == 1


def test_a_symlink_to_dev_zero_is_refused_without_reading_it(tmp_path):
    store = Store(tmp_path)
    path = current_path(store)
    path.symlink_to("/dev/zero")
    with pytest.raises(StoreError, match="not a regular file"):
        in_time(lambda: store.current(1), 2.0)


def test_an_oversized_file_is_refused_without_reading_it(tmp_path):
    store = Store(tmp_path)
    path = current_path(store)
    with open(path, "wb") as f:
        f.truncate(200 * 1024 * 1024)  # sparse: costs no disk
    with pytest.raises(StoreError, match="too large"):
        in_time(lambda: store.current(1), 2.0)


def _result_doc(wobj=1, matrix=None):
    m = frame() if matrix is None else matrix
    return {"wocfd_store": 1, "kind": "result", "work_object": {"id": wobj, "name": "w"},
            "run_id": "old", "time_utc": "2026-01-01T00:00:00Z",
            "base_T_wobj": np.asarray(m).tolist()}


@pytest.mark.parametrize("doc", [
    _result_doc(matrix=np.diag([1.0, 2.0, 1.0, 1.0])),                  # not a rotation
    {**_result_doc(), "base_T_wobj": [[float("nan")] * 4] * 4},         # NaN
    _result_doc(wobj=2),                                                 # another work object
], ids=["not-a-rotation", "nan", "other-work-object"])
def test_a_current_file_with_bad_content_is_kept_aside_when_overwritten(tmp_path, doc):
    store = Store(tmp_path)
    path = current_path(store)
    path.write_text(json.dumps(doc))  # NaN is written as the bare token, as a foreign tool would
    with pytest.raises(StoreError):
        store.current(1)
    save(store)
    assert store.current(1).run_id == "r1"
    assert len(asides(path)) == 1, "the unreadable file was overwritten without a copy"
