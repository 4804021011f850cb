"""Camera plugins through the real OpenCV capture path: the sim MJPEG stream (FFmpeg), replay
files (image sequences, video), V4L2 device handling, lens correction."""

from __future__ import annotations

import glob
import json
import os
import threading
import time

import cv2
import numpy as np
import pytest

from wocfd.drivers.opencv_capture import Undistorter, to_grey
from wocfd.drivers.replay import ReplayCamera
from wocfd.drivers.stream import StreamCamera, redact_url
from wocfd.drivers.v4l2 import (Setting, V4l2Camera, apply_settings, device_path,
                                fourcc_code)
from wocfd.errors import (CameraError, CameraTimeoutError, ConfigError,
                          DriverInitializationError)
from wocfd.plugins import CAMERA_GROUP, create_plugin
from wocfd.sim.stream import read_stamp, stamp_band_rows, start_stream

from tests.camera_helpers import (HEIGHT, WIDTH, MovingSquare, run_cli, square_left_edge,
                                  threads_left)


@pytest.fixture(autouse=True)
def no_stray_threads():
    yield
    stray = threads_left(("mjpeg-", "camera:"), 4.0)
    if stray:
        pytest.fail(f"threads left running: {stray}")


@pytest.fixture
def scene():
    return MovingSquare()


@pytest.fixture
def stream(scene):
    handle = start_stream(scene.render, fps=20.0)
    yield handle
    handle.close()


@pytest.fixture
def world_stream():
    from wocfd.sim.world import create_world

    world = create_world("camera-test")
    handle = start_stream(world, fps=20.0)
    yield world, handle
    handle.close()


# --- the stream plugin against the sim stream --------------------------------------------------

def test_grab_after_a_move_never_returns_a_frame_rendered_before_it(stream, scene):
    with StreamCamera(url=stream.url, latency_s=0.15) as cam:
        for i, x in enumerate([100, 160, 220, 140, 300, 260, 180, 120]):
            scene.move(x)                     # the robot has settled at its new pose
            settled = time.monotonic()
            frame = cam.grab(not_before=settled)
            stamp = read_stamp(frame.image)
            assert stamp is not None, "frame stamp unreadable"
            assert stamp.mono_s >= settled, (
                f"move {i}: frame rendered {settled - stamp.mono_s:.3f} s before the move")
            assert frame.stamp >= settled
            assert frame.image.dtype == np.uint8 and frame.image.shape == (HEIGHT, WIDTH)
            assert square_left_edge(frame.image, scene.y, scene.side) == pytest.approx(
                x - 0.5, abs=0.3)


def test_sim_world_stream_after_moves_shows_the_new_pose(world_stream):
    world, handle = world_stream
    with StreamCamera(url=handle.url, latency_s=0.15) as cam:
        for dx, dy in [(12.0, 0.0), (0.0, -10.0), (-15.0, 8.0), (6.0, 6.0)]:
            before = world.render()                       # the view at the old pose
            target = world.reported_pose()
            target[:3, 3] += (dx, dy, 0.0)
            world.execute(world.plan_move(target))        # moved and settled (world clock)
            settled, settled_world = time.monotonic(), world.clock.now()
            frame = cam.grab(not_before=settled)
            after = world.render()                        # the view at the new pose
            stamp = read_stamp(frame.image)
            assert stamp.mono_s >= settled and stamp.world_s >= settled_world - 1e-6
            rows = frame.image.shape[0] - stamp_band_rows(*frame.image.shape[::-1])
            grey = frame.image[:rows].astype(int)
            # only noise and JPEG separate the frame from a render at the new pose; a render at
            # the old pose differs wherever a cusp moved
            assert np.count_nonzero(np.abs(grey - after[:rows]) > 60) < 50
            assert np.count_nonzero(np.abs(grey - before[:rows]) > 60) > 500


def test_a_naive_reader_does_get_stale_frames(stream, scene):
    """The control for the test above: the stale-buffer problem is real on this path, and the
    stamp shows it."""
    cap = cv2.VideoCapture(stream.url, cv2.CAP_FFMPEG)
    try:
        assert cap.read()[0]
        time.sleep(0.5)                       # frames pile up in the socket meanwhile
        scene.move(300)
        settled = time.monotonic()
        ok, frame = cap.read()
        assert ok and read_stamp(frame).mono_s < settled
    finally:
        cap.release()


