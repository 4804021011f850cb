"""The motion gate: the one check every commanded motion passes before it reaches a driver.

A target is refused when the flange would leave the workspace envelope, when one move would
translate or rotate more than the maximum step, when the requested speed exceeds the limits, or
when the robot state the move is planned from is older than the allowed age. A wrong estimate
must never become a big motion.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from . import geometry
from .typed import require_positive
from .errors import LimitViolation


@dataclass(frozen=True)
class MotionSpeed:
    """Speed of a linear move: flange translation mm/s and rotation rad/s."""

    linear_mm_s: float
    angular_rad_s: float

    def __post_init__(self):
        if not (self.linear_mm_s > 0.0 and self.angular_rad_s > 0.0):
            raise ValueError(f"speeds must be positive, got {self}")


@dataclass(frozen=True)
class SafetyLimits:
    """Limits of the motion gate. The envelope bounds the flange origin in the base frame (mm)."""

    envelope_min_mm: tuple[float, float, float] = (-1000.0, -1000.0, 0.0)
    envelope_max_mm: tuple[float, float, float] = (1000.0, 1000.0, 1200.0)
    max_step_mm: float = 350.0
    max_step_rad: float = math.radians(120.0)
    max_speed_mm_s: float = 250.0
    max_speed_rad_s: float = math.radians(60.0)
    max_state_age_s: float = 0.5

    def __post_init__(self):
        lo, hi = np.asarray(self.envelope_min_mm), np.asarray(self.envelope_max_mm)
        if lo.shape != (3,) or hi.shape != (3,) or np.any(lo >= hi):
            raise ValueError("the envelope needs three (min < max) bounds")
        require_positive(max_step_mm=self.max_step_mm, max_step_rad=self.max_step_rad,
                         max_speed_mm_s=self.max_speed_mm_s, max_speed_rad_s=self.max_speed_rad_s,
                         max_state_age_s=self.max_state_age_s)

    @property
    def default_speed(self) -> MotionSpeed:
        return MotionSpeed(self.max_speed_mm_s, self.max_speed_rad_s)


class MotionGate:
    """Checks one planned move; raises :class:`~wocfd.errors.LimitViolation` with the reason."""

    def __init__(self, limits: SafetyLimits | None = None):
        self.limits = limits or SafetyLimits()

    def check(self, current: np.ndarray, target: np.ndarray, speed: MotionSpeed,
              state_age_s: float) -> None:
        """:param current: ``base_T_flange`` the move starts from (the robot's latest state)
        :param target: ``base_T_flange`` to move to
        :param speed: requested speed
        :param state_age_s: age of ``current``
        :raises LimitViolation: when any limit is exceeded
        """
        lim = self.limits
        target = np.asarray(target, dtype=float)
        if target.shape != (4, 4) or not np.all(np.isfinite(target)):
            raise LimitViolation("target is not a finite 4x4 transform")
        r = target[:3, :3]
        if np.max(np.abs(r.T @ r - np.eye(3))) > 1e-6 or np.linalg.det(r) < 0.0:
            raise LimitViolation("target rotation is not a proper rotation matrix")
        if not state_age_s <= lim.max_state_age_s:
            raise LimitViolation(
                f"robot state is {state_age_s:.3f} s old (limit {lim.max_state_age_s:.3f} s); "
                "refusing to move on stale state")
        p = target[:3, 3]
        lo, hi = np.asarray(lim.envelope_min_mm), np.asarray(lim.envelope_max_mm)
        outside = [f"{axis}={v:.1f} not in [{a:.1f}, {b:.1f}]"
                   for axis, v, a, b in zip("xyz", p, lo, hi) if not a <= v <= b]
        if outside:
            raise LimitViolation("target outside the workspace envelope: " + ", ".join(outside))
        step_mm, step_rad = geometry.pose_distance(np.asarray(current, dtype=float), target)
        if step_mm > lim.max_step_mm * (1 + 1e-9):
            raise LimitViolation(
                f"step of {step_mm:.1f} mm exceeds the maximum step {lim.max_step_mm:.1f} mm")
        if step_rad > lim.max_step_rad * (1 + 1e-9):
            raise LimitViolation(
                f"rotation of {math.degrees(step_rad):.1f} deg exceeds the maximum step "
                f"{math.degrees(lim.max_step_rad):.1f} deg")
        if speed.linear_mm_s > lim.max_speed_mm_s * (1 + 1e-9):
            raise LimitViolation(
                f"speed {speed.linear_mm_s:.1f} mm/s exceeds the limit {lim.max_speed_mm_s:.1f}")
        if speed.angular_rad_s > lim.max_speed_rad_s * (1 + 1e-9):
            raise LimitViolation(
                f"speed {math.degrees(speed.angular_rad_s):.1f} deg/s exceeds the limit "
                f"{math.degrees(lim.max_speed_rad_s):.1f}")
