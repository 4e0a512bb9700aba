"""INA219 driver over the simulated chip: calibration written, values right end to end."""

from __future__ import annotations

import errno

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_ref.drivers.ina219 import (
    DEFAULT_CALIBRATION,
    Ina219,
    Ina219ConfigError,
    compute_calibration,
    swap16,
)
from firmware_ref.hal import SteppedClock
from rig.sim.i2c_bus import SimI2CBus
from rig.sim.ina219 import SimIna219


class Rig:
    def __init__(self) -> None:
        self.clock = SteppedClock()
        self.current_a = 0.0
        self.bus_v = 7.4
        self.sim = SimIna219(self.clock, lambda: self.current_a, lambda: self.bus_v)
        self.bus = SimI2CBus()
        self.bus.attach(0x40, self.sim)
        self.drv = Ina219(self.bus)


def test_default_calibration_follows_datasheet_procedure() -> None:
    cal = DEFAULT_CALIBRATION
    assert cal.calibration == 4096
    assert cal.current_lsb_a == 0.001
    assert cal.power_lsb_w == pytest.approx(0.02)
    assert cal.pga == 1
    assert cal.config == 0x099F


def test_calibration_refuses_impossible_ranges() -> None:
    with pytest.raises(Ina219ConfigError, match="320 mV"):
        compute_calibration(shunt_ohms=0.1, max_expected_a=8.0)
    with pytest.raises(Ina219ConfigError, match="Current_LSB"):
        compute_calibration(current_lsb_a=0.01)
    with pytest.raises(Ina219ConfigError):
        compute_calibration(shunt_ohms=float("nan"))


def test_init_writes_config_and_calibration_big_endian() -> None:
    r = Rig()
    r.drv.init()
    assert r.sim.register(0) == 0x099F
    assert r.sim.register(5) == 4096
    assert swap16(0x099F) == 0x9F09


@pytest.mark.parametrize("amps", [0.0, 0.001, 0.4567, 1.2345, 3.9, -0.75, 7.9])
def test_reads_back_injected_current_within_one_lsb(amps: float) -> None:
    r = Rig()
    r.drv.init()
    r.sim.inject_current(amps)
    r.clock.advance_us(1064)
    reading = r.drv.read()
    assert abs(reading.current_a - amps) <= DEFAULT_CALIBRATION.current_lsb_a
    assert reading.bus_voltage_v == pytest.approx(7.4, abs=0.004)
    assert reading.shunt_voltage_mv == pytest.approx(amps * 10, abs=0.01)
    assert reading.power_w == pytest.approx(abs(amps) * 7.4, abs=0.02 + abs(amps) * 0.004)
    assert reading.conversion_ready
    assert not reading.overflow
    assert not r.drv.read().conversion_ready  # the POWER read cleared CNVR


def test_over_range_current_flags_overflow() -> None:
    r = Rig()
    r.drv.init()
    r.sim.inject_current(12.0)  # 120 mV on a +-80 mV range
    r.clock.advance_us(1064)
    reading = r.drv.read()
    assert reading.overflow
    assert reading.current_a == pytest.approx(8.0)


def test_reset_chip_shows_lost_calibration() -> None:
    r = Rig()
    r.drv.init()
    assert r.drv.calibration_intact()
    r.drv.reset()
    assert not r.drv.calibration_intact()


def test_missing_chip_raises_oserror() -> None:
    r = Rig()
    r.bus.inject_nack(0x40)
    with pytest.raises(OSError) as info:
        r.drv.read()
    assert info.value.errno == errno.EREMOTEIO


@settings(max_examples=100, deadline=None)
@given(st.floats(-7.99, 7.99))
def test_any_current_in_range_reads_back_within_one_lsb(amps: float) -> None:
    r = Rig()
    r.drv.init()
    r.sim.inject_current(amps)
    r.clock.advance_us(1064)
    assert abs(r.drv.read().current_a - amps) <= DEFAULT_CALIBRATION.current_lsb_a
