"""SAFE-ESTOP input path: the button's edge "ISR" and its 50 ms debounce on a scheduler one-shot.

Turns raw edges into debounced pressed/released events; it knows nothing of states, motors
or the relay (the core decides what a press means).
"""

from __future__ import annotations

from collections.abc import Callable

from firmware_ref.scheduler import Scheduler, Timer


class EstopDebouncer:
    """The level must hold for ``debounce_us`` after the last edge before it counts.

    Each edge re-arms one one-shot (like restarting a hardware timer from the GPIO ISR), so
    the debounced event fires exactly ``debounce_us`` after the last bounce.
    """

    def __init__(
        self,
        scheduler: Scheduler,
        debounce_us: int,
        on_change: Callable[[bool], None],
        initial_pressed: bool = False,
    ) -> None:
        self._scheduler = scheduler
        self._debounce_us = debounce_us
        self._on_change = on_change
        self._timer: Timer | None = None
        self.raw_pressed = initial_pressed
        self.pressed = initial_pressed  # debounced
        self.last_edge_us: int | None = None
        self.edges = 0

    def reset_level(self, pressed: bool) -> None:
        """Take a level read directly (boot): no edge history, so no debounce applies."""
        self.raw_pressed = pressed
        self.pressed = pressed

    def on_edge(self, pressed: bool) -> None:
        """The GPIO ISR: called on every edge with the new level (as pressed/released)."""
        self.edges += 1
        self.raw_pressed = pressed
        self.last_edge_us = self._scheduler.clock.now_us()
        if self._timer is not None:
            self._timer.cancel()
        self._timer = self._scheduler.call_later(self._debounce_us, self._settled, "estop_debounce")

    def cancel(self) -> None:
        if self._timer is not None:
            self._timer.cancel()
        self._timer = None

    def _settled(self) -> None:
        self._timer = None
        if self.raw_pressed != self.pressed:
            self.pressed = self.raw_pressed
            self._on_change(self.pressed)
