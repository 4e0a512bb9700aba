"""SimIna219 against the INA219 datasheet: defaults, byte order, PGA, CNVR/OVF, calibration."""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_ref.hal import SteppedClock
from rig.sim.i2c_bus import SimI2CBus
from rig.sim.ina219 import SimIna219, adc_conversion_time_us

ADDR = 0x40


class Rig:
    def __init__(self) -> None:
        self.clock = SteppedClock()
        self.current_a = 0.0
        self.bus_v = 7.4
        self.ina = SimIna219(self.clock, lambda: self.current_a, lambda: self.bus_v)
        self.bus = SimI2CBus()
        self.bus.attach(ADDR, self.ina)

    def reg(self, pointer: int) -> int:
        """Big-endian register value read with a raw block read (MSB first on the wire)."""
        msb, lsb = self.bus.read_i2c_block_data(ADDR, pointer, 2)
        return (msb << 8) | lsb

    def write(self, pointer: int, value: int) -> None:
        self.bus.write_i2c_block_data(ADDR, pointer, [value >> 8, value & 0xFF])


@pytest.fixture
def r() -> Rig:
    return Rig()


def test_power_on_defaults(r: Rig) -> None:
    assert r.reg(0) == 0x399F
    assert [r.reg(p) for p in range(1, 6)] == [0, 0, 0, 0, 0]


def test_register_is_big_endian_so_smbus_word_is_swapped(r: Rig) -> None:
    assert r.bus.read_word_data(ADDR, 0) == 0x9F39


def test_conversion_time_of_default_mode(r: Rig) -> None:
    assert adc_conversion_time_us(0b0011) == 532
    assert adc_conversion_time_us(0b1111) == 68100
    assert r.ina.conversion_time_us == 1064
    r.clock.set_us(1063)
    assert r.reg(2) & 0x2 == 0  # CNVR not yet
    r.clock.set_us(1064)
    bus = r.reg(2)
    assert bus & 0x2
    assert bus >> 3 == round(7.4 / 0.004)


def test_cnvr_cleared_by_power_read_and_config_write(r: Rig) -> None:
    r.clock.set_us(2000)
    assert r.reg(2) & 0x2
    r.reg(3)
    assert r.reg(2) & 0x2 == 0
    r.clock.set_us(3200)
    assert r.reg(2) & 0x2
    r.write(0, 0x399F)
    assert r.reg(2) & 0x2 == 0


def test_calibration_math_exactly_as_datasheet(r: Rig) -> None:
    r.write(5, 4097)
    assert r.reg(5) == 4096  # bit 0 is void
    r.current_a = 1.234
    r.clock.set_us(1064)
    shunt = r.reg(1)
    assert shunt == 1234  # 12.34 mV at 10 uV/LSB
    assert r.reg(4) == shunt * 4096 // 4096
    bus_counts = r.reg(2) >> 3
    assert r.reg(3) == r.reg(4) * bus_counts // 5000


def test_calibration_zero_reads_zero_current_and_power(r: Rig) -> None:
    r.current_a = 2.0
    r.clock.set_us(5000)
    assert r.reg(1) == 2000
    assert r.reg(4) == 0
    assert r.reg(3) == 0


def test_negative_current_is_twos_complement(r: Rig) -> None:
    r.write(5, 8192)
    r.current_a = -0.5
    r.clock.set_us(1064)
    assert r.reg(1) == (-500) & 0xFFFF
    assert r.reg(4) == (-1000) & 0xFFFF


@pytest.mark.parametrize(("pga", "full"), [(0, 4000), (1, 8000), (2, 16000), (3, 32000)])
def test_pga_clips_shunt_and_sets_ovf(r: Rig, pga: int, full: int) -> None:
    r.write(0, (0x399F & ~0x1800) | (pga << 11))
    r.current_a = full * 10e-6 / 0.01 * 1.5
    r.clock.set_us(2000)
    assert r.reg(1) == full
    assert r.reg(2) & 0x1
    r.current_a = -full * 10e-6 / 0.01 * 1.5
    r.clock.set_us(4000)
    assert r.reg(1) == (-full) & 0xFFFF
    r.current_a = full * 10e-6 / 0.01 * 0.5
    r.clock.set_us(6000)
    assert r.reg(2) & 0x1 == 0


