"""Register model of the Bosch BNO055 9-axis IMU (page 0), fed by the world model.

Knows the register map, power-on and mode-switch timing, output units and a calibration
status that converges in fusion modes; it reads yaw, yaw rate and body acceleration from the
world and knows nothing of the firmware.

Modelled: POR (no ACK for 650 ms), OPR_MODE switches (19 ms into CONFIGMODE, 7 ms out of it;
the old mode stays in force and writes are ignored meanwhile), CONFIGMODE-only registers,
UNIT_SEL (m/s^2 or mg, dps or rps, degrees or radians), data refreshed at 100 Hz, SYS_STATUS,
SYS_TRIGGER.RST_SYS, PAGE_ID (page 1 is plain storage). Sensor noise, axis remapping and the
magnetometer's dependence on motion are not modelled. Euler heading is the BNO055's
clockwise compass heading (= -yaw); the quaternion is the REP-103 rotation about z by yaw.
"""

from __future__ import annotations

import math

from firmware_ref.hal import Clock
from rig.sim.i2c_bus import I2CNack
from rig.sim.world import World

POR_US = 650_000
TO_CONFIG_US = 19_000
FROM_CONFIG_US = 7_000
OUTPUT_PERIOD_US = 10_000
GRAVITY_MPS2 = 9.80665
EARTH_FIELD_UT = (20.0, 0.0, -40.0)  # north, (east), down-ish field in the world frame

REG_CHIP_ID = 0x00
REG_PAGE_ID = 0x07
REG_ACC_DATA = 0x08
REG_MAG_DATA = 0x0E
REG_GYR_DATA = 0x14
REG_EUL_DATA = 0x1A
REG_QUA_DATA = 0x20
REG_LIA_DATA = 0x28
REG_GRV_DATA = 0x2E
REG_TEMP = 0x34
REG_CALIB_STAT = 0x35
REG_ST_RESULT = 0x36
REG_SYS_STATUS = 0x39
REG_SYS_ERR = 0x3A
REG_UNIT_SEL = 0x3B
REG_OPR_MODE = 0x3D
REG_PWR_MODE = 0x3E
REG_SYS_TRIGGER = 0x3F
REG_LAST = 0x7F

MODE_CONFIG = 0x00
MODE_IMU = 0x08
MODE_NDOF = 0x0C
FUSION_MODES = frozenset(range(0x08, 0x0D))
MAG_MODES = frozenset({0x02, 0x04, 0x06, 0x07, 0x09, 0x0A, 0x0B, 0x0C})
ACC_MODES = frozenset({0x01, 0x04, 0x05, 0x07, *FUSION_MODES})
GYR_MODES = frozenset({0x03, 0x05, 0x06, 0x07, 0x08, 0x0A, 0x0B, 0x0C})
# Writable only in CONFIGMODE: UNIT_SEL, TEMP_SOURCE, AXIS_MAP_*, offsets and radii.
CONFIG_ONLY = frozenset({0x3B, 0x40, 0x41, 0x42, *range(0x55, 0x6B)})
READ_ONLY = frozenset(range(0x00, 0x07)) | frozenset(range(0x08, 0x3B))

# Time (in fusion modes) for each calibration level step, per sensor.
GYR_CAL_STEP_US = 400_000
ACC_CAL_STEP_US = 1_500_000
MAG_CAL_STEP_US = 1_000_000

_DEFAULTS = {
    0x00: 0xA0,  # CHIP_ID
    0x01: 0xFB,  # ACC_ID
    0x02: 0x32,  # MAG_ID
    0x03: 0x0F,  # GYR_ID
    0x04: 0x11,  # SW_REV_ID_LSB
    0x05: 0x03,  # SW_REV_ID_MSB
    0x06: 0x15,  # BL_REV_ID
    REG_ST_RESULT: 0x0F,  # all four self tests passed
    REG_UNIT_SEL: 0x80,
    0x41: 0x24,  # AXIS_MAP_CONFIG
}


def _put16(buf: bytearray, offset: int, value: float) -> None:
    raw = max(-0x8000, min(0x7FFF, round(value))) & 0xFFFF
    buf[offset] = raw & 0xFF
    buf[offset + 1] = raw >> 8


