"""The sim MJPEG stream: frame stamps, the HTTP stream read by OpenCV, fault switches."""

from __future__ import annotations

import time
import urllib.error
import urllib.request

import cv2
import numpy as np
import pytest

from wocfd.sim.stream import (FrameStamp, embed_stamp, read_stamp, stamp_band_rows,
                              start_stream)

from tests.camera_helpers import HEIGHT, WIDTH, MovingSquare, threads_left

CAPTURE_PARAMS = [cv2.CAP_PROP_OPEN_TIMEOUT_MSEC, 3000, cv2.CAP_PROP_READ_TIMEOUT_MSEC, 2000]


@pytest.fixture(autouse=True)
def no_stray_stream_threads():
    yield
    stray = threads_left(("mjpeg-",), 3.0)
    if stray:
        pytest.fail(f"stream threads left running: {stray}")


@pytest.fixture
def scene():
    return MovingSquare()


@pytest.fixture
def stream(scene):
    handle = start_stream(scene.render, fps=20.0)
    yield handle
    handle.close()


def open_capture(url):
    cap = cv2.VideoCapture(url, cv2.CAP_FFMPEG, CAPTURE_PARAMS)
    assert cap.isOpened()
    return cap


# --- stamps ------------------------------------------------------------------------------------

@pytest.mark.parametrize("size", [(640, 480), (1280, 720), (1920, 1080), (801, 601)])
@pytest.mark.parametrize("quality", [30, 75, 95])
def test_stamp_survives_jpeg(size, quality):
    rng = np.random.default_rng(1)
    image = np.clip(rng.normal(150, 40, size[::-1]), 0, 255).astype(np.uint8)
    stamp = FrameStamp(counter=123456, mono_s=98765.432101, world_s=12.5)
    ok, jpeg = cv2.imencode(".jpg", embed_stamp(image, stamp),
                            [cv2.IMWRITE_JPEG_QUALITY, quality])
    assert ok
    assert read_stamp(cv2.imdecode(jpeg, cv2.IMREAD_COLOR)) == stamp


def test_stamp_only_touches_the_bottom_band():
    image = MovingSquare().render()
    stamped = embed_stamp(image, FrameStamp(1, 2.0, 3.0))
    rows = stamp_band_rows(WIDTH, HEIGHT)
    assert rows == 32
    assert np.array_equal(stamped[:-rows], image[:-rows])
    band = stamped[-rows:].astype(int)
    # low contrast around the plate's grey: no strong edge for a detector to pick up
    assert band.max() - band.min() <= 32
    assert abs(np.median(band) - np.median(image)) <= 16


def test_no_stamp_or_a_damaged_one_reads_as_none():
    image = MovingSquare().render()
    assert read_stamp(image) is None
    stamped = embed_stamp(image, FrameStamp(5, 6.0, 7.0))
    stamped[-8:, :] = stamped[-8:, ::-1]       # scramble the last cell row
    assert read_stamp(stamped) is None
    with pytest.raises(ValueError, match="too small"):
        stamp_band_rows(320, 240)


# --- the HTTP stream ---------------------------------------------------------------------------

def test_opencv_reads_the_stream_with_increasing_stamps(stream, scene):
    cap = open_capture(stream.url)
    try:
        stamps = []
        for _ in range(5):
            ok, frame = cap.read()
            assert ok and frame.shape == (HEIGHT, WIDTH, 3)
            stamps.append(read_stamp(frame))
        rendered = scene.render()
        grey = cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)
        rows = stamp_band_rows(WIDTH, HEIGHT)
        # JPEG at quality 95 changes the picture by about a grey level (noise sigma is 2)
        error = np.abs(grey[:-rows].astype(int) - rendered[:-rows].astype(int))
        assert error.mean() < 3.0
    finally:
        cap.release()
    assert all(s is not None for s in stamps)
    counters = [s.counter for s in stamps]
    assert counters == sorted(counters) and len(set(counters)) == 5
    assert all(0.0 < time.monotonic() - s.mono_s < 5.0 for s in stamps)


