"""INA219 driver: configuration and calibration at init, then V / mV / A / W readings.

Knows the register map, the datasheet's calibration procedure and the byte order; it knows
nothing of thermal models or limits (the safety subsystem consumes :class:`Ina219Reading`).

Calibration (datasheet 8.5.1), board defaults: shunt R = 0.01 ohm, max expected 8 A.

* PGA: 8 A * 0.01 ohm = 80 mV -> gain /2 (+-80 mV full scale, 10 uV per count = 1 mA).
* Current_LSB must lie in [max/32767, max/4096] = [0.244 mA, 1.95 mA]; 1 mA is chosen so
  one current count equals one shunt-ADC count (no false precision).
* CAL = trunc(0.04096 / (Current_LSB * R_shunt)) = trunc(0.04096 / (1e-3 * 0.01)) = 4096.
* Power_LSB = 20 * Current_LSB = 20 mW.
* CONFIG = 0x099F: BRNG=0 (16 V range, the 2S pack is <= 8.4 V), PG=/2, BADC=SADC=12-bit
  (532 us each), MODE=111 shunt and bus continuous: a fresh result every 1.064 ms.

SMBus word transfers put the low byte first on the wire; the INA219 sends MSB first, so every
word read and written here is byte-swapped.
"""

from __future__ import annotations

import errno
import math
from dataclasses import dataclass

from firmware_ref.board import INA219_ADDR
from firmware_ref.hal import I2CBus

REG_CONFIG = 0x00
REG_SHUNT_VOLTAGE = 0x01
REG_BUS_VOLTAGE = 0x02
REG_POWER = 0x03
REG_CURRENT = 0x04
REG_CALIBRATION = 0x05

CONFIG_RST = 0x8000
CONFIG_BRNG_32V = 0x2000
ADC_12BIT = 0x3  # BADC/SADC value 0011: 12-bit, 532 us
MODE_SHUNT_BUS_CONTINUOUS = 0x7
PGA_FULL_SCALE_MV = (40.0, 80.0, 160.0, 320.0)


def swap16(word: int) -> int:
    """SMBus (little-endian) word <-> INA219 (big-endian) register value."""
    return ((word & 0xFF) << 8) | (word >> 8)


def _signed16(value: int) -> int:
    return value - 0x10000 if value & 0x8000 else value


class Ina219ConfigError(ValueError):
    """The requested shunt / current range cannot be expressed in the INA219's registers."""


@dataclass(frozen=True)
class Ina219Calibration:
    """The numbers :meth:`Ina219.init` writes, derived per the datasheet."""

    shunt_ohms: float
    max_expected_a: float
    current_lsb_a: float
    calibration: int
    pga: int  # 0..3 -> +-40/80/160/320 mV
    config: int

    @property
    def power_lsb_w(self) -> float:
        return 20.0 * self.current_lsb_a


def compute_calibration(
    shunt_ohms: float = 0.01,
    max_expected_a: float = 8.0,
    current_lsb_a: float = 0.001,
    bus_32v: bool = False,
) -> Ina219Calibration:
    """Datasheet 8.5.1 steps 1..4 for a shunt and an expected current; raises
    :class:`Ina219ConfigError` when the combination does not fit."""
    if not (math.isfinite(shunt_ohms) and shunt_ohms > 0):
        raise Ina219ConfigError(f"shunt resistance must be a positive number, got {shunt_ohms}")
    if not (math.isfinite(max_expected_a) and max_expected_a > 0):
        raise Ina219ConfigError(f"max expected current must be positive, got {max_expected_a}")
    shunt_mv = max_expected_a * shunt_ohms * 1000.0
    pga = next((i for i, fs in enumerate(PGA_FULL_SCALE_MV) if shunt_mv <= fs), None)
    if pga is None:
        raise Ina219ConfigError(
            f"{max_expected_a} A through {shunt_ohms} ohm is {shunt_mv:.0f} mV, above the "
            "320 mV range; use a smaller shunt"
        )
    lo, hi = max_expected_a / 32767, max_expected_a / 4096
    if not lo <= current_lsb_a <= hi:
        raise Ina219ConfigError(
            f"Current_LSB {current_lsb_a} A is outside [{lo:.3g}, {hi:.3g}] A for a "
            f"{max_expected_a} A range; pick one inside"
        )
    cal = math.trunc(0.04096 / (current_lsb_a * shunt_ohms)) & 0xFFFE
    if not 0 < cal <= 0xFFFE:
        raise Ina219ConfigError(f"calibration value {cal} does not fit the 16-bit register")
    config = (
        (CONFIG_BRNG_32V if bus_32v else 0)
        | (pga << 11)
        | (ADC_12BIT << 7)
        | (ADC_12BIT << 3)
        | MODE_SHUNT_BUS_CONTINUOUS
    )
    return Ina219Calibration(shunt_ohms, max_expected_a, current_lsb_a, cal, pga, config)


