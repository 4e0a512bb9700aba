"""DRV8833 driver: duty -> IN1/IN2 per the truth table, and refusal of bad duties."""

from __future__ import annotations

import math

import pytest

from firmware_ref.board import MotorPins
from firmware_ref.drivers.drv8833 import Decay, Drv8833Motors
from rig.sim.gpio import SimDigitalOut, SimPwmOut


def make() -> tuple[Drv8833Motors, list[MotorPins], SimDigitalOut]:
    pins = [MotorPins(SimPwmOut(), SimPwmOut()) for _ in range(4)]
    nsleep = SimDigitalOut()
    drv = Drv8833Motors((pins[0], pins[1], pins[2], pins[3]), nsleep)
    return drv, pins, nsleep


def inputs(pins: MotorPins) -> tuple[float, float]:
    return pins.in1.duty(), pins.in2.duty()


def test_starts_coasting_and_asleep() -> None:
    drv, pins, nsleep = make()
    assert all(inputs(p) == (0.0, 0.0) for p in pins)
    assert not nsleep.level() and drv.asleep and drv.is_stopped()
    drv.sleep(False)
    assert nsleep.level()


@pytest.mark.parametrize(
    ("duty", "decay", "expected"),
    [
        (0.5, Decay.FAST, (0.5, 0.0)),
        (-0.5, Decay.FAST, (0.0, 0.5)),
        (0.25, Decay.SLOW, (1.0, 0.75)),
        (-0.25, Decay.SLOW, (0.75, 1.0)),
        (0.0, Decay.FAST, (0.0, 0.0)),
        (0.0, Decay.SLOW, (1.0, 1.0)),
        (1.0, Decay.SLOW, (1.0, 0.0)),
        (-1.0, Decay.FAST, (0.0, 1.0)),
    ],
)
def test_truth_table_mapping(duty: float, decay: Decay, expected: tuple[float, float]) -> None:
    drv, pins, _ = make()
    drv.set_motor(2, duty, decay)
    assert inputs(pins[2]) == expected
    assert drv.commanded_duty(2) == duty


def test_brake_coast_stop_all() -> None:
    drv, pins, _ = make()
    for i in range(4):
        drv.set_motor(i, 0.8)
    drv.coast(1)
    assert inputs(pins[1]) == (0.0, 0.0)
    drv.brake(0)
    assert inputs(pins[0]) == (1.0, 1.0)
    drv.sleep(False)
    assert not drv.is_stopped()
    drv.motor_stop_all()
    assert all(inputs(p) == (1.0, 1.0) for p in pins)
    assert drv.is_stopped()


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf, 1.0001, -2.0, 1e308])
def test_invalid_duty_raises_valueerror(bad: float) -> None:
    drv, _pins, _ = make()
    drv.set_motor(0, 0.3)
    with pytest.raises(ValueError, match="duty"):
        drv.set_motor(0, bad)
    assert drv.commanded_duty(0) == 0.3  # nothing half-applied


def test_invalid_index_and_decay() -> None:
    drv, _, _ = make()
    with pytest.raises(ValueError, match="motor index"):
        drv.set_motor(4, 0.1)
    with pytest.raises(ValueError, match="decay"):
        drv.set_motor(0, 0.1, "slow")  # type: ignore[arg-type]
