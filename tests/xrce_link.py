"""Test helper: a ClientSession and an Agent wired through framing over a seeded lossy link."""

from __future__ import annotations

import random
from dataclasses import dataclass, field

from firmware_ref.xrce.session import ClientConfig, ClientSession, Event
from rig.uros.xrce_agent import Agent


@dataclass
class LossyLink:
    """Flips bits and drops bytes with a seeded RNG; rates are per byte."""

    rng: random.Random
    bit_error_rate: float = 0.0  # probability a byte has one bit flipped
    drop_rate: float = 0.0
    corrupted: int = 0
    dropped: int = 0

    def carry(self, data: bytes) -> bytes:
        if not self.bit_error_rate and not self.drop_rate:
            return data
        out = bytearray()
        for byte in data:
            if self.rng.random() < self.drop_rate:
                self.dropped += 1
                continue
            if self.rng.random() < self.bit_error_rate:
                byte ^= 1 << self.rng.randrange(8)
                self.corrupted += 1
            out.append(byte)
        return bytes(out)


@dataclass
class Bench:
    client: ClientSession
    agent: Agent
    up: LossyLink
    down: LossyLink
    now_us: int = 0
    client_events: list[Event] = field(default_factory=list)
    agent_events: list[Event] = field(default_factory=list)
    agent_alive: bool = True

    def step(self, dt_us: int = 1_000) -> None:
        self.now_us += dt_us
        self.client.poll(self.now_us)
        up = self.up.carry(self.client.data_to_send())
        if self.agent_alive:
            if up:
                self.agent.receive_data(up, self.now_us)
            self.agent.poll(self.now_us)
            down = self.down.carry(self.agent.data_to_send())
            if down:
                self.client.receive_data(down, self.now_us)
        self.client_events.extend(self.client.events())
        self.agent_events.extend(self.agent.events())

    def run(self, duration_us: int, dt_us: int = 1_000) -> None:
        end = self.now_us + duration_us
        while self.now_us < end:
            self.step(dt_us)

    def run_until(self, predicate: object, timeout_us: int, dt_us: int = 1_000) -> bool:
        assert callable(predicate)
        end = self.now_us + timeout_us
        while self.now_us < end:
            self.step(dt_us)
            if predicate():
                return True
        return False


def make_bench(
    seed: int = 1,
    bit_error_rate: float = 0.0,
    drop_rate: float = 0.0,
    config: ClientConfig | None = None,
) -> Bench:
    rng = random.Random(seed)
    return Bench(
        ClientSession(config),
        Agent(),
        LossyLink(rng, bit_error_rate, drop_rate),
        LossyLink(rng, bit_error_rate, drop_rate),
    )
