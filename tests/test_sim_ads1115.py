"""The ADS1115 model (rig/sim/ads1115.py) against the datasheet (TI SBAS444): register map and
reset values, OS as "start" / "busy", single-shot and continuous timing per data rate, the
input multiplexer, PGA full scales and clipping, big-endian transfers, the reserved pointer
bits NACKed; through the simulated bus with smbus2's calls."""

from __future__ import annotations

import errno

import pytest

from firmware_ref.hal import SteppedClock
from rig.sim.ads1115 import (
    CONFIG_DEFAULT,
    DATA_RATES_SPS,
    PGA_FULL_SCALE_V,
    SimAds1115,
    code_for,
    conversion_time_us,
)
from rig.sim.i2c_bus import SimI2CBus

ADDR = 0x48


class Rig:
    def __init__(self) -> None:
        self.clock = SteppedClock()
        self.volts = [0.0, 0.0, 0.0, 0.0]
        self.adc = SimAds1115(self.clock, [lambda i=i: self.volts[i] for i in range(4)])
        self.bus = SimI2CBus()
        self.bus.attach(ADDR, self.adc)

    def write(self, reg: int, value: int) -> None:
        self.bus.write_i2c_block_data(ADDR, reg, [value >> 8, value & 0xFF])

    def read(self, reg: int) -> int:
        hi, lo = self.bus.read_i2c_block_data(ADDR, reg, 2)
        return hi << 8 | lo

    def signed(self) -> int:
        code = self.read(0)
        return code - 0x10000 if code & 0x8000 else code


@pytest.fixture
def rig() -> Rig:
    return Rig()


def config(mux: int = 0, pga: int = 2, single: bool = True, dr: int = 4, start: bool = True
           ) -> int:
    return (start << 15) | (mux << 12) | (pga << 9) | (single << 8) | (dr << 5) | 0b11


def test_reset_values(rig: Rig) -> None:
    assert rig.read(1) == CONFIG_DEFAULT == 0x8583
    assert rig.read(0) == 0x0000
    assert rig.read(2) == 0x8000 and rig.read(3) == 0x7FFF


def test_single_shot_busy_for_one_over_the_data_rate_then_idle(rig: Rig) -> None:
    rig.volts[0] = 1.0
    rig.write(1, config(dr=7))  # 860 SPS: 1163 us
    assert not rig.read(1) & 0x8000  # converting
    rig.clock.advance_us(1162)
    assert not rig.read(1) & 0x8000 and rig.read(0) == 0
    rig.clock.advance_us(1)
    assert rig.read(1) & 0x8000
    assert rig.signed() == round(1.0 / 2.048 * 32768)
    # powered down afterwards: the input moving changes nothing until the next start
    rig.volts[0] = 0.5
    rig.clock.advance_us(10_000)
    assert rig.signed() == 16000
    assert rig.adc.conversions == 1


@pytest.mark.parametrize("dr", range(8))
def test_conversion_time_per_data_rate(dr: int) -> None:
    assert conversion_time_us(dr) == -(-1_000_000 // DATA_RATES_SPS[dr])
    assert conversion_time_us(4) == 7813  # the default 128 SPS


def test_a_start_while_converting_is_ignored(rig: Rig) -> None:
    rig.write(1, config(dr=0))  # 8 SPS: 125 ms
    rig.clock.advance_us(100_000)
    rig.write(1, config(dr=0))
    rig.clock.advance_us(25_000)
    assert rig.read(1) & 0x8000  # the first conversion finished on its own time


def test_continuous_mode_converts_every_period_from_the_config_write(rig: Rig) -> None:
    rig.write(1, config(single=False, dr=7, start=False))
    assert rig.read(1) & 0x8000  # OS reads 1: no single-shot conversion in continuous mode
    for step, volts in enumerate((0.25, 0.5, -0.5)):
        rig.volts[0] = volts
        rig.clock.advance_us(conversion_time_us(7))
        assert rig.signed() == code_for(volts, 2.048)
        assert rig.adc.conversions == step + 1


@pytest.mark.parametrize(("mux", "expected"), [
    (0, 0.9 - 0.2), (1, 0.9 - 0.4), (2, 0.2 - 0.4), (3, 0.3 - 0.4),
    (4, 0.9), (5, 0.2), (6, 0.3), (7, 0.4),
])
def test_input_multiplexer(rig: Rig, mux: int, expected: float) -> None:
    rig.volts = [0.9, 0.2, 0.3, 0.4]
    rig.write(1, config(mux=mux, dr=7))
    rig.clock.advance_us(2000)
    assert rig.signed() == code_for(expected, 2.048)
    assert rig.read(1) >> 12 & 0x7 == mux


@pytest.mark.parametrize("pga", range(8))
def test_pga_full_scale_and_clipping(rig: Rig, pga: int) -> None:
    fs = PGA_FULL_SCALE_V[pga]
    for volts, code in ((fs / 2, 16384), (fs * 2, 0x7FFF), (-fs * 2, -0x8000)):
        rig.volts = [max(volts, 0.0), max(-volts, 0.0), 0.0, 0.0]
        rig.write(1, config(pga=pga, dr=7))
        rig.clock.advance_us(2000)
        assert rig.signed() == code
    assert PGA_FULL_SCALE_V[:6] == (6.144, 4.096, 2.048, 1.024, 0.512, 0.256)


def test_one_lsb_is_full_scale_over_32768() -> None:
    assert code_for(62.5e-6, 2.048) == 1
    assert code_for(-62.5e-6, 2.048) == -1
    assert code_for(31e-6, 2.048) == 0


def test_thresholds_are_writable_and_conversion_register_is_read_only(rig: Rig) -> None:
    rig.write(2, 0x1234)
    rig.write(3, 0x4321)
    rig.write(0, 0xBEEF)
    assert (rig.read(2), rig.read(3), rig.read(0)) == (0x1234, 0x4321, 0)


def test_reserved_pointer_bits_are_nacked_and_reads_repeat_the_register(rig: Rig) -> None:
    with pytest.raises(OSError) as info:
        rig.bus.write_byte(ADDR, 0x04)
    assert info.value.errno == errno.EREMOTEIO
    assert rig.bus.read_i2c_block_data(ADDR, 1, 4) == [0x85, 0x83, 0x85, 0x83]
    # a read without a pointer write returns the last pointed-to register
    assert rig.bus.read_byte(ADDR) == 0x85


def test_wrong_input_count_is_refused() -> None:
    with pytest.raises(ValueError, match="four inputs"):
        SimAds1115(SteppedClock(), [lambda: 0.0])
