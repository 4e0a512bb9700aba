"""Test helper: the firmware on a SimBoard with its micro-ROS node, wired to an XRCE Agent core
through an optional lossy byte link, all on one stepped clock."""

from __future__ import annotations

import random
from dataclasses import dataclass, field

from xrce_link import LossyLink

from firmware_ref.config import DEFAULT_CONFIG, FirmwareConfig
from firmware_ref.uros.node import UrosConfig, UrosNode
from firmware_ref.uros.transport import BufferUart
from firmware_ref.xrce.session import Event, split_sample_identity
from firmware_ref.xrce.types import TWIST, ServiceType, message_type_by_dds_name
from rig.sim.runner import SimRunner
from rig.uros.xrce_agent import Agent, DataWritten


@dataclass
class UrosBench:
    runner: SimRunner
    node: UrosNode
    uart: BufferUart
    agent: Agent
    up: LossyLink
    down: LossyLink
    agent_alive: bool = True
    step_us: int = 1_000
    events: list[Event] = field(default_factory=list)
    keys: int = 1
    # While set, the node's bytes wait (as in a pty nobody reads) and reach the agent at
    # the first step after it is cleared: an agent that is not pumped between exchanges.
    hold_uplink: bool = False
    held: bytearray = field(default_factory=bytearray)

    @property
    def now_us(self) -> int:
        return self.runner.now_us

    def step(self) -> None:
        self.runner.run_for_us(self.step_us)
        now = self.runner.now_us
        up = self.up.carry(self.uart.take())
        if not self.agent_alive:
            return
        if self.hold_uplink:
            self.held += up
            up = b""
        elif self.held:
            up = bytes(self.held) + up
            self.held.clear()
        if up:
            self.agent.receive_data(up, now)
        self.agent.poll(now)
        down = self.down.carry(self.agent.data_to_send())
        if down and self.node.running:
            self.node.receive_data(down)
        self.events.extend(self.agent.events())

    def run_ms(self, ms: float) -> None:
        end = self.runner.now_us + int(ms * 1000)
        while self.runner.now_us < end:
            self.step()

    def run_until(self, predicate: object, timeout_ms: float) -> bool:
        assert callable(predicate)
        end = self.runner.now_us + int(timeout_ms * 1000)
        while self.runner.now_us < end:
            self.step()
            if predicate():
                return True
        return False

    def samples(self, ros_topic: str) -> list[dict[str, object]]:
        out = []
        for e in self.events:
            if isinstance(e, DataWritten) and e.topic_name == "rt" + ros_topic:
                mt = message_type_by_dds_name(e.type_name)
                assert mt is not None, e.type_name
                out.append(mt.decode(e.data))
        return out

    def restart_agent(self) -> None:
        self.agent = Agent()

    def reboot_board(self) -> None:
        self.node.stop()
        firmware = self.runner.power_cycle()
        self.keys += 1
        self.node = UrosNode(
            firmware,
            self.runner.scheduler,
            self.uart,
            client_key=bytes((0x10, 0x20, 0x30, self.keys)),
            config=self.node.config,
        )
        self.node.start()


def make_uros_bench(
    seed: int = 1,
    bit_error_rate: float = 0.0,
    drop_rate: float = 0.0,
    config: FirmwareConfig = DEFAULT_CONFIG,
    uros_config: UrosConfig | None = None,
) -> UrosBench:
    runner = SimRunner("stepped", config=config, seed=seed)
    firmware = runner.boot()
    uart = BufferUart()
    node = UrosNode(firmware, runner.scheduler, uart, b"\x10\x20\x30\x01", uros_config)
    node.start()
    rng = random.Random(seed)
    return UrosBench(
        runner,
        node,
        uart,
        Agent(),
        LossyLink(rng, bit_error_rate, drop_rate),
        LossyLink(random.Random(seed + 1), bit_error_rate, drop_rate),
    )


def cmd_vel(bench: UrosBench, vx: float = 0.0, vy: float = 0.0, wz: float = 0.0) -> int:
    """One /cmd_vel from the agent side; returns how many readers took it."""
    data = TWIST.encode({"linear": {"x": vx, "y": vy}, "angular": {"z": wz}})
    return bench.agent.publish("rt/cmd_vel", data, bench.now_us)


def call(
    bench: UrosBench, service: str, st: ServiceType, request: dict[str, object], timeout_ms: float
) -> dict[str, object] | None:
    """Call a service through the agent core; the decoded response, or None on timeout."""
    seq = bench.agent.call_service(service, st.request.encode(request), bench.now_us)
    assert seq is not None, f"{service}: no replier with an active READ_DATA"
    start = len(bench.events)

    def reply() -> bytes | None:
        for e in bench.events[start:]:
            if isinstance(e, DataWritten) and e.topic_name == service:
                got, payload = split_sample_identity(e.data)
                if got == seq:
                    return payload
        return None

    if not bench.run_until(lambda: reply() is not None, timeout_ms):
        return None
    payload = reply()
    assert payload is not None
    return st.response.decode(payload)