def test_stream_renders_only_while_a_client_is_connected(scene):
    with start_stream(scene.render, fps=50.0) as handle:
        time.sleep(0.3)
        assert handle.frames_rendered == 0
        cap = open_capture(handle.url)
        assert cap.read()[0]
        cap.release()
        assert handle.frames_rendered > 0


def test_single_frame_endpoint_and_unknown_paths(stream):
    base = f"http://{stream.host}:{stream.port}"
    with urllib.request.urlopen(base + "/frame.jpg", timeout=5) as reply:
        assert reply.headers["Content-Type"] == "image/jpeg"
        image = cv2.imdecode(np.frombuffer(reply.read(), np.uint8), cv2.IMREAD_GRAYSCALE)
    assert image.shape == (HEIGHT, WIDTH) and read_stamp(image) is not None
    with pytest.raises(urllib.error.HTTPError) as err:
        urllib.request.urlopen(base + "/nothing", timeout=5)
    assert err.value.code == 404


def test_world_clock_goes_into_the_stamp():
    class World:
        class clock:  # noqa: N801 (the SimWorld shape: render() and clock.now())
            @staticmethod
            def now():
                return 42.25

        @staticmethod
        def render():
            return np.full((HEIGHT, WIDTH), 180, np.uint8)

    with start_stream(World(), fps=20.0) as handle:
        cap = open_capture(handle.url)
        ok, frame = cap.read()
        cap.release()
    assert ok and read_stamp(frame).world_s == 42.25


def test_frozen_stream_sends_nothing_until_resumed(stream):
    cap = open_capture(stream.url)
    try:
        assert cap.read()[0]
        stream.freeze()
        time.sleep(0.2)
        frozen_at = stream.frames_rendered
        time.sleep(0.3)
        assert stream.frames_rendered == frozen_at
        stream.resume()
        ok, frame = cap.read()
        assert ok and read_stamp(frame) is not None
    finally:
        cap.release()


def test_close_ends_clients_and_frees_the_port(scene):
    handle = start_stream(scene.render, fps=20.0)
    cap = open_capture(handle.url)
    assert cap.read()[0]
    port = handle.port
    handle.close()
    handle.close()                      # idempotent
    started = time.monotonic()
    while cap.read()[0]:                # what was already in flight, then the end
        assert time.monotonic() - started < 3.0
    cap.release()
    with start_stream(scene.render, port=port, fps=20.0) as again:
        assert again.port == port


def test_loopback_only_and_sane_arguments(scene):
    for host in ("0.0.0.0", "192.0.2.1"):
        with pytest.raises(ValueError, match="loopback"):
            start_stream(scene.render, host=host)
    with pytest.raises(ValueError, match="fps"):
        start_stream(scene.render, fps=0)
    with pytest.raises(ValueError, match="quality"):
        start_stream(scene.render, quality=101)
    with pytest.raises(TypeError):
        start_stream(object())


def test_a_world_that_cannot_render_stalls_the_stream_until_it_can():
    from wocfd.sim.world import create_world

    world = create_world("stream-fault")
    with start_stream(world, fps=20.0) as handle:
        cap = open_capture(handle.url)
        try:
            assert cap.read()[0]
            world.faults.camera_lost = True          # render() raises CameraError
            time.sleep(0.3)
            stalled_at = handle.frames_rendered
            time.sleep(0.3)
            assert handle.frames_rendered == stalled_at and handle.render_errors > 0
            assert "simulated camera lost" in handle.last_error
            world.faults.camera_lost = False
            for _ in range(20):                      # past what was already in the socket
                ok, frame = cap.read()
                assert ok
                if read_stamp(frame).counter >= stalled_at:
                    break
            assert read_stamp(frame).counter >= stalled_at and handle.last_error is None
        finally:
            cap.release()
