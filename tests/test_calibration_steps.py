"""The pure steps against exact synthetic data: each must recover what generated the data."""

import math

import numpy as np
import pytest

from wocfd import geometry as g
from wocfd.calibration import steps

RNG = np.random.default_rng(11)


def pinhole(f, cpp, base_T_camera, point):
    p = g.transform_points(g.invert(base_T_camera), point)
    return np.asarray(cpp) + f * p[:2] / p[2]


def camera_pose(tilt_deg=18.0):
    r = g.rot_x(math.pi) @ g.rot_z(0.4) @ g.rot_y(math.radians(tilt_deg)) @ g.rot_z(1.1)
    return g.make_transform(r, [400.0, 20.0, 380.0])


def test_central_difference_jacobian_is_exact_at_the_feature():
    f, cpp = 1100.0, (650.0, 350.0)
    cam = camera_pose()
    feature = g.transform_points(cam, [40.0, -30.0, 260.0])   # off the principal point
    d = 20.0
    u0 = pinhole(f, cpp, cam, feature)
    up, um = np.zeros((3, 2)), np.zeros((3, 2))
    for k in range(3):
        for sign, store in ((1, up), (-1, um)):
            moved = cam.copy()
            moved[:3, 3] += sign * d * np.eye(3)[k]
            store[k] = pinhole(f, cpp, moved, feature)
    jac, q = steps.central_difference_jacobian(d, np.eye(3), u0, up, um)
    numeric = np.zeros((2, 3))
    for k in range(3):
        moved = cam.copy()
        moved[:3, 3] += 1e-5 * np.eye(3)[k]
        numeric[:, k] = (pinhole(f, cpp, moved, feature) - u0) / 1e-5
    assert np.allclose(jac, numeric, rtol=1e-4, atol=1e-4)
    orient = steps.orientation_from_jacobian(jac)
    depth = steps.depth_from_q(q, np.eye(3), orient.base_R_camera, d)
    assert depth == pytest.approx(np.linalg.norm(g.transform_points(g.invert(cam), feature)),
                                  rel=0.01)


def test_polar_decomposition_recovers_an_isotropic_camera():
    r = g.rotvec_to_matrix(RNG.normal(size=3))
    s = 4.2
    orient = steps.orientation_from_jacobian(-s * r.T[:2])
    assert orient.scale_px_per_mm == pytest.approx(s)
    assert np.allclose(orient.base_R_camera, r, atol=1e-12)
    assert orient.anisotropy == pytest.approx(0.0, abs=1e-12)


def test_paper_closed_form_exact_on_a_generic_camera_and_fails_without_a_root():
    r = g.rotvec_to_matrix([0.7, -0.4, 2.2])
    orient = steps.paper_orientation(-3.0 * r.T[:2])
    assert np.allclose(orient.base_R_camera, r, atol=1e-9)
    assert orient.scale_px_per_mm == pytest.approx(3.0)
    # columns whose x-y parts are already orthogonal leave no real z: -a c / b <= 0
    with pytest.raises(ValueError):
        steps.paper_orientation(-np.array([[1.0, 0.0, 1.0], [0.0, 1.0, 1.0]]))


def synthetic_camera():
    r_fc = g.rotvec_to_matrix([0.1, 0.25, -0.3])
    jac = 4.0 * np.array([[1.0, 0.0, 0.0], [0.0, 1.03, 0.0]]) @ r_fc.T   # 3 % anisotropic
    return steps.LocalCamera(jac, r_fc[:, 2].copy(), None), r_fc


def model_offset(camera, pose, feature, vtcp):
    return camera.jacobian @ (g.transform_points(g.invert(pose), feature) - vtcp)


def test_local_camera_sight_is_the_null_direction():
    camera, r_fc = synthetic_camera()
    assert np.allclose(camera.jacobian @ camera.sight, 0.0, atol=1e-12)
    base_j = -camera.jacobian @ np.eye(3)
    again = steps.LocalCamera.from_base_jacobian(base_j, np.eye(3), r_fc[:, 2], None)
    assert np.allclose(again.sight, camera.sight)


