"""The E-stop mushroom button: two NC poles with contact bounce, one to the ESP32, one in the
relay coil supply.

Knows contacts and bounce; it drives the GPIO the firmware reads (whose edge callback is the
'ISR') and the relay's coil supply, and knows nothing of debouncing or safety states.

Polarity: both poles are normally closed. Released: the signal pole shorts GPIO4 to GND
(reads False) and the supply pole feeds the coils. Pressed: both open, the pull-up makes
GPIO4 read True and the coils lose their supply. A cut wire therefore reads "pressed" and
drops the relays. Each press and release bounces: a seeded number (1..3) of extra open/close
pairs at seeded instants inside ``bounce_window_us`` (5 ms), ending in the new state.
"""

from __future__ import annotations

import random
from collections.abc import Callable

from firmware_ref.scheduler import Scheduler, Timer
from rig.sim.gpio import SimDigitalIn

BOUNCE_WINDOW_US = 5_000


class SimButton:
    """The button's mechanics; ``contact_open`` is its electrical state right now."""

    def __init__(
        self,
        scheduler: Scheduler,
        signal: SimDigitalIn,
        coil_supply: Callable[[bool], None],
        seed: int = 0,
        bounce_window_us: int = BOUNCE_WINDOW_US,
        bounce: bool = True,
    ) -> None:
        self._scheduler = scheduler
        self._signal = signal
        self._coil_supply = coil_supply
        self._rng = random.Random(seed)
        self.bounce_window_us = bounce_window_us
        self.bounce = bounce
        self.pressed = False
        self.contact_open = False
        self._pending: list[Timer] = []
        self.last_edge_times_us: list[int] = []

    def _set_contact(self, open_: bool) -> None:
        self.contact_open = open_
        self._coil_supply(not open_)
        self._signal.set_level(open_)  # runs the firmware's edge callback

    def _edge_offsets_us(self) -> list[int]:
        """Instants (relative to the actuation) of every contact edge, first one at 0."""
        if not self.bounce:
            return [0]
        extra_pairs = self._rng.randint(1, 3)
        inner = sorted(self._rng.sample(range(50, self.bounce_window_us), 2 * extra_pairs))
        return [0, *inner]

    def _actuate(self, pressed: bool) -> None:
        if pressed == self.pressed:
            return
        self.pressed = pressed
        for timer in self._pending:
            timer.cancel()
        self._pending.clear()
        offsets = self._edge_offsets_us()
        now = self._scheduler.clock.now_us()
        self.last_edge_times_us = [now + o for o in offsets]
        # Edges alternate and the last one (an odd count in all) lands in the new state.
        for i, offset in enumerate(offsets):
            level = pressed if i % 2 == 0 else not pressed

            def edge(level: bool = level) -> None:
                self._set_contact(level)

            self._pending.append(self._scheduler.call_at(now + offset, edge, name="estop_edge"))

    def press(self) -> None:
        self._actuate(True)

    def release(self) -> None:
        self._actuate(False)
