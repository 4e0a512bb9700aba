"""HC-SR04-style ultrasonic module: trigger in, echo pulse out, width from the world's wall.

Knows the module's timing and range; it asks the world how far the wall is and knows nothing
of the RMT channel or the firmware that reads it.

Timing per ping: the module waits ~460 us (10 us trigger + 8 cycles at 40 kHz + its MCU),
then holds ECHO high for the round trip, width = 2 d / 343 m/s (5.83 us per mm). Nothing
within 4 m (or the wall more than 15 degrees off the beam axis): no echo, and the module
gives up after 38 ms. Closer than 2 cm: the transducer is still ringing and the module
reports its 2 cm minimum.
"""

from __future__ import annotations

from firmware_ref.drivers.ultrasonic import (
    MAX_RANGE_M,
    MIN_RANGE_M,
    distance_to_echo_width_us,
)
from rig.sim.world import World

BURST_DELAY_US = 460
NO_ECHO_TIMEOUT_US = 38_000


class SimUltrasonic:
    """The module as an :class:`rig.sim.gpio.EchoSource`; ``blind`` injects a dead sensor."""

    def __init__(self, world: World) -> None:
        self.world = world
        self.blind = False

    def echo_for_trigger(self, trigger_us: int) -> tuple[int, int | None]:
        distance = None if self.blind else self.world.sensor_range_m()
        if distance is None or distance > MAX_RANGE_M:
            return trigger_us + NO_ECHO_TIMEOUT_US, None
        width = distance_to_echo_width_us(max(MIN_RANGE_M, distance))
        return trigger_us + BURST_DELAY_US + width, width
