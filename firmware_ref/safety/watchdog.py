"""SAFE-WATCHDOG: safety_feed_watchdog() and the expiry one-shot that runs beside the loop.

Armed on the first feed only; each feed re-arms one scheduler one-shot (a hardware timer), so
a stalled control loop is caught without its help. Knows nothing of what expiry does.
"""

from __future__ import annotations

from collections.abc import Callable

from firmware_ref.scheduler import Scheduler, Timer


class Watchdog:
    def __init__(
        self, scheduler: Scheduler, timeout_us: int, on_expire: Callable[[], None]
    ) -> None:
        self._scheduler = scheduler
        self.timeout_us = timeout_us
        self._on_expire = on_expire
        self._timer: Timer | None = None
        self.armed = False
        self.last_feed_us: int | None = None
        self.last_expiry_us: int | None = None
        self.expiries = 0

    @property
    def deadline_us(self) -> int | None:
        return None if self._timer is None else self._timer.deadline_us

    @property
    def fed_since_expiry(self) -> bool:
        """True unless it expired and nothing has fed it since (the stall is still going on)."""
        if self.last_expiry_us is None:
            return True
        return self.last_feed_us is not None and self.last_feed_us > self.last_expiry_us

    def safety_feed_watchdog(self) -> None:
        now = self._scheduler.clock.now_us()
        self.armed = True
        self.last_feed_us = now
        if self._timer is not None:
            self._timer.cancel()
        self._timer = self._scheduler.call_at(now + self.timeout_us, self._expired, "watchdog")

    feed = safety_feed_watchdog

    def disarm(self) -> None:
        """Power-down only: a running firmware never disarms its watchdog."""
        if self._timer is not None:
            self._timer.cancel()
        self._timer = None
        self.armed = False

    def _expired(self) -> None:
        self._timer = None
        self.last_expiry_us = self._scheduler.clock.now_us()
        self.expiries += 1
        self._on_expire()
