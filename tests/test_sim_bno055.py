"""BNO055 register model: boot, ids, mode-switch timing, units, calibration convergence."""

from __future__ import annotations

import errno
import math

import pytest

from firmware_ref.hal import SteppedClock
from rig.sim.bno055 import FROM_CONFIG_US, POR_US, TO_CONFIG_US, SimBno055
from rig.sim.i2c_bus import SimI2CBus
from rig.sim.world import World

ADDR = 0x28


class Rig:
    def __init__(self) -> None:
        self.clock = SteppedClock()
        self.world = World()
        self.imu = SimBno055(self.clock, self.world)
        self.bus = SimI2CBus()
        self.bus.attach(ADDR, self.imu)

    def booted(self) -> Rig:
        self.clock.set_us(POR_US)
        return self

    def s16(self, register: int) -> int:
        lo, hi = self.bus.read_i2c_block_data(ADDR, register, 2)
        v = lo | hi << 8
        return v - 0x10000 if v & 0x8000 else v

    def set_mode(self, mode: int) -> None:
        self.bus.write_byte_data(ADDR, 0x3D, mode)
        self.clock.advance_us(TO_CONFIG_US if mode == 0 else FROM_CONFIG_US)


def test_no_ack_during_power_on_reset() -> None:
    r = Rig()
    r.clock.set_us(POR_US - 1)
    with pytest.raises(OSError) as info:
        r.bus.read_byte_data(ADDR, 0x00)
    assert info.value.errno == errno.EREMOTEIO
    r.clock.set_us(POR_US)
    assert r.bus.read_byte_data(ADDR, 0x00) == 0xA0


def test_ids_and_defaults() -> None:
    r = Rig().booted()
    assert r.bus.read_i2c_block_data(ADDR, 0x00, 4) == [0xA0, 0xFB, 0x32, 0x0F]
    assert r.bus.read_byte_data(ADDR, 0x3D) == 0x00  # CONFIGMODE
    assert r.bus.read_byte_data(ADDR, 0x3B) == 0x80  # UNIT_SEL
    assert r.bus.read_byte_data(ADDR, 0x36) == 0x0F  # self tests passed
    assert r.bus.read_byte_data(ADDR, 0x39) == 0x00  # idle
    with pytest.raises(OSError):
        r.bus.read_byte_data(ADDR, 0x80)


def test_mode_switch_takes_the_datasheet_time() -> None:
    r = Rig().booted()
    r.bus.write_byte_data(ADDR, 0x3D, 0x0C)
    r.clock.advance_us(FROM_CONFIG_US - 1)
    assert r.bus.read_byte_data(ADDR, 0x3D) == 0x00
    r.bus.write_byte_data(ADDR, 0x3B, 0x01)  # ignored: busy switching
    r.clock.advance_us(1)
    assert r.bus.read_byte_data(ADDR, 0x3D) == 0x0C
    assert r.bus.read_byte_data(ADDR, 0x3B) == 0x80
    assert r.bus.read_byte_data(ADDR, 0x39) == 5  # fusion running
    r.bus.write_byte_data(ADDR, 0x3D, 0x00)
    r.clock.advance_us(TO_CONFIG_US - 1)
    assert r.bus.read_byte_data(ADDR, 0x3D) == 0x0C
    r.clock.advance_us(1)
    assert r.bus.read_byte_data(ADDR, 0x3D) == 0x00


def test_config_only_registers_refused_outside_config_mode() -> None:
    r = Rig().booted()
    r.set_mode(0x0C)
    r.bus.write_byte_data(ADDR, 0x3B, 0x06)
    assert r.bus.read_byte_data(ADDR, 0x3B) == 0x80
    r.set_mode(0x00)
    r.bus.write_byte_data(ADDR, 0x3B, 0x06)
    assert r.bus.read_byte_data(ADDR, 0x3B) == 0x06


def test_fusion_outputs_follow_world_and_units() -> None:
    r = Rig().booted()
    r.bus.write_byte_data(ADDR, 0x3B, 0x00)
    r.set_mode(0x0C)
    r.world.set_pose(0.0, 0.0, math.radians(30))
    r.clock.advance_us(10_000)
    assert r.s16(0x1A) == 330 * 16  # heading is clockwise
    assert r.s16(0x20) == round(math.cos(math.radians(15)) * 2**14)
    assert r.s16(0x26) == round(math.sin(math.radians(15)) * 2**14)
    assert r.s16(0x32) == round(9.80665 * 100)  # gravity z
    r.set_mode(0x00)
    r.bus.write_byte_data(ADDR, 0x3B, 0x04)  # radians
    r.set_mode(0x0C)
    r.clock.advance_us(10_000)
    assert r.s16(0x1A) == round(math.radians(330) * 900)


def test_data_reads_zero_in_config_mode() -> None:
    r = Rig().booted()
    r.world.set_pose(0.0, 0.0, 1.0)
    r.clock.advance_us(10_000)
    assert r.bus.read_i2c_block_data(ADDR, 0x1A, 6) == [0] * 6


def test_calibration_converges_in_fusion_mode_only() -> None:
    r = Rig().booted()
    r.clock.advance_us(10_000_000)
    assert r.bus.read_byte_data(ADDR, 0x35) == 0
    r.set_mode(0x0C)
    r.clock.advance_us(500_000)
    gyr = r.bus.read_byte_data(ADDR, 0x35) >> 4 & 3
    assert gyr == 1
    r.clock.advance_us(5_000_000)
    assert r.bus.read_byte_data(ADDR, 0x35) == 0xFF


def test_rst_sys_reboots() -> None:
    r = Rig().booted()
    r.set_mode(0x0C)
    r.bus.write_byte_data(ADDR, 0x3F, 0x20)
    with pytest.raises(OSError):
        r.bus.read_byte_data(ADDR, 0x00)
    r.clock.advance_us(POR_US)
    assert r.bus.read_byte_data(ADDR, 0x3D) == 0x00


def test_page_one_is_separate_storage() -> None:
    r = Rig().booted()
    r.bus.write_byte_data(ADDR, 0x07, 1)
    assert r.bus.read_byte_data(ADDR, 0x07) == 1
    r.bus.write_byte_data(ADDR, 0x08, 0x0D)
    r.bus.write_byte_data(ADDR, 0x07, 0)
    assert r.bus.read_byte_data(ADDR, 0x08) == 0
    assert r.bus.read_byte_data(ADDR, 0x00) == 0xA0