def test_stream_camera_is_a_plugin_with_typed_options(stream):
    cam = create_plugin(CAMERA_GROUP, {"driver": "stream", "url": stream.url, "latency_s": 0.2},
                        file="cell.yaml", key="camera")
    assert isinstance(cam, StreamCamera) and cam.latency_s == 0.2
    with pytest.raises(ConfigError, match=r"cell.yaml: camera.latency: unknown option"):
        create_plugin(CAMERA_GROUP, {"driver": "stream", "url": stream.url, "latency": 1},
                      file="cell.yaml", key="camera")
    with pytest.raises(ConfigError, match=r"camera.url: required option is missing"):
        create_plugin(CAMERA_GROUP, {"driver": "stream"}, file="cell.yaml", key="camera")
    with pytest.raises(ConfigError, match="url must look like"):
        create_plugin(CAMERA_GROUP, {"driver": "stream", "url": "nonsense"},
                      file="cell.yaml", key="camera")


def test_stalled_stream_times_out_within_the_deadline_then_recovers(stream, scene):
    cam = StreamCamera(url=stream.url, latency_s=0.1, read_timeout_s=1.0, grab_timeout_s=0.4)
    with cam:
        cam.grab()
        stream.freeze()
        time.sleep(0.1)
        started = time.monotonic()
        with pytest.raises(CameraTimeoutError, match="no fresh frame .* within 0.4 s"):
            cam.grab()                        # the worker is blocked inside FFmpeg meanwhile
        assert time.monotonic() - started < 1.0
        time.sleep(1.0)                       # past FFmpeg's read timeout: the link is dropped
        stream.resume()
        frame = _grab_eventually(cam, within_s=8.0)
        assert read_stamp(frame.image) is not None
        assert cam.stats.losses >= 1 and cam.stats.reconnects >= 1


def test_stream_that_ends_gives_a_clear_error_then_reconnects(scene):
    handle = start_stream(scene.render, fps=20.0)
    port = handle.port
    cam = StreamCamera(url=handle.url, latency_s=0.1, grab_timeout_s=1.0)
    try:
        cam.open()
        cam.grab()
        handle.close()                        # the camera goes away mid-run
        started = time.monotonic()
        with pytest.raises(CameraError, match="disconnected: the stream ended"):
            while time.monotonic() - started < 3.0:
                cam.grab()
        assert time.monotonic() - started < 3.0
        with pytest.raises(CameraError, match="reconnect attempt .* failed"):
            time.sleep(0.6)
            cam.grab()
        handle = start_stream(scene.render, port=port, fps=20.0)   # plugged back in
        scene.move(250)
        settled = time.monotonic()
        frame = _grab_eventually(cam, within_s=8.0, not_before=settled)
        assert read_stamp(frame.image).mono_s >= settled
    finally:
        cam.close()
        handle.close()


def test_dropped_connection_reconnects(stream):
    with StreamCamera(url=stream.url, latency_s=0.1, grab_timeout_s=1.0) as cam:
        cam.grab()
        stream.drop_clients()
        frame = _grab_eventually(cam, within_s=8.0)
        assert frame.image.shape == (HEIGHT, WIDTH)


def test_stream_that_does_not_exist_fails_open_quickly():
    with start_stream(MovingSquare().render) as handle:
        url = handle.url
    cam = StreamCamera(url=url, open_timeout_s=1.0)   # nothing listens there any more
    started = time.monotonic()
    with pytest.raises(DriverInitializationError, match="could not open stream"):
        cam.open()
    assert time.monotonic() - started < 3.0
    assert not cam.is_open


def test_close_during_a_grab_ends_it(stream):
    cam = StreamCamera(url=stream.url, latency_s=0.1, grab_timeout_s=5.0)
    cam.open()
    errors = []

    def grab_far_ahead():
        try:
            cam.grab(not_before=time.monotonic() + 60.0)
        except CameraError as err:
            errors.append(err)

    waiter = threading.Thread(target=grab_far_ahead)
    waiter.start()
    time.sleep(0.3)
    started = time.monotonic()
    cam.close()
    waiter.join(3.0)
    assert not waiter.is_alive() and time.monotonic() - started < 3.0
    assert errors and "closed" in str(errors[0])
    with pytest.raises(CameraError, match="not open"):
        cam.grab()


