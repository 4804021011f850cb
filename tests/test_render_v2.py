"""Scene format 2, image side: each effect in isolation changes the image as docs/scenes.md
says (lens terms, defocus, lighting, specular spots, plate texture, clutter, feature style)."""

import math
from importlib import resources
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from wocfd import vision
from wocfd.sim.render import (CUSP_GREY, PLATE_GREY, SceneRenderer, clutter_layout,
                              cusp_outline_mm, cusp_shape, defocus_sigma, looking_at,
                              project_point, project_points)
from wocfd.sim.scene import parse_scene

SCENES = Path(resources.files("wocfd.sim")) / "scenes"


def scene_with(camera=None, work_object=None, lighting=None):
    m = yaml.safe_load((SCENES / "default.yaml").read_text())
    m["wocfd_scene"] = 2
    m["camera"].update({"blur_px": 1.0, "grey_noise": 0.0, **(camera or {})})
    m["work_object"].update(work_object or {})
    if lighting is not None:
        m["lighting"] = lighting
    return parse_scene(m, "test.yaml")


def view(scene, name="origin", distance=250.0, tilt_deg=0.0, offset=(0.0, 0.0), roll=0.3):
    point = scene.work_object.features[name]
    return looking_at(scene.camera, point, distance, math.radians(tilt_deg), 0.7, roll, offset)


def render(scene, camera_T_wobj, seed=1, features=None):
    features = scene.work_object.features if features is None else features
    return SceneRenderer(scene).render(scene.camera, camera_T_wobj, features,
                                       np.random.default_rng(seed), np.random.default_rng(seed))


def truth(scene, camera_T_wobj, name="origin"):
    p = camera_T_wobj[:3, :3] @ scene.work_object.features[name] + camera_T_wobj[:3, 3]
    return np.array(project_point(scene.camera, p))


def found(image, near):
    d = vision.find_cusp(image, predicted=tuple(near), gate_px=20.0)
    return np.array([d.u, d.v])


# --- lens ------------------------------------------------------------------------------------

def test_the_lens_model_is_opencvs():
    scene = scene_with(camera={"k1": -0.12, "k2": 0.04, "p1": 0.002, "p2": -0.0015})
    cam = scene.camera
    pts = np.random.default_rng(2).uniform([-150, -90, 200], [150, 90, 320], size=(50, 3))
    k = np.array([[cam.fx, 0, cam.cx], [0, cam.fy, cam.cy], [0, 0, 1.0]])
    want, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), k, np.array(cam.distortion))
    np.testing.assert_allclose(project_points(cam, pts), want.reshape(-1, 2), atol=1e-6)
    np.testing.assert_allclose(cam.project(pts), want.reshape(-1, 2), atol=1e-6)


def test_a_cusp_is_drawn_where_the_full_lens_model_puts_it():
    scene = scene_with(camera={"k1": -0.1, "k2": 0.03, "p1": 0.004, "p2": -0.004})
    t = view(scene, offset=(380.0, 200.0))          # far from the centre, where p1, p2 matter
    plain = scene_with(camera={"k1": -0.1})
    where, plain_where = truth(scene, t), truth(plain, t)
    assert np.linalg.norm(where - plain_where) > 1.0
    assert np.linalg.norm(found(render(scene, t), where) - where) < 0.15


# --- defocus ---------------------------------------------------------------------------------

def sharpness(image):
    g = cv2.Sobel(image.astype(np.float32), cv2.CV_32F, 1, 0) ** 2 + \
        cv2.Sobel(image.astype(np.float32), cv2.CV_32F, 0, 1) ** 2
    return float(np.sqrt(g.max()))


def test_blur_grows_away_from_the_focus_distance():
    scene = scene_with(camera={"focus_mm": 250.0, "blur_per_mm_defocus": 0.05, "blur_px": 0.8})
    assert defocus_sigma(scene.camera, 250.0) == pytest.approx(0.8)
    assert defocus_sigma(scene.camera, 310.0) == pytest.approx(math.hypot(0.8, 3.0))
    in_focus = render(scene, view(scene, distance=250.0))
    far = render(scene, view(scene, distance=310.0))
    near = render(scene, view(scene, distance=190.0))
    assert sharpness(far) < 0.5 * sharpness(in_focus)
    assert sharpness(near) < 0.5 * sharpness(in_focus)


# --- lighting --------------------------------------------------------------------------------

def test_gain_and_offset_scale_the_grey_levels():
    scene = scene_with(lighting={"gain": [0.7, 0.7], "offset": [10, 10]})
    image = render(scene, view(scene, distance=900.0)).astype(float)   # mostly plate
    assert np.median(image) == pytest.approx(0.7 * PLATE_GREY + 10, abs=1.0)


def test_vignetting_darkens_the_corners_and_the_gradient_tilts_the_image():
    vig = scene_with(lighting={"vignetting": 0.3})
    empty = looking_at(vig.camera, [90.0, 60.0, 0.0], 2000.0, 0.0, 0.7, 0.3)  # between cusps
    image = render(vig, empty).astype(float)
    assert image[0, 0] == pytest.approx(PLATE_GREY * 0.7, abs=1.5)
    assert image[360, 640] == pytest.approx(PLATE_GREY, abs=1.5)
    grad = scene_with(lighting={"gradient": 0.4})
    images = [render(grad, empty, seed=s).astype(float) for s in range(6)]
    spans = [abs(float(np.mean(im[:, :50]) - np.mean(im[:, -50:]))) +
             abs(float(np.mean(im[:50]) - np.mean(im[-50:]))) for im in images]
    assert max(spans) > 10.0 and len({round(s) for s in spans}) > 1     # drawn per image
    assert max(spans) < 0.4 * PLATE_GREY * 2


