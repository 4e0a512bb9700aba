"""Encoder driver: 16-bit wrap handling, cumulative counts and wheel speed."""

from __future__ import annotations

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from firmware_ref.drivers.drv8833 import Drv8833Motors
from firmware_ref.drivers.encoders import COUNTS_PER_WHEEL_REV, WheelEncoders, wrap_delta
from firmware_ref.hal import SteppedClock
from firmware_ref.scheduler import Scheduler, advance_to
from rig.sim.board import SimBoard
from rig.sim.gpio import SimPulseCounter


def test_counts_per_rev() -> None:
    assert COUNTS_PER_WHEEL_REV == 11 * 4 * 30 == 1320


@pytest.mark.parametrize(
    ("now", "before", "delta"),
    [(10, 5, 5), (-32768, 32767, 1), (32767, -32768, -1), (100, -100, 200), (0, 0, 0)],
)
def test_wrap_delta(now: int, before: int, delta: int) -> None:
    assert wrap_delta(now, before) == delta


def test_cumulative_counts_across_wraps() -> None:
    counters = [SimPulseCounter() for _ in range(4)]
    enc = WheelEncoders((counters[0], counters[1], counters[2], counters[3]))
    for _ in range(10):
        counters[0].add_counts(20_000)
        counters[1].add_counts(-20_000)
        enc.update(100_000)
    assert enc.counts == (200_000, -200_000, 0, 0)
    assert enc.speeds.fl == pytest.approx(20_000 / 1320 * 2 * math.pi * 10)
    assert enc.wheel_angles_rad().fr == pytest.approx(-200_000 / 1320 * 2 * math.pi)


def test_clear_is_seen_as_a_backward_jump() -> None:
    counter = SimPulseCounter()
    enc = WheelEncoders((counter, SimPulseCounter(), SimPulseCounter(), SimPulseCounter()))
    counter.add_counts(500)
    enc.update(1000)
    counter.clear()
    enc.update(1000)
    assert enc.counts[0] == 0


def test_bad_interval() -> None:
    enc = WheelEncoders(tuple(SimPulseCounter() for _ in range(4)))  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="interval"):
        enc.update(0)


def test_speed_from_sim_encoders_matches_wheel_speed() -> None:
    clock = SteppedClock()
    scheduler = Scheduler(clock)
    board = SimBoard(clock, scheduler)
    motors = Drv8833Motors(board.io.motors, board.io.driver_nsleep)
    enc = WheelEncoders(board.io.encoders)
    for coil in board.io.relay_coils:
        coil.write(True)
    motors.sleep(False)
    advance_to(clock, scheduler, 10_000)
    for i, duty in enumerate((0.8, -0.4, 0.2, -1.0)):
        motors.set_motor(i, duty)
    advance_to(clock, scheduler, 1_000_000)  # steady state
    enc.update(10_000)
    t = 1_000_000
    for _ in range(400):  # 4 s: every counter wraps at least once at full speed
        t += 10_000
        advance_to(clock, scheduler, t)
        speeds = enc.update(10_000)
    truth = board.wheel_speeds_radps()
    for measured, actual in zip(speeds, truth, strict=True):
        assert measured == pytest.approx(actual, abs=2 * math.pi / 1320 / 0.01 + 0.01)
    assert enc.counts[3] < -32768


@given(st.lists(st.integers(-32767, 32767), min_size=1, max_size=50))
def test_cumulative_count_is_the_sum_of_increments(increments: list[int]) -> None:
    counter = SimPulseCounter()
    enc = WheelEncoders((counter, SimPulseCounter(), SimPulseCounter(), SimPulseCounter()))
    for inc in increments:
        counter.add_counts(inc)
        enc.update(10_000)
    assert enc.counts[0] == sum(increments)