def test_passwords_stay_out_of_messages():
    assert redact_url("rtsp://admin:s3cret@127.0.0.1:8554/cam") == \
        "rtsp://admin:***@127.0.0.1:8554/cam"
    assert redact_url("http://127.0.0.1/x.mjpg") == "http://127.0.0.1/x.mjpg"
    cam = StreamCamera(url="rtsp://admin:s3cret@127.0.0.1:9/cam", open_timeout_s=0.5)
    with pytest.raises(DriverInitializationError) as err:
        cam.open()
    assert "s3cret" not in str(err.value)


def _grab_eventually(cam, within_s, not_before=None):
    """Grab, retrying through the 'disconnected, reconnecting' errors for a bounded time."""
    deadline = time.monotonic() + within_s
    while True:
        try:
            return cam.grab(not_before=not_before)
        except CameraError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.1)


# --- V4L2 --------------------------------------------------------------------------------------

@pytest.mark.parametrize("device", ["/dev/video97", 97, "97", "/dev/v4l/by-id/usb-none-video0"])
def test_v4l2_device_that_does_not_exist(device):
    cam = V4l2Camera(device=device)
    started = time.monotonic()
    with pytest.raises(DriverInitializationError, match="no V4L2 device at .*wocfd cameras"):
        cam.open()
    assert time.monotonic() - started < 2.0
    assert not cam.is_open


def test_v4l2_node_that_is_not_a_camera(tmp_path):
    plain = tmp_path / "video0"
    plain.write_text("")
    with pytest.raises(DriverInitializationError, match="not a device node"):
        V4l2Camera(device=str(plain)).open()
    # a character device OpenCV's V4L2 backend cannot use
    with pytest.raises(DriverInitializationError, match="V4L2 backend could not open /dev/null"):
        V4l2Camera(device="/dev/null").open()


def test_v4l2_settings_are_applied_in_the_order_v4l2_needs():
    cam = V4l2Camera(device=0, fourcc="MJPG", width=1280, height=720, fps=30, buffer_size=1,
                     exposure=150, gain=4, focus=20)
    assert [s.key for s in cam.settings] == [
        "fourcc", "width", "height", "fps", "buffer_size", "exposure (auto off)", "exposure",
        "gain", "focus (autofocus off)", "focus"]
    assert cam.settings[0].value == cv2.VideoWriter_fourcc(*"MJPG")
    assert cam.settings[5].value == 1               # UVC: 1 = manual exposure
    assert device_path(3) == "/dev/video3"
    assert cam.path == "/dev/video0"


def test_v4l2_options_are_checked():
    for bad, match in [({"width": 640}, "both width and height"),
                       ({"fourcc": "MJPEG"}, "four ASCII characters"),
                       ({"buffer_size": 0}, "buffer_size"),
                       ({"fps": -5}, "fps"),
                       ({"device": -1}, "negative")]:
        with pytest.raises(ConfigError, match=match):
            create_plugin(CAMERA_GROUP, {"driver": "v4l2", **bad}, file="c.yaml", key="camera")
    cam = create_plugin(CAMERA_GROUP, {"driver": "v4l2", "device": 2, "exposure": 100},
                        file="c.yaml", key="camera")
    assert cam.path == "/dev/video2"


def test_a_silently_refused_setting_fails_clearly(tmp_path):
    """apply_settings against a real OpenCV capture (a video file, which, like a camera that
    cannot do a mode, accepts the call and keeps its own size)."""
    video = _write_video(tmp_path / "clip.avi", frames=3)
    cap = cv2.VideoCapture(str(video), cv2.CAP_FFMPEG)
    try:
        granted = apply_settings(cap, [Setting("width", cv2.CAP_PROP_FRAME_WIDTH, WIDTH),
                                       Setting("height", cv2.CAP_PROP_FRAME_HEIGHT, HEIGHT)],
                                 "test camera")
        assert granted == {"width": WIDTH, "height": HEIGHT}
        with pytest.raises(DriverInitializationError,
                           match=r"test camera: width=1280 was silently refused \(the camera "
                                 r"reports 640\); `wocfd cameras` lists"):
            apply_settings(cap, [Setting("width", cv2.CAP_PROP_FRAME_WIDTH, 1280),
                                 Setting("height", cv2.CAP_PROP_FRAME_HEIGHT, 720)],
                           "test camera")
        with pytest.raises(DriverInitializationError, match=r"fourcc=YUYV was .* reports MJPG"):
            apply_settings(cap, [Setting("fourcc", cv2.CAP_PROP_FOURCC, fourcc_code("YUYV"))],
                           "test camera")
    finally:
        cap.release()


