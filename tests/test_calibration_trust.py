import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

from wocfd import geometry
from wocfd.calibration import CalibrationParams, calibrate
from wocfd.calibration.engine import GateRefusal, ImprovedRun
from wocfd.calibration.identity import (Appearance, check_consistency, chi2_quantile,
                                        prediction_radius_mm)
from wocfd.calibration.model import AcceptanceGates
from wocfd.errors import CalibrationError, ErrorCode
from wocfd.sim import random_scenes
from wocfd.sim.adversarial import adversarial_case, bump_camera, with_features
from wocfd.sim.plugins import SimCamera, SimRobot
from wocfd.sim.scene import load_scene
from wocfd.sim.world import create_world

SCENES = Path(__file__).resolve().parents[1] / "sim" / "scenes"  # the bundled scenes
#: every refusal names one of these causes
CAUSES = ("ambiguous", "no cusp fits", "feature lost", "do not fit the part",
          "misses the acceptance gates", "camera moved", "out of the robot's reach",
          "does not fit a camera")


def cell(scene, name="trust"):
    create_world(name, scene)
    robot, camera = SimRobot(world=name), SimCamera(world=name)
    robot.connect()
    camera.open()
    return robot, camera


def honest_or_refused(scene, **kwargs):
    """Calibrate; a success must be within max(0.5 mm, 3x its bound), a refusal must name its
    cause. Returns the result or the error."""
    robot, camera = cell(scene, kwargs.pop("name", "trust"))
    try:
        result = calibrate(robot, camera, scene.work_object_spec(), **kwargs)
    except CalibrationError as err:
        assert err.code == ErrorCode.CALIBRATION_FAILED
        assert any(c in err.reason for c in CAUSES), err.reason
        return err
    pos, ang = geometry.frame_error(result.base_T_wobj, scene.work_object.base_T_wobj)
    assert pos <= max(0.5, 3.0 * result.uncertainty_mm), (pos, result.uncertainty_mm)
    assert ang <= 3.0 * result.uncertainty_rad, (math.degrees(ang),
                                                 math.degrees(result.uncertainty_rad))
    return result


# --- a second cusp near a designated point -----------------------------------------------------

@pytest.mark.parametrize("extra, seed", [
    ({"d1": [-18.67, 7.17, 0.0]}, 3),          # the two cases: both were 20 mm off
    ({"d1": [-2.04, 19.90, 0.0]}, 4),
])
def test_a_second_cusp_20_mm_from_the_origin_is_never_taken_for_it(extra, seed):
    scene = with_features(load_scene(SCENES / "paper-table2.yaml"), extra).replace(seed=seed)
    outcome = honest_or_refused(scene)
    if isinstance(outcome, CalibrationError):
        assert "origin" in outcome.reason


@pytest.mark.parametrize("near, distance, angle_deg", [
    ("origin", 15.0, 200.0), ("x_axis", 22.0, 30.0), ("x_axis", 40.0, 250.0),
    ("xy_plane", 30.0, 100.0),
])
def test_second_cusps_15_to_40_mm_away_in_several_directions(near, distance, angle_deg):
    base = random_scenes.random_scene(7)
    a = math.radians(angle_deg)
    where = base.work_object.features[near] + distance * np.array([math.cos(a), math.sin(a), 0])
    honest_or_refused(with_features(base, {"d1": where}))


# --- noise, capture range, gates ---------------------------------------------------------------

def test_a_robot_repeating_to_half_a_millimetre_is_refused_or_honest():
    base = random_scenes.random_scene(2)
    robot = dataclasses.replace(base.robot, repeatability_mm=0.5,
                                repeatability_rad=base.robot.repeatability_rad * 25)
    outcome = honest_or_refused(base.replace(robot=robot))
    assert isinstance(outcome, GateRefusal)                 # 0.5 mm cannot meet 0.3 mm
    assert "accept.max_uncertainty_mm" in outcome.reason and "stored result is kept" in \
        outcome.reason
    r = outcome.result                                      # what was refused, honestly bound
    pos, _ = geometry.frame_error(r.base_T_wobj, base.work_object.base_T_wobj)
    assert pos <= max(0.5, 3 * r.uncertainty_mm) and r.uncertainty_mm > 0.3


def test_the_gates_refuse_with_the_numbers():
    scene = random_scenes.random_scene(3)
    params = CalibrationParams(accept=AcceptanceGates(max_uncertainty_mm=0.01))
    with pytest.raises(GateRefusal) as info:
        calibrate(*cell(scene), scene.work_object_spec(), params)
    assert info.value.step == "FRAME" and info.value.code == ErrorCode.CALIBRATION_FAILED
    assert "mm > 0.010 mm (accept.max_uncertainty_mm)" in info.value.reason


