"""Simulated ESP32-S3 peripherals behind the HAL: GPIO in/out, LEDC PWM, PCNT, RMT echo timer.

Each is the pin-level face of one peripheral; the parts wired to it (button, relay, motor
driver, ultrasonic module) drive or observe it and the firmware cannot tell it from silicon.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Protocol

from firmware_ref.hal import Clock, EdgeCallback

LEDC_RESOLUTION_BITS = 11  # 20 kHz from the 80 MHz APB clock leaves 11 bits of duty
PCNT_MODULUS = 1 << 16


class SimDigitalIn:
    """A GPIO input; a part sets its level and every edge calls the firmware's 'ISR'."""

    def __init__(self, level: bool = False) -> None:
        self._level = level
        self._callback: EdgeCallback | None = None
        self.edges = 0

    def read(self) -> bool:
        return self._level

    def set_edge_callback(self, callback: EdgeCallback | None) -> None:
        self._callback = callback

    def set_level(self, level: bool) -> None:
        if level == self._level:
            return
        self._level = level
        self.edges += 1
        if self._callback is not None:
            self._callback(level)


class SimDigitalOut:
    """A GPIO output; parts wired to it register listeners for its level changes."""

    def __init__(self, level: bool = False) -> None:
        self._level = level
        self._listeners: list[Callable[[bool], None]] = []

    def write(self, level: bool) -> None:
        level = bool(level)
        changed = level != self._level
        self._level = level
        if changed:
            for listener in self._listeners:
                listener(level)

    def level(self) -> bool:
        return self._level

    def on_change(self, listener: Callable[[bool], None]) -> None:
        self._listeners.append(listener)


class SimPwmOut:
    """One LEDC channel; the duty is quantised to the timer's resolution as LEDC does."""

    def __init__(self, resolution_bits: int = LEDC_RESOLUTION_BITS) -> None:
        self._steps = 1 << resolution_bits
        self._duty = 0.0

    def set_duty(self, duty: float) -> None:
        if not isinstance(duty, int | float) or not math.isfinite(duty) or not 0 <= duty <= 1:
            raise ValueError(f"PWM duty must be a number within 0.0..1.0, got {duty!r}")
        self._duty = round(duty * self._steps) / self._steps

    def duty(self) -> float:
        return self._duty


class SimPulseCounter:
    """A PCNT unit in x4 quadrature mode: signed 16-bit count that wraps (two's complement).

    The motor model feeds it fractional counts; the register holds the whole edges seen.
    """

    def __init__(self) -> None:
        self._position = 0.0
        self._zero = 0

    def add_counts(self, counts: float) -> None:
        self._position += counts

    @property
    def total_counts(self) -> int:
        """Edges since power-on, unwrapped (ground truth)."""
        return math.floor(self._position)

    def get_count(self) -> int:
        raw = (self.total_counts - self._zero) % PCNT_MODULUS
        return raw - PCNT_MODULUS if raw >= PCNT_MODULUS // 2 else raw

    def clear(self) -> None:
        self._zero = self.total_counts


class EchoSource(Protocol):
    """The ultrasonic module behind an RMT channel."""

    def echo_for_trigger(self, trigger_us: int) -> tuple[int, int | None]:
        """(time the measurement completes, echo width in us or None for no echo)."""
        ...


class SimEchoTimer:
    """RMT channel pair: emits the 10 us trigger and measures the echo pulse width.

    A trigger while a measurement is in flight is ignored, as the HC-SR04 ignores it.
    """

    def __init__(self, clock: Clock, source: EchoSource) -> None:
        self._clock = clock
        self._source = source
        self._pending: tuple[int, int | None] | None = None
        self._last: int | None = None
        self.triggers = 0

    def _settle(self) -> None:
        if self._pending is not None and self._clock.now_us() >= self._pending[0]:
            self._last = self._pending[1]
            self._pending = None

    def trigger(self) -> None:
        self._settle()
        if self._pending is not None:
            return
        self.triggers += 1
        self._pending = self._source.echo_for_trigger(self._clock.now_us())

    def echo_width_us(self) -> int | None:
        self._settle()
        return self._last

    @property
    def busy(self) -> bool:
        self._settle()
        return self._pending is not None