class SimBno055:
    """The IMU on the I2C bus; call :meth:`power_on` to restart its boot timer."""

    def __init__(self, clock: Clock, world: World) -> None:
        self._clock = clock
        self._world = world
        self.power_on()

    # -- power, reset ---------------------------------------------------------------------
    def power_on(self) -> None:
        now = self._clock.now_us()
        self._page0 = bytearray(0x80)
        self._page1 = bytearray(0x80)
        self._page1[REG_PAGE_ID] = 1
        for register, value in _DEFAULTS.items():
            self._page0[register] = value
        self._boot_done_us = now + POR_US
        self._mode = MODE_CONFIG
        self._switch: tuple[int, int] | None = None  # (target mode, done at)
        self._pointer = 0
        self._cal_us = [0, 0, 0]  # fusion time accumulated: gyr, acc, mag
        self._last_update_us = now
        self._next_output_us = now
        self.nack_while_booting = True

    @property
    def booting(self) -> bool:
        return self._clock.now_us() < self._boot_done_us

    @property
    def mode(self) -> int:
        self._update()
        return self._mode

    # -- time -----------------------------------------------------------------------------
    def _update(self) -> None:
        now = self._clock.now_us()
        if self._switch is not None and now >= self._switch[1]:
            self._accumulate(self._switch[1])
            self._mode = self._switch[0]
            self._page0[REG_OPR_MODE] = self._mode
            self._switch = None
            self._next_output_us = now  # the new mode's outputs appear at once
        self._accumulate(now)
        if now >= self._next_output_us:
            self._refresh_outputs()
            self._next_output_us = now - (now % OUTPUT_PERIOD_US) + OUTPUT_PERIOD_US
        self._refresh_status()

    def _accumulate(self, until_us: int) -> None:
        dt = until_us - self._last_update_us
        self._last_update_us = until_us
        if dt <= 0 or self._mode not in FUSION_MODES:
            return
        self._cal_us[0] += dt
        self._cal_us[1] += dt
        if self._mode in MAG_MODES:
            self._cal_us[2] += dt

    def calib_levels(self) -> tuple[int, int, int, int]:
        """(sys, gyr, acc, mag), each 0..3."""
        gyr = min(3, self._cal_us[0] // GYR_CAL_STEP_US)
        acc = min(3, self._cal_us[1] // ACC_CAL_STEP_US)
        mag = min(3, self._cal_us[2] // MAG_CAL_STEP_US)
        if self._mode in FUSION_MODES:
            sys = min(gyr, acc, mag) if self._mode in MAG_MODES else min(gyr, acc)
        else:
            sys = 0
        return sys, gyr, acc, mag

    def _refresh_outputs(self) -> None:
        p = self._page0
        mode = self._mode
        for register in range(REG_ACC_DATA, REG_TEMP):
            p[register] = 0
        unit = p[REG_UNIT_SEL]
        acc_scale = 1000.0 / GRAVITY_MPS2 if unit & 0x01 else 100.0  # mg or m/s^2
        w = self._world
        yaw = w.yaw_rad
        ax, ay = w.accel_body_mps2
        if mode in ACC_MODES:
            for i, v in enumerate((ax, ay, GRAVITY_MPS2)):
                _put16(p, REG_ACC_DATA + 2 * i, v * acc_scale)
        if mode in MAG_MODES:
            north, east, down = EARTH_FIELD_UT
            mx = north * math.cos(yaw) + east * math.sin(yaw)
            my = -north * math.sin(yaw) + east * math.cos(yaw)
            for i, v in enumerate((mx, my, -down)):
                _put16(p, REG_MAG_DATA + 2 * i, v * 16.0)
        if mode in GYR_MODES:
            gyr_raw = (
                w.twist.wz_radps * 900.0 if unit & 0x02 else math.degrees(w.twist.wz_radps) * 16.0
            )
            _put16(p, REG_GYR_DATA + 4, gyr_raw)
        if mode in FUSION_MODES:
            heading_deg = (-math.degrees(yaw)) % 360.0
            if unit & 0x04:
                _put16(p, REG_EUL_DATA, math.radians(heading_deg) * 900.0)
            else:
                _put16(p, REG_EUL_DATA, heading_deg * 16.0)
            q = (math.cos(yaw / 2.0), 0.0, 0.0, math.sin(yaw / 2.0))
            for i, v in enumerate(q):
                _put16(p, REG_QUA_DATA + 2 * i, v * (1 << 14))
            for i, v in enumerate((ax, ay, 0.0)):
                _put16(p, REG_LIA_DATA + 2 * i, v * acc_scale)
            _put16(p, REG_GRV_DATA + 4, GRAVITY_MPS2 * acc_scale)
        p[REG_TEMP] = 25

    def _refresh_status(self) -> None:
        p = self._page0
        mode = self._mode
        sys, gyr, acc, mag = self.calib_levels()
        p[REG_CALIB_STAT] = sys << 6 | gyr << 4 | acc << 2 | mag
        if mode == MODE_CONFIG:
            p[REG_SYS_STATUS] = 0  # idle
        else:
            p[REG_SYS_STATUS] = 5 if mode in FUSION_MODES else 6

    # -- registers ------------------------------------------------------------------------
    def _page(self) -> bytearray:
        return self._page1 if self._page0[REG_PAGE_ID] == 1 else self._page0

    def _write(self, register: int, value: int) -> None:
        if self._switch is not None:
            return  # busy switching modes
        page = self._page()
        if register == REG_PAGE_ID:
            self._page0[REG_PAGE_ID] = self._page1[REG_PAGE_ID] = value & 1
            return
        if page is self._page1:
            page[register] = value
            return
        if register in READ_ONLY:
            return
        if register in CONFIG_ONLY and self._mode != MODE_CONFIG:
            return
        if register == REG_OPR_MODE:
            target = value & 0x0F
            if target != self._mode:
                delay = TO_CONFIG_US if target == MODE_CONFIG else FROM_CONFIG_US
                self._switch = (target, self._clock.now_us() + delay)
            return
        if register == REG_SYS_TRIGGER:
            if value & 0x20:  # RST_SYS
                self.power_on()
                return
            value &= 0x80  # only CLK_SEL sticks; self-test and RST_INT act and self-clear
        page[register] = value
        if register == REG_UNIT_SEL:
            self._refresh_outputs()

    def _check_present(self) -> None:
        if self.booting and self.nack_while_booting:
            raise I2CNack(0)

    def i2c_write(self, data: bytes) -> None:
        self._check_present()
        if not data:
            return
        if data[0] > REG_LAST:
            raise I2CNack(0)
        self._update()
        self._pointer = data[0]
        for value in data[1:]:
            self._write(self._pointer, value)
            self._pointer = (self._pointer + 1) & REG_LAST

    def i2c_read(self, length: int) -> bytes:
        self._check_present()  # a booting chip does not ACK its address
        self._update()
        page = self._page()
        out = bytearray()
        for _ in range(length):
            out.append(page[self._pointer])
            self._pointer = (self._pointer + 1) & REG_LAST
        return bytes(out)
