"""What the command-port tests share: a stored result as the server reads it."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class Stored:
    """A stored result with the fields the replies use (RESULT, POSE, FRAME, QUALITY)."""

    base_T_wobj: np.ndarray
    work_object: int = 1
    time_utc: str = "2026-12-20T13:20:00.123+00:00"
    details: dict = field(default_factory=lambda: {
        "uncertainty_mm": 0.0784, "uncertainty_deg": 0.05123, "residual_mm": 0.0,
        "points_mm": {"origin": [0, 0, 0], "x_axis": [1, 0, 0], "xy_plane": [0, 1, 0]}})
