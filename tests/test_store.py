import json
import os
import random
import signal
import subprocess
import sys
import textwrap
import time

import cv2
import numpy as np
import pytest

from wocfd import geometry
from wocfd.calibration.model import CameraCalibration
from wocfd.errors import StoreError
from wocfd.store import Store, atomic_write, camera_identity, encode_png


def frame(x=400.0, yaw=-36.0):
    return geometry.pose_from_xyz_rpy_deg([x, 70.0, 90.0], [180.0, 0.0, yaw])


def camera_calibration(scale=2.0):
    return CameraCalibration(geometry.rot_z(0.3), scale, np.array([0.0, 1.0, 250.0]), np.eye(4),
                             (640.0, 360.0), (1280, 720), {"residual_px": 0.1})


def save(store, wobj=1, x=400.0, run="r1"):
    return store.save_result(wobj, "fixture", frame(x), run, camera_calibration_reused=False,
                             details={"residual_mm": 0.01, "array": np.arange(3)})


def test_result_round_trip_and_history(tmp_path):
    store = Store(tmp_path)
    assert store.current(1) is None and store.history(1) == []
    save(store, x=400.0, run="20260101T000000-a")
    save(store, x=401.5, run="20260101T000001-b")
    current = store.current(1)
    np.testing.assert_allclose(current.base_T_wobj, frame(401.5))
    assert current.run_id == "20260101T000001-b" and current.name == "fixture"
    assert [h.run_id for h in store.history(1)] == ["20260101T000000-a", "20260101T000001-b"]
    assert store.current(2) is None
    reopened = Store(tmp_path)
    np.testing.assert_allclose(reopened.current(1).base_T_wobj, frame(401.5))
    assert not [p for p in tmp_path.rglob("*") if p.name.endswith(".tmp")]


@pytest.mark.parametrize("content, reason", [
    (b"\x00\xff garbage", "not valid JSON"),
    (b'{"some": "other program"}', "no 'wocfd_store' version key"),
    (b'[1, 2, 3]', "no 'wocfd_store' version key"),
    (b'{"wocfd_store": 99, "kind": "result"}', "written by a newer wocfd"),
    (b'{"wocfd_store": 1, "kind": "audit"}', "is a 'audit' file, expected 'result'"),
    (b'{"wocfd_store": 1, "kind": "result"}', "not a valid result record"),
])
def test_unreadable_or_foreign_result_is_a_clear_error(tmp_path, content, reason):
    store = Store(tmp_path)
    path = tmp_path / "results" / "wobj-1" / "current.json"
    path.parent.mkdir(parents=True)
    path.write_bytes(content)
    with pytest.raises(StoreError) as err:
        store.current(1)
    assert str(path) in str(err.value) and reason in str(err.value)


def test_a_result_that_is_not_a_rotation_is_refused(tmp_path):
    store = Store(tmp_path)
    stored = save(store)
    doc = json.loads(stored.path.read_text())
    doc["base_T_wobj"][0][0] = 5.0
    stored.path.write_text(json.dumps(doc))
    with pytest.raises(StoreError, match="proper rotation"):
        store.current(1)


def test_saving_over_an_unreadable_file_moves_it_aside(tmp_path):
    store = Store(tmp_path)
    path = tmp_path / "results" / "wobj-1" / "current.json"
    path.parent.mkdir(parents=True)
    path.write_bytes(b"not ours")
    save(store)
    assert store.current(1) is not None
    aside = list(path.parent.glob("current.json.unreadable-*"))
    assert len(aside) == 1 and aside[0].read_bytes() == b"not ours"


def test_an_unreadable_history_entry_is_skipped(tmp_path):
    store = Store(tmp_path)
    save(store, run="a")
    (tmp_path / "results" / "wobj-1" / "history" / "b.json").write_text("{")
    save(store, run="c")
    assert [h.run_id for h in store.history(1)] == ["a", "c"]


