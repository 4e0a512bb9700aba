"""World model: pose from wheel speeds, a wall ahead that gets closer, contact at 0."""

from __future__ import annotations

import math

import pytest

from firmware_ref.motion.mecanum import WheelSpeeds, inverse_kinematics
from rig.sim.world import World


def drive(world: World, wheels: WheelSpeeds, seconds: float, dt: float = 0.001) -> None:
    for _ in range(round(seconds / dt)):
        world.step(dt, wheels)


def test_forward_strafe_and_spin_integrate_through_kinematics() -> None:
    w = World()
    drive(w, inverse_kinematics(0.5, 0.0, 0.0), 2.0)
    assert w.pose.x_m == pytest.approx(1.0) and w.pose.y_m == pytest.approx(0.0, abs=1e-9)
    w = World()
    drive(w, inverse_kinematics(0.0, 0.3, 0.0), 1.0)
    assert w.pose.y_m == pytest.approx(0.3)
    w = World()
    drive(w, inverse_kinematics(0.0, 0.0, math.pi / 2), 1.0)
    assert w.pose.yaw_rad == pytest.approx(math.pi / 2)


def test_arc_closes_a_circle() -> None:
    w = World()
    drive(w, inverse_kinematics(0.5, 0.0, 1.0), 2 * math.pi)
    assert math.hypot(w.pose.x_m, w.pose.y_m) < 1e-3


def test_obstacle_distance_shrinks_and_clamps_at_contact() -> None:
    w = World()
    w.set_obstacle_distance(1.0)
    drive(w, inverse_kinematics(0.5, 0.0, 0.0), 1.0)
    assert w.obstacle_distance_m() == pytest.approx(0.5)
    drive(w, inverse_kinematics(0.5, 0.0, 0.0), 2.0)
    assert w.obstacle_distance_m() == 0.0 and w.in_contact
    assert w.pose.x_m == pytest.approx(1.0)  # stopped at the wall
    assert w.twist.vx_mps == pytest.approx(0.0, abs=1e-9)
    drive(w, inverse_kinematics(-0.5, 0.0, 0.0), 1.0)
    assert w.obstacle_distance_m() == pytest.approx(0.5)


def test_wall_outside_the_beam_is_not_seen() -> None:
    w = World()
    w.set_obstacle_distance(2.0)
    w.set_pose(0.0, 0.0, math.radians(10))
    assert w.sensor_range_m() is not None
    w.set_pose(0.0, 0.0, math.radians(30))
    assert w.sensor_range_m() is None


def test_acceleration_in_body_frame() -> None:
    w = World()
    w.step(0.001, WheelSpeeds(0, 0, 0, 0))
    w.step(0.1, inverse_kinematics(0.2, 0.0, 0.0))
    assert w.accel_body_mps2[0] == pytest.approx(2.0)


def test_bad_distance_refused() -> None:
    with pytest.raises(ValueError, match="obstacle distance"):
        World().set_obstacle_distance(-1.0)
