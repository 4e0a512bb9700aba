"""The hardware abstraction the firmware port runs on: clock, I2C, GPIO, PWM, counters, flash.

Real hardware, the emulator's simulated chips and unit-test fakes all implement these
protocols; the firmware never learns which one it got.

Time is integer microseconds (``now_us``) so timing rules compare exactly on a stepped clock.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Protocol, runtime_checkable

US_PER_MS = 1_000
US_PER_S = 1_000_000


def ms(value: float) -> int:
    """Milliseconds to the HAL's integer microseconds."""
    return round(value * US_PER_MS)


@runtime_checkable
class Clock(Protocol):
    """Monotonic time source (``esp_timer_get_time`` on the ESP32)."""

    def now_us(self) -> int: ...


class SteppedClock:
    """A clock that only moves when told to: the rig advances it, tests assert exactly."""

    def __init__(self, start_us: int = 0) -> None:
        self._now_us = start_us

    def now_us(self) -> int:
        return self._now_us

    def set_us(self, t_us: int) -> None:
        if t_us < self._now_us:
            raise ValueError(f"clock cannot go backwards ({t_us} < {self._now_us})")
        self._now_us = t_us

    def advance_us(self, delta_us: int) -> None:
        if delta_us < 0:
            raise ValueError(f"cannot advance by a negative time ({delta_us} us)")
        self._now_us += delta_us


@runtime_checkable
class I2CBus(Protocol):
    """An I2C master with smbus2's method names and error behaviour.

    Errors are raised as ``OSError`` exactly as smbus2 raises them on Linux i2c-dev: a device
    that does not answer its address gives ``OSError(errno.EREMOTEIO, ...)`` (errno 121).
    Note SMBus word transfers are little-endian on the wire (low byte first); chips with
    big-endian registers (INA219) need the driver to swap bytes.
    """

    def read_byte(self, i2c_addr: int) -> int: ...

    def write_byte(self, i2c_addr: int, value: int) -> None: ...

    def read_byte_data(self, i2c_addr: int, register: int) -> int: ...

    def write_byte_data(self, i2c_addr: int, register: int, value: int) -> None: ...

    def read_word_data(self, i2c_addr: int, register: int) -> int: ...

    def write_word_data(self, i2c_addr: int, register: int, value: int) -> None: ...

    def read_i2c_block_data(self, i2c_addr: int, register: int, length: int) -> list[int]: ...

    def write_i2c_block_data(self, i2c_addr: int, register: int, data: Sequence[int]) -> None: ...


EdgeCallback = Callable[[bool], None]
"""Called from the 'ISR' with the new pin level after an edge."""


@runtime_checkable
class DigitalIn(Protocol):
    """A GPIO input; ``set_edge_callback`` is the ISR hook (``gpio_isr_handler_add``)."""

    def read(self) -> bool: ...

    def set_edge_callback(self, callback: EdgeCallback | None) -> None: ...


@runtime_checkable
class DigitalOut(Protocol):
    """A GPIO output (relay coil, driver nSLEEP, ultrasonic trigger)."""

    def write(self, level: bool) -> None: ...

    def level(self) -> bool: ...


@runtime_checkable
class PwmOut(Protocol):
    """One LEDC PWM channel; duty is a fraction 0.0..1.0 of the period."""

    def set_duty(self, duty: float) -> None: ...

    def duty(self) -> float: ...


@runtime_checkable
class PulseCounter(Protocol):
    """A PCNT unit counting quadrature edges of one wheel encoder (signed, wraps at 16 bits)."""

    def get_count(self) -> int: ...

    def clear(self) -> None: ...


@runtime_checkable
class EchoTimer(Protocol):
    """The RMT channel that fires the ultrasonic trigger and measures the echo pulse.

    ``trigger`` starts a measurement; ``echo_width_us`` returns the width of the last
    completed echo pulse, or ``None`` if none arrived (no obstacle in range / timeout).
    """

    def trigger(self) -> None: ...

    def echo_width_us(self) -> int | None: ...


class FlashError(OSError):
    """A flash operation failed (out of range, misaligned, or power cut mid-operation)."""


@runtime_checkable
class Flash(Protocol):
    """SPI NOR flash: a write can only clear bits; an erase sets a 4096-byte sector to 0xFF."""

    SECTOR_SIZE: int

    @property
    def size(self) -> int: ...

    def read(self, offset: int, length: int) -> bytes: ...

    def write(self, offset: int, data: bytes) -> None: ...

    def erase(self, offset: int, length: int) -> None: ...
