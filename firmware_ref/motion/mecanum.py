"""Mecanum kinematics of the four-wheel base: body twist <-> wheel angular speeds.

Pure math shared by the firmware (``motor_mecanum_drive``) and the emulator's world model;
it knows nothing of PWM or drivers.

Geometry (ROS REP-103 body frame: x forward, y left, z up; wheels seen from above)::

        front
    FL \\\\   // FR       rollers at 45 degrees, "X" pattern seen from above
         |   |          half wheelbase  LX = 0.080 m (centre to front axle)
    RL //   \\\\ RR       half track      LY = 0.100 m (centre to wheel contact)
        rear            wheel radius    R  = 0.030 m (60 mm wheels)

Wheel order everywhere is (front-left, front-right, rear-left, rear-right), motor index 0..3.
A positive wheel speed drives the robot forward.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple


@dataclass(frozen=True)
class MecanumGeometry:
    half_wheelbase_m: float = 0.080
    half_track_m: float = 0.100
    wheel_radius_m: float = 0.030

    @property
    def lever_m(self) -> float:
        """The (LX + LY) lever arm that couples yaw rate to wheel speed."""
        return self.half_wheelbase_m + self.half_track_m


DEFAULT_GEOMETRY = MecanumGeometry()


class WheelSpeeds(NamedTuple):
    """Wheel angular speeds in rad/s, in motor order FL, FR, RL, RR."""

    fl: float
    fr: float
    rl: float
    rr: float


class Twist2D(NamedTuple):
    vx_mps: float
    vy_mps: float
    wz_radps: float


def inverse_kinematics(
    vx_mps: float, vy_mps: float, wz_radps: float, geometry: MecanumGeometry = DEFAULT_GEOMETRY
) -> WheelSpeeds:
    """Body twist -> wheel speeds (rad/s)."""
    r = geometry.wheel_radius_m
    k = geometry.lever_m * wz_radps
    return WheelSpeeds(
        fl=(vx_mps - vy_mps - k) / r,
        fr=(vx_mps + vy_mps + k) / r,
        rl=(vx_mps + vy_mps - k) / r,
        rr=(vx_mps - vy_mps + k) / r,
    )


def forward_kinematics(
    wheels: WheelSpeeds, geometry: MecanumGeometry = DEFAULT_GEOMETRY
) -> Twist2D:
    """Wheel speeds (rad/s) -> body twist; the exact inverse of :func:`inverse_kinematics`."""
    r = geometry.wheel_radius_m
    fl, fr, rl, rr = wheels
    return Twist2D(
        vx_mps=r * (fl + fr + rl + rr) / 4.0,
        vy_mps=r * (-fl + fr + rl - rr) / 4.0,
        wz_radps=r * (-fl + fr - rl + rr) / (4.0 * geometry.lever_m),
    )


def wheel_rim_speed_mps(wheel_radps: float, geometry: MecanumGeometry = DEFAULT_GEOMETRY) -> float:
    return wheel_radps * geometry.wheel_radius_m
