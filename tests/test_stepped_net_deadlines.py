"""On a stepped clock the network stack's own timers run at their exact board time: one long
advance sends every 20 Hz telemetry datagram, each stamped at its own 50 ms period, whatever
the network thread's wall-clock polling does meanwhile."""

from __future__ import annotations

import itertools
from collections.abc import Iterator
from pathlib import Path

import pytest

from rig.emulator.board import EmulatorOptions
from rig.emulator.process import InProcessEmulator
from rig.links.telemetry import TelemetryListener

PERIOD_US = 50_000


@pytest.fixture(scope="module")
def emulator(tmp_path_factory: pytest.TempPathFactory) -> Iterator[InProcessEmulator]:
    state = tmp_path_factory.mktemp("stepped-net")
    with InProcessEmulator(EmulatorOptions(state_dir=Path(state), pace=False)) as emu:
        yield emu


def test_one_long_advance_sends_every_telemetry_period(emulator: InProcessEmulator) -> None:
    board = emulator.board
    listener = TelemetryListener("127.0.0.1", board.telemetry_port)
    try:
        board.executor.advance_us(200_000)
        listener.drain()
        # one job, so the network thread cannot get a look in between: 1 s of board time
        board.executor.advance_us(1_000_000, chunk_us=1_000_000)
        stamps: list[int] = []
        while (message := listener.receive(2.0)) is not None:
            stamps.append(int(message.uptime_us))
            if len(stamps) >= 20:
                break
    finally:
        listener.close()
    assert len(stamps) == 20, stamps
    gaps = {b - a for a, b in itertools.pairwise(stamps)}
    assert gaps == {PERIOD_US}, sorted(gaps)
