"""Ultrasonic driver over the simulated module: range follows the world's wall."""

from __future__ import annotations

import pytest

from firmware_ref.drivers.ultrasonic import (
    MAX_RANGE_M,
    MIN_RANGE_M,
    Ultrasonic,
    distance_to_echo_width_us,
    echo_width_to_m,
)
from firmware_ref.hal import SteppedClock
from firmware_ref.scheduler import Scheduler, advance_to
from rig.sim.board import SimBoard
from rig.sim.ultrasonic import BURST_DELAY_US, NO_ECHO_TIMEOUT_US


def make() -> tuple[SteppedClock, Scheduler, SimBoard, Ultrasonic]:
    clock = SteppedClock()
    scheduler = Scheduler(clock)
    board = SimBoard(clock, scheduler)
    return clock, scheduler, board, Ultrasonic(board.io.ultrasonic)


def test_width_conversion() -> None:
    assert echo_width_to_m(5831) == pytest.approx(1.0, abs=1e-3)
    assert distance_to_echo_width_us(1.0) == 5831
    assert echo_width_to_m(10) == MIN_RANGE_M
    assert echo_width_to_m(distance_to_echo_width_us(4.01)) is None
    assert echo_width_to_m(distance_to_echo_width_us(MAX_RANGE_M)) == pytest.approx(4.0, abs=1e-3)


@pytest.mark.parametrize("distance", [0.02, 0.15, 1.0, 2.5, 3.99])
def test_range_follows_world_distance(distance: float) -> None:
    clock, scheduler, board, us = make()
    board.set_obstacle_distance(distance)
    us.trigger()
    width = distance_to_echo_width_us(distance)
    advance_to(clock, scheduler, BURST_DELAY_US + width - 1)
    assert us.ultrasonic_get_last() is None  # echo not finished yet
    advance_to(clock, scheduler, BURST_DELAY_US + width)
    measured = us.ultrasonic_get_last()
    assert measured is not None
    assert measured == pytest.approx(distance, abs=0.0005)


def test_nothing_in_range_is_none() -> None:
    clock, scheduler, board, us = make()
    board.set_obstacle_distance(4.5)
    us.trigger()
    advance_to(clock, scheduler, NO_ECHO_TIMEOUT_US)
    assert us.ultrasonic_get_last() is None
    board.set_obstacle_distance(None)
    us.trigger()
    advance_to(clock, scheduler, 2 * NO_ECHO_TIMEOUT_US)
    assert us.ultrasonic_get_last() is None


def test_contact_reads_minimum_and_blind_sensor_reads_none() -> None:
    clock, scheduler, board, us = make()
    board.set_obstacle_distance(0.0)
    us.trigger()
    advance_to(clock, scheduler, 60_000)
    assert us.ultrasonic_get_last() == pytest.approx(MIN_RANGE_M, abs=0.001)
    board.ultrasonic.blind = True
    us.trigger()
    advance_to(clock, scheduler, 120_000)
    assert us.ultrasonic_get_last() is None


def test_trigger_while_busy_is_ignored() -> None:
    clock, scheduler, board, us = make()
    board.set_obstacle_distance(3.0)
    us.trigger()
    advance_to(clock, scheduler, 1_000)
    board.set_obstacle_distance(1.0)
    us.trigger()  # ignored: the first ping is still in flight
    advance_to(clock, scheduler, 60_000)
    assert us.ultrasonic_get_last() == pytest.approx(3.0, abs=0.001)
    assert board.echo.triggers == 1


def test_range_shrinks_while_driving_toward_the_wall() -> None:
    from firmware_ref.drivers.drv8833 import Drv8833Motors

    clock, scheduler, board, us = make()
    board.set_obstacle_distance(2.0)
    motors = Drv8833Motors(board.io.motors, board.io.driver_nsleep)
    for coil in board.io.relay_coils:
        coil.write(True)
    motors.sleep(False)
    advance_to(clock, scheduler, 10_000)
    for i in range(4):
        motors.set_motor(i, 0.5)
    readings = []
    for k in range(1, 11):
        us.trigger()
        advance_to(clock, scheduler, 10_000 + k * 60_000)
        readings.append(us.ultrasonic_get_last())
    assert all(r is not None for r in readings)
    values = [r for r in readings if r is not None]
    assert values == sorted(values, reverse=True)
    truth = board.obstacle_distance_m
    assert truth is not None and values[-1] - truth < 0.05
