"""A bumped camera seen through the real daemon (``wocfd serve --sim``): the scene moves the
simulated mount between two runs of one world (``camera.bumps``, the same seam as
``camera.drift_per_run``), and the daemon's cached camera model must notice."""

import math

import numpy as np
import yaml

from daemonproc import DaemonProcess
from wocfd import geometry
from wocfd.sim.scene import default_scene, scene_to_mapping
from wocfd.store import Store

#: the issue's bump: 0.1 mm along the flange x axis and 0.1 deg about the camera's x axis
BUMP = {"run": 2, "xyz_mm": [0.1, 0.0, 0.0], "rpy_deg": [0.1, 0.0, 0.0]}


def bumped_scene(path):
    mapping = scene_to_mapping(default_scene())
    mapping["wocfd_scene"] = 2
    mapping["camera"]["bumps"] = [BUMP]
    path.write_text(yaml.safe_dump(mapping))
    return path


def test_a_bumped_camera_fails_verify_and_a_cached_cal_recalibrates_it(tmp_path):
    scene = bumped_scene(tmp_path / "bumped.yaml")
    daemon = DaemonProcess(tmp_path, "--sim", "--scene", str(scene), "--no-web",
                           "--state-dir", str(tmp_path / "state")).start()
    try:
        daemon.wait_status(lambda r: r == "OK,STATUS,IDLE", timeout=30)
        with daemon.client(timeout=300) as c:
            assert c.ask("CALW,1,300,FULL") == "OK,CALW,1", daemon.log[-3000:]   # run 1
            first = c.ask("RESULT,1")
            # run 2 starts after the bump: the cached camera model no longer fits
            verify = c.ask("VERIFY,1,300")
            # (the command port sends a message's commas as ';', docs/protocol.md)
            assert verify.startswith("ER,VERIFY,07,CAMERA_CHECK: camera moved since its "
                                     "calibration; run CAL;n;FULL"), verify
            assert c.ask("RESULT,1") == first            # VERIFY changed nothing
            # run 3: a cached CAL falls back to the camera steps and succeeds
            assert c.ask("CALW,1,300") == "OK,CALW,1", daemon.log[-3000:]
            second = c.ask("RESULT,1")
            # with the camera recalibrated, VERIFY passes again (run 4, no bump)
            again = c.ask("VERIFY,1,300").split(",")
            assert again[:4] == ["OK", "VERIFY", "1", "PASS"], again
    finally:
        assert daemon.stop() == 0
    assert "Traceback" not in daemon.log
    store = Store(tmp_path / "state")
    records = [store.read_audit(run) for run in store.audit_runs()]
    assert [(r["verb"], r["outcome"]) for r in records] == [
        ("CAL", "DONE"), ("VERIFY", "FAILED"), ("CAL", "DONE"), ("VERIFY", "DONE")]
    steps = [[t["to"] for t in r["transitions"]] for r in records]
    assert "CAMERA_ORIENTATION" not in steps[1]                   # VERIFY never recalibrates
    cached_cal = steps[2]
    assert cached_cal.index("CAMERA_CHECK") < cached_cal.index("CAMERA_ORIENTATION") \
        < cached_cal.index("FRAME"), cached_cal
    assert "camera moved since its calibration" in daemon.log
    # the new frame is as good as the first: the fallback measured with the moved camera
    truth = np.array(default_scene().work_object.base_T_wobj)
    for reply in (first, second):
        values = [float(v) for v in reply.split(",")[3:]]
        error_mm, error_rad = geometry.frame_error(
            geometry.pose_from_xyz_rpy_deg(values[:3], values[3:]), truth)
        assert error_mm < 0.3 and math.degrees(error_rad) < 0.1, reply
