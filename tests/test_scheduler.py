from firmware_ref.hal import SteppedClock
from firmware_ref.scheduler import Scheduler, advance_to


def test_events_run_at_their_own_deadline_in_order() -> None:
    clock = SteppedClock()
    sched = Scheduler(clock)
    seen: list[tuple[str, int]] = []
    sched.call_every(10_000, lambda: seen.append(("tick", clock.now_us())), "tick")
    sched.call_at(25_000, lambda: seen.append(("once", clock.now_us())))
    advance_to(clock, sched, 30_000)
    assert seen == [("tick", 10_000), ("tick", 20_000), ("once", 25_000), ("tick", 30_000)]
    assert clock.now_us() == 30_000


def test_postponed_periodic_timer_resumes_from_the_stall() -> None:
    clock = SteppedClock()
    sched = Scheduler(clock)
    ticks: list[int] = []
    timer = sched.call_every(10_000, lambda: ticks.append(clock.now_us()))
    advance_to(clock, sched, 10_000)
    sched.postpone(timer, 55_000)
    advance_to(clock, sched, 70_000)
    assert ticks == [10_000, 55_000, 65_000]


def test_cancelled_timer_never_runs() -> None:
    clock = SteppedClock()
    sched = Scheduler(clock)
    ran: list[int] = []
    t = sched.call_later(5, lambda: ran.append(1))
    t.cancel()
    advance_to(clock, sched, 100)
    assert ran == []
    assert sched.next_deadline_us() is None
