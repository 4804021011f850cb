"""Kinematics of the simulated robot: the ITRI 7A6 of Huang et al. 2020, Table I, and 'free'.

The 7A6 is a six-axis arm with a spherical wrist, written in standard Denavit-Hartenberg form
(``T_i = Rz(theta_i) Tz(d_i) Tx(a_i) Rx(alpha_i)``, lengths mm)::

    joint   a     d     alpha   limits (deg)
    1       80    350   -90     -170 .. 170
    2       270   0       0      -60 .. 135
    3       100   0     -90      -40 .. 170
    4       0     350    90     -180 .. 180
    5       0     0     -90     -100 .. 100
    6       0     100     0     -360 .. 360

**Joint zero.** Read literally (theta = q), the all-zero configuration folds the arm down: the
upper arm lies horizontal and the forearm points at the floor, with the flange 100 mm *below* the
base (z = -100). With ``theta_2 = q_2 - 90 deg`` the zero is the usual industrial home (upper arm
vertical, forearm horizontal, flange at (530, 0, 720) pointing forward) and the joint-2 range
-60..135 deg reads as "60 deg back, 135 deg forward of vertical", which is what an arm of this
shape has. We take that offset; the joint limits apply to q (the controller's joint values).
Checked against the paper's cell: its start pose (450, 0, 400) tool down and the work object at
(497, 66, 88) seen from 250-300 mm with the camera tilted +-45 deg are inside the limits with this
reading (tests/test_kinematics.py).

The flange frame is DH frame 6. The inverse is analytic: the wrist centre (flange origin minus
d6 along the flange z) gives joints 1-3 (shoulder front/back, elbow up/down), the wrist rotation
joints 4-6 (two wrist flips); every joint is then shifted by whole turns to lie inside its limits
as close as possible to the seed, and the solution nearest the seed wins.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from wocfd.errors import UnreachableError

DEG = math.pi / 180.0

#: largest joint change allowed between two samples of a path (samples are <= 5 mm / 1 deg apart)
MAX_JOINT_STEP_RAD = 10.0 * DEG


@dataclass(frozen=True)
class Configuration:
    """The IK branch of a joint vector: shoulder (+1 front, -1 back), elbow (+1 up, -1 down),
    wrist (sign of joint 5). Along a linear move the branch must not change."""

    shoulder: int
    elbow: int
    wrist: int


class Itri7A6:
    """Forward and inverse kinematics of the ITRI 7A6 (mm, radians)."""

    name = "itri-7a6"
    a = (80.0, 270.0, 100.0, 0.0, 0.0, 0.0)
    d = (350.0, 0.0, 0.0, 350.0, 0.0, 100.0)
    alpha = (-90.0 * DEG, 0.0, -90.0 * DEG, 90.0 * DEG, -90.0 * DEG, 0.0)
    #: theta_i = q_i + offset_i (see the module docstring)
    offset = (0.0, -90.0 * DEG, 0.0, 0.0, 0.0, 0.0)
    limits = ((-170.0 * DEG, 170.0 * DEG), (-60.0 * DEG, 135.0 * DEG), (-40.0 * DEG, 170.0 * DEG),
              (-180.0 * DEG, 180.0 * DEG), (-100.0 * DEG, 100.0 * DEG),
              (-360.0 * DEG, 360.0 * DEG))
    #: a comfortable configuration: upper arm vertical, forearm horizontal, flange pointing down
    home = np.array([0.0, 0.0, 0.0, 0.0, 90.0 * DEG, 0.0])

    _lo = np.array([lo for lo, _ in limits])
    _hi = np.array([hi for _, hi in limits])

    # derived lengths of the planar shoulder-elbow-wrist triangle
    _l2 = 270.0
    _l3 = math.hypot(100.0, 350.0)
    _phi = math.atan2(350.0, 100.0)   # angle of the wrist centre in the joint-3 frame

    def forward(self, q) -> np.ndarray:
        """``base_T_flange`` (4x4, mm) of the joint vector ``q`` (radians)."""
        t = np.eye(4)
        for i in range(6):
            t = t @ self._link(i, float(q[i]) + self.offset[i])
        return t

    def _link(self, i: int, theta: float) -> np.ndarray:
        ct, st = math.cos(theta), math.sin(theta)
        ca, sa = math.cos(self.alpha[i]), math.sin(self.alpha[i])
        return np.array([[ct, -st * ca, st * sa, self.a[i] * ct],
                         [st, ct * ca, -ct * sa, self.a[i] * st],
                         [0.0, sa, ca, self.d[i]],
                         [0.0, 0.0, 0.0, 1.0]])

    def configuration(self, q) -> Configuration:
        """The branch (shoulder, elbow, wrist) of ``q``."""
        theta = np.asarray(q, dtype=float) + self.offset
        elbow = 1 if math.sin(theta[2] + self._phi) >= 0.0 else -1
        wrist = 1 if math.sin(theta[4]) >= 0.0 else -1
        t3 = np.eye(4)
        for i in range(3):
            t3 = t3 @ self._link(i, theta[i])
        wrist_centre = t3[:3, 3] + self.d[3] * t3[:3, 2]
        x1 = np.array([math.cos(theta[0]), math.sin(theta[0])])
        shoulder = 1 if float(wrist_centre[:2] @ x1) >= 0.0 else -1
        return Configuration(shoulder, elbow, wrist)

    def limit_violations(self, q) -> list[str]:
        """One message per joint of ``q`` outside its limits (empty when all are inside)."""
        out = []
        for i, (v, (lo, hi)) in enumerate(zip(q, self.limits)):
            if not lo - 1e-12 <= v <= hi + 1e-12:
                out.append(f"joint {i + 1} at {math.degrees(v):.1f} deg is outside its limits "
                           f"[{math.degrees(lo):.0f}, {math.degrees(hi):.0f}] deg")
        return out

    def solutions(self, base_T_flange: np.ndarray, seed) -> list[np.ndarray]:
        """Every IK solution (up to 8), each joint shifted by whole turns towards ``seed`` and
        into its limits where possible (a returned vector may still violate a limit).

        :raises UnreachableError: when the wrist centre is out of the arm's reach
        """
        t = np.asarray(base_T_flange, dtype=float)
        r_target = t[:3, :3]
        wc = t[:3, 3] - self.d[5] * t[:3, 2]
        seed = np.asarray(seed, dtype=float)
        seed_theta = seed + self.offset
        horizontal = math.hypot(wc[0], wc[1])
        if horizontal < 1e-9:
            thetas1 = [seed_theta[0], seed_theta[0] + math.pi]
        else:
            base_angle = math.atan2(wc[1], wc[0])
            thetas1 = [base_angle, base_angle + math.pi]
        l2, l3 = self._l2, self._l3
        out: list[tuple[float, ...]] = []
        shortfall = math.inf
        for th1 in thetas1:
            c1, s1 = math.cos(th1), math.sin(th1)
            x = wc[0] * c1 + wc[1] * s1 - self.a[0]
            y = -(wc[2] - self.d[0])
            reach = math.hypot(x, y)
            cos_g = (reach * reach - l2 * l2 - l3 * l3) / (2.0 * l2 * l3)
            if cos_g > 1.0 + 1e-12:
                shortfall = min(shortfall, reach - (l2 + l3))
                continue
            if cos_g < -1.0 - 1e-12:
                shortfall = min(shortfall, abs(l2 - l3) - reach)
                continue
            g_abs = math.acos(max(-1.0, min(1.0, cos_g)))
            for gamma in (g_abs, -g_abs):
                th2 = math.atan2(y, x) - math.atan2(l3 * math.sin(gamma), l2 + l3 * math.cos(gamma))
                th3 = gamma - self._phi
                r03 = (self._link(0, th1) @ self._link(1, th2) @ self._link(2, th3))[:3, :3]
                r36 = r03.T @ r_target
                for wrist in self._wrist(r36, seed_theta):
                    out.append((th1, th2, th3, *wrist))
        if not out:
            raise UnreachableError(f"target flange pose {_where(t)} is out of reach by "
                                   f"{shortfall:.1f} mm")
        return list(self._towards(np.array(out) - self.offset, seed))

    @staticmethod
    def _wrist(r36: np.ndarray, seed_theta: np.ndarray) -> list[tuple[float, float, float]]:
        # R36 = Rz(theta4) Ry(-theta5) Rz(theta6): Z-Y-Z Euler angles with b = -theta5.
        sb = math.hypot(r36[0, 2], r36[1, 2])
        b = math.atan2(sb, r36[2, 2])
        if sb < 1e-9:
            # Wrist singularity: only theta4 + theta6 (b = 0) is defined; keep theta4.
            total = math.atan2(r36[1, 0], r36[0, 0])
            th4 = seed_theta[3]
            return [(th4, -b, total - th4)]
        a = math.atan2(r36[1, 2], r36[0, 2])
        c = math.atan2(r36[2, 1], -r36[2, 0])
        return [(a, -b, c), (a + math.pi, b, c + math.pi)]

    def _towards(self, q: np.ndarray, seed: np.ndarray) -> np.ndarray:
        """Shift every joint of the solutions ``q`` (N, 6) by whole turns: the turn nearest the
        seed if it is inside the limits, else the next turn towards the range if that is inside
        or nearer to it."""
        two_pi = 2.0 * math.pi
        lo, hi = self._lo - 1e-12, self._hi + 1e-12
        v = q + two_pi * np.round((seed - q) / two_pi)
        w = np.where(v < lo, v + two_pi, v - two_pi)
        outside_v = np.maximum(lo - v, v - hi)
        outside_w = np.maximum(lo - w, w - hi)
        use_w = (outside_v > 0.0) & ((outside_w <= 0.0) | (outside_w < outside_v))
        return np.where(use_w, w, v)

    def nearest(self, base_T_flange: np.ndarray, seed) -> np.ndarray:
        """The IK solution nearest ``seed``, whether or not it is inside the joint limits.

        :raises UnreachableError: when the pose is out of reach
        """
        seed = np.asarray(seed, dtype=float)
        candidates = np.array(self.solutions(base_T_flange, seed))
        return candidates[int(np.argmin(np.sum((candidates - seed) ** 2, axis=1)))]

    def inverse(self, base_T_flange: np.ndarray, seed=None) -> np.ndarray:
        """The joint vector (radians) reaching ``base_T_flange`` inside the joint limits, the one
        nearest ``seed`` (default: :attr:`home`), in any configuration.

        :raises UnreachableError: out of reach, or every solution violates a joint limit
        """
        seed = self.home if seed is None else np.asarray(seed, dtype=float)
        candidates = self.solutions(base_T_flange, seed)
        valid = [q for q in candidates if not self.limit_violations(q)]
        if valid:
            return min(valid, key=lambda q: float(np.sum((q - seed) ** 2)))
        nearest = min(candidates, key=lambda q: (len(self.limit_violations(q)),
                                                  float(np.sum((q - seed) ** 2))))
        raise UnreachableError(f"target flange pose {_where(base_T_flange)} violates the joint "
                               "limits: " + "; ".join(self.limit_violations(nearest)))

    def inverse_in_configuration(self, base_T_flange: np.ndarray, seed) -> np.ndarray:
        """The solution nearest ``seed`` in the same configuration (shoulder, elbow, wrist) as
        ``seed``, inside the joint limits.

        :raises UnreachableError: out of reach, a joint limit, or only another configuration
        """
        seed = np.asarray(seed, dtype=float)
        want = self.configuration(seed)
        candidates = self.solutions(base_T_flange, seed)
        same = [q for q in candidates if self.configuration(q) == want]
        q = min(same, key=lambda q: float(np.sum((q - seed) ** 2))) if same else None
        bad = self.limit_violations(q) if q is not None else ["no solution"]
        if not bad:
            return q
        other = [c for c in candidates if not self.limit_violations(c)]
        if other:
            raise UnreachableError(
                f"target flange pose {_where(base_T_flange)} is reachable only in another arm "
                f"configuration ({_describe(self.configuration(other[0]))}); in "
                f"{_describe(want)}: " + "; ".join(bad))
        raise UnreachableError(f"target flange pose {_where(base_T_flange)} violates the joint "
                               "limits: " + "; ".join(bad))

    def follow(self, poses, q_start, max_joint_step_rad: float = MAX_JOINT_STEP_RAD) -> np.ndarray:
        """Joint vectors (N, 6) along a densely sampled path of flange poses, starting from
        ``q_start``. Each sample takes the solution nearest the previous one; it must stay in
        the start's configuration, inside the joint limits, and no joint may move more than
        ``max_joint_step_rad`` between samples (that happens only near a singularity).

        :raises UnreachableError: naming the first sample that fails and why
        """
        q = np.asarray(q_start, dtype=float)
        want = self.configuration(q)
        out = np.empty((len(poses), 6))
        for k, pose in enumerate(poses):
            nxt = self.nearest(pose, q)
            bad = self.limit_violations(nxt)
            if bad:
                raise UnreachableError(f"the path passes {_where(pose)}, where "
                                       + "; ".join(bad))
            conf = self.configuration(nxt)
            if conf != want:
                raise UnreachableError(
                    f"the path would flip the arm from {_describe(want)} to {_describe(conf)} at "
                    f"{_where(pose)}; move in smaller steps or around the singularity")
            step = np.abs(nxt - q)
            j = int(np.argmax(step))
            if step[j] > max_joint_step_rad:
                raise UnreachableError(
                    f"joint {j + 1} would swing {math.degrees(step[j]):.1f} deg within one path "
                    f"sample at {_where(pose)} (near a singularity)")
            out[k] = q = nxt
        return out


def _where(base_T_flange: np.ndarray) -> str:
    p = np.asarray(base_T_flange)[:3, 3]
    return f"({p[0]:.1f}, {p[1]:.1f}, {p[2]:.1f}) mm"


def _describe(conf: Configuration) -> str:
    return ("shoulder " + ("front" if conf.shoulder > 0 else "back") + ", elbow "
            + ("up" if conf.elbow > 0 else "down") + ", wrist " + ("+" if conf.wrist > 0 else "-"))


def arm_for(model: str) -> Itri7A6 | None:
    """The kinematic model of a scene's ``robot.model``: None for 'free' (no kinematic limits)."""
    if model == "itri-7a6":
        return Itri7A6()
    if model == "free":
        return None
    raise ValueError(f"unknown robot model {model!r} (known: itri-7a6, free)")


