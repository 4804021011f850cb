import math

import numpy as np
import pytest

from wocfd.errors import VisionError
from wocfd.sim.render import looking_at, render_view
from wocfd.vision import Detection, detect_cusps, draw_detection, find_cusp

from vision_views import FEATURES, Camera, random_view, truth_px

ORIGIN_ONLY = {"origin": FEATURES["origin"]}


def render(camera, camera_T_wobj, features=FEATURES, seed=0):
    return render_view(camera, camera_T_wobj, features, np.random.default_rng(seed))


def visible(camera, points, margin=40.0):
    width, height = camera.resolution
    return {name: p for name, p in points.items()
            if margin <= p[0] <= width - 1 - margin and margin <= p[1] <= height - 1 - margin}


# --- accuracy --------------------------------------------------------------------------------

@pytest.mark.parametrize("blur", [0.7, 1.0, 1.5])
@pytest.mark.parametrize("noise", [1.0, 2.0, 4.0])
def test_accuracy_with_a_prediction(blur, noise):
    rng = np.random.default_rng(int(blur * 10) * 100 + int(noise))
    camera = Camera(blur_px=blur, grey_noise=noise)
    errors = []
    for _ in range(6):
        camera_T_wobj = random_view(rng, camera)
        truth = truth_px(camera, camera_T_wobj)["origin"]
        image = render(camera, camera_T_wobj, seed=int(rng.integers(1 << 30)))
        predicted = np.array(truth) + rng.uniform(-15.0, 15.0, 2)
        errors.append(find_cusp(image, predicted, gate_px=25.0).distance_to(truth))
    assert max(errors) < 0.1
    assert np.mean(errors) < 0.05


def test_accuracy_noise_free_is_a_hundredth_of_a_pixel():
    rng = np.random.default_rng(11)
    camera = Camera(blur_px=1.0, grey_noise=0.0)
    errors = []
    for _ in range(8):
        camera_T_wobj = random_view(rng, camera)
        truth = truth_px(camera, camera_T_wobj)["origin"]
        errors.append(find_cusp(render(camera, camera_T_wobj), truth, 20.0).distance_to(truth))
    assert max(errors) < 0.02


def test_full_frame_finds_every_visible_cusp_and_nothing_else():
    # Without p6: its wedge can overlap p4's (58 mm apart) and hide a vertex.
    features = {name: p for name, p in FEATURES.items() if name != "p6"}
    rng = np.random.default_rng(3)
    camera = Camera(blur_px=1.2, grey_noise=3.0)
    found = wrong = 0
    for _ in range(8):
        camera_T_wobj = random_view(rng, camera, features=features, max_tilt_deg=30.0)
        truth = truth_px(camera, camera_T_wobj, features)
        detections = detect_cusps(render(camera, camera_T_wobj, features,
                                         seed=int(rng.integers(99))))
        for name, p in visible(camera, truth, margin=60.0).items():
            errors = [d.distance_to(p) for d in detections]
            assert min(errors, default=np.inf) < 0.15, name
            found += 1
        for d in detections:
            if min(d.distance_to(p) for p in truth.values() if np.isfinite(p).all()) > 1.0:
                wrong += 1
    assert found >= 15
    assert wrong == 0


def test_blur_two_noise_five_is_still_found():
    rng = np.random.default_rng(5)
    camera = Camera(blur_px=2.0, grey_noise=5.0)
    for _ in range(5):
        camera_T_wobj = random_view(rng, camera)
        truth = truth_px(camera, camera_T_wobj)["origin"]
        image = render(camera, camera_T_wobj, seed=int(rng.integers(99)))
        assert find_cusp(image, truth, 20.0).distance_to(truth) < 0.2


def test_mild_radial_distortion():
    rng = np.random.default_rng(8)
    camera = Camera(blur_px=1.0, grey_noise=2.0, k1=-0.1)
    for _ in range(6):
        camera_T_wobj = random_view(rng, camera)
        truth = truth_px(camera, camera_T_wobj)["origin"]
        image = render(camera, camera_T_wobj, seed=int(rng.integers(99)))
        assert find_cusp(image, truth, 20.0).distance_to(truth) < 0.1


