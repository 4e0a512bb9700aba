"""The board lock hands itself over first come, first served, so a thread waiting for the board
(the bench supply switch, the ROM loader) is not kept out by the board thread taking the lock
again at once; and a real-clock scheduler that fell behind skips periods instead of replaying
them."""

from __future__ import annotations

import threading
import time

import pytest

from firmware_ref.hal import SteppedClock
from firmware_ref.scheduler import Scheduler
from rig.emulator.fair_lock import FairRLock

DEADLINE_S = 30.0


def test_a_waiter_gets_the_lock_before_the_holder_takes_it_again() -> None:
    lock = FairRLock()
    order: list[str] = []
    waiting = threading.Event()

    def waiter() -> None:
        waiting.set()
        with lock:
            order.append("waiter")

    with lock:
        thread = threading.Thread(target=waiter)
        thread.start()
        assert waiting.wait(DEADLINE_S)
        deadline = time.monotonic() + DEADLINE_S
        while not lock._waiting:  # the waiter is queued on the lock
            assert time.monotonic() < deadline
            time.sleep(0.001)
    # what the board thread does: release and take the lock again straight away
    for _ in range(50):
        with lock:
            order.append("holder")
    thread.join(DEADLINE_S)
    assert order[0] == "waiter", order[:5]


def test_it_is_reentrant_and_refuses_a_release_by_another_thread() -> None:
    lock = FairRLock()
    with lock, lock:
        errors: list[BaseException] = []

        def stranger() -> None:
            try:
                lock.release()
            except RuntimeError as exc:
                errors.append(exc)
            errors.append(AssertionError("acquired") if lock.acquire(timeout=0.05) else
                          RuntimeError("timed out"))

        t = threading.Thread(target=stranger)
        t.start()
        t.join(DEADLINE_S)
        assert [type(e) for e in errors] == [RuntimeError, RuntimeError]
    assert lock.acquire(blocking=False)  # free again after the two nested exits
    lock.release()
    with pytest.raises(RuntimeError):
        lock.release()


def test_a_timed_out_waiter_leaves_the_queue() -> None:
    lock = FairRLock()
    got: list[bool] = []
    with lock:
        t = threading.Thread(target=lambda: got.append(lock.acquire(timeout=0.05)))
        t.start()
        t.join(DEADLINE_S)
    assert got == [False] and not lock._waiting
    assert lock.acquire(blocking=False)
    lock.release()


def test_a_lagging_periodic_timer_skips_its_missed_periods_only_when_asked() -> None:
    clock = SteppedClock()
    runs: list[int] = []
    scheduler = Scheduler(clock)
    scheduler.call_every(1_000, lambda: runs.append(clock.now_us()))
    clock.set_us(500_000)  # a host starved for half a second
    assert scheduler.run_due() == 500  # exact catch-up, as the stepped clock relies on
    clock.set_us(1_000_000)
    runs.clear()
    # the oldest missed period and the one due now run; the 498 between them are skipped
    assert scheduler.run_due(max_lag_us=100_000) == 2
    assert runs == [1_000_000, 1_000_000] and scheduler.skipped_periods == 498
    assert scheduler.next_deadline_us() == 1_001_000  # still on its 1 ms grid
