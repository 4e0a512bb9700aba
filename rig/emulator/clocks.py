"""Clocks the emulator can run the firmware on: the OS monotonic clock, or a stepped one.

The firmware only ever sees :class:`firmware_ref.hal.Clock`; this module is the one place
the emulator reads the OS clock for it.
"""

from __future__ import annotations

import time

from firmware_ref.hal import SteppedClock

__all__ = ["MonotonicClock", "SteppedClock"]


class MonotonicClock:
    """Real time in integer microseconds since the emulator booted."""

    def __init__(self) -> None:
        self._origin_ns = time.monotonic_ns()

    def now_us(self) -> int:
        return (time.monotonic_ns() - self._origin_ns) // 1_000
