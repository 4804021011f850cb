"""The 95 % bound is honest: on synthetic runs whose truth is known, the true frame error is
inside the bound the engine's own code states (``engine.pixel_noise``, ``engine.frame_bound``)
in 90-98 % of runs, and the bound is not just big (p95 of error / bound at least 0.5), for
position and for orientation.

Math level, so that 300 runs cost a few seconds: an exact affine camera on the
flange, the step-B/C poses of the virtual TCP (the anchor's first image, the 5 deg probe about
the flange origin, the 60 deg turn about the line of sight, the 40 deg tilt), two images per view
of each designated point, each image taken after a stop with the robot's repeatability (a base
translation) and the detector's noise; optionally an arm whose error differs at each flange
orientation, with ``arm_accuracy_mm`` configured. Whole image calibrations on the same
distribution are ``wocfd bench --coverage`` (docs/benchmarks.md).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from wocfd import geometry
from wocfd.calibration import engine, steps
from wocfd.calibration.model import CalibrationParams

CAD = np.array([[0.0, 0.0, 0.0], [180.0, 0.0, 0.0], [0.0, 120.0, 0.0]])
NAMES = ["origin", "x_axis", "xy_plane"]
SCALE_PX_PER_MM = 4.5


def _camera(rng):
    """An exact affine camera: tilted 10-25 deg, its line of sight through the virtual TCP I
    250 mm from a camera 40-100 mm off the flange axis."""
    tilt = math.radians(rng.uniform(10, 25))
    azimuth = rng.uniform(-math.pi, math.pi)
    axis = np.array([math.cos(azimuth), math.sin(azimuth), 0.0])
    flange_R_camera = geometry.axis_angle_to_matrix(axis, tilt) @ geometry.rot_z(rng.uniform(0, 6))
    centre = rng.uniform(40, 100) * np.array([-math.sin(azimuth), math.cos(azimuth), 0.0]) + \
        np.array([0.0, 0.0, rng.uniform(20, 60)])
    vtcp = centre + 250.0 * flange_R_camera[:, 2]
    return steps.LocalCamera.from_rotation(flange_R_camera, SCALE_PX_PER_MM), vtcp


def _look(cam, vtcp, pose, point, rep_mm, detector_px, rng, arm_mm=(0.0, 0.0, 0.0)):
    """One image after a stop at ``pose``: the flange really is rep_mm off (base translation),
    and ``arm_mm`` off (the arm's error at this orientation)."""
    actual = pose.copy()
    actual[:3, 3] += rng.normal(0.0, rep_mm, 3) + np.asarray(arm_mm)
    q = geometry.transform_points(geometry.invert(actual), point)
    offset = cam.jacobian @ (q - vtcp) + rng.normal(0.0, detector_px, 2)
    return steps.Observation(pose, offset)


def _pose_putting(vtcp, base_R_flange, point):
    return geometry.make_transform(base_R_flange, point - base_R_flange @ vtcp)


def _synthetic_run(seed: int, arm_mm: float = 0.0, configure: bool = True):
    """(position error / bound, orientation error / bound) of one synthetic run; ``arm_mm``: an
    arm whose error differs by that much (1 sigma per axis) at each flange orientation other
    than view 1's, configured as ``arm_accuracy_mm`` (unless not ``configure``)."""
    rng = np.random.default_rng(seed)
    cam, vtcp = _camera(rng)
    rep = math.exp(rng.uniform(math.log(0.005), math.log(0.3)))
    detector = rng.uniform(0.03, 0.3)
    yaw = rng.uniform(-math.pi, math.pi)
    base_T_wobj = geometry.make_transform(geometry.rot_z(yaw), [500.0, 0.0, 0.0])
    truth = geometry.transform_points(base_T_wobj, CAD)
    r1 = geometry.rot_x(math.pi) @ geometry.rot_z(rng.uniform(-math.pi, math.pi))
    sight = cam.sight
    anchor = truth[0]
    # steps B and C: the anchor from the start, the probe, the turn, the tilt
    start = _pose_putting(vtcp, r1, anchor + rng.normal(0, 0.3, 3))
    probe = start @ geometry.rotation_about_point(np.zeros(3), sight, math.radians(5.0))
    turn = _pose_putting(vtcp, r1 @ geometry.axis_angle_to_matrix(sight, math.radians(60)),
                         anchor + rng.normal(0, 0.2, 3))
    tilt_axis = np.cross(sight, [0.0, 0.0, 1.0])
    view2 = geometry.rotation_about_point(vtcp, tilt_axis / np.linalg.norm(tilt_axis),
                                          math.radians(40.0))
    r2 = r1 @ view2[:3, :3]
    arm = {"probe": rng.normal(0.0, arm_mm, 3), "turn": rng.normal(0.0, arm_mm, 3),
           "view2": rng.normal(0.0, arm_mm, 3), "view1": np.zeros(3)}
    anchor_obs = [_look(cam, vtcp, pose, anchor, rep, detector, rng, arm[name])
                  for pose, name in ((start, "view1"), (probe, "probe"), (turn, "turn"),
                                     (_pose_putting(vtcp, r2, anchor + rng.normal(0, 0.2, 3)),
                                      "view2"))]
    weights = engine.offset_weights([o.offset_px for o in anchor_obs])
    anchor_est, vtcp_est, _ = steps.solve_feature_and_vtcp(anchor_obs, cam, (250.0, 1000.0),
                                                           weights)
    # step D: two images per view of each point, the first off by the prediction's error
    observations, measured = [], []
    for point in truth:
        obs = []
        for r, name in ((r1, "view1"), (r2, "view2")):
            for miss in (1.0, 0.05):
                pose = _pose_putting(vtcp_est, r, point + rng.normal(0.0, miss, 3))
                obs.append(_look(cam, vtcp, pose, point, rep, detector, rng, arm[name]))
        x, _ = steps.triangulate(obs, vtcp_est, cam,
                                 engine.offset_weights([o.offset_px for o in obs]))
        observations.append(obs)
        measured.append(x)
    measured = np.array(measured)
    noise = engine.pixel_noise(list(zip(observations, measured)), (anchor_obs, anchor_est), cam,
                               vtcp_est, rep * SCALE_PX_PER_MM)

    def vtcp_covariance(sigma_px):
        return steps.vtcp_covariance(anchor_obs, cam, 1000.0, engine.unit_weights(anchor_obs),
                                     sigma_px)

    params = CalibrationParams(robot_repeatability_mm=rep,
                               arm_accuracy_mm=arm_mm if configure else 0.0)
    bound = engine.frame_bound(NAMES, CAD, measured, observations, cam, noise, vtcp_covariance,
                               params, samples=200, anchor_observations=anchor_obs,
                               reference_R=r1)
    frame, _ = steps.fit_work_object_frame(CAD, measured, True)
    pos, ang = geometry.frame_error(frame, base_T_wobj)
    return pos / bound.uncertainty_mm, ang / bound.uncertainty_rad


@pytest.fixture(scope="module", params=[0.0, 0.1], ids=["repeatable arm", "arm error 0.1 mm"])
def ratios(request):
    return np.array([_synthetic_run(seed, request.param) for seed in range(300)])


@pytest.mark.parametrize("column, what", [(0, "position"), (1, "orientation")])
def test_the_95_percent_bound_covers_90_to_98_percent_of_runs(ratios, column, what):
    inside = float(np.mean(ratios[:, column] <= 1.0))
    assert 0.90 <= inside <= 0.98, f"{what}: the true error is inside the bound in {inside:.1%}"


@pytest.mark.parametrize("column, what", [(0, "position"), (1, "orientation")])
def test_the_bound_is_not_just_big(ratios, column, what):
    p95 = float(np.percentile(ratios[:, column], 95))
    assert p95 >= 0.5, f"{what}: p95 of error / bound is {p95:.2f}"


def test_without_the_arm_prior_an_arm_error_is_not_covered():
    """The residuals cannot show an arm's pose-dependent error: unconfigured, it is missed."""
    ratios = np.array([_synthetic_run(seed, 0.1, configure=False) for seed in range(60)])
    inside = float(np.mean(ratios[:, 0] <= 1.0))
    assert inside < 0.85, f"an unconfigured 0.1 mm arm error is inside the bound in {inside:.0%}"
