"""motor_mecanum_drive(): a clamped body twist -> one signed PWM duty per wheel (open loop).

Pure math over the mecanum geometry and the motors' full-duty rim speed; it knows nothing of
the speed limit (callers clamp first) or of the DRV8833 pins.
"""

from __future__ import annotations

import math
from typing import NamedTuple

from firmware_ref.motion.mecanum import (
    DEFAULT_GEOMETRY,
    MecanumGeometry,
    Twist2D,
    inverse_kinematics,
    wheel_rim_speed_mps,
)


class WheelDuties(NamedTuple):
    """Signed duty -1..1 per motor FL, FR, RL, RR; positive drives the robot forward."""

    fl: float
    fr: float
    rl: float
    rr: float


ZERO_DUTIES = WheelDuties(0.0, 0.0, 0.0, 0.0)


def motor_mecanum_drive(
    twist: Twist2D,
    max_rim_speed_mps: float,
    geometry: MecanumGeometry = DEFAULT_GEOMETRY,
) -> WheelDuties:
    """Inverse kinematics, then duty = rim speed / full-duty rim speed.

    If one wheel would need more than full duty, all four are scaled by the same factor so
    the direction of travel is kept and no duty exceeds 1.0.
    """
    if not (math.isfinite(max_rim_speed_mps) and max_rim_speed_mps > 0):
        raise ValueError(f"max_rim_speed_mps must be positive and finite, got {max_rim_speed_mps}")
    if not all(math.isfinite(v) for v in twist):
        raise ValueError(f"twist must be finite (clamp it first), got {twist}")
    wheels = inverse_kinematics(*twist, geometry=geometry)
    duties = [wheel_rim_speed_mps(w, geometry) / max_rim_speed_mps for w in wheels]
    peak = max(abs(d) for d in duties)
    if peak > 1.0:
        duties = [d / peak for d in duties]
    return WheelDuties(*(max(-1.0, min(1.0, d)) for d in duties))
