"""Vendor pose conventions against independent formulas, and round trips through the text."""

import math

import numpy as np
import pytest

from wocfd import geometry
from wocfd.conventions import (Convention, canonical_quaternion, format_pose, format_speed,
                               from_values, matrix_to_quaternion, parse_convention, to_values)
from wocfd.safety import MotionSpeed


# Independent formulas, written from the vendors' definitions (not from wocfd.geometry).
def rx(deg):
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def ry(deg):
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def rz(deg):
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def hamilton(a, b):
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return np.array([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                     w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2])


def rotate_by_quaternion(q, v):
    """q v q* with v as a pure quaternion: the definition, not the matrix formula."""
    conj = np.array([q[0], -q[1], -q[2], -q[3]])
    return hamilton(hamilton(q, [0.0, *v]), conj)[1:]


def rodrigues(rotvec):
    angle = np.linalg.norm(rotvec)
    if angle == 0:
        return np.eye(3)
    k = np.asarray(rotvec) / angle
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(angle) * kx + (1 - math.cos(angle)) * kx @ kx


def random_rotations(n, seed=3):
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        out.append(np.array([[1 - 2 * (q[2]**2 + q[3]**2), 2 * (q[1]*q[2] - q[0]*q[3]),
                              2 * (q[1]*q[3] + q[0]*q[2])],
                             [2 * (q[1]*q[2] + q[0]*q[3]), 1 - 2 * (q[1]**2 + q[3]**2),
                              2 * (q[2]*q[3] - q[0]*q[1])],
                             [2 * (q[1]*q[3] - q[0]*q[2]), 2 * (q[2]*q[3] + q[0]*q[1]),
                              1 - 2 * (q[1]**2 + q[2]**2)]]))
    return out


def awkward_rotations():
    """Half turns about many axes, rotations a hair short of them, gimbal locks, identity."""
    out = [np.eye(3), rx(180), ry(180), rz(180), rz(-179.9999), rx(179.99), ry(-179.9)]
    for axis in ([1, 1, 0], [1, -2, 3], [0, 1, -1], [-1, -1, -1]):
        for angle in (math.pi, math.pi - 1e-6, math.pi - 2e-3):
            out.append(geometry.axis_angle_to_matrix(axis, angle))
    for b in (90.0, -90.0, 89.9999, -89.99, 90.0 - 1e-7):
        for a, c in ((30.0, 0.0), (10.0, -50.0), (-170.0, 120.0)):
            out.append(rz(a) @ ry(b) @ rx(c))
    return out


def pose(r, xyz=(412.5, -125.25, 30.125)):
    return geometry.make_transform(r, np.array(xyz))


def parse_back(conv, fields):
    return from_values(conv, [float(f) for f in fields])


def angle_between(a, b):
    return geometry.rotation_angle(a[:3, :3].T @ b[:3, :3])


# --- against independent formulas -------------------------------------------------------------

@pytest.mark.parametrize("r", random_rotations(20) + awkward_rotations())
def test_kuka_abc_is_rz_a_ry_b_rx_c(r):
    x, y, z, a, b, c = to_values(Convention.KUKA, pose(r))
    assert (x, y, z) == pytest.approx((412.5, -125.25, 30.125))
    assert np.allclose(rz(a) @ ry(b) @ rx(c), r, atol=1e-9)
    assert -90.0 <= b <= 90.0 and -180.0 <= a <= 180.0 and -180.0 <= c <= 180.0


@pytest.mark.parametrize("r", random_rotations(20) + awkward_rotations())
def test_fanuc_wpr_is_rz_r_ry_p_rx_w(r):
    _, _, _, w, p, rr = to_values(Convention.FANUC, pose(r))
    assert np.allclose(rz(rr) @ ry(p) @ rx(w), r, atol=1e-9)
    assert -90.0 <= p <= 90.0


@pytest.mark.parametrize("r", random_rotations(20) + awkward_rotations())
def test_abb_quaternion_rotates_vectors_as_the_matrix_does(r):
    x, y, z, *q = to_values(Convention.ABB, pose(r))
    assert (x, y, z) == pytest.approx((412.5, -125.25, 30.125))
    assert np.linalg.norm(q) == pytest.approx(1.0, abs=1e-12)
    assert q[0] > -0.5e-5                       # prints as >= 0 (a half turn: the tie-break)
    assert not format_pose(Convention.ABB, pose(r))[3].startswith("-")
    for v in np.eye(3):
        assert np.allclose(rotate_by_quaternion(q, v), r @ v, atol=1e-9)


@pytest.mark.parametrize("r", random_rotations(20) + awkward_rotations())
def test_ur_rotation_vector_and_metres(r):
    x, y, z, *rv = to_values(Convention.UR, pose(r))
    assert (x, y, z) == pytest.approx((0.4125, -0.12525, 0.030125))
    assert np.linalg.norm(rv) <= math.pi + 1e-9
    assert np.allclose(rodrigues(rv), r, atol=1e-8)


def test_rpy_is_the_result_verb():
    from wocfd.server import result_fields

    for r in random_rotations(10) + awkward_rotations():
        assert format_pose(Convention.RPY, pose(r)) == result_fields(pose(r))


def test_known_values():
    # A tool pointing straight down, turned 90 deg about the base z: every vendor's textbook case.
    r = rz(90) @ rx(180)
    assert format_pose(Convention.KUKA, pose(r))[3:] in (["90.0000", "0.0000", "180.0000"],
                                                         ["90.0000", "0.0000", "-180.0000"])
    assert format_pose(Convention.FANUC, pose(r))[3:] in (["180.0000", "0.0000", "90.0000"],
                                                          ["-180.0000", "0.0000", "90.0000"])
    assert format_pose(Convention.ABB, pose(r))[3:] == ["0.00000", "0.70711", "0.70711",
                                                        "0.00000"]
    assert format_pose(Convention.UR, pose(np.eye(3))) == ["0.412500", "-0.125250", "0.030125",
                                                           "0.000000", "0.000000", "0.000000"]