# --- the real arm: the model its controller uses, plus kinematic errors ---------------------

def draw_dh_delta(rng: np.random.Generator, length_sigma_mm: float,
                  angle_sigma_rad: float) -> np.ndarray:
    """Kinematic errors of an arm: one row [da_mm, dd_mm, dalpha_rad, dtheta_rad] per joint, each
    normal with the given sigma."""
    sigmas = np.array([length_sigma_mm, length_sigma_mm, angle_sigma_rad, angle_sigma_rad])
    return rng.normal(size=(6, 4)) * sigmas


class RealItri7A6:
    """The physical 7A6: the nominal DH parameters of :class:`Itri7A6` plus ``dh_delta`` (one
    row [da_mm, dd_mm, dalpha_rad, dtheta_rad] per joint). It only moves (forward kinematics):
    the controller solves its inverse kinematics with the nominal model, so the flange lands at
    ``RealItri7A6.forward(q)`` where the controller believes ``Itri7A6.forward(q)``."""

    def __init__(self, dh_delta):
        delta = np.asarray(dh_delta, dtype=float).reshape(6, 4)
        nominal = Itri7A6
        self.dh_delta = delta
        self.a = tuple(nominal.a[i] + delta[i, 0] for i in range(6))
        self.d = tuple(nominal.d[i] + delta[i, 1] for i in range(6))
        self.alpha = tuple(nominal.alpha[i] + delta[i, 2] for i in range(6))
        self.offset = tuple(nominal.offset[i] + delta[i, 3] for i in range(6))

    def forward(self, q) -> np.ndarray:
        """The true ``base_T_flange`` (4x4, mm) at joint vector ``q`` (radians)."""
        t = np.eye(4)
        for i in range(6):
            theta = float(q[i]) + self.offset[i]
            ct, st = math.cos(theta), math.sin(theta)
            ca, sa = math.cos(self.alpha[i]), math.sin(self.alpha[i])
            t = t @ np.array([[ct, -st * ca, st * sa, self.a[i] * ct],
                              [st, ct * ca, -ct * sa, self.a[i] * st],
                              [0.0, sa, ca, self.d[i]],
                              [0.0, 0.0, 0.0, 1.0]])
        return t