def test_feature_and_vtcp_from_turns_and_a_tilt():
    camera, r_fc = synthetic_camera()
    vtcp = r_fc @ np.array([-30.0, 45.0, 280.0])
    p0 = g.make_transform(g.rot_x(math.pi), [450.0, 0.0, 400.0])
    feature = g.transform_points(p0, vtcp)
    poses = [p0,
             p0 @ g.rotation_about_point(np.zeros(3), camera.sight, math.radians(5)),
             p0 @ g.rotation_about_point(vtcp + [3, -2, 0], camera.sight, math.radians(90)),
             p0 @ steps.second_view_transform(vtcp + [1, 1, 20], r_fc, math.radians(45))]
    obs = [steps.Observation(p, model_offset(camera, p, feature, vtcp)) for p in poses]
    x, i, rms = steps.solve_feature_and_vtcp(obs, camera, (250.0, 1000.0))
    assert np.allclose(x, feature, atol=1e-6)
    assert np.allclose(i, vtcp, atol=1e-6)
    assert rms < 1e-4


def test_without_a_tilt_the_depth_prior_holds_the_tcp_depth():
    camera, r_fc = synthetic_camera()
    vtcp = r_fc @ np.array([-30.0, 45.0, 280.0])
    p0 = g.make_transform(g.rot_x(math.pi), [450.0, 0.0, 400.0])
    feature = g.transform_points(p0, vtcp)
    poses = [p0, p0 @ g.rotation_about_point(vtcp, camera.sight, math.radians(90))]
    obs = [steps.Observation(p, model_offset(camera, p, feature, vtcp)) for p in poses]
    _, i, _ = steps.solve_feature_and_vtcp(obs, camera, (200.0, 30.0))
    assert float(camera.sight @ i) == pytest.approx(200.0, abs=1e-6)
    lateral = i - (camera.sight @ i) * camera.sight
    true_lateral = vtcp - (camera.sight @ vtcp) * camera.sight
    assert np.allclose(lateral, true_lateral, atol=1e-6)


def test_triangulate_two_views_and_residual_correction():
    camera, r_fc = synthetic_camera()
    vtcp = r_fc @ np.array([0.0, 0.0, 260.0])
    r1 = g.rot_x(math.pi)
    view2 = steps.second_view_transform(vtcp, r_fc, math.radians(45))
    point = np.array([520.0, -40.0, 90.0])
    # both views a little off the point: the least squares reports the point, not the TCP
    p1 = g.make_transform(r1, point + [0.3, -0.2, 0.4] - r1 @ vtcp)
    p2 = p1 @ view2
    obs = [steps.Observation(p, model_offset(camera, p, point, vtcp)) for p in (p1, p2)]
    x, rms = steps.triangulate(obs, vtcp, camera)
    assert np.allclose(x, point, atol=1e-9)
    cov = steps.point_covariance(obs, camera, 0.1, 0.02)
    assert np.all(np.linalg.eigvalsh(cov) > 0)


def test_single_view_needs_the_prior():
    camera, r_fc = synthetic_camera()
    vtcp = r_fc @ np.array([0.0, 0.0, 260.0])
    pose = g.make_transform(g.rot_x(math.pi), [500.0, 0.0, 400.0])
    point = g.transform_points(pose, vtcp) + [0.5, 0.5, 5.0]
    obs = [steps.Observation(pose, model_offset(camera, pose, point, vtcp))]
    x, _ = steps.triangulate(obs, vtcp, camera, prior=(point + [0, 0, 3.0], 10.0))
    # laterally from the image (to a few hundredths of a pixel), along the line of sight
    # from the prior
    j = steps.point_jacobian(pose[:3, :3], camera)
    assert np.allclose(j @ (x - point), 0.0, atol=0.05)
    sight = pose[:3, :3] @ camera.sight
    assert float(sight @ (x - point)) == pytest.approx(float(sight @ [0, 0, 3.0]), abs=0.05)