def test_specular_spots_move_with_the_view_unlike_the_part():
    light = {"specular": {"count": 6, "radius_px": 30.0, "level": 50.0}}
    scene = scene_with(lighting=light)
    renderer = SceneRenderer(scene)
    from wocfd.sim.render import specular_spots
    a_t = view(scene, distance=260.0, tilt_deg=0.0)
    b_t = view(scene, distance=260.0, tilt_deg=20.0)
    a = specular_spots(scene.camera, a_t, renderer.lights, renderer.plate_z)
    b = specular_spots(scene.camera, b_t, renderer.lights, renderer.plate_z)
    assert len(a) == len(b) == 6
    part_move = truth(scene, b_t) - truth(scene, a_t)
    spot_moves = np.array(b) - np.array(a)
    assert np.min(np.linalg.norm(spot_moves - part_move, axis=1)) > 20.0
    image = render(scene, a_t).astype(float)
    inside = [(u, v) for u, v in a if 10 < u < 1270 and 10 < v < 710]
    assert inside, "some spot lands in the image"
    u, v = inside[0]
    assert image[int(round(v)), int(round(u))] > PLATE_GREY + 20.0 or \
        image[int(round(v)), int(round(u))] > CUSP_GREY + 20.0


# --- the plate -------------------------------------------------------------------------------

@pytest.mark.parametrize("texture", ["noise", "machined"])
def test_a_textured_plate_has_its_contrast_and_stays_on_the_part(texture):
    scene = scene_with(work_object={"background": {"texture": texture, "contrast": 0.08}})
    t = view(scene, "xy_plane", distance=250.0)
    image = render(scene, t).astype(float)
    patch = image[:120, :200]                                  # plate away from the cusps
    assert 2.0 < patch.std() < 0.08 * PLATE_GREY
    plain = render(scene_with(), t).astype(float)[:120, :200]
    assert plain.std() < 0.5
    again = render(scene, t, seed=9).astype(float)[:120, :200]  # fixed in the plate
    assert np.allclose(patch, again)


def test_clutter_keeps_its_distance_and_its_lookalike_has_a_designated_shape():
    keys = {"clutter": {"corners": 4, "lookalikes": 1, "holes": 3, "edges": 2, "text": 2,
                        "min_distance_mm": 45.0}}
    scene = scene_with(work_object=keys)
    layout = clutter_layout(scene)
    assert len(layout.corners) == 4 and len(layout.holes) == 3 and len(layout.grooves) == 2
    assert len(layout.text) == 2
    feats = [p[:2] for p in scene.work_object.features.values()]
    for point, _ in layout.corners:
        assert min(np.linalg.norm(point[:2] - f) for f in feats) >= 45.0
    shapes = [shape for _, shape in layout.corners]
    assert shapes[0] in scene.nominal.designated_points.values()
    assert cusp_shape(shapes[0]) == cusp_shape(scene.nominal.designated_points["origin"])
    assert all(np.array_equal(a[0], b[0]) and a[1] == b[1]     # a pure function of the seed
               for a, b in zip(clutter_layout(scene).corners, layout.corners))
    far = looking_at(scene.camera, [90.0, 60.0, 0.0], 600.0, 0.0, 0.7, 0.3)
    plain = vision.detect_cusps(render(scene_with(), far))
    busy = vision.detect_cusps(render(scene, far))
    assert len(busy) > len(plain)


# --- feature style ---------------------------------------------------------------------------

def test_a_rounded_vertex_is_lighter_at_the_tip_and_still_found_where_the_legs_meet():
    # 0.5 mm: the detector once refused this narrow cusp as "not sharp" (from 0.4 mm on)
    sharp, round_ = scene_with(), scene_with(work_object={"feature_style":
                                                          {"vertex_radius_mm": 0.5}})
    t = view(sharp, distance=200.0)
    where = truth(sharp, t)
    a, b = render(sharp, t, features={"origin": [0, 0, 0]}), \
        render(round_, t, features={"origin": [0, 0, 0]})
    u, v = (int(round(x)) for x in where)
    assert b[v - 2:v + 3, u - 2:u + 3].astype(float).mean() > \
        a[v - 2:v + 3, u - 2:u + 3].astype(float).mean() + 3.0
    assert np.linalg.norm(found(b, where) - where) < 0.1
    area = cusp_outline_mm("origin", 0.5)
    assert np.linalg.norm(area, axis=1).min() > 0.1            # no outline point at the vertex


def test_a_raised_corner_shows_its_walls_when_seen_at_an_angle():
    boss = scene_with(work_object={"feature_style": {"height_mm": 3.0}})
    flat = scene_with()
    only = {"origin": [0, 0, 0]}
    top = view(boss, distance=250.0, tilt_deg=0.0)
    tilted = view(boss, distance=250.0, tilt_deg=40.0)
    def dark(image):
        return float(((PLATE_GREY - image.astype(float)) / (PLATE_GREY - CUSP_GREY)).sum())

    assert dark(render(boss, tilted, features=only)) > \
        dark(render(flat, tilted, features=only)) + 50
    # straight down the walls hide behind the face (a little perspective shows)
    assert dark(render(boss, top, features=only)) < dark(render(flat, top, features=only)) * 1.1
    pocket = scene_with(work_object={"feature_style": {"height_mm": -3.0}})
    image = render(pocket, tilted, features=only).astype(float)
    grey_walls = np.count_nonzero(np.abs(image - 120.0) < 15.0)
    assert grey_walls > 100