def test_camera_calibration_cache(tmp_path):
    store = Store(tmp_path)
    identity = camera_identity({"driver": "ur_rtde", "host": "10.0.0.1"}, {"driver": "v4l2"})
    assert identity == camera_identity({"host": "10.0.0.1", "driver": "ur_rtde"},
                                       {"driver": "v4l2"})
    assert identity != camera_identity({"driver": "ur_rtde", "host": "10.0.0.2"},
                                       {"driver": "v4l2"})
    assert identity.startswith("ur_rtde-v4l2-")
    assert store.camera_calibration(identity) is None
    store.save_camera_calibration(identity, camera_calibration(), "run-1", {"robot": {}})
    cached = store.camera_calibration(identity)
    np.testing.assert_allclose(cached.flange_R_camera, geometry.rot_z(0.3))
    assert cached.scale_px_per_mm == 2.0 and cached.image_size == (1280, 720)
    assert store.forget_camera_calibration(identity)
    assert store.camera_calibration(identity) is None
    assert not store.forget_camera_calibration(identity)


def test_a_broken_camera_calibration_is_a_clear_error(tmp_path):
    store = Store(tmp_path)
    path = tmp_path / "camera" / "x.json"
    path.write_text('{"wocfd_store": 1, "kind": "camera_calibration", "calibration": {}}')
    with pytest.raises(StoreError, match="not a valid camera calibration"):
        store.camera_calibration("x")


def test_png_encoder_round_trips_grey_and_colour():
    rng = np.random.default_rng(3)
    grey = rng.integers(0, 256, (37, 53), dtype=np.uint8)
    bgr = rng.integers(0, 256, (20, 30, 3), dtype=np.uint8)
    for image in (grey, bgr):
        decoded = cv2.imdecode(np.frombuffer(encode_png(image), np.uint8), cv2.IMREAD_UNCHANGED)
        np.testing.assert_array_equal(decoded, image)
    with pytest.raises(ValueError):
        encode_png(np.zeros((4, 4), np.float32))


def test_audit_record(tmp_path):
    store = Store(tmp_path)
    run = store.new_run_id("CAL", 1)
    audit = store.begin_audit(run, {"verb": "CAL"})
    assert store.read_audit(run)["outcome"] == "RUNNING"
    audit.transition("IDLE", "CAMERA_ORIENTATION", "start")
    audit.move(np.eye(4), np.eye(4), 0.5)
    raw = np.random.default_rng(4).integers(0, 256, (10, 12), dtype=np.uint8)
    audit.image(np.full((10, 12, 3), 200, np.uint8), 1.25, "orientation x", {"px": (1.0, 2.0)},
                raw=raw)
    audit.progress(0.5, "half")
    audit.finish("DONE", timings={"robot_time_s": 3.0}, result={"base_T_wobj": np.eye(4)})
    doc = store.read_audit(run)
    assert doc["outcome"] == "DONE" and doc["verb"] == "CAL"
    assert doc["transitions"][0]["to"] == "CAMERA_ORIENTATION"
    assert doc["moves"][0]["duration_s"] == 0.5
    image = doc["images"][0]
    assert image["detection"] == {"px": [1.0, 2.0]}
    png = cv2.imread(str(tmp_path / "audit" / run / image["file"]), cv2.IMREAD_UNCHANGED)
    assert png.shape == (10, 12, 3)
    kept = cv2.imread(str(tmp_path / "audit" / run / image["raw_file"]), cv2.IMREAD_UNCHANGED)
    np.testing.assert_array_equal(kept, raw)   # the raw image is kept bit for bit
    assert doc["timings"]["robot_time_s"] == 3.0 and doc["timings"]["wall_s"] >= 0.0


def test_audit_retention_keeps_the_newest(tmp_path):
    store = Store(tmp_path, keep_runs=3)
    runs = [store.new_run_id("CAL", 1) for _ in range(5)]
    for run in runs:
        store.begin_audit(run, {}).finish("DONE")
    removed = store.prune_audit()
    assert removed == runs[:2]
    assert store.audit_runs() == runs[2:]


