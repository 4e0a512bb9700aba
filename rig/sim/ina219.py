"""Register-accurate model of the TI INA219 current/power monitor (SBOS448), on a simulated clock.

Knows the chip's six big-endian registers, its PGA/ADC/calibration arithmetic and conversion
timing; the analog inputs (shunt current, bus voltage) come from callables the board supplies.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from firmware_ref.hal import Clock
from rig.sim.i2c_bus import I2CNack

REG_CONFIG = 0x00
REG_SHUNT_VOLTAGE = 0x01
REG_BUS_VOLTAGE = 0x02
REG_POWER = 0x03
REG_CURRENT = 0x04
REG_CALIBRATION = 0x05

CONFIG_DEFAULT = 0x399F
CONFIG_RST = 0x8000
CONFIG_BRNG = 0x2000

SHUNT_LSB_V = 10e-6
BUS_LSB_V = 4e-3
# PGA setting (CONFIG bits 12..11) -> full-scale shunt register counts (+-40/80/160/320 mV)
PGA_FULL_SCALE_COUNTS = (4000, 8000, 16000, 32000)


def adc_conversion_time_us(field: int) -> int:
    """Conversion time of one BADC/SADC setting (datasheet table 5)."""
    if not field & 0x8:
        return (84, 148, 276, 532)[field & 0x3]
    return (532, 1060, 2130, 4260, 8510, 17020, 34050, 68100)[field & 0x7]


def _to_u16(value: int) -> int:
    return value & 0xFFFF


@dataclass
class _Ramp:
    start_a: float
    end_a: float
    start_us: int
    duration_us: int

    def at(self, now_us: int) -> float:
        if self.duration_us <= 0 or now_us >= self.start_us + self.duration_us:
            return self.end_a
        frac = (now_us - self.start_us) / self.duration_us
        return self.start_a + (self.end_a - self.start_a) * frac


class SimIna219:
    """The INA219 as seen over I2C, sampling ``shunt_current_a()`` and ``bus_voltage_v()``.

    Conversions are evaluated lazily on every register access from the clock: in continuous
    modes one completes every (shunt time + bus time) of the configured ADC settings, in
    triggered modes one completes that long after the CONFIG write. The ADC samples the
    inputs as they are when the conversion completes (the averaging window is not modelled).
    CNVR is set on completion and cleared by reading POWER or writing CONFIG.
    """

    def __init__(
        self,
        clock: Clock,
        shunt_current_a: Callable[[], float],
        bus_voltage_v: Callable[[], float],
        shunt_ohms: float = 0.01,
    ) -> None:
        self._clock = clock
        self._source_current_a = shunt_current_a
        self._source_bus_v = bus_voltage_v
        self.shunt_ohms = shunt_ohms
        self._extra_current_a = 0.0
        self._ramp: _Ramp | None = None
        self.reset()

    # -- fault injection ----------------------------------------------------------------
    def inject_current(self, amps: float) -> None:
        """Add a constant current through the shunt (a short, a jammed gearbox)."""
        self._ramp = None
        self._extra_current_a = amps

    def inject_current_ramp(self, start_a: float, end_a: float, duration_us: int) -> None:
        """Add a current rising linearly from ``start_a`` to ``end_a`` over ``duration_us``,
        then held at ``end_a`` until cleared (sustained load that heats a thermal estimate)."""
        if duration_us < 0:
            raise ValueError(f"ramp duration must not be negative, got {duration_us} us")
        self._ramp = _Ramp(start_a, end_a, self._clock.now_us(), duration_us)

    def clear_injected_current(self) -> None:
        self._ramp = None
        self._extra_current_a = 0.0

    def injected_current_a(self) -> float:
        if self._ramp is not None:
            return self._ramp.at(self._clock.now_us())
        return self._extra_current_a

    def true_current_a(self) -> float:
        """What actually flows through the shunt now (ground truth)."""
        return self._source_current_a() + self.injected_current_a()

    def true_bus_voltage_v(self) -> float:
        return self._source_bus_v()

    # -- chip state -----------------------------------------------------------------------
    def reset(self) -> None:
        """Power-on reset, also what CONFIG.RST does."""
        self._config = CONFIG_DEFAULT
        self._calibration = 0
        self._shunt_reg = 0
        self._bus_counts = 0
        self._current_reg = 0
        self._power_reg = 0
        self._cnvr = False
        self._ovf = False
        self._pointer = 0
        self._restart_conversions()

    def _restart_conversions(self) -> None:
        self._cycle_start_us = self._clock.now_us()
        mode = self._config & 0x7
        self._triggered_pending = mode in (1, 2, 3)

    @property
    def conversion_time_us(self) -> int:
        """Time one full conversion cycle of the configured mode takes."""
        mode = self._config & 0x7
        total = 0
        if mode & 0x1:
            total += adc_conversion_time_us((self._config >> 3) & 0xF)
        if mode & 0x2:
            total += adc_conversion_time_us((self._config >> 7) & 0xF)
        return total

    def _update(self) -> None:
        mode = self._config & 0x7
        if mode in (0, 4):
            return
        period = self.conversion_time_us
        now = self._clock.now_us()
        if mode & 0x4:
            done = (now - self._cycle_start_us) // period
            if done >= 1:
                self._cycle_start_us += done * period
                self._convert(mode)
        elif self._triggered_pending and now >= self._cycle_start_us + period:
            self._triggered_pending = False
            self._convert(mode)

    def _convert(self, mode: int) -> None:
        ovf = False
        if mode & 0x1:
            full = PGA_FULL_SCALE_COUNTS[(self._config >> 11) & 0x3]
            counts = round(self.true_current_a() * self.shunt_ohms / SHUNT_LSB_V)
            if counts > full or counts < -full:
                ovf = True
                counts = max(-full, min(full, counts))
            self._shunt_reg = counts
        if mode & 0x2:
            full_v = 32.0 if self._config & CONFIG_BRNG else 16.0
            volts = max(0.0, min(full_v, self.true_bus_voltage_v()))
            self._bus_counts = min(0x1FFF, round(volts / BUS_LSB_V))
        current = int(self._shunt_reg * self._calibration / 4096)  # truncates toward zero
        if not -0x8000 <= current <= 0x7FFF:
            ovf = True
            current = max(-0x8000, min(0x7FFF, current))
        power = abs(current) * self._bus_counts // 5000
        if power > 0xFFFF:
            ovf = True
            power = 0xFFFF
        self._current_reg = current
        self._power_reg = power
        self._ovf = ovf
        self._cnvr = True

    def register(self, pointer: int) -> int:
        """A register's 16-bit value as the chip would send it (no read side effects)."""
        self._update()
        if pointer == REG_CONFIG:
            return self._config
        if pointer == REG_SHUNT_VOLTAGE:
            return _to_u16(self._shunt_reg)
        if pointer == REG_BUS_VOLTAGE:
            return (self._bus_counts << 3) | (int(self._cnvr) << 1) | int(self._ovf)
        if pointer == REG_POWER:
            return self._power_reg
        if pointer == REG_CURRENT:
            return _to_u16(self._current_reg)
        if pointer == REG_CALIBRATION:
            return self._calibration
        raise ValueError(f"INA219 has no register 0x{pointer:02x}")

    def _write_register(self, pointer: int, value: int) -> None:
        self._update()
        if pointer == REG_CONFIG:
            if value & CONFIG_RST:
                self.reset()  # RST self-clears; every register returns to its default
                return
            self._config = value & 0x7FFF
            self._cnvr = False
            self._restart_conversions()
        elif pointer == REG_CALIBRATION:
            self._calibration = value & 0xFFFE  # FS0 is a void bit, always 0
        # The four result registers are read-only; the chip ACKs and ignores the data.

    # -- I2C --------------------------------------------------------------------------
    def i2c_write(self, data: bytes) -> None:
        if not data:
            return
        if data[0] > REG_CALIBRATION:
            raise I2CNack(0)
        self._pointer = data[0]
        # A register is written only when both bytes (MSB first) arrived; the pointer does
        # not auto-increment, and bytes beyond the first pair are ignored.
        if len(data) >= 3:
            self._write_register(self._pointer, (data[1] << 8) | data[2])

    def i2c_read(self, length: int) -> bytes:
        value = self.register(self._pointer)
        if self._pointer == REG_POWER and length > 0:
            self._cnvr = False
        # No auto-increment: a long read repeats the same register, MSB first.
        return bytes((value >> 8) & 0xFF if i % 2 == 0 else value & 0xFF for i in range(length))
