"""The little world the robot lives in: its pose on the floor and one wall ahead.

Knows kinematics and geometry only: wheel speeds in (from the motor model), pose, body
velocity and acceleration, and the wall's distance out (to the ultrasonic and IMU models).

The base pose (x, y, yaw; REP-103 world frame) integrates the body twist that
``forward_kinematics`` gives for the wheel speeds (wheels roll without slip). The obstacle
is a wall: :meth:`World.set_obstacle_distance` puts it ``d`` ahead of the ultrasonic
sensor's face, square to the robot's heading at that moment. Driving toward it shrinks the
distance; at 0 the bumper touches and motion into the wall is stopped (the wheels slip).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from firmware_ref.motion.mecanum import (
    DEFAULT_GEOMETRY,
    MecanumGeometry,
    Twist2D,
    WheelSpeeds,
    forward_kinematics,
)

SENSOR_OFFSET_M = 0.10  # ultrasonic face ahead of the base centre
BEAM_HALF_ANGLE_RAD = math.radians(15.0)  # beyond this a wall reflects the ping away
_STILL = Twist2D(0.0, 0.0, 0.0)


@dataclass(frozen=True)
class Pose:
    x_m: float
    y_m: float
    yaw_rad: float


class World:
    """Pose, velocity and the wall; stepped by the board's physics tick."""

    def __init__(self, geometry: MecanumGeometry = DEFAULT_GEOMETRY) -> None:
        self.geometry = geometry
        self.x_m = 0.0
        self.y_m = 0.0
        self.yaw_rad = 0.0
        self.twist = Twist2D(0.0, 0.0, 0.0)
        self.accel_body_mps2 = (0.0, 0.0)
        self._v_world = (0.0, 0.0)
        self._wall: tuple[float, float, float, float] | None = None  # point, inward normal
        self.in_contact = False

    @property
    def pose(self) -> Pose:
        return Pose(self.x_m, self.y_m, self.yaw_rad)

    def set_pose(self, x_m: float, y_m: float, yaw_rad: float) -> None:
        self.x_m, self.y_m, self.yaw_rad = x_m, y_m, yaw_rad

    def set_obstacle_distance(self, distance_m: float | None) -> None:
        """Place the wall ``distance_m`` ahead of the sensor (None: open floor)."""
        if distance_m is None:
            self._wall = None
            return
        if not math.isfinite(distance_m) or distance_m < 0:
            raise ValueError(f"obstacle distance must be >= 0 m, got {distance_m}")
        hx, hy = math.cos(self.yaw_rad), math.sin(self.yaw_rad)
        sx, sy = self._sensor_position()
        self._wall = (sx + hx * distance_m, sy + hy * distance_m, -hx, -hy)
        self.in_contact = distance_m == 0

    def _sensor_position(self) -> tuple[float, float]:
        return (
            self.x_m + SENSOR_OFFSET_M * math.cos(self.yaw_rad),
            self.y_m + SENSOR_OFFSET_M * math.sin(self.yaw_rad),
        )

    def obstacle_distance_m(self) -> float | None:
        """Perpendicular distance from the sensor face to the wall (ground truth)."""
        if self._wall is None:
            return None
        px, py, nx, ny = self._wall
        sx, sy = self._sensor_position()
        return max(0.0, (sx - px) * nx + (sy - py) * ny)

    def still(self) -> bool:
        """Whether a step with the wheels at rest would change nothing: no velocity or
        acceleration left over, and clear of the wall (a base touching it is pushed back out
        at every step, which rounding can move)."""
        if self.in_contact or self._v_world != (0.0, 0.0) or self.twist != _STILL:
            return False
        if self.accel_body_mps2 != (0.0, 0.0):
            return False
        if self._wall is None:
            return True
        px, py, nx, ny = self._wall
        sx, sy = self._sensor_position()
        return (sx - px) * nx + (sy - py) * ny > 0.0

    def sensor_range_m(self) -> float | None:
        """What an ideal ranger would measure: the wall if it is inside the beam."""
        distance = self.obstacle_distance_m()
        if distance is None or self._wall is None:
            return None
        _, _, nx, ny = self._wall
        facing = -(math.cos(self.yaw_rad) * nx + math.sin(self.yaw_rad) * ny)
        if facing < math.cos(BEAM_HALF_ANGLE_RAD):
            return None
        return distance

    def step(self, dt_s: float, wheels: WheelSpeeds) -> None:
        twist = forward_kinematics(wheels, self.geometry)
        # Translating along the mid-step heading keeps arcs accurate at 1 ms steps.
        mid = self.yaw_rad + 0.5 * twist.wz_radps * dt_s
        c, s = math.cos(mid), math.sin(mid)
        vx_w = twist.vx_mps * c - twist.vy_mps * s
        vy_w = twist.vx_mps * s + twist.vy_mps * c
        self.yaw_rad = math.remainder(self.yaw_rad + twist.wz_radps * dt_s, math.tau)
        self.x_m += vx_w * dt_s
        self.y_m += vy_w * dt_s
        self.in_contact = False
        if self._wall is not None:
            px, py, nx, ny = self._wall
            sx, sy = self._sensor_position()
            penetration = (sx - px) * nx + (sy - py) * ny
            if penetration <= 0:
                # Push back out along the wall normal: no motion into the wall.
                self.x_m -= penetration * nx
                self.y_m -= penetration * ny
                into = vx_w * nx + vy_w * ny
                if into < 0:
                    vx_w -= into * nx
                    vy_w -= into * ny
                self.in_contact = True
        if dt_s > 0:
            ax_w = (vx_w - self._v_world[0]) / dt_s
            ay_w = (vy_w - self._v_world[1]) / dt_s
            c, s = math.cos(self.yaw_rad), math.sin(self.yaw_rad)
            self.accel_body_mps2 = (ax_w * c + ay_w * s, -ax_w * s + ay_w * c)
        self._v_world = (vx_w, vy_w)
        # The body-frame velocity actually achieved (zero into the wall on contact).
        c, s = math.cos(self.yaw_rad), math.sin(self.yaw_rad)
        self.twist = Twist2D(vx_w * c + vy_w * s, -vx_w * s + vy_w * c, twist.wz_radps)