def test_rotation_invariance():
    camera = Camera(blur_px=1.0, grey_noise=2.0)
    openings, bisectors = [], []
    for step in range(12):
        roll = math.radians(30.0 * step + 7.0)
        camera_T_wobj = looking_at(camera, FEATURES["origin"], 250.0, math.radians(20.0), 0.4,
                                   roll, (40.0, -30.0))
        truth = truth_px(camera, camera_T_wobj)["origin"]
        detection = find_cusp(render(camera, camera_T_wobj, ORIGIN_ONLY, seed=step))
        assert detection.distance_to(truth) < 0.06
        openings.append(detection.opening_rad)
        bisectors.append(detection.bisector_rad - roll)
    assert np.ptp(openings) < math.radians(0.5)
    turned = np.angle(np.exp(1j * (np.array(bisectors) - bisectors[0])))
    assert np.abs(turned).max() < math.radians(1.0)             # the cusp turns with the camera


# --- selection and gating --------------------------------------------------------------------

def two_close_cusps():
    """origin and p5 (60, 40, 25) mm apart, seen from 400 mm: ~150 px apart."""
    camera = Camera(blur_px=1.0, grey_noise=2.0)
    camera_T_wobj = looking_at(camera, (30.0, 20.0, 0.0), 450.0, offset_px=(-60.0, 40.0))
    features = {"origin": FEATURES["origin"], "p5": FEATURES["p5"]}
    return camera, camera_T_wobj, features


def test_several_cusps_the_prediction_picks_one():
    camera, camera_T_wobj, features = two_close_cusps()
    image = render(camera, camera_T_wobj, features)
    truth = truth_px(camera, camera_T_wobj, features)
    assert 100.0 < math.dist(truth["origin"], truth["p5"]) < 200.0
    assert len(detect_cusps(image)) == 2
    for p in truth.values():
        predicted = np.array(p) + (12.0, -9.0)
        assert find_cusp(image, predicted, gate_px=30.0).distance_to(p) < 0.1
    centre = (639.5, 359.5)
    nearest = min(truth, key=lambda n: math.dist(truth[n], centre))
    assert find_cusp(image).distance_to(truth[nearest]) < 0.1


def test_two_cusps_120_px_apart_are_told_apart():
    camera = Camera(blur_px=1.0, grey_noise=2.0)
    features = {"origin": (0.0, 0.0, 0.0), "b": (54.0, 0.0, 0.0)}
    camera_T_wobj = looking_at(camera, (27.0, 0.0, 0.0), 450.0, math.radians(15.0), 2.0, 1.0)
    image = render(camera, camera_T_wobj, features)
    truth = truth_px(camera, camera_T_wobj, features)
    assert 110.0 < math.dist(truth["origin"], truth["b"]) < 130.0
    detections = detect_cusps(image)
    assert len(detections) == 2
    for p in truth.values():
        assert min(d.distance_to(p) for d in detections) < 0.1
        assert find_cusp(image, np.array(p) + (5.0, 5.0), gate_px=40.0).distance_to(p) < 0.1


def test_prediction_outside_the_gate_says_how_far_the_nearest_is():
    camera = Camera()
    camera_T_wobj = looking_at(camera, FEATURES["origin"], 250.0)
    image = render(camera, camera_T_wobj, ORIGIN_ONLY)
    truth = truth_px(camera, camera_T_wobj)["origin"]
    predicted = (truth[0] + 48.0, truth[1] - 14.0)
    with pytest.raises(VisionError, match=r"within 20\.0 px.*50\.0 px away"):
        find_cusp(image, predicted, gate_px=20.0)
    assert find_cusp(image, predicted, gate_px=60.0).distance_to(truth) < 0.1
    assert find_cusp(image, predicted).distance_to(truth) < 0.1  # no gate: the nearest


def test_detect_cusps_roi_limits_where_vertices_may_be():
    camera, camera_T_wobj, features = two_close_cusps()
    image = render(camera, camera_T_wobj, features)
    truth = truth_px(camera, camera_T_wobj, features)
    u, v = truth["origin"]
    found = detect_cusps(image, roi=(int(u) - 40, int(v) - 40, 80, 80))
    assert len(found) == 1 and found[0].distance_to(truth["origin"]) < 0.1


# --- failures and borders --------------------------------------------------------------------

def test_no_cusp_in_a_plain_image():
    image = render(Camera(grey_noise=5.0), np.eye(4), {})
    assert detect_cusps(image) == []
    with pytest.raises(VisionError, match="no cusp found in the 1280x720 image"):
        find_cusp(image)
    with pytest.raises(VisionError, match="no cusp found"):
        find_cusp(image, (640.0, 360.0), gate_px=30.0)


