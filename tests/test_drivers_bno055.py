"""BNO055 driver over the simulated IMU: clocked init, heading follows the world's yaw."""

from __future__ import annotations

import math

import pytest

from firmware_ref.drivers.bno055 import (
    Bno055,
    Bno055Error,
    CalibStatus,
    InitState,
    heading_to_yaw_rad,
)
from firmware_ref.drivers.drv8833 import Drv8833Motors
from firmware_ref.hal import SteppedClock
from firmware_ref.scheduler import Scheduler, advance_to
from rig.sim.board import SimBoard


def make() -> tuple[SteppedClock, Scheduler, SimBoard, Bno055, list[bool]]:
    clock = SteppedClock()
    scheduler = Scheduler(clock)
    board = SimBoard(clock, scheduler)
    imu = Bno055(board.io.i2c, board.io.clock)
    done: list[bool] = []
    imu.start(scheduler, done.append)
    return clock, scheduler, board, imu, done


def test_init_waits_for_boot_and_mode_switches_without_sleeping() -> None:
    clock, scheduler, _, imu, done = make()
    advance_to(clock, scheduler, 640_000)
    assert imu.state is InitState.RUNNING and done == []
    advance_to(clock, scheduler, 700_000)
    assert done == [True] and imu.ready
    assert imu.read_sys_status() == 5


def test_ready_time_matches_datasheet_waits() -> None:
    clock, scheduler, _, imu, done = make()
    # first CHIP_ID answer at the 10 ms poll at or after 650 ms, then 19 ms + 7 ms
    advance_to(clock, scheduler, 650_000 + 19_000 + 7_000 - 1)
    assert not imu.ready
    advance_to(clock, scheduler, 650_000 + 19_000 + 7_000)
    assert imu.ready and done == [True]


def test_missing_imu_fails_with_clear_error() -> None:
    clock, scheduler, board, imu, done = make()
    board.i2c_nack(0x28)
    advance_to(clock, scheduler, 2_000_000)
    assert done == [False] and imu.state is InitState.FAILED
    assert isinstance(imu.error, Bno055Error)
    assert "no BNO055 at 0x28" in str(imu.error)


def test_init_steps_generator_raises() -> None:
    clock = SteppedClock()
    scheduler = Scheduler(clock)
    board = SimBoard(clock, scheduler)
    board.i2c_nack(0x28)
    imu = Bno055(board.io.i2c, clock)
    steps = imu.init_steps()
    with pytest.raises(Bno055Error, match="CHIP_ID"):
        for delay in steps:
            clock.advance_us(delay)


def test_heading_gyro_and_quaternion_follow_the_world() -> None:
    clock, scheduler, board, imu, _ = make()
    motors = Drv8833Motors(board.io.motors, board.io.driver_nsleep)
    for coil in board.io.relay_coils:
        coil.write(True)
    motors.sleep(False)
    advance_to(clock, scheduler, 700_000)
    for i, duty in enumerate((-0.3, 0.3, -0.3, 0.3)):  # spin counter-clockwise
        motors.set_motor(i, duty)
    advance_to(clock, scheduler, 1_500_000)
    sample = imu.read_sample()
    yaw = board.pose.yaw_rad
    assert heading_to_yaw_rad(sample.euler.heading_deg) == pytest.approx(yaw, abs=0.2)
    wz = board.world.twist.wz_radps
    assert wz > 1.0
    assert math.radians(sample.gyro_dps.z) == pytest.approx(wz, rel=0.05)
    q = sample.quaternion
    assert 2 * math.atan2(q.z, q.w) == pytest.approx(yaw, abs=0.2)
    assert imu.read_euler().heading_deg == pytest.approx(sample.euler.heading_deg, abs=0.1)


def test_linear_accel_and_calibration() -> None:
    clock, scheduler, _, imu, _ = make()
    advance_to(clock, scheduler, 6_000_000)
    la = imu.read_linear_accel()
    assert (la.x, la.y, la.z) == (0.0, 0.0, 0.0)
    assert imu.read_calib_stat() == CalibStatus(3, 3, 3, 3)


def test_heading_to_yaw() -> None:
    assert heading_to_yaw_rad(90.0) == pytest.approx(-math.pi / 2)
    assert heading_to_yaw_rad(270.0) == pytest.approx(math.pi / 2)
    assert heading_to_yaw_rad(0.0) == 0.0
