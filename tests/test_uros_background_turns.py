"""BackgroundAgent lets a waiting caller in at the pump thread's next read slice: the pump
loop releases and re-takes the agent every 5 ms, and with a plain lock (CPython's are not
fair) a caller on a busy host could wait for seconds: a companion's service call then never
reached the board ("no reply from /safety/confirm_reset within 30 s")."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import Any

from rig.uros.agent import BackgroundAgent

DEADLINE_S = 30.0


class GatedAgent:
    """A SerialAgent stand-in whose pump blocks until the test opens its gate, and that
    records the order in which pumps and callers got the agent."""

    def __init__(self) -> None:
        self.order: list[str] = []
        self.gate = threading.Event()
        self.in_pump = threading.Event()

    def add_listener(self, listener: Callable[[Any], None]) -> Callable[[], None]:
        return lambda: None

    def pump(self) -> None:
        self.order.append("pump")
        self.in_pump.set()
        assert self.gate.wait(DEADLINE_S), "the test never opened the gate"
        self.gate.clear()

    def link_stats(self) -> dict[str, Any]:
        self.order.append("caller")
        return {}

    def close(self) -> None:
        pass


def _until(done: Callable[[], bool], what: str) -> None:
    deadline = time.monotonic() + DEADLINE_S
    while not done():
        assert time.monotonic() < deadline, what
        time.sleep(0.001)


def test_a_waiting_caller_gets_the_agent_before_the_next_pump() -> None:
    fake = GatedAgent()
    bg = BackgroundAgent(fake)  # type: ignore[arg-type]
    bg.start()
    try:
        for _ in range(20):
            _until(fake.in_pump.is_set, "the pump thread never pumped")
            fake.in_pump.clear()
            mark = len(fake.order)
            caller = threading.Thread(target=bg.link_stats)
            caller.start()
            _until(lambda: bg._callers == 1, "the caller never queued for the agent")
            fake.gate.set()  # the pump in progress ends; the caller is next, not a pump
            caller.join(DEADLINE_S)
            assert not caller.is_alive()
            assert fake.order[mark:mark + 1] == ["caller"], fake.order[mark - 1:]
    finally:
        bg._stop.set()
        fake.gate.set()
        bg.stop()


def test_the_pump_thread_goes_on_once_the_callers_are_done() -> None:
    fake = GatedAgent()
    bg = BackgroundAgent(fake)  # type: ignore[arg-type]
    bg.start()
    try:
        _until(fake.in_pump.is_set, "the pump thread never pumped")
        fake.in_pump.clear()
        caller = threading.Thread(target=bg.link_stats)
        caller.start()
        _until(lambda: bg._callers == 1, "the caller never queued for the agent")
        fake.gate.set()
        caller.join(DEADLINE_S)
        _until(fake.in_pump.is_set, "no pump after the caller left")
        assert fake.order[-2:] == ["caller", "pump"]
    finally:
        bg._stop.set()
        fake.gate.set()
        bg.stop()