def test_arcs_and_fillets_are_not_cusps():
    camera = Camera(blur_px=1.0, grey_noise=2.0)
    rng = np.random.default_rng(21)
    for _ in range(6):
        camera_T_wobj = random_view(rng, camera, max_tilt_deg=40.0)
        truth = truth_px(camera, camera_T_wobj, ORIGIN_ONLY)["origin"]
        detections = detect_cusps(render(camera, camera_T_wobj, ORIGIN_ONLY))
        assert len(detections) == 1 and detections[0].distance_to(truth) < 0.1


def test_a_leg_cut_by_the_border_is_reported_and_still_measured():
    camera = Camera(blur_px=1.0, grey_noise=2.0)
    for roll_deg in (0.0, 90.0, 180.0, 270.0):
        for offset in ((590.0, 0.0), (0.0, 300.0), (-590.0, 0.0), (0.0, -300.0)):
            camera_T_wobj = looking_at(camera, FEATURES["origin"], 250.0,
                                       roll_rad=math.radians(roll_deg), offset_px=offset)
            truth = truth_px(camera, camera_T_wobj)["origin"]
            detections = detect_cusps(render(camera, camera_T_wobj, ORIGIN_ONLY))
            assert len(detections) <= 1
            if detections:
                assert detections[0].distance_to(truth) < 0.1
    # One placement where a leg certainly runs out of the image: the vertex 50 px from the
    # right border and the wedge opening towards it.
    camera_T_wobj = looking_at(camera, FEATURES["origin"], 250.0, offset_px=(590.0, 0.0))
    for roll_deg in range(0, 360, 15):
        camera_T_wobj = looking_at(camera, FEATURES["origin"], 250.0,
                                   roll_rad=math.radians(roll_deg), offset_px=(590.0, 0.0))
        detection = detect_cusps(render(camera, camera_T_wobj, ORIGIN_ONLY))
        if detection and abs(math.cos(detection[0].bisector_rad)) > 0.9 \
                and math.cos(detection[0].bisector_rad) > 0:
            assert detection[0].truncated
            truth = truth_px(camera, camera_T_wobj)["origin"]
            assert detection[0].distance_to(truth) < 0.1
            break
    else:
        pytest.fail("no placement with the wedge opening towards the border was detected")


def test_a_vertex_outside_the_image_gives_no_false_corner_on_the_border():
    camera = Camera(blur_px=1.0, grey_noise=2.0)
    for roll_deg in range(0, 360, 30):
        camera_T_wobj = looking_at(camera, FEATURES["origin"], 250.0,
                                   roll_rad=math.radians(roll_deg), offset_px=(660.0, 0.0))
        assert detect_cusps(render(camera, camera_T_wobj, ORIGIN_ONLY)) == []


def test_bad_images_are_refused_clearly():
    with pytest.raises(VisionError, match="grey uint8"):
        detect_cusps(np.zeros((100, 100), np.float32))
    camera = Camera()
    camera_T_wobj = looking_at(camera, FEATURES["origin"], 250.0)
    grey = render(camera, camera_T_wobj, ORIGIN_ONLY)
    colour = np.dstack([grey] * 3)
    assert find_cusp(colour).uv == find_cusp(grey).uv
    with pytest.raises(VisionError, match="not a finite"):
        find_cusp(grey, (math.nan, 3.0))


# --- drawing ---------------------------------------------------------------------------------

def test_draw_detection_marks_the_cusp_and_the_target():
    camera = Camera()
    camera_T_wobj = looking_at(camera, FEATURES["origin"], 250.0, offset_px=(80.0, 40.0))
    grey = render(camera, camera_T_wobj, ORIGIN_ONLY)
    detection = find_cusp(grey)
    canvas = draw_detection(grey, detection, (639.5, 359.5))
    assert canvas.shape == (720, 1280, 3) and canvas.dtype == np.uint8
    u, v = int(round(detection.u)), int(round(detection.v))
    ring = canvas[v - 7: v + 8, u - 7: u + 8]
    assert (ring[..., 2] > ring[..., 1] + 80).any()             # the red ring around the vertex
    assert (canvas[350:370, 630:650, 0] > 200).any()             # the blue target cross
    assert draw_detection(grey, None).shape == (720, 1280, 3)
    assert isinstance(detection, Detection)