def test_v4l2_buffer_timestamps_are_used_only_on_the_monotonic_clock():
    class FakeCap:      # only the one property the stamp logic reads
        def __init__(self, msec):
            self.msec = msec

        def get(self, prop):
            assert prop == cv2.CAP_PROP_POS_MSEC
            return self.msec

    cam = V4l2Camera(device=0, latency_s=0.05)
    now = time.monotonic()
    # on CLOCK_MONOTONIC, 20 ms before receipt: the buffer time minus the latency bound
    assert cam._exposure_start(FakeCap((now - 0.02) * 1000), now, now) == \
        pytest.approx(now - 0.07)
    # an epoch time stamp is not trusted: receive time minus latency from then on
    assert cam._exposure_start(FakeCap(time.time() * 1000), now, now) == \
        pytest.approx(now - 0.05)
    assert cam._exposure_start(FakeCap((now - 0.02) * 1000), now, now) == \
        pytest.approx(now - 0.05)
    strict = V4l2Camera(device=0, timestamps="buffer")
    assert strict._exposure_start(FakeCap(0.0), now, now) == float("-inf")


#: a real camera for the lab PC: WOCFD_TEST_CAMERA=/dev/v4l/by-id/... pytest tests/test_camera.py
REAL_CAMERA = os.environ.get("WOCFD_TEST_CAMERA")
require_camera = pytest.mark.skipif(
    not REAL_CAMERA, reason="set WOCFD_TEST_CAMERA to a V4L2 device to test a real camera")


@require_camera
def test_real_v4l2_camera_delivers_fresh_grey_frames():
    from wocfd.drivers.v4l2_devices import list_devices

    with V4l2Camera(device=REAL_CAMERA) as cam:
        frames = []
        for _ in range(5):
            asked = time.monotonic()
            frames.append(cam.grab(not_before=asked))
            assert frames[-1].stamp >= asked
        assert all(f.image.dtype == np.uint8 and f.image.ndim == 2 for f in frames)
        assert [f.sequence for f in frames] == sorted({f.sequence for f in frames})
        assert cam._use_buffer_stamps, "V4L2 buffer timestamps are not on CLOCK_MONOTONIC"
    node = os.path.basename(os.path.realpath(REAL_CAMERA))
    listed = [d for d in list_devices() if os.path.basename(d.node) == node]
    assert listed and listed[0].capture and listed[0].formats


# --- replay ------------------------------------------------------------------------------------

def _write_video(path, frames):
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (WIDTH, HEIGHT))
    scene = MovingSquare()
    for i in range(frames):
        scene.move(100 + 40 * i)
        writer.write(cv2.cvtColor(scene.render(), cv2.COLOR_GRAY2BGR))
    writer.release()
    return path


def _write_images(folder, count, colour=False):
    folder.mkdir(exist_ok=True)
    scene = MovingSquare()
    for i in range(count):
        scene.move(100 + 40 * i)
        image = scene.render()
        if colour:
            image = cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
        cv2.imwrite(str(folder / f"frame_{i:03d}.png"), image)
    return folder


@pytest.mark.parametrize("form", ["folder", "glob", "printf"])
def test_replay_an_image_sequence_in_order(tmp_path, form):
    folder = _write_images(tmp_path / "shots", 3, colour=True)
    path = {"folder": str(folder), "glob": str(folder / "*.png"),
            "printf": str(folder / "frame_%03d.png")}[form]
    with ReplayCamera(path=path) as cam:
        edges = [square_left_edge(cam.grab().image, 120, 120) for _ in range(3)]
        with pytest.raises(CameraError, match="no more frames after 3"):
            cam.grab()
    assert edges == pytest.approx([99.5, 139.5, 179.5], abs=0.3)


def test_replay_a_video_file(tmp_path):
    video = _write_video(tmp_path / "run.avi", frames=4)
    with ReplayCamera(path=str(video)) as cam:
        frames = [cam.grab() for _ in range(4)]
        with pytest.raises(CameraError, match="no more frames"):
            cam.grab()
    assert all(f.image.ndim == 2 and f.image.dtype == np.uint8 for f in frames)
    assert [square_left_edge(f.image, 120, 120) for f in frames] == pytest.approx(
        [99.5, 139.5, 179.5, 219.5], abs=0.5)