def test_brng_16v_clips_bus_voltage(r: Rig) -> None:
    r.write(0, 0x399F & ~0x2000)
    r.bus_v = 20.0
    r.clock.set_us(2000)
    assert r.reg(2) >> 3 == 4000  # 16 V / 4 mV
    r.write(0, 0x399F)
    r.clock.set_us(4000)
    assert r.reg(2) >> 3 == 5000


def test_rst_bit_restores_defaults_and_self_clears(r: Rig) -> None:
    r.write(5, 4096)
    r.write(0, 0x0000)
    r.write(0, 0x8000)
    assert r.reg(0) == 0x399F
    assert r.reg(5) == 0


def test_triggered_mode_converts_once(r: Rig) -> None:
    r.write(0, (0x399F & ~0x7) | 0x3)  # shunt and bus, triggered
    r.current_a = 0.1
    r.clock.set_us(1064)
    assert r.reg(1) == 100
    r.reg(3)
    r.current_a = 0.2
    r.clock.set_us(10_000)
    assert r.reg(1) == 100  # no new conversion without a new trigger
    assert r.reg(2) & 0x2 == 0
    r.write(0, (0x399F & ~0x7) | 0x3)
    r.clock.set_us(11_064)
    assert r.reg(1) == 200


def test_power_down_holds_last_values(r: Rig) -> None:
    r.current_a = 0.3
    r.clock.set_us(1064)
    r.write(0, 0x3998)  # mode 000
    r.current_a = 0.9
    r.clock.set_us(50_000)
    assert r.reg(1) == 300


def test_unknown_register_nacks_and_result_registers_are_read_only(r: Rig) -> None:
    with pytest.raises(OSError) as info:
        r.bus.read_word_data(ADDR, 6)
    assert info.value.errno == 121
    r.write(4, 0x1234)
    assert r.reg(4) == 0


def test_injected_current_ramp(r: Rig) -> None:
    r.write(5, 4096)
    r.ina.inject_current_ramp(1.0, 3.0, 100_000)
    r.clock.set_us(50_000 + 1064 - 50_000 % 1064)
    assert abs(r.ina.true_current_a() - 2.0) < 0.02
    r.clock.set_us(200_000)
    assert r.ina.true_current_a() == 3.0
    assert r.reg(4) == 3000
    r.ina.clear_injected_current()
    assert r.ina.true_current_a() == 0.0


@settings(max_examples=200, deadline=None)
@given(
    amps=st.floats(-7.9, 7.9),
    volts=st.floats(0.0, 15.9),
    cal=st.integers(0, 0x7FFF).map(lambda v: v * 2),
)
def test_result_registers_follow_the_datasheet_formulas(
    amps: float, volts: float, cal: int
) -> None:
    r = Rig()
    r.write(0, 0x099F)  # PG /2, 16 V, 12-bit, continuous
    r.write(5, cal)
    r.current_a, r.bus_v = amps, volts
    r.clock.set_us(1064)
    shunt = r.reg(1)
    shunt_signed = shunt - 0x10000 if shunt & 0x8000 else shunt
    assert shunt_signed == round(amps * 0.01 / 10e-6)
    bus = r.reg(2)
    assert bus >> 3 == round(volts / 0.004)
    current = int(shunt_signed * cal / 4096)
    ovf = not -0x8000 <= current <= 0x7FFF
    current = max(-0x8000, min(0x7FFF, current))
    power = abs(current) * (bus >> 3) // 5000
    ovf = ovf or power > 0xFFFF
    assert r.reg(4) == current & 0xFFFF
    assert r.reg(3) == min(power, 0xFFFF)
    assert bool(bus & 1) == ovf
