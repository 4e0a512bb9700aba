"""The rig's SerialAgent calling the firmware node's services through a port double on the
stepped clock: a request lost with a re-login is asked again, replies are never missed."""

from __future__ import annotations

import time

import pytest
from uros_harness import UrosBench, make_uros_bench

from firmware_ref.safety.state import SafetyState
from firmware_ref.uros.node import UrosConfig
from rig.uros.agent import SerialAgent


class BenchPort:
    """A PortLike over a UrosBench: each read moves board time 1 ms and returns what the
    node wrote; while ``deaf`` the node's bytes are thrown away (a pty nobody reads)."""

    def __init__(self, bench: UrosBench) -> None:
        self.bench = bench
        self.timeout: float | None = 0.0
        self.buffer = bytearray()
        self.deaf = False

    def _step(self) -> None:
        self.bench.runner.run_for_us(1_000)
        out = self.bench.uart.take()
        if not self.deaf:
            self.buffer += out

    @property
    def in_waiting(self) -> int:
        return len(self.buffer)

    def read(self, size: int = 1) -> bytes:
        if not self.buffer:
            self._step()
        data = bytes(self.buffer[:size])
        del self.buffer[:size]
        return data

    def write(self, data: bytes, /) -> int | None:
        if self.bench.node.running:
            self.bench.node.receive_data(data)
        return len(data)

    def close(self) -> None:
        pass


def _connected(uros_config: UrosConfig | None = None) -> tuple[UrosBench, BenchPort, SerialAgent]:
    bench = make_uros_bench(uros_config=uros_config)
    port = BenchPort(bench)
    agent = SerialAgent(port, clock=lambda: bench.runner.now_us)
    assert agent.run_until(
        lambda: bench.node.ready and bench.node.firmware.core.state is SafetyState.SAFETY_NORMAL,
        30.0,
    )
    agent.run_until(lambda: len(agent.agent.sessions) == 1 and bool(
        next(iter(agent.agent.sessions.values())).read_requests.get(
            next(s.replier for s in agent.services() if s.name == "/safety/get_speed_limit"))),
        10.0)
    return bench, port, agent


@pytest.mark.req("NET-UROS")
def test_set_then_get_speed_limit_each_answer_the_first_time() -> None:
    # state keep-alives every 200 ms: a pause of the agent fills the node's reliable history
    bench, _port, agent = _connected(UrosConfig(state_period_us=200_000))
    for limit in (0.5, 0.9, 0.7):
        assert agent.call("/safety/set_speed_limit", {"limit_mps": limit}, timeout_s=10.0) == {
            "success": True, "message": f"speed limit {limit:g} m/s"}
        got = agent.call("/safety/get_speed_limit", {}, timeout_s=10.0)
        assert got["limit_mps"] == pytest.approx(limit)
        agent.port.deaf = True  # type: ignore[attr-defined]
        for _ in range(800):  # the agent is not pumped for 0.8 s of board time
            agent.port.read(0)
        agent.port.deaf = False  # type: ignore[attr-defined]
    assert bench.node.stats.service_calls == 6


@pytest.mark.req("NET-UROS")
@pytest.mark.req("SAFE-RECOVERY")
def test_a_request_lost_with_the_client_s_relogin_is_asked_again() -> None:
    """The suites' thermal test: the agent was not pumped for seconds, the node gave it up
    and logs in again while the request (sent to the old session's stream) is lost."""
    bench, port, agent = _connected()
    port.deaf = True
    for _ in range(2_500):  # 2.5 s of silence: past the node's 2 s agent timeout
        port.read(0)
    port.deaf = False
    assert not bench.node.session.established
    started = time.monotonic()
    got = agent.call("/safety/get_speed_limit", {}, timeout_s=20.0)
    assert got["limit_mps"] == pytest.approx(1.0)
    assert time.monotonic() - started < 20.0
    assert bench.node.stats.service_calls == 1 and bench.node.stats.sessions == 2
