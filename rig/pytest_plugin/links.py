"""Link drivers the suites use on top of a target: the micro-ROS agent kept in step with a
stepped clock, a timeline sampler over the bench API's ground truth; plaintext UDP control
is ``rig.links.plaintext``.

They drive a target only through its public face (bench API, UART, UDP); nothing here knows
the firmware's internals.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from typing import Any, TypeVar

from rig.links.plaintext import PlaintextLink
from rig.pytest_plugin.recorder import Timeline, TimelineSample
from rig.target import Target
from rig.uros.agent import SerialAgent, UrosError

T = TypeVar("T")

# Board time the ticker adds per step while a UART exchange waits on a stepped target: the
# node's spin period, so a reply is never held back by more than one spin.
TICK_MS = 5.0


class UrosLink:
    """The rig's micro-ROS agent on a target's UART; on a stepped emulator board time moves
    only while an exchange is waiting (a ticker advances it in 5 ms steps)."""

    def __init__(self, target: Target, agent: SerialAgent) -> None:
        self.target = target
        self.agent = agent
        self.latest: dict[str, dict[str, Any]] = {}
        self._sessions_seen = -1  # the agent's login count when the graph was last complete

    @classmethod
    def open(cls, target: Target) -> UrosLink:
        return cls(target, SerialAgent(target.info.uart))

    @contextmanager
    def _time_moving(self) -> Iterator[None]:
        if not self.target.stepped:
            yield
            return
        stop = threading.Event()

        def tick() -> None:
            while not stop.is_set():
                self.target.wait(TICK_MS)
                time.sleep(0.001)

        thread = threading.Thread(target=tick, name="uros-ticker", daemon=True)
        thread.start()
        try:
            yield
        finally:
            stop.set()
            thread.join(5)

    def _run(self, fn: Callable[[], T]) -> T:
        with self._time_moving():
            return fn()

    def wait_graph(self, timeout_s: float = 10.0) -> None:
        """Until the node's session, its 6 topics and 4 services are on the agent."""

        def ready() -> bool:
            return (
                self.agent.has_client()
                and len(self.agent.topics()) >= 6
                and len(self.agent.services()) >= 4
            )

        with self._time_moving():
            if not self.agent.run_until(ready, timeout_s):
                raise UrosError(f"the micro-ROS node did not show its graph within {timeout_s} s")
        self._sessions_seen = self.agent.stats.sessions

    def _replier(self, service: str) -> bool:
        return any(entry.name == service for entry in self.agent.services())

    def call(
        self, service: str, request: Mapping[str, Any] | None = None, timeout_s: float = 3.0
    ) -> dict[str, Any]:
        """One service call and its reply, asked once: the node's services are not all
        repeatable (a second reset is refused), so the reply itself is what a suite judges."""

        def exchange() -> dict[str, Any]:
            # While nobody pumped the agent (a long probe on a stepped board) the node may
            # have given the silent agent up and logged in again: what it sent meanwhile is
            # read first, and a re-creation of its entities (the repliers' READ_DATA comes
            # last) is waited out before the request goes. With no new login and the replier
            # there, nothing is waited for: on a real clock a wait would spend the time the
            # call is about (the graph may never look settled while the node's reliable
            # samples are in flight, and the wait then lasts its whole 10 s).
            self.agent.pump(0)
            if self.agent.stats.sessions != self._sessions_seen or not self._replier(service):
                self.agent.wait_for_graph(timeout_s=10.0)
                self._sessions_seen = self.agent.stats.sessions
            return self.agent.call(service, request or {}, timeout_s=timeout_s)

        return self._run(exchange)

    def publish(self, topic: str, value: Mapping[str, Any]) -> int:
        return self._run(lambda: self.agent.publish(topic, value, timeout_s=5.0))

    def cmd_vel(self, vx: float, vy: float = 0.0, wz: float = 0.0) -> int:
        return self.publish(
            "/cmd_vel",
            {"linear": {"x": vx, "y": vy, "z": 0.0}, "angular": {"x": 0.0, "y": 0.0, "z": wz}},
        )

    def next_sample(self, topic: str, timeout_s: float = 5.0) -> dict[str, Any]:
        """The next sample the node publishes on ``topic`` (board time moves meanwhile)."""

        def take() -> dict[str, Any]:
            for sample in self.agent.echo(topic, count=1, timeout_s=timeout_s):
                return sample
            raise UrosError(f"no sample on {topic}")

        sample = self._run(take)
        self.latest[topic] = sample
        return sample

    def reopen(self) -> None:
        """A new agent on the same port (after a power cycle: the node logs in afresh)."""
        self.agent.close()
        self.agent = SerialAgent(self.target.info.uart)
        self.wait_graph()

    def close(self) -> None:
        self.agent.close()


# The suites' name for the rig's one plaintext client (velocity / soft_stop answer None when
# the robot sends nothing back, which is what the port does unless plaintext is enabled).
PlaintextControl = PlaintextLink


def motor_drive(gt: Mapping[str, Any]) -> float:
    """The largest |drive| over the four motors, 0 when motor power is cut."""
    if not gt.get("motor_power", True):
        return 0.0
    return max(abs(float(m["drive"])) for m in gt["motors"])


def safety_state(gt: Mapping[str, Any]) -> str:
    safety = gt.get("safety") or {}
    return str(safety.get("state", "OFF"))


class Probe:
    """Advances a target's time in control-period steps while sampling its ground truth into a
    :class:`Timeline`, so a timing rule is measured and plotted from what the bench saw."""

    def __init__(self, target: Target, timeline: Timeline, step_ms: float = 10.0) -> None:
        self.target = target
        self.timeline = timeline
        self.step_ms = step_ms
        self.t0_us: int | None = None

    def sample(self) -> dict[str, Any]:
        gt = self.target.ground_truth()
        now = int(gt["now_us"])
        if self.t0_us is None:
            self.t0_us = now
        self.timeline.samples.append(
            TimelineSample((now - self.t0_us) / 1000, safety_state(gt), motor_drive(gt))
        )
        return gt

    def now_ms(self) -> float:
        gt = self.target.ground_truth()
        if self.t0_us is None:
            self.t0_us = int(gt["now_us"])
        return (int(gt["now_us"]) - self.t0_us) / 1000

    def mark(self, label: str) -> float:
        t = self.now_ms()
        self.timeline.marks.append((t, label))
        return t

    def _step(self, index: int) -> None:
        self.target.wait(self.step_ms)
        if index % 50 == 49:
            self.on_idle()

    def on_idle(self) -> None:
        """Every 50 steps: let the test's links read what arrived (set by the plugin)."""

    def run(self, ms: float) -> dict[str, Any]:
        """Let ``ms`` pass in steps, sampling after each; returns the last ground truth."""
        gt = self.sample()
        steps = max(1, round(ms / self.step_ms))
        for i in range(steps):
            self._step(i)
            gt = self.sample()
        return gt

    def until(
        self, predicate: Callable[[dict[str, Any]], bool], limit_ms: float
    ) -> tuple[float | None, dict[str, Any]]:
        """Step until ``predicate(ground_truth)`` holds; (time in ms on the timeline or None
        if ``limit_ms`` ran out, the last ground truth)."""
        gt = self.sample()
        waited = 0.0
        i = 0
        while not predicate(gt):
            if waited >= limit_ms:
                return None, gt
            self._step(i)
            i += 1
            waited += self.step_ms
            gt = self.sample()
        return self.timeline.samples[-1].t_ms, gt