#: the rms (vector norm) flange error of a 7A6 with kinematic errors, per unit sigma, around its
#: home configuration (joints +-0.5 rad; tests/test_kinematics.py measures it): translation per
#: mm of length sigma and per rad of angle sigma, rotation per rad of angle sigma. A 'free'
#: robot's error field has these rms values.
FREE_MM_PER_LENGTH_SIGMA = 3.4
FREE_MM_PER_ANGLE_SIGMA_RAD = 920.0
FREE_RAD_PER_ANGLE_SIGMA_RAD = 3.5
#: wavelength range (mm) of the field's spatial waves; rotation couples through the flange axis
FREE_WAVELENGTH_MM = (600.0, 1500.0)
_FREE_WAVES = 4


class SmoothErrorField:
    """A 'free' robot's kinematic error: the real flange pose is the commanded one moved by a
    smooth function of the commanded pose, with the rms of a 7A6 that has the same sigmas.

    Translation and rotation (a rotation vector about the flange origin, base axes) are each a
    sum of ``_FREE_WAVES`` plane waves ``A_k sin(w_k . p + c_k . z + phi_k)`` of the flange
    position p (wavelengths 600-1500 mm) and flange z axis z (so that a turn of the tool also
    changes the error, as joint errors do). Drawn once from ``rng``.
    """

    def __init__(self, rng: np.random.Generator, length_sigma_mm: float, angle_sigma_rad: float):
        t_rms = math.hypot(FREE_MM_PER_LENGTH_SIGMA * length_sigma_mm,
                           FREE_MM_PER_ANGLE_SIGMA_RAD * angle_sigma_rad)
        r_rms = FREE_RAD_PER_ANGLE_SIGMA_RAD * angle_sigma_rad
        n = _FREE_WAVES
        lo, hi = FREE_WAVELENGTH_MM

        def waves():
            directions = rng.normal(size=(n, 3))
            directions /= np.linalg.norm(directions, axis=1, keepdims=True)
            k = 2.0 * math.pi / rng.uniform(lo, hi, size=(n, 1)) * directions
            tilt = rng.normal(size=(n, 3))
            phase = rng.uniform(0.0, 2.0 * math.pi, size=n)
            amplitude = rng.normal(size=(n, 3))
            # a sum of waves a_k sin(.) has the rms sqrt(sum a_k^2 / 2): make it 1 per axis,
            # so that every draw has the stated size
            return k, tilt, phase, amplitude / np.sqrt(np.sum(amplitude ** 2, axis=0) / 2.0)

        self._t = waves()
        self._r = waves()
        self._t_scale = t_rms / math.sqrt(3.0)
        self._r_scale = r_rms / math.sqrt(3.0)

    @staticmethod
    def _eval(waves, p: np.ndarray, z: np.ndarray) -> np.ndarray:
        k, tilt, phase, amplitude = waves
        return np.sin(k @ p + tilt @ z + phase) @ amplitude

    def error(self, base_T_flange: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(translation mm, rotation vector rad) of the real flange against the commanded one."""
        t = np.asarray(base_T_flange, dtype=float)
        p, z = t[:3, 3], t[:3, 2]
        return self._t_scale * self._eval(self._t, p, z), self._r_scale * self._eval(self._r, p, z)

    def real(self, base_T_flange: np.ndarray) -> np.ndarray:
        """Where the flange really is when the controller reports ``base_T_flange``."""
        from wocfd import geometry
        dt, dr = self.error(base_T_flange)
        out = np.array(base_T_flange, dtype=float)
        out[:3, :3] = geometry.rotvec_to_matrix(dr) @ out[:3, :3]
        out[:3, 3] += dt
        return out