def test_a_nominal_pose_50_mm_and_15_deg_off_still_calibrates():
    case = adversarial_case("capture", 7)                   # 49 mm and 12 deg off
    result = honest_or_refused(case.scene)
    assert not isinstance(result, CalibrationError), result


# --- camera moved ------------------------------------------------------------------------------

def test_a_bumped_camera_is_detected_by_cal_and_verify():
    scene = random_scenes.random_scene(8)
    first = calibrate(*cell(scene, "first"), scene.work_object_spec())
    same = calibrate(*cell(scene.replace(seed=9), "same"), scene.work_object_spec(),
                     camera_calibration=first.camera_calibration)
    assert not same.camera_steps_run
    assert [t[1] for t in same.transitions] == ["POINTS", "CAMERA_CHECK", "FRAME", "DONE"]
    bumped = bump_camera(scene, 0.1, 0.1, [1.0, 0.3, 0.0], seed=10)
    again = honest_or_refused(bumped, camera_calibration=first.camera_calibration, name="bumped")
    assert again.camera_steps_run                          # CAL fell back to the camera steps
    assert ("CAMERA_CHECK", "CAMERA_ORIENTATION") in [t[:2] for t in again.transitions]
    with pytest.raises(CalibrationError, match="camera moved since its calibration; run "
                                               "CAL,n,FULL"):
        calibrate(*cell(bumped, "verify"), bumped.work_object_spec(),
                  camera_calibration=first.camera_calibration, camera_moved="fail")


# --- pure parts --------------------------------------------------------------------------------

def test_the_prediction_radius_shrinks_as_points_are_measured():
    q = np.array([180.0, 0.0, 0.0])
    args = (25.0, math.radians(8.0), math.radians(3.0))
    none = prediction_radius_mm(q, [], *args)
    one = prediction_radius_mm(q, [np.zeros(3)], *args)
    two = prediction_radius_mm(np.array([0.0, 120.0, 0.0]), [np.zeros(3), q], *args)
    three = prediction_radius_mm(np.array([180.0, 120.0, 0.0]),
                                 [np.zeros(3), q, np.array([0.0, 120.0, 0.0])], *args)
    assert none > one > two > three == pytest.approx(3.0)
    assert one == pytest.approx(180.0 * math.radians(8.0) + 3.0)


def test_appearance_tells_cusps_apart_and_wraps_the_bisector():
    a = Appearance(math.radians(90), math.radians(179))
    assert a.matches(Appearance(math.radians(93), math.radians(-178)))
    assert not a.matches(Appearance(math.radians(120), math.radians(179)))
    assert not a.matches(Appearance(math.radians(90), math.radians(100)))


def test_consistency_names_the_point_that_does_not_fit():
    cad = np.array([[0, 0, 0], [180, 0, 0], [0, 120, 0], [180, 120, 0]], dtype=float)
    names = ["origin", "x_axis", "xy_plane", "p4"]
    covs = [np.eye(3) * 0.03 ** 2] * 4
    rng = np.random.default_rng(1)
    good = cad + rng.normal(0, 0.03, cad.shape)
    assert check_consistency(names, cad, good, covs, 0.001, 0.2).ok
    bad = good.copy()
    bad[2] += [1.5, -1.0, 0.0]                            # xy_plane is another corner
    c = check_consistency(names, cad, bad, covs, 0.001, 0.2)
    assert not c.ok and c.suspect == "xy_plane" and c.misfit_mm > 1.0
    drawing = good.copy()
    drawing[3] += [0.15, 0.0, 0.0]                        # the part differs from its drawing
    assert check_consistency(names, cad, drawing, covs, 0.001, 0.2).ok


def test_chi2_quantile_is_close_to_the_tables():
    for dof, p, table in ((1, 0.05, 3.841), (3, 0.001, 16.266), (6, 0.05, 12.592),
                          (20, 0.7, 16.266)):
        assert chi2_quantile(dof, p) == pytest.approx(table, rel=0.03)


def test_the_anisotropy_failure_names_the_causes_it_saw():
    scene = random_scenes.random_scene(3)
    run = ImprovedRun(*cell(scene), scene.work_object_spec(), CalibrationParams(), None, None,
                      None)
    run.image_size = (1280, 720)
    text = run._anisotropy_causes(np.array([1100.0, 600.0]), [np.array([1150.0, 600.0])],
                                  np.array([0.02, 0.5, 0.01]))
    assert text.startswith("a second cusp 50 px from the anchor")
    assert "moved unevenly" in text and "px from the image centre" in text
    assert "k1 of 0.15" in text and "mirrored" in text