def test_replay_loops_and_stamps_on_its_clock(tmp_path):
    from wocfd.clock import SimClock

    image = tmp_path / "still.png"
    cv2.imwrite(str(image), MovingSquare().render())
    clock = SimClock(10.0)
    cam = create_plugin(CAMERA_GROUP, {"driver": "replay", "path": str(image), "loop": True},
                        file="c.yaml", key="camera", clock=clock)
    with cam:
        assert [cam.grab().sequence for _ in range(3)] == [1, 2, 3]
        frame = cam.grab(not_before=12.5)          # a time still to come: waits on the clock
        assert frame.stamp == 12.5 and clock.now() == 12.5


def test_replay_errors_name_the_problem(tmp_path):
    with pytest.raises(DriverInitializationError, match="no such file or folder"):
        ReplayCamera(path=str(tmp_path / "missing.avi")).open()
    (tmp_path / "empty").mkdir()
    with pytest.raises(DriverInitializationError, match="no images there"):
        ReplayCamera(path=str(tmp_path / "empty")).open()
    bad = tmp_path / "broken"
    bad.mkdir()
    (bad / "a.png").write_bytes(b"not a png")
    with ReplayCamera(path=str(bad)) as cam:
        with pytest.raises(CameraError, match="cannot read .*a.png as an image"):
            cam.grab()


def test_sixteen_bit_and_colour_images_become_grey_uint8():
    deep = np.full((4, 5), 40000, np.uint16)
    assert to_grey(deep, "x").dtype == np.uint8 and to_grey(deep, "x")[0, 0] == 40000 >> 8
    bgr = np.zeros((4, 5, 3), np.uint8)
    bgr[..., 1] = 100
    assert to_grey(bgr, "x").shape == (4, 5)
    with pytest.raises(CameraError, match="empty image"):
        to_grey(None, "x")
    with pytest.raises(CameraError, match="float64"):
        to_grey(np.zeros((4, 5)), "x")


# --- lens correction ---------------------------------------------------------------------------

def test_lens_correction_puts_points_where_the_pinhole_model_says():
    k = np.array([[800.0, 0.0, 320.0], [0.0, 800.0, 240.0], [0.0, 0.0, 1.0]])
    dist = np.array([-0.25, 0.08, 0.0, 0.0, 0.0])
    # dots on a grid, drawn where the distorted lens images them (sub-pixel, anti-aliased)
    grid = np.array([[x, y, 1.0] for x in np.linspace(-0.3, 0.3, 5)
                     for y in np.linspace(-0.22, 0.22, 5)])
    distorted, _ = cv2.projectPoints(grid, np.zeros(3), np.zeros(3), k, dist)
    ideal, _ = cv2.projectPoints(grid, np.zeros(3), np.zeros(3), k, None)
    image = np.full((HEIGHT, WIDTH), 220, np.uint8)
    for (u, v) in distorted.reshape(-1, 2):
        cv2.circle(image, (round(u * 16), round(v * 16)), 6 * 16, 30, -1, cv2.LINE_AA, shift=4)
    corrected = Undistorter(k, dist, (WIDTH, HEIGHT))(image)
    found = []
    for (u, v) in ideal.reshape(-1, 2):
        x0, y0 = int(u) - 12, int(v) - 12
        patch = 255.0 - corrected[y0:y0 + 25, x0:x0 + 25].astype(float)
        patch -= np.median(patch)
        patch[patch < 0] = 0
        ys, xs = np.mgrid[0:25, 0:25]
        found.append((x0 + (xs * patch).sum() / patch.sum(), y0 + (ys * patch).sum() / patch.sum()))
    error = np.linalg.norm(np.array(found) - ideal.reshape(-1, 2), axis=1)
    assert error.max() < 0.15
    uncorrected_shift = np.linalg.norm(distorted - ideal, axis=2).max()
    assert uncorrected_shift > 5.0          # the correction had real work to do


def test_lens_correction_options_are_checked(tmp_path):
    k = [[800.0, 0.0, 320.0], [0.0, 800.0, 240.0], [0.0, 0.0, 1.0]]
    for bad, match in [({"camera_matrix": k}, "both camera_matrix and dist_coeffs"),
                       ({"camera_matrix": k, "dist_coeffs": [0.1, 0.0]}, "4, 5, 8, 12 or 14"),
                       ({"camera_matrix": [[1.0, 0.0], [0.0, 1.0]], "dist_coeffs": [0.0] * 5},
                        "3 x 3"),
                       ({"intrinsics_resolution": [640, 480]}, "needs camera_matrix")]:
        with pytest.raises(ConfigError, match=match):
            create_plugin(CAMERA_GROUP, {"driver": "replay", "path": "x.png", **bad},
                          file="c.yaml", key="camera")
    image = tmp_path / "big.png"
    cv2.imwrite(str(image), np.zeros((100, 200), np.uint8))
    with ReplayCamera(path=str(image), camera_matrix=k, dist_coeffs=[0.0] * 5,
                      intrinsics_resolution=(640, 480)) as cam:
        with pytest.raises(CameraError, match="200 x 100 px but the intrinsics are for 640 x 480"):
            cam.grab()