def test_vtcp_lateral_from_rotation_is_exact_for_the_model():
    p = np.array([12.0, -7.0])
    angle = math.radians(30)
    c, s = math.cos(-angle), math.sin(-angle)
    after = np.array([[c, -s], [s, c]]) @ p
    assert np.allclose(steps.vtcp_lateral_from_rotation(p * 4.0 - p * 4.0, (after - p) * 4.0,
                                                        angle, 4.0), p)


def test_circumcentre():
    centre = np.array([640.0, 360.0])
    pts = [centre + 50 * np.array([math.cos(a), math.sin(a)]) for a in (0.1, 1.3, 2.9)]
    assert np.allclose(steps.circumcentre(*pts), centre)
    with pytest.raises(ValueError):
        steps.circumcentre([0, 0], [1, 1], [2, 2])


def test_second_view_fixes_the_tcp_and_tilts_by_the_angle():
    _, r_fc = synthetic_camera()
    vtcp = r_fc @ np.array([5.0, -3.0, 270.0])
    for azimuth in (0.0, math.pi / 2):
        view2 = steps.second_view_transform(vtcp, r_fc, math.radians(45), azimuth)
        assert np.allclose(g.transform_points(view2, vtcp), vtcp)
        sight2 = view2[:3, :3] @ r_fc[:, 2]
        assert math.degrees(math.acos(sight2 @ r_fc[:, 2])) == pytest.approx(45.0)


def test_second_view_candidates_drop_edge_on_views():
    r_fc = g.rot_y(math.radians(20))          # line of sight 20 deg from the flange axis
    vtcp = r_fc @ np.array([0, 0, 280.0])
    down = g.rot_x(math.pi)                    # flange pointing down, part normal up
    options = steps.second_view_candidates(vtcp, r_fc, down, np.array([0, 0, 1.0]),
                                           math.radians(45), math.radians(55))
    angles = []
    for view2 in options:
        sight = down @ view2[:3, :3] @ r_fc[:, 2]
        angles.append(math.degrees(math.acos(abs(sight[2]))))
    assert angles[0] == pytest.approx(25.0, abs=0.01)       # towards the flange axis first
    assert all(a <= 55.0 for a in angles)
    assert len(options) == 6                                 # the 65 deg one is left out


def test_depth_on_plane():
    pose = g.make_transform(g.rot_x(math.pi), [0.0, 0.0, 300.0])   # flange z points down
    r_fc = np.eye(3)
    depth = steps.depth_on_plane(pose, r_fc, np.zeros(2), np.array([0, 0, 100.0]),
                                 np.array([0, 0, 1.0]))
    assert depth == pytest.approx(200.0)
    assert steps.depth_on_plane(pose, g.rot_x(math.pi / 2), np.zeros(2), np.zeros(3),
                                np.array([0, 0, 1.0])) is None


@pytest.mark.parametrize("three", [True, False])
def test_fit_work_object_frame(three):
    truth = g.make_transform(g.rotvec_to_matrix([0.02, -0.01, 0.8]) @ g.rot_x(math.pi),
                             [480.0, 40.0, 90.0])
    cad = np.array([[10.0, 5.0, 0.0], [150.0, 5.0, 0.0], [40.0, 110.0, 0.0], [150.0, 110.0, 0.0]])
    measured = g.transform_points(truth, cad)
    n = 3 if three else 4
    frame, residuals = steps.fit_work_object_frame(cad[:n], measured[:n], three)
    assert np.allclose(frame, truth, atol=1e-9)
    assert np.allclose(residuals, 0.0, atol=1e-9)


def test_frame_uncertainty_grows_with_point_noise():
    cad = np.array([[0, 0, 0], [180.0, 0, 0], [0, 120.0, 0]])
    small = steps.frame_uncertainty(cad, cad, [np.eye(3) * 0.01 ** 2] * 3, True)
    large = steps.frame_uncertainty(cad, cad, [np.eye(3) * 0.05 ** 2] * 3, True)
    assert large[0] > 3 * small[0] and large[1] > 3 * small[1]