# --- the awkward cases ----------------------------------------------------------------------

def test_quaternion_sign_is_canonical():
    # q and -q are the same rotation; the sent one has q1 >= 0 ...
    r = geometry.axis_angle_to_matrix([1, 2, 3], 2.5)
    assert to_values(Convention.ABB, pose(r))[3] > 0
    # ... and for a half turn (q1 = 0) the first component that does not print as 0 is > 0.
    for axis in ([0, -1, 0], [0, 0, -1], [-1, 1, 0], [0, -1, 2]):
        fields = format_pose(Convention.ABB, pose(geometry.axis_angle_to_matrix(axis, math.pi)))
        q = [float(f) for f in fields[3:]]
        assert fields[3] == "0.00000"
        assert next(v for v in q if v != 0.0) > 0.0, fields
    assert list(canonical_quaternion([-0.000001, -0.6, 0.8, 0.0])) == [0.000001, 0.6, -0.8, 0.0]
    assert list(matrix_to_quaternion(np.eye(3))) == [1.0, 0.0, 0.0, 0.0]


def test_a_negated_quaternion_reads_as_the_same_rotation():
    r = geometry.axis_angle_to_matrix([1, -2, 0.5], 1.2)
    x, y, z, *q = to_values(Convention.ABB, pose(r))
    back = from_values(Convention.ABB, [x, y, z, *(-np.array(q))])
    assert angle_between(back, pose(r)) < 1e-12


@pytest.mark.parametrize("b", [90.0, -90.0])
def test_gimbal_lock_puts_the_rotation_in_the_first_angle(b):
    r = rz(40.0) @ ry(b) @ rx(-25.0)
    a_, b_, c_ = to_values(Convention.KUKA, pose(r))[3:]
    assert b_ == pytest.approx(b) and c_ == 0.0
    assert np.allclose(rz(a_) @ ry(b_) @ rx(c_), r, atol=1e-9)
    w, p, rr = to_values(Convention.FANUC, pose(r))[3:]
    assert p == pytest.approx(b) and w == 0.0
    assert np.allclose(rz(rr) @ ry(p) @ rx(w), r, atol=1e-9)


# --- round trips through the sent text -------------------------------------------------------

#: worst rotation error of the printed numbers: UR 1e-6 rad per component; ABB 5 decimals;
#: Euler 4 decimals of a degree per angle.
ROTATION_TOLERANCE_DEG = {Convention.UR: 2e-4, Convention.ABB: 2e-3, Convention.KUKA: 2e-4,
                          Convention.FANUC: 2e-4, Convention.RPY: 2e-4}
#: half a step of the last digit (0.001 mm, UR 1e-6 m) on each of x, y, z
POSITION_TOLERANCE_MM = math.sqrt(3) * 0.0005


@pytest.mark.parametrize("conv", list(Convention))
def test_round_trip_through_text(conv):
    rng = np.random.default_rng(11)
    for r in random_rotations(40) + awkward_rotations():
        p = pose(r, rng.uniform(-9999.0, 9999.0, size=3))
        back = parse_back(conv, format_pose(conv, p))
        assert np.linalg.norm(back[:3, 3] - p[:3, 3]) <= POSITION_TOLERANCE_MM + 1e-9
        assert math.degrees(angle_between(back, p)) <= ROTATION_TOLERANCE_DEG[conv]
        # printing the parsed pose again gives the same text (stable), up to the sign of a
        # +-180 deg angle and the last digit; near the gimbal lock A and C (W and R) trade
        # places freely, so there only the rotation is compared (above)
        fields = format_pose(conv, p)
        if conv not in (Convention.UR, Convention.ABB) and abs(float(fields[4])) > 89.0:
            continue
        again = format_pose(conv, back)
        for f, g in zip(fields, again):
            assert abs(abs(float(f)) - abs(float(g))) <= 2.1 * 10.0 ** -len(f.split(".")[1])


@pytest.mark.parametrize("conv", list(Convention))
def test_every_frame_reply_fits_79_characters(conv):
    from wocfd.server import frame_reply

    worst = np.diag([1.0, -1.0, -1.0])            # signs everywhere with the position below
    for r in awkward_rotations() + random_rotations(30) + [worst]:
        p = pose(r, (-9999.999, -9999.999, -9999.999))
        assert len(frame_reply(9999, conv, p)) <= 79


def test_bad_numbers_are_refused():
    with pytest.raises(ValueError, match="takes 7 numbers"):
        from_values(Convention.ABB, [1, 2, 3, 1, 0, 0])
    with pytest.raises(ValueError, match="norm"):
        from_values(Convention.ABB, [1, 2, 3, 0.5, 0.5, 0.0, 0.0])
    with pytest.raises(ValueError, match="finite"):
        from_values(Convention.KUKA, [1, 2, math.nan, 0, 0, 0])
    with pytest.raises(ValueError, match="unknown convention"):
        parse_convention("YASKAWA")
    assert parse_convention("abb") is Convention.ABB


def test_speeds_round_down_in_the_conventions_units():
    speed = MotionSpeed(250.0, math.radians(60.0))
    assert format_speed(Convention.ABB, speed) == ["250", "60"]
    assert format_speed(Convention.UR, speed) == ["0.250", "1.047"]
    assert format_speed(Convention.KUKA, MotionSpeed(12.9, math.radians(1.4))) == ["12", "1"]
    with pytest.raises(ValueError, match="resolution"):
        format_speed(Convention.FANUC, MotionSpeed(12.9, math.radians(0.4)))