def test_audit_retention_by_age(tmp_path):
    store = Store(tmp_path, keep_runs=100, keep_days=1.0)
    old, new = store.new_run_id("CAL", 1), store.new_run_id("CAL", 1)
    for run in (old, new):
        store.begin_audit(run, {}).finish("DONE")
    two_days_ago = time.time() - 2 * 86400
    os.utime(tmp_path / "audit" / old, (two_days_ago, two_days_ago))
    assert store.prune_audit() == [old]


def test_reopening_marks_an_interrupted_run_and_removes_temporaries(tmp_path):
    store = Store(tmp_path)
    run = store.new_run_id("CAL", 1)
    store.begin_audit(run, {})
    stale = tmp_path / "results" / ".current.json.123-456.tmp"
    stale.parent.mkdir(parents=True, exist_ok=True)
    stale.write_bytes(b"half a file")
    Store(tmp_path)
    assert store.read_audit(run)["outcome"] == "INTERRUPTED"
    assert not stale.exists()


def test_a_run_that_died_before_it_began_gets_a_record(tmp_path):
    store = Store(tmp_path)
    store.mark_interrupted("run-x", "device worker exited (-9) during the run")
    doc = store.read_audit("run-x")
    assert doc["outcome"] == "INTERRUPTED" and "-9" in doc["message"]


def test_an_unusable_state_directory_is_a_clear_error(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("")
    with pytest.raises(StoreError, match="not usable"):
        Store(blocker / "state")


def test_atomic_write_replaces(tmp_path):
    path = tmp_path / "f"
    atomic_write(path, b"one")
    atomic_write(path, b"two")
    assert path.read_bytes() == b"two"
    assert os.listdir(tmp_path) == ["f"]


WRITER = textwrap.dedent("""
    import sys
    import numpy as np
    from wocfd import geometry
    from wocfd.calibration.model import CameraCalibration
    from wocfd.store import Store
    store = Store(sys.argv[1])
    cam = CameraCalibration(np.eye(3), 2.0, np.zeros(3), np.eye(4), (640.0, 360.0), (1280, 720))
    start = int(sys.argv[2])
    image = np.random.default_rng(0).integers(0, 256, (240, 320), dtype=np.uint8)
    for n in range(start, start + 100000):
        run = f"{n:08d}"
        audit = store.begin_audit(run, {"n": n})
        audit.image(image, 0.0, "view", None)
        store.save_result(1, "w", geometry.make_transform(translation=[n, 0.0, 0.0]), run,
                          camera_calibration_reused=False, details={"n": n})
        store.save_camera_calibration("cam", cam, run, {})
        audit.finish("DONE")
        store.prune_audit()
        print(n, flush=True)
""")


def test_sigkill_during_writes_never_loses_a_stored_result(tmp_path):
    """Kill a process writing results at random moments; every acknowledged result survives."""
    rng = random.Random(7)
    acknowledged = -1
    kills = 20
    for _ in range(kills):
        proc = subprocess.Popen([sys.executable, "-c", WRITER, str(tmp_path),
                                 str(acknowledged + 1)], stdout=subprocess.PIPE, text=True)
        first = proc.stdout.readline()  # the writer is up and has stored one result
        assert first, "writer died"
        time.sleep(rng.uniform(0.0, 0.05))
        proc.send_signal(signal.SIGKILL)
        out, _ = proc.communicate(timeout=30)
        done = [int(x) for x in (first + out).split()]
        acknowledged = max(done)
        store = Store(tmp_path, keep_runs=1000)
        current = store.current(1)
        assert current is not None
        assert int(current.base_T_wobj[0, 3]) >= acknowledged
        assert store.camera_calibration("cam") is not None
        history = [int(h.run_id) for h in store.history(1)]
        assert set(range(acknowledged + 1)) <= set(history)
        for run in store.audit_runs():
            assert store.read_audit(run)["outcome"] in ("DONE", "INTERRUPTED")
    assert not list(tmp_path.rglob("*.unreadable-*"))
