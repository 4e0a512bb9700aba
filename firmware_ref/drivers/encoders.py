"""Wheel encoders on the PCNT units: signed 16-bit counters -> cumulative counts and rad/s.

Knows the counter width and the encoder/gear geometry; it knows nothing of motors, PWM or
control (the app decides when to sample and what to do with the speeds).

Counts per wheel revolution: 11 pulses per motor revolution (magnetic Hall encoder) x 4
(both edges of both quadrature channels) x 30 (gearbox) = 1320. At the motors' 45 rad/s
no-load wheel speed that is ~9450 counts/s, so the 16-bit counter wraps every ~3.5 s; any
sample interval under ~3.4 s (half the counter range at full speed) is unambiguous.
"""

from __future__ import annotations

import math

from firmware_ref.hal import PulseCounter
from firmware_ref.motion.mecanum import WheelSpeeds

ENCODER_PPR = 11
QUADRATURE_EDGES = 4
GEAR_RATIO = 30
COUNTS_PER_WHEEL_REV = ENCODER_PPR * QUADRATURE_EDGES * GEAR_RATIO  # 1320
COUNTER_MODULUS = 1 << 16


def wrap_delta(now: int, before: int) -> int:
    """The signed difference of two 16-bit counter readings, across a wrap."""
    return (now - before + COUNTER_MODULUS // 2) % COUNTER_MODULUS - COUNTER_MODULUS // 2


class Encoder:
    """One wheel's counter, extended to an unbounded cumulative count."""

    def __init__(self, counter: PulseCounter, counts_per_rev: int = COUNTS_PER_WHEEL_REV) -> None:
        self._counter = counter
        self.counts_per_rev = counts_per_rev
        self._last_raw = counter.get_count()
        self.counts = 0

    def update(self) -> int:
        """Read the counter; returns counts since the previous update (wrap-aware)."""
        raw = self._counter.get_count()
        delta = wrap_delta(raw, self._last_raw)
        self._last_raw = raw
        self.counts += delta
        return delta

    def counts_to_rad(self, counts: int) -> float:
        return counts * 2.0 * math.pi / self.counts_per_rev


class WheelEncoders:
    """The four wheel encoders, FL, FR, RL, RR."""

    def __init__(
        self,
        counters: tuple[PulseCounter, PulseCounter, PulseCounter, PulseCounter],
        counts_per_rev: int = COUNTS_PER_WHEEL_REV,
    ) -> None:
        self.wheels = tuple(Encoder(c, counts_per_rev) for c in counters)
        self.speeds = WheelSpeeds(0.0, 0.0, 0.0, 0.0)

    def update(self, interval_us: int) -> WheelSpeeds:
        """Sample all four counters; speeds (rad/s) are the counts since the last call over
        ``interval_us``, which the caller measured with its clock."""
        if interval_us <= 0:
            raise ValueError(f"sample interval must be positive, got {interval_us} us")
        scale = 2.0 * math.pi * 1_000_000 / interval_us
        fl, fr, rl, rr = (w.update() * scale / w.counts_per_rev for w in self.wheels)
        self.speeds = WheelSpeeds(fl, fr, rl, rr)
        return self.speeds

    @property
    def counts(self) -> tuple[int, int, int, int]:
        fl, fr, rl, rr = (w.counts for w in self.wheels)
        return fl, fr, rl, rr

    def wheel_angles_rad(self) -> WheelSpeeds:
        """Cumulative wheel rotation in radians (same NamedTuple shape as the speeds)."""
        fl, fr, rl, rr = (w.counts_to_rad(w.counts) for w in self.wheels)
        return WheelSpeeds(fl, fr, rl, rr)
