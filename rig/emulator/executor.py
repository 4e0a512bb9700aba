"""The one thread that runs firmware and simulated hardware; every other thread posts to it.

Sockets, ptys and the bench API live on their own threads and hand work over as callables,
so the firmware port stays single-threaded exactly like its cooperative scheduler assumes.
On a real clock the thread also sleeps until the next timer is due; on a stepped clock time
moves only through :meth:`BoardExecutor.advance_us`.
"""

from __future__ import annotations

import functools
import queue
import threading
from collections.abc import Callable
from concurrent.futures import Future
from contextlib import AbstractContextManager, nullcontext
from typing import TypeVar

from firmware_ref.hal import Clock, SteppedClock
from firmware_ref.scheduler import Scheduler, advance_to

T = TypeVar("T")

# Upper bound on one idle wait so a stop request is noticed promptly even with no timers.
_MAX_IDLE_WAIT_S = 0.05
# A long stepped advance runs as jobs of this much board time each; the board lock is free
# between them, so other clients' operations and the network interleave with it.
ADVANCE_CHUNK_US = 100_000


# On the real clock a periodic timer more than this far behind skips its missed periods (a
# starved host must not replay them back to back while the bench waits for the board).
REAL_CLOCK_MAX_LAG_US = 100_000


class ExecutorStopped(RuntimeError):
    """The board thread is not running (the emulator is shutting down)."""


class BoardExecutor:
    def __init__(
        self,
        clock: Clock,
        scheduler: Scheduler,
        lock: AbstractContextManager[object] | None = None,
    ) -> None:
        self.clock = clock
        self.scheduler = scheduler
        # Held around every job and timer run, so threads that must touch the board directly
        # (the network host, the ROM loader) serialise with it.
        self._lock: AbstractContextManager[object] = lock if lock is not None else nullcontext()
        self.stepped = isinstance(clock, SteppedClock)
        self._inbox: queue.SimpleQueue[Callable[[], None] | None] = queue.SimpleQueue()
        self._thread: threading.Thread | None = None
        self._running = threading.Event()
        self.error: BaseException | None = None
        # Deadlines outside the scheduler that a stepped advance also stops at (the network
        # stack's telemetry, DTLS retransmission and authority timers): without them those
        # ran only when the network thread next woke, at whatever board time the advance
        # had reached by then (a 100 ms chunk: one telemetry datagram instead of two).
        self._timed: tuple[Callable[[], int | None], Callable[[], None]] | None = None

    # -- lifecycle ---------------------------------------------------------------------------
    def start(self) -> None:
        self._running.set()
        self._thread = threading.Thread(target=self._run, name="board", daemon=True)
        self._thread.start()

    def stop(self, timeout_s: float = 5.0) -> None:
        if not self._running.is_set():
            return
        self._running.clear()
        self._inbox.put(None)
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout_s)

    @property
    def running(self) -> bool:
        return self._running.is_set()

    def stop_at(self, next_deadline_us: Callable[[], int | None],
                on_deadline: Callable[[], None]) -> None:
        """Make stepped advances stop at ``next_deadline_us()`` too and run ``on_deadline``
        there, on this thread under the board lock, as if a timer had fired."""
        self._timed = (next_deadline_us, on_deadline)

    # -- posting work ------------------------------------------------------------------------
    def submit(self, fn: Callable[[], T]) -> Future[T]:
        """Run ``fn`` on the board thread; the future carries its result or exception."""
        if not self._running.is_set():
            raise ExecutorStopped("the emulated board is not running")
        future: Future[T] = Future()

        def job() -> None:
            if not future.set_running_or_notify_cancel():
                return
            try:
                future.set_result(fn())
            except BaseException as exc:  # handed to the caller, not lost
                future.set_exception(exc)

        if threading.current_thread() is self._thread:
            job()
        else:
            self._inbox.put(job)
        return future

    def call(self, fn: Callable[[], T], timeout_s: float = 10.0) -> T:
        return self.submit(fn).result(timeout_s)

    def advance_us(
        self, delta_us: int, timeout_s: float = 60.0, chunk_us: int = ADVANCE_CHUNK_US
    ) -> int:
        """Advance a stepped clock, running every timer at its own deadline; returns now.

        Off the board thread the advance is cut into ``chunk_us`` jobs, each posted when the
        previous one is done (``timeout_s`` bounds each), so a long advance never holds the
        board lock for longer than one chunk's worth of timers."""
        if not isinstance(self.clock, SteppedClock):
            raise ValueError("this emulator runs on real time; only a stepped clock advances")
        clock = self.clock

        def step(us: int) -> int:
            self._advance_to(clock, clock.now_us() + us)
            return clock.now_us()

        if threading.current_thread() is self._thread:
            return step(delta_us)
        left = delta_us
        now = clock.now_us()
        while True:
            us = min(left, max(1, chunk_us))
            now = self.call(functools.partial(step, us), timeout_s)
            left -= us
            if left <= 0:
                return now

    def _advance_to(self, clock: SteppedClock, t_us: int) -> None:
        timed = self._timed
        if timed is None:
            advance_to(clock, self.scheduler, t_us)
            return
        next_deadline_us, on_deadline = timed
        while True:
            deadline = next_deadline_us()
            if deadline is None or deadline > t_us:
                break
            advance_to(clock, self.scheduler, max(deadline, clock.now_us()))
            on_deadline()
            after = next_deadline_us()
            if after is not None and after <= clock.now_us():
                break  # still due at this instant: the network thread takes it from here
        advance_to(clock, self.scheduler, t_us)

    # -- the thread --------------------------------------------------------------------------
    def _wait_s(self) -> float | None:
        if self.stepped:
            return None
        deadline = self.scheduler.next_deadline_us()
        if deadline is None:
            return _MAX_IDLE_WAIT_S
        return min(_MAX_IDLE_WAIT_S, max(0.0, (deadline - self.clock.now_us()) / 1e6))

    def _run(self) -> None:
        try:
            while self._running.is_set():
                try:
                    job = self._inbox.get(timeout=self._wait_s())
                except queue.Empty:
                    job = None
                while job is not None:
                    with self._lock:
                        job()
                    try:
                        job = self._inbox.get_nowait()
                    except queue.Empty:
                        job = None
                if not self.stepped:
                    with self._lock:
                        self.scheduler.run_due(max_lag_us=REAL_CLOCK_MAX_LAG_US)
        except BaseException as exc:
            self.error = exc
            self._running.clear()
            raise