DEFAULT_CALIBRATION = compute_calibration()


@dataclass(frozen=True)
class Ina219Reading:
    bus_voltage_v: float
    shunt_voltage_mv: float
    current_a: float
    power_w: float
    conversion_ready: bool  # CNVR: a conversion completed since the last POWER read
    overflow: bool  # OVF: shunt beyond the PGA range, or current/power out of range


class Ina219VerifyError(OSError):
    """The INA219 did not keep the configuration or calibration just written."""

    def __init__(self, register: str, wrote: int, read: int) -> None:
        super().__init__(
            errno.EIO,
            f"INA219 {register} reads back 0x{read:04x} after writing 0x{wrote:04x}; "
            "check the chip and its address",
        )


class Ina219:
    """The motor-supply current monitor at ``address`` on ``bus``."""

    def __init__(
        self,
        bus: I2CBus,
        address: int = INA219_ADDR,
        calibration: Ina219Calibration = DEFAULT_CALIBRATION,
    ) -> None:
        self.bus = bus
        self.address = address
        self.cal = calibration

    def _write(self, register: int, value: int) -> None:
        self.bus.write_word_data(self.address, register, swap16(value))

    def _read(self, register: int) -> int:
        return swap16(self.bus.read_word_data(self.address, register))

    def reset(self) -> None:
        """Set CONFIG.RST: every register back to its power-on default."""
        self._write(REG_CONFIG, CONFIG_RST)

    def init(self) -> None:
        """Write CONFIGURATION and CALIBRATION and verify both; raises OSError."""
        self._write(REG_CONFIG, self.cal.config)
        self._write(REG_CALIBRATION, self.cal.calibration)
        config = self._read(REG_CONFIG)
        if config != self.cal.config:
            raise Ina219VerifyError("CONFIGURATION", self.cal.config, config)
        calibration = self._read(REG_CALIBRATION)
        if calibration != self.cal.calibration:
            raise Ina219VerifyError("CALIBRATION", self.cal.calibration, calibration)

    def read_bus_voltage_v(self) -> float:
        return (self._read(REG_BUS_VOLTAGE) >> 3) * 0.004

    def read_shunt_voltage_mv(self) -> float:
        return _signed16(self._read(REG_SHUNT_VOLTAGE)) * 0.01

    def read_current_a(self) -> float:
        return _signed16(self._read(REG_CURRENT)) * self.cal.current_lsb_a

    def read_power_w(self) -> float:
        """Reading POWER also clears CNVR."""
        return self._read(REG_POWER) * self.cal.power_lsb_w

    def read(self) -> Ina219Reading:
        """All four results; bus voltage first so CNVR is seen before POWER clears it.

        A chip that was reset (brown-out) reads CALIBRATION 0 and thus current 0: callers
        that need to know should check :meth:`calibration_intact`.
        """
        bus = self._read(REG_BUS_VOLTAGE)
        shunt = _signed16(self._read(REG_SHUNT_VOLTAGE))
        current = _signed16(self._read(REG_CURRENT))
        power = self._read(REG_POWER)
        return Ina219Reading(
            bus_voltage_v=(bus >> 3) * 0.004,
            shunt_voltage_mv=shunt * 0.01,
            current_a=current * self.cal.current_lsb_a,
            power_w=power * self.cal.power_lsb_w,
            conversion_ready=bool(bus & 0x2),
            overflow=bool(bus & 0x1),
        )

    def calibration_intact(self) -> bool:
        return self._read(REG_CALIBRATION) == self.cal.calibration