# --- wocfd cameras -----------------------------------------------------------------------------

def test_cameras_says_plainly_when_there_are_none(monkeypatch, capsys, tmp_path):
    code = run_cli(monkeypatch, ["cameras", "--sysfs-root", str(tmp_path / "sys"),
                                 "--dev-root", str(tmp_path / "dev")])
    out = capsys.readouterr().out
    assert code == 1
    assert out.startswith("No V4L2 cameras found")


@pytest.mark.skipif(os.path.exists("/sys/class/video4linux") or bool(glob.glob("/dev/video*")),
                    reason="this machine has V4L2 devices")
def test_cameras_on_this_machine_finds_none(monkeypatch, capsys):
    assert run_cli(monkeypatch, ["cameras"]) == 1
    assert "No V4L2 cameras found" in capsys.readouterr().out
    assert run_cli(monkeypatch, ["cameras", "--json"]) == 1
    assert json.loads(capsys.readouterr().out) == []


def test_cameras_lists_names_stable_paths_and_unqueryable_nodes(monkeypatch, capsys, tmp_path):
    """A sysfs and /dev tree as udev lays them out; the nodes are plain files here, so the V4L2
    query fails and the listing says why instead of crashing."""
    sys_root, dev_root = tmp_path / "sys", tmp_path / "dev"
    for node, name in (("video0", "HD Pro Webcam C920"), ("video1", "HD Pro Webcam C920"),
                       ("video10", "Other cam")):
        (sys_root / node).mkdir(parents=True)
        (sys_root / node / "name").write_text(name + "\n")
        (dev_root / node).parent.mkdir(parents=True, exist_ok=True)
        (dev_root / node).write_text("")
    by_id = dev_root / "v4l" / "by-id"
    by_id.mkdir(parents=True)
    (by_id / "usb-046d_HD_Pro_Webcam_C920_ABC-video-index0").symlink_to(dev_root / "video0")
    (sys_root / "video2").mkdir()
    (sys_root / "video2" / "name").write_text("Gone\n")
    code = run_cli(monkeypatch, ["cameras", "--sysfs-root", str(sys_root),
                                 "--dev-root", str(dev_root)])
    out = capsys.readouterr().out
    assert code == 0
    nodes = [line.split()[0] for line in out.splitlines() if line.startswith(str(dev_root))]
    assert nodes == [str(dev_root / n) for n in ("video0", "video1", "video2", "video10")]
    assert "HD Pro Webcam C920" in out and "Other cam" in out
    assert f"stable path: {by_id}/usb-046d_HD_Pro_Webcam_C920_ABC-video-index0" in out
    assert "V4L2 query failed: Inappropriate ioctl for device" in out
    assert "device node is missing" in out
    run_cli(monkeypatch, ["cameras", "--json", "--sysfs-root", str(sys_root),
                          "--dev-root", str(dev_root)])
    listed = json.loads(capsys.readouterr().out)
    assert listed[0]["name"] == "HD Pro Webcam C920"
    assert listed[0]["stable_paths"] == [f"{by_id}/usb-046d_HD_Pro_Webcam_C920_ABC-video-index0"]


def test_v4l2_ioctl_numbers_match_the_kernel_headers():
    from wocfd.drivers import v4l2_devices as v

    assert (v.CAPABILITY.size, v.FMTDESC.size, v.FRMSIZEENUM.size, v.FRMIVALENUM.size) == \
        (104, 64, 44, 52)
    assert v.VIDIOC_QUERYCAP == 0x80685600
    assert v.VIDIOC_ENUM_FMT == 0xC0405602
    assert v.VIDIOC_ENUM_FRAMESIZES == 0xC02C564A
    assert v.VIDIOC_ENUM_FRAMEINTERVALS == 0xC034564B


def test_cameras_is_registered_in_the_cli():
    from wocfd.cli import main

    assert "wocfd.cli.cameras" in main.SUBCOMMAND_MODULES
    assert "wocfd.cli.snapshot" in main.SUBCOMMAND_MODULES
