"""SAFE-CLAMP: the speed limit (validated, hard-capped) and safety_clamp_speed() for a body twist.

Pure arithmetic over mecanum geometry; it knows nothing of where a command came from, of
storage (the core persists the limit) or of PWM.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from firmware_ref.motion.mecanum import DEFAULT_GEOMETRY, MecanumGeometry, Twist2D
from firmware_ref.settings import (
    DEFAULT_SPEED_LIMIT_MPS,
    HARD_SPEED_CAP_MPS,
    SPEED_CAP_F32_SLACK_MPS,
    speed_limit_mm_s,
)

# NVS keeps the limit in whole mm/s (settings.py); the RAM copy uses the same resolution so a
# reboot restores exactly the limit that was in force.
SPEED_LIMIT_RESOLUTION_MPS = 0.001


class SpeedLimitError(ValueError):
    """A requested speed limit was refused; the limit in force is unchanged."""


class SpeedLimitAboveCapError(SpeedLimitError):
    """The request exceeded the 1.2 m/s hard cap (channels report REFUSED_ABOVE_CAP)."""


def validate_speed_limit(speed_limit_mps: float) -> float:
    """The limit that ``safety_set_speed_limit(speed_limit_mps)`` would install, or raise.

    Values are rounded to the nearest mm/s (what NVS stores, so a reboot restores exactly
    the limit in force); a value within f32 rounding of the 1.2 m/s cap is the cap.
    """
    if not isinstance(speed_limit_mps, int | float) or isinstance(speed_limit_mps, bool):
        raise SpeedLimitError(f"speed limit must be a number in m/s, got {speed_limit_mps!r}")
    if not math.isfinite(speed_limit_mps):
        raise SpeedLimitError(
            f"speed limit {speed_limit_mps} is not a finite number; give a value in "
            f"0.001..{HARD_SPEED_CAP_MPS} m/s"
        )
    if speed_limit_mps > HARD_SPEED_CAP_MPS + SPEED_CAP_F32_SLACK_MPS:
        raise SpeedLimitAboveCapError(
            f"speed limit {speed_limit_mps:g} m/s is above the {HARD_SPEED_CAP_MPS} m/s hard cap; "
            f"choose a value up to {HARD_SPEED_CAP_MPS} m/s"
        )
    # only a positive value is converted: -1e308 / 0.001 would overflow to -inf
    mm_s = speed_limit_mm_s(speed_limit_mps) if speed_limit_mps > 0 else 0
    if mm_s <= 0:
        raise SpeedLimitError(
            f"speed limit {speed_limit_mps:g} m/s must be at least {SPEED_LIMIT_RESOLUTION_MPS} m/s"
            " (use an E-stop or soft stop to halt the robot)"
        )
    return mm_s / round(1 / SPEED_LIMIT_RESOLUTION_MPS)  # 700 / 1000 is exactly 0.7


def restore_speed_limit(persisted_mps: float) -> tuple[float, bool]:
    """The limit to run with after boot, and whether the persisted value had to be rejected."""
    try:
        return validate_speed_limit(persisted_mps), False
    except SpeedLimitError:
        return DEFAULT_SPEED_LIMIT_MPS, True


def max_rim_speed_mps(twist: Twist2D, geometry: MecanumGeometry = DEFAULT_GEOMETRY) -> float:
    """The fastest wheel's rim speed for a twist: |vx| + |vy| + (LX + LY)|wz| (exact for mecanum).

    It bounds the body's linear speed too (|vx| + |vy| >= sqrt(vx^2 + vy^2)).
    """
    return abs(twist.vx_mps) + abs(twist.vy_mps) + geometry.lever_m * abs(twist.wz_radps)


@dataclass(frozen=True)
class ClampResult:
    twist: Twist2D
    clamped: bool  # the command was scaled down
    invalid: bool  # a component was NaN/inf: the result is a stop


STOP = Twist2D(0.0, 0.0, 0.0)


def safety_clamp_speed(
    vx_mps: float,
    vy_mps: float,
    wz_radps: float,
    speed_limit_mps: float,
    geometry: MecanumGeometry = DEFAULT_GEOMETRY,
) -> ClampResult:
    """Clamp a body twist so no wheel rim (hence no body point's translation) exceeds the limit.

    The whole twist is scaled by one factor, so direction and curvature are kept: a command
    at twice the limit drives the same path at the limit. A non-finite component makes the
    command a stop (``invalid``); a component too large to compute with is scaled like any
    other (the division by the largest component keeps the arithmetic finite).
    """
    if not all(math.isfinite(v) for v in (vx_mps, vy_mps, wz_radps)):
        return ClampResult(STOP, clamped=False, invalid=True)
    twist = Twist2D(float(vx_mps), float(vy_mps), float(wz_radps))
    if max_rim_speed_mps(twist, geometry) <= speed_limit_mps:  # inf for huge input: scaled
        return ClampResult(twist, clamped=False, invalid=False)
    largest = max(abs(twist.vx_mps), abs(twist.vy_mps), geometry.lever_m * abs(twist.wz_radps))
    # rim/largest is in [1, 3], so neither the sum nor the scale factor can overflow
    rim_over_largest = max_rim_speed_mps(
        Twist2D(twist.vx_mps / largest, twist.vy_mps / largest, twist.wz_radps / largest), geometry
    )
    scale = (speed_limit_mps / largest) / rim_over_largest
    scaled = _scaled(twist, scale)
    # rounding can leave the product one ulp above the limit; step the factor down until not
    while max_rim_speed_mps(scaled, geometry) > speed_limit_mps:
        scale = math.nextafter(scale, 0.0)
        scaled = _scaled(twist, scale)
    return ClampResult(scaled, clamped=True, invalid=False)


def _scaled(twist: Twist2D, scale: float) -> Twist2D:
    return Twist2D(twist.vx_mps * scale, twist.vy_mps * scale, twist.wz_radps * scale)
