"""Poses in the robot vendors' own conventions: units, rotation parametrisation and decimals.

Pure math, no I/O. Inside wocfd a pose is a 4x4 ``base_T_x`` in mm; at a protocol boundary it
becomes six or seven numbers in one of these conventions (``docs/protocol.md``, ``FRAME``):

=========  =============================================  ============================
name       numbers, in this order                         decimals
=========  =============================================  ============================
``UR``     x, y, z in m; rotation vector rx, ry, rz rad   6, 6
``ABB``    x, y, z in mm; quaternion q1 q2 q3 q4          3, 5 (q1 scalar, q1 >= 0)
``KUKA``   X, Y, Z in mm; A, B, C in deg                  3, 4 (R = Rz(A) Ry(B) Rx(C))
``FANUC``  X, Y, Z in mm; W, P, R in deg                  3, 4 (R = Rz(R) Ry(P) Rx(W))
``RPY``    x, y, z in mm; roll, pitch, yaw in deg         3, 4 (as ``RESULT``)
=========  =============================================  ============================

Angles come out in (-180, 180], the middle Euler angle in [-90, 90]; at the gimbal lock
(B or P = +-90 deg) the first rotation (KUKA C, FANUC W) is 0 and the rest is in the last
(A, R). The quaternion has q1 >= 0; when q1 prints as zero (a half turn) the first of q2, q3,
q4 that does not print as zero is positive, so one rotation always prints one way. Five
decimals keep an ABB reply within 79 characters; they resolve the rotation to 0.001 deg.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Sequence

import numpy as np

from . import geometry
from .safety import MotionSpeed


class Convention(str, enum.Enum):
    UR = "UR"
    ABB = "ABB"
    KUKA = "KUKA"
    FANUC = "FANUC"
    RPY = "RPY"


#: (position decimals, rotation decimals) as sent
DECIMALS: dict[Convention, tuple[int, int]] = {
    Convention.UR: (6, 6),
    Convention.ABB: (3, 5),
    Convention.KUKA: (3, 4),
    Convention.FANUC: (3, 4),
    Convention.RPY: (3, 4),
}

#: how many numbers a pose has
COUNTS: dict[Convention, int] = {c: (7 if c is Convention.ABB else 6) for c in Convention}

#: the numbers' names, for documents and error messages
FIELDS: dict[Convention, tuple[str, ...]] = {
    Convention.UR: ("x", "y", "z", "rx", "ry", "rz"),
    Convention.ABB: ("x", "y", "z", "q1", "q2", "q3", "q4"),
    Convention.KUKA: ("X", "Y", "Z", "A", "B", "C"),
    Convention.FANUC: ("X", "Y", "Z", "W", "P", "R"),
    Convention.RPY: ("x", "y", "z", "roll", "pitch", "yaw"),
}

#: how far a received quaternion's norm may be from 1 (a float32 quaternion printed with
#: five or six decimals is well inside this; a wrong field order is not)
QUATERNION_NORM_TOLERANCE = 1e-3


def parse_convention(text: str) -> Convention:
    """:raises ValueError: not one of UR, ABB, KUKA, FANUC, RPY (case-insensitive)"""
    try:
        return Convention(text.strip().upper())
    except ValueError:
        raise ValueError(f"unknown convention {text[:12]!r}; one of "
                         f"{', '.join(c.value for c in Convention)}") from None


# --- quaternions -----------------------------------------------------------------------------

def matrix_to_quaternion(rotation: np.ndarray) -> np.ndarray:
    """(q1, q2, q3, q4) = (w, x, y, z) of a rotation matrix, unit norm, q1 >= 0.

    The largest of the four squared components is taken from the diagonal and the others from
    the off-diagonal sums (Shepperd), so no component is the root of a small difference."""
    r = geometry.orthonormalize(rotation)
    trace = np.trace(r)
    squares = [1.0 + trace, 1.0 + 2 * r[0, 0] - trace, 1.0 + 2 * r[1, 1] - trace,
               1.0 + 2 * r[2, 2] - trace]      # 4 q_i^2
    i = int(np.argmax(squares))
    s = 2.0 * math.sqrt(squares[i])             # 4 q_i
    if i == 0:
        q = [s / 4, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s]
    elif i == 1:
        q = [(r[2, 1] - r[1, 2]) / s, s / 4, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s]
    elif i == 2:
        q = [(r[0, 2] - r[2, 0]) / s, (r[0, 1] + r[1, 0]) / s, s / 4, (r[1, 2] + r[2, 1]) / s]
    else:
        q = [(r[1, 0] - r[0, 1]) / s, (r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, s / 4]
    q = np.array(q) / np.linalg.norm(q)
    return canonical_quaternion(q)


def canonical_quaternion(q: Sequence[float], decimals: int = DECIMALS[Convention.ABB][1]
                         ) -> np.ndarray:
    """The one of q and -q that prints with q1 > 0, or, when q1 prints as zero, with the
    first component that does not print as zero positive."""
    q = np.asarray(q, dtype=float)
    half_step = 0.5 * 10.0 ** -decimals
    for value in q:
        if abs(value) >= half_step:
            return q if value > 0 else -q
    return q


def quaternion_to_matrix(q: Sequence[float]) -> np.ndarray:
    """Rotation matrix of (q1, q2, q3, q4) = (w, x, y, z); the quaternion is normalised first."""
    w, x, y, z = np.asarray(q, dtype=float) / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


# --- poses -----------------------------------------------------------------------------------

def to_values(convention: Convention, base_T_x: np.ndarray) -> tuple[float, ...]:
    """The pose's numbers in ``convention``'s units, unrounded."""
    xyz = geometry.translation(base_T_x)
    r = np.asarray(base_T_x, dtype=float)[:3, :3]
    if convention is Convention.UR:
        return (*(xyz / 1000.0), *geometry.matrix_to_rotvec(r))
    if convention is Convention.ABB:
        return (*xyz, *matrix_to_quaternion(r))
    roll, pitch, yaw = np.degrees(geometry.matrix_to_rpy(r))
    if convention is Convention.KUKA:          # Rz(A) Ry(B) Rx(C): A = yaw, B = pitch, C = roll
        return (*xyz, yaw, pitch, roll)
    return (*xyz, roll, pitch, yaw)            # FANUC W, P, R and RPY: roll, pitch, yaw


def from_values(convention: Convention, values: Sequence[float]) -> np.ndarray:
    """``base_T_x`` (mm) from the numbers of ``convention``.

    :raises ValueError: wrong count, a number that is not finite, or a quaternion whose norm is
        not 1 within :data:`QUATERNION_NORM_TOLERANCE`
    """
    v = [float(x) for x in values]
    if len(v) != COUNTS[convention]:
        raise ValueError(f"{convention.value} pose takes {COUNTS[convention]} numbers "
                         f"({','.join(FIELDS[convention])}), got {len(v)}")
    if not all(math.isfinite(x) for x in v):
        raise ValueError("pose numbers must be finite")
    if convention is Convention.UR:
        return geometry.make_transform(geometry.rotvec_to_matrix(v[3:]),
                                       np.array(v[:3]) * 1000.0)
    if convention is Convention.ABB:
        norm = float(np.linalg.norm(v[3:]))
        if abs(norm - 1.0) > QUATERNION_NORM_TOLERANCE:
            raise ValueError(f"quaternion norm {norm:.4f} is not 1 (q1 q2 q3 q4 in that order?)")
        return geometry.make_transform(quaternion_to_matrix(v[3:]), v[:3])
    a, b, c = np.radians(v[3:])
    if convention is Convention.KUKA:
        return geometry.make_transform(geometry.rpy_to_matrix(c, b, a), v[:3])
    return geometry.make_transform(geometry.rpy_to_matrix(a, b, c), v[:3])


def fixed(value: float, decimals: int) -> str:
    """Fixed-point, '.' decimal point, no exponent, no '-0': independent of any locale."""
    if not math.isfinite(value):
        raise ValueError(f"cannot send {value!r} as a number")
    text = f"{value:.{decimals}f}"
    return text[1:] if text.startswith("-") and not text.strip("-0.") else text


def format_pose(convention: Convention, base_T_x: np.ndarray) -> list[str]:
    """The pose's numbers as sent: fixed-point with the convention's decimals."""
    values = to_values(convention, base_T_x)
    position, rotation = DECIMALS[convention]
    return [fixed(x, position) for x in values[:3]] + [fixed(x, rotation) for x in values[3:]]


def format_speed(convention: Convention, speed: MotionSpeed) -> list[str]:
    """Linear and angular speed: m/s and rad/s with 3 decimals for ``UR``, whole mm/s and
    deg/s for the others; rounded down, never faster than asked.

    :raises ValueError: a speed below one step of that resolution
    """
    if convention is Convention.UR:
        steps = [math.floor(s * 1000.0 + 1e-6) for s in (speed.linear_mm_s / 1000.0,
                                                           speed.angular_rad_s)]
        text = [fixed(n / 1000.0, 3) for n in steps]
    else:
        steps = [math.floor(s + 1e-6) for s in (speed.linear_mm_s,
                                                 math.degrees(speed.angular_rad_s))]
        text = [str(n) for n in steps]
    if min(steps) < 1:
        raise ValueError(f"speed {speed} is below the {convention.value} resolution")
    return text
