"""Front ultrasonic ranger (HC-SR04 style) over the RMT echo timer: ``ultrasonic_get_last``.

Knows the echo-width-to-distance conversion and the module's range; it knows nothing of when
to measure (the app's ``range_timer_callback`` triggers it) or what a close obstacle means.

d = width_us * 343 m/s / 2 (sound at 20 degC, out and back). Range 0.02 .. 4.0 m: an echo
shorter than 2 cm is reported as 2 cm (the module cannot resolve closer), longer than 4 m or
no echo at all (the module times out) is "nothing in range" (``None``). Trigger at most every
60 ms so a late echo of the previous ping is not taken for a new one.
"""

from __future__ import annotations

from firmware_ref.hal import EchoTimer

SPEED_OF_SOUND_MPS = 343.0
MIN_RANGE_M = 0.02
MAX_RANGE_M = 4.0
MIN_CYCLE_US = 60_000


def distance_to_echo_width_us(distance_m: float) -> int:
    """The echo width an obstacle at ``distance_m`` produces (the inverse, for models)."""
    return round(distance_m * 2.0 / SPEED_OF_SOUND_MPS * 1e6)


# Compared in whole microseconds, as the RMT measures, so 4.0 m itself is in range.
MAX_ECHO_WIDTH_US = distance_to_echo_width_us(MAX_RANGE_M)


def echo_width_to_m(width_us: int) -> float | None:
    """Distance for one echo width, clamped / rejected to the module's range."""
    if width_us > MAX_ECHO_WIDTH_US:
        return None
    distance = width_us * 1e-6 * SPEED_OF_SOUND_MPS / 2.0
    return min(MAX_RANGE_M, max(MIN_RANGE_M, distance))


class Ultrasonic:
    """The ranger behind an :class:`firmware_ref.hal.EchoTimer`."""

    def __init__(self, echo: EchoTimer) -> None:
        self._echo = echo

    def trigger(self) -> None:
        """Fire a ping; the result shows in :meth:`ultrasonic_get_last` once the echo ends."""
        self._echo.trigger()

    def ultrasonic_get_last(self) -> float | None:
        """Last completed range in metres, or ``None`` when nothing is within 4 m."""
        width = self._echo.echo_width_us()
        if width is None:
            return None
        return echo_width_to_m(width)
