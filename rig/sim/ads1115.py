"""Register-accurate model of the TI ADS1115 16-bit delta-sigma ADC (SBAS444), on a simulated
clock.

Knows the chip's four big-endian registers (conversion, config, Lo_thresh, Hi_thresh), the
input multiplexer, the PGA's full-scale ranges, the data rates and the single-shot /
continuous conversion timing; the four analog inputs (volts to GND) come from callables the
board supplies. The comparator's registers are kept but its ALERT/RDY pin is not modelled
(the bench leaves it unconnected).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

from firmware_ref.hal import Clock
from rig.sim.i2c_bus import I2CNack

REG_CONVERSION = 0x00
REG_CONFIG = 0x01
REG_LO_THRESH = 0x02
REG_HI_THRESH = 0x03

CONFIG_DEFAULT = 0x8583  # OS=1, AIN0-AIN1, +-2.048 V, single-shot, 128 SPS, comparator off
LO_THRESH_DEFAULT = 0x8000
HI_THRESH_DEFAULT = 0x7FFF
CONFIG_OS = 0x8000
CONFIG_MODE_SINGLE = 0x0100

# MUX (bits 14..12) -> (positive input, negative input or None for GND)
MUX_INPUTS: tuple[tuple[int, int | None], ...] = (
    (0, 1), (0, 3), (1, 3), (2, 3), (0, None), (1, None), (2, None), (3, None),
)
# PGA (bits 11..9) -> full-scale range in volts (codes 5..7 are all +-0.256 V)
PGA_FULL_SCALE_V = (6.144, 4.096, 2.048, 1.024, 0.512, 0.256, 0.256, 0.256)
# DR (bits 7..5) -> samples per second
DATA_RATES_SPS = (8, 16, 32, 64, 128, 250, 475, 860)
CODE_MAX, CODE_MIN = 0x7FFF, -0x8000


def conversion_time_us(dr_field: int) -> int:
    """One conversion at a data-rate setting: 1/DR (the datasheet's nominal, +-10 %)."""
    rate = DATA_RATES_SPS[dr_field & 0x7]
    return -(-1_000_000 // rate)  # round up: the result is never early


def code_for(volts: float, full_scale_v: float) -> int:
    """The output code for a differential input: LSB = FS/32768, clipped at the rails."""
    code = round(volts / full_scale_v * 32768)
    return max(CODE_MIN, min(CODE_MAX, code))


class SimAds1115:
    """The ADS1115 as seen over I2C, converting ``inputs[i]()`` (AINi to GND, volts).

    Conversions are evaluated lazily from the clock on every register access. Single-shot
    (MODE=1): writing CONFIG with OS=1 starts one conversion; OS reads 0 until it completes
    ``1/DR`` later, then the device powers down and OS reads 1. Continuous (MODE=0): a new
    result every ``1/DR`` from the CONFIG write. The input is sampled as it is when the
    conversion completes (the sinc filter's averaging window is not modelled; the bench's RC
    low-pass already presents a settled average).
    """

    def __init__(self, clock: Clock, inputs: Sequence[Callable[[], float]]) -> None:
        if len(inputs) != 4:
            raise ValueError(f"the ADS1115 has four inputs, got {len(inputs)}")
        self._clock = clock
        self._inputs = tuple(inputs)
        self.conversions = 0
        self.reset()

    def reset(self) -> None:
        """Power-on state (also what an I2C general-call reset does)."""
        self._config = CONFIG_DEFAULT
        self._lo = LO_THRESH_DEFAULT
        self._hi = HI_THRESH_DEFAULT
        self._result = 0
        self._pointer = REG_CONVERSION
        self._busy_until_us: int | None = None  # single-shot conversion in progress
        self._cycle_start_us = self._clock.now_us()

    # -- conversions ----------------------------------------------------------------------
    @property
    def conversion_time_us(self) -> int:
        return conversion_time_us(self._config >> 5)

    @property
    def full_scale_v(self) -> float:
        return PGA_FULL_SCALE_V[(self._config >> 9) & 0x7]

    def input_v(self) -> float:
        """The differential voltage the multiplexer presents now (ground truth)."""
        pos, neg = MUX_INPUTS[(self._config >> 12) & 0x7]
        volts = self._inputs[pos]()
        return volts - (self._inputs[neg]() if neg is not None else 0.0)

    def _convert(self) -> None:
        self._result = code_for(self.input_v(), self.full_scale_v)
        self.conversions += 1

    def _update(self) -> None:
        now = self._clock.now_us()
        if self._config & CONFIG_MODE_SINGLE:
            if self._busy_until_us is not None and now >= self._busy_until_us:
                self._busy_until_us = None
                self._convert()
            return
        period = self.conversion_time_us
        done = (now - self._cycle_start_us) // period
        if done >= 1:
            self._cycle_start_us += done * period
            self._convert()

    @property
    def converting(self) -> bool:
        self._update()
        return self._busy_until_us is not None

    # -- registers ------------------------------------------------------------------------
    def register(self, pointer: int) -> int:
        """A register's 16-bit value as the chip would send it."""
        self._update()
        if pointer == REG_CONVERSION:
            return self._result & 0xFFFF
        if pointer == REG_CONFIG:
            # OS reads 1 when no conversion is in progress
            os_bit = 0 if self._busy_until_us is not None else CONFIG_OS
            return (self._config & ~CONFIG_OS & 0xFFFF) | os_bit
        if pointer == REG_LO_THRESH:
            return self._lo
        if pointer == REG_HI_THRESH:
            return self._hi
        raise ValueError(f"ADS1115 has no register 0x{pointer:02x}")

    def _write_register(self, pointer: int, value: int) -> None:
        self._update()
        if pointer == REG_CONFIG:
            start = bool(value & CONFIG_OS)
            self._config = value & ~CONFIG_OS & 0xFFFF
            now = self._clock.now_us()
            if self._config & CONFIG_MODE_SINGLE:
                # OS=1 starts a conversion only from power-down; while one runs it is ignored
                if start and self._busy_until_us is None:
                    self._busy_until_us = now + self.conversion_time_us
            else:
                self._busy_until_us = None
                self._cycle_start_us = now  # continuous conversions restart on a write
        elif pointer == REG_LO_THRESH:
            self._lo = value
        elif pointer == REG_HI_THRESH:
            self._hi = value
        # the conversion register is read-only: the chip ACKs and ignores the data

    # -- I2C ------------------------------------------------------------------------------
    def i2c_write(self, data: bytes) -> None:
        if not data:
            return
        if data[0] & 0xFC:
            # pointer bits 7..2 are reserved and must be 0
            raise I2CNack(0)
        self._pointer = data[0]
        if len(data) >= 3:
            # registers are written MSB first; bytes past the pair are ignored
            self._write_register(self._pointer, (data[1] << 8) | data[2])

    def i2c_read(self, length: int) -> bytes:
        value = self.register(self._pointer)
        # no auto-increment: a longer read repeats the register, MSB first
        return bytes((value >> 8) & 0xFF if i % 2 == 0 else value & 0xFF for i in range(length))
