"""Cooperative timers standing in for FreeRTOS tasks and esp_timer callbacks.

Events run in deadline order on whatever clock the board provides. The scheduler never reads
the OS clock and never sleeps: on a stepped clock the rig calls :func:`advance_to`; on a
real clock a runner thread calls :meth:`Scheduler.run_due` and sleeps until
:meth:`Scheduler.next_deadline_us` itself.
"""

from __future__ import annotations

import heapq
import itertools
from collections.abc import Callable
from dataclasses import dataclass, field

from firmware_ref.hal import Clock, SteppedClock


@dataclass(eq=False)
class Timer:
    """One scheduled callback; periodic when ``period_us`` is set (fixed rate, no drift)."""

    name: str
    callback: Callable[[], None]
    deadline_us: int
    period_us: int | None = None
    cancelled: bool = False
    _generation: int = field(default=0, repr=False)

    def cancel(self) -> None:
        self.cancelled = True


class Scheduler:
    """Deadline-ordered callbacks over an injected clock."""

    def __init__(self, clock: Clock) -> None:
        self.clock = clock
        self._heap: list[tuple[int, int, int, Timer]] = []
        self._seq = itertools.count()
        # real-clock runs only: periods a lagging periodic timer skipped (run_due max_lag_us)
        self.skipped_periods = 0

    def _push(self, timer: Timer) -> None:
        timer._generation += 1
        heapq.heappush(self._heap, (timer.deadline_us, next(self._seq), timer._generation, timer))

    def call_at(self, deadline_us: int, callback: Callable[[], None], name: str = "") -> Timer:
        timer = Timer(name or getattr(callback, "__name__", "timer"), callback, deadline_us)
        self._push(timer)
        return timer

    def call_later(self, delay_us: int, callback: Callable[[], None], name: str = "") -> Timer:
        return self.call_at(self.clock.now_us() + delay_us, callback, name)

    def call_every(
        self,
        period_us: int,
        callback: Callable[[], None],
        name: str = "",
        first_us: int | None = None,
    ) -> Timer:
        if period_us <= 0:
            raise ValueError(f"period must be positive, got {period_us} us")
        start = self.clock.now_us() + period_us if first_us is None else first_us
        timer = Timer(name or getattr(callback, "__name__", "timer"), callback, start, period_us)
        self._push(timer)
        return timer

    def postpone(self, timer: Timer, until_us: int) -> None:
        """Hold ``timer`` back until ``until_us`` (a stalled task); a periodic one resumes its
        period from there."""
        if timer.cancelled or until_us <= timer.deadline_us:
            return
        timer.deadline_us = until_us
        self._push(timer)

    def _prune(self) -> None:
        while self._heap:
            _, _, generation, timer = self._heap[0]
            if timer.cancelled or generation != timer._generation:
                heapq.heappop(self._heap)
            else:
                return

    def next_deadline_us(self) -> int | None:
        self._prune()
        return self._heap[0][0] if self._heap else None

    def run_due(self, max_lag_us: int | None = None) -> int:
        """Run every event whose deadline has passed on the clock; returns how many ran.

        ``max_lag_us`` (a real-clock runner's choice): a periodic timer that has fallen
        further behind than this skips the periods it missed, counted in
        :attr:`skipped_periods`, instead of running them all back to back. A host starved for a
        second would otherwise replay a second of 1 ms ticks while holding the board, fall
        further behind doing it, and never serve anything else."""
        ran = 0
        now = self.clock.now_us()
        while True:
            self._prune()
            if not self._heap or self._heap[0][0] > now:
                return ran
            _, _, _, timer = heapq.heappop(self._heap)
            if timer.period_us is not None:
                timer.deadline_us += timer.period_us
                lag = now - timer.deadline_us
                if max_lag_us is not None and lag > max_lag_us:
                    missed = lag // timer.period_us
                    timer.deadline_us += missed * timer.period_us
                    self.skipped_periods += missed
                self._push(timer)
            else:
                timer.cancelled = True
            timer.callback()
            ran += 1


def advance_to(clock: SteppedClock, scheduler: Scheduler, t_us: int) -> None:
    """Move a stepped clock to ``t_us``, running each event at exactly its own deadline."""
    while True:
        deadline = scheduler.next_deadline_us()
        if deadline is None or deadline > t_us:
            break
        clock.set_us(max(deadline, clock.now_us()))
        scheduler.run_due()
    clock.set_us(t_us)
